"""A TCP proxy that delays every byte it forwards by a settable time, for fault injection: the
services of a run dial the proxy, which dials the launcher's router, so every message of the
run crosses a link whose latency the test sets while the run goes on (a congested or
misrouted network; Linux's netem is not available in this kernel).

Each direction of each connection is one thread that reads what arrives, keeps it with the
time it arrived and writes it out once ``delay_s`` has passed since then: order is kept, and a
longer delay holds back everything behind it (as a queue in a router does). :meth:`cut`
severs every connection and refuses new ones for a while: what was on its way is lost (a
cable pulled, a switch restarting).
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections import deque


def _network_priority() -> None:
    """Run the calling thread under SCHED_FIFO above the services (priority 10): a network
    is not slowed by the load of the host it serves, and a starved proxy thread stalled a
    15 ms link for 270 ms under the test suite's load. Without the right to, it stays
    normal."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))


class DelayProxy:
    """Listens on 127.0.0.1:``port`` (0: a free one) and forwards to ``target`` (host, port)."""

    def __init__(self, target: tuple[str, int], port: int = 0) -> None:
        self.target = target
        self.delay_s = 0.0
        self._stop = threading.Event()
        self._listen = socket.create_server(("127.0.0.1", port))
        self._listen.settimeout(0.2)
        self.port = self._listen.getsockname()[1]
        self._socks: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self.forwarded = 0  # bytes
        self.refused = 0    # connections refused while cut
        self._cut_until = 0.0
        self._lock = threading.Lock()
        t = threading.Thread(target=self._accept, name="proxy-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def _accept(self) -> None:
        _network_priority()
        while not self._stop.is_set():
            try:
                client, _ = self._listen.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if time.monotonic() < self._cut_until:
                client.close()
                self.refused += 1
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=2.0)
            except OSError:
                client.close()
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(None)
            with self._lock:
                self._socks += [client, upstream]
            for src, dst in ((client, upstream), (upstream, client)):
                t = threading.Thread(target=self._pump, args=(src, dst), daemon=True,
                                     name="proxy-pump")
                t.start()
                self._threads.append(t)

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        """Read from src as it comes; a writer thread sends each chunk when it is due."""
        queue: deque[tuple[float, bytes]] = deque()  # (arrived at, bytes), in order
        cond = threading.Condition()
        done = [False]

        def writer() -> None:
            _network_priority()
            n = 0
            while True:
                with cond:
                    while not queue and not done[0]:
                        cond.wait(0.05)
                    if not queue and done[0]:
                        break
                    due, chunk = queue[0]
                    wait = due + self.delay_s - time.monotonic()
                    if wait > 0:
                        cond.wait(min(wait, 0.01))
                        continue
                    queue.popleft()
                try:
                    dst.sendall(chunk)
                    n += len(chunk)
                except OSError:
                    break
            with self._lock:
                self.forwarded += n
            with contextlib.suppress(OSError):
                dst.shutdown(socket.SHUT_WR)

        w = threading.Thread(target=writer, daemon=True, name="proxy-writer")
        w.start()
        _network_priority()
        while not self._stop.is_set():
            try:
                chunk = src.recv(65536)
            except OSError:
                break
            if not chunk:
                break
            with cond:
                queue.append((time.monotonic(), chunk))
                cond.notify()
        with cond:
            done[0] = True
            cond.notify()
        w.join(timeout=5.0)

    def cut(self, seconds: float) -> None:
        """Sever every connection now, and refuse new ones for ``seconds``."""
        self._cut_until = time.monotonic() + seconds
        with self._lock:
            socks, self._socks = list(self._socks), []
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()

    def close(self) -> None:
        self._stop.set()
        self._listen.close()
        with self._lock:
            socks = list(self._socks)
        for s in socks:
            with contextlib.suppress(OSError):
                s.close()
        for t in self._threads:
            t.join(timeout=2.0)
