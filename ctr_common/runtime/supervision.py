"""A service process does not outlive its launcher (docs/security.md, "Supervision").

Two mechanisms, one for each way a launcher can go:

* on the same host, :func:`die_with_parent` asks Linux to signal this process when its parent
  dies (``prctl(PR_SET_PDEATHSIG)``), SIGKILL of the launcher included: SIGKILL for a
  service that holds no hardware, which the kernel carries out whatever the process's threads
  are doing; SIGTERM, for an orderly hold, for one that does (the motor driver), with a thread
  that ends it one second later if it is still running;
* on any host, the service watches the launcher's liveliness token
  (:meth:`ctr_common.runtime.keys.Keys.launcher_alive`) and stops when it has been gone for
  :data:`LAUNCHER_GRACE_S` (:func:`watch_launcher`): Zenoh drops the token when the
  launcher's session ends, and also when this service's own link to the router drops, which
  a network glitch does; the service then reconnects (``BusConfig``: first retry after
  0.1 s) and sees the token again. Stopping at once made a 0.5 s cut of the link end every
  service of the run (tests/test_link_delay.py).

Each alone stops the service and thereby its commands: the driver's watchdog then holds the
axes.
"""

from __future__ import annotations

import ctypes
import faulthandler
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

import zenoh

__all__ = ["LAUNCHER_GRACE_S", "die_with_parent", "dump_stacks_later", "watch_launcher"]

#: how long (s) the launcher's token may be gone before a service stops: a link that drops
#: and reconnects comes back well within it; a launcher that died does not
LAUNCHER_GRACE_S = 1.0

_PR_SET_PDEATHSIG = 1


#: how long a process that holds hardware has after its parent's death to stop by itself
ORDERLY_STOP_S = 1.0
_EXIT_ARMED = threading.Event()
_TIMER_LOCK = threading.Lock()  # faulthandler keeps one timer: who sets it, and how


def die_with_parent(parent_pid: int | None, *, hard: bool = True) -> bool:
    """End this process when its parent (the launcher, pid ``parent_pid``) dies; at once if it
    is already gone. False where the OS has no such call.

    ``hard``: the kernel sends SIGKILL, which needs nothing of the process (one plant whose
    main thread sat in a futex wait outlived its SIGKILLed launcher under SIGTERM: its Python
    handler never ran). The cost is the tail of its recording. Otherwise SIGTERM, so that the
    process can stop in order (the driver holds its axes), and a thread that sees the parent
    gone arms faulthandler's watchdog, a C thread that dumps every thread's stack to stderr
    and exits the process ``ORDERLY_STOP_S`` later, if the orderly stop has not by then.
    """
    if parent_pid is None or not sys.platform.startswith("linux"):
        return False
    sig = signal.SIGKILL if hard else signal.SIGTERM
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if not hard:
        threading.Thread(target=_exit_after_parent, args=(parent_pid,), daemon=True,
                         name="die-with-parent").start()
    if os.getppid() != parent_pid:  # it died before the call above
        os.kill(os.getpid(), sig)
    return True


def _exit_after_parent(parent_pid: int, poll_s: float = 0.1) -> None:
    while os.getppid() == parent_pid:
        time.sleep(poll_s)
    print(f"the launcher (pid {parent_pid}) is gone: this process ends in "
          f"{ORDERLY_STOP_S:g} s unless it stops by itself", file=sys.stderr, flush=True)
    with _TIMER_LOCK:  # dump_stacks_later must not replace this timer
        _EXIT_ARMED.set()
        faulthandler.dump_traceback_later(ORDERLY_STOP_S, exit=True)


#: a service asked to stop that is still running this much later dumps its threads' stacks
#: (the launcher's SIGKILL follows at 5 s)
STOP_DUMP_S = 4.0


def dump_stacks_later(after_s: float = STOP_DUMP_S) -> None:
    """If this process is still running ``after_s`` from now, write every thread's stack to
    stderr (the service's log), from faulthandler's C thread, which needs no interpreter lock.
    Called when a stop is asked: a plant once kept running past the launcher's grace and was
    SIGKILLed without a word of where it was. (Does nothing once the parent-death exit is
    armed: faulthandler keeps a single timer.)"""
    if not _TIMER_LOCK.acquire(timeout=0.05):  # (a signal handler must not wait long)
        return
    try:
        if not _EXIT_ARMED.is_set():
            faulthandler.dump_traceback_later(after_s, exit=False)
    finally:
        _TIMER_LOCK.release()


def watch_launcher(session: zenoh.Session, key: str, on_gone: Callable[[], None],
                   grace_s: float = LAUNCHER_GRACE_S,
                   on_note: Callable[[str], None] | None = None) -> zenoh.Subscriber:
    """Call ``on_gone()`` once the launcher's token ``key``, after it was seen, has been gone
    for ``grace_s`` without coming back; ``on_note(text)`` (optional) hears of a token that
    went and came back. Returns the liveliness subscriber (undeclare it when done)."""
    seen = threading.Event()
    lock = threading.Lock()
    pending: list[threading.Timer] = []
    went = [0.0]

    def gone() -> None:
        with lock:
            if not pending:
                return  # back meanwhile
            pending.clear()
        on_gone()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.set()
                if pending:
                    pending.pop().cancel()
                    if on_note is not None:
                        on_note(f"the launcher's token is back after "
                                f"{time.monotonic() - went[0]:.2f} s (a link that dropped)")
                return
            if not seen.is_set() or pending:
                return
            went[0] = time.monotonic()
            timer = threading.Timer(grace_s, gone)
            timer.daemon = True
            pending.append(timer)
            timer.start()
        if on_note is not None:
            on_note(f"the launcher's token is gone: stopping unless it is back within "
                    f"{grace_s:g} s")

    return session.liveliness().declare_subscriber(key, on_sample, history=True)
