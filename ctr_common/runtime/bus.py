"""Zenoh plumbing: sessions from config, the key space, typed inboxes, liveliness, queries.

Facts this is built on (docs/architecture.md): loopback has no multicast, so every
session gets explicit endpoints and multicast scouting is off unless asked for; one session
listens (the launcher's, or a router) and the others connect. Queryables on one key all get
every query, so work is split by the requester across per-worker keys found through
liveliness tokens. Sessions are closed by their owners (``with open_session(cfg) as s:``).
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from ctr_common.runtime.messages import Message, MessageError, decode, encode

__all__ = [
    "HOST",
    "BusConfig",
    "Inbox",
    "Sender",
    "SenderGuard",
    "age_s",
    "live_names",
    "open_session",
    "request",
    "service_bus",
    "wait_first",
    "wait_listening",
    "wait_tick",
]

MODES = ("peer", "client", "router")


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip().replace("-", "")
    except OSError:  # no boot id: no receiver trusts this process's monotonic stamps
        return "unknown-" + uuid.uuid4().hex


#: this host's boot id, which every message sent from here carries (``Message.host``):
#: processes of one boot share CLOCK_MONOTONIC, so a receiver with the same id can tell how
#: long a message has been on its way (network namespaces of one machine share it too)
HOST = _boot_id()


def age_s(msg: Message, received_at: float, now: float | None = None) -> float:
    """How old ``msg`` is (s) at ``now`` (``time.monotonic()``; default: now): since it was
    sent when its sender shares this host's monotonic clock, else since it arrived
    (``received_at``, monotonic). A slow link makes a message old before it arrives, however
    regularly such messages keep coming."""
    now = time.monotonic() if now is None else now
    return now - (msg.mono if msg.host == HOST else received_at)


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus: Zenoh mode and explicit endpoints (``tcp/127.0.0.1:7447``).

    ``listen`` endpoints accept connections, ``connect`` endpoints are dialled; ``multicast``
    turns scouting on (off by default: loopback has none, and labs' networks often block it).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool = False
    # further Zenoh settings (path -> value): a run member's id, credentials and access
    # control (:meth:`ctr_common.runtime.security.RunSecrets.zenoh_settings`); never on a
    # command line
    settings: tuple[tuple[str, Any], ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"bus mode {self.mode!r} is not one of {', '.join(MODES)}")
        for ep in (*self.listen, *self.connect):
            if not isinstance(ep, str) or "/" not in ep:
                raise ValueError(f"bus endpoint {ep!r} is not like 'tcp/127.0.0.1:7447'")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BusConfig:
        unknown = set(d) - {"mode", "listen", "connect", "multicast"}
        if unknown:
            raise ValueError(f"[bus] unknown key(s) {sorted(unknown)}; valid: mode, listen, "
                             "connect, multicast")
        return cls(mode=d.get("mode", "peer"), listen=tuple(d.get("listen", ())),
                   connect=tuple(d.get("connect", ())), multicast=bool(d.get("multicast", False)))

    def with_settings(self, settings: dict[str, Any]) -> BusConfig:
        """The same bus with further Zenoh settings (path -> JSON-able value)."""
        return BusConfig(mode=self.mode, listen=self.listen, connect=self.connect,
                         multicast=self.multicast,
                         settings=(*self.settings, *settings.items()))

    def to_args(self) -> list[str]:
        """Command-line form, for the launcher to pass to a service."""
        return ["--bus", json.dumps({"mode": self.mode, "listen": list(self.listen),
                                     "connect": list(self.connect),
                                     "multicast": self.multicast})]

    def zenoh_config(self) -> zenoh.Config:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.connect:
            # a link that dropped is dialled again after 0.1 s, then at most every second
            # (Zenoh's default first retry is after 1 s: longer than the services wait for
            # the launcher's token to come back, supervision.LAUNCHER_GRACE_S)
            cfg.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
        if self.mode == "peer":
            # of two peers that learn of each other, only the one with the greater ZID dials:
            # when both dialled, 22-28 handshakes of a run were refused ("close (INVALID) in
            # response to an OpenSyn"), and a pair could stay unlinked for the whole run, its
            # messages lost (docs/architecture.md, "Bus")
            cfg.insert_json5("scouting/gossip/autoconnect_strategy", json.dumps(
                {"peer": {"to_peer": "greater-zid", "to_router": "always"}}))
        for path, value in self.settings:
            cfg.insert_json5(path, json.dumps(value))
        return cfg


def service_bus(run_bus: BusConfig) -> BusConfig:
    """How a service that the launcher starts joins the run's bus.

    ``run_bus`` is the deploy's ``[bus]``: the launcher's own session is a router on its
    ``listen`` endpoints, and a service dials ``connect`` (or, without it, those endpoints).
    Mode ``peer``: the service also listens on an ephemeral port of the same host, learns the
    other services' endpoints from the router (gossip) and links to each directly, so a
    message makes one hop. Mode ``client``: every message passes through the router.
    """
    if run_bus.mode not in ("peer", "client"):
        raise ValueError(f"[bus] mode {run_bus.mode!r}: services join as 'peer' or 'client' "
                         "(the launcher's session is always the router)")
    listen = (tuple(ep.rsplit(":", 1)[0] + ":0" for ep in run_bus.listen)
              if run_bus.mode == "peer" else ())
    return BusConfig(mode=run_bus.mode, listen=listen,
                     connect=run_bus.connect or run_bus.listen, multicast=run_bus.multicast)


def open_session(cfg: BusConfig, wait_s: float = 0.0) -> zenoh.Session:
    """Open a session (use it as a context manager so that it is closed).

    ``wait_s`` > 0: first wait up to that long for one of the endpoints ``cfg`` dials to
    accept a TCP connection (a remote worker started before the launcher's router listens),
    then open once. A router that is up but refuses the session (credentials, certificate)
    is not retried: that :class:`zenoh.ZError` is raised at once.
    """
    if wait_s > 0 and cfg.connect:
        wait_listening(cfg.connect, wait_s)
    return zenoh.open(cfg.zenoh_config())


def wait_listening(endpoints: tuple[str, ...], wait_s: float) -> bool:
    """Whether one of ``endpoints`` (``tcp/`` or ``tls/HOST:PORT``) accepts a TCP connection
    within ``wait_s`` seconds (tried every 0.2 s; other protocols count as listening)."""
    import socket

    addrs = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.partition("#")[0].rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit():
            return True
        addrs.append((host.strip("[]"), int(port)))
    deadline = time.monotonic() + wait_s
    while True:
        for addr in addrs:
            try:
                with socket.create_connection(addr, timeout=0.5):
                    return True
            except OSError:
                pass
        if time.monotonic() + 0.2 > deadline:
            return False
        time.sleep(0.2)


@dataclass
class Sender:
    """What a sender puts in every message it publishes (docs/security.md): the run id, its
    own source id (drawn once) and a sequence number that increases by one per message, with
    the wall-clock stamp and the monotonic one of this host (:data:`HOST`). The receiving
    end's :class:`SenderGuard` checks them; :func:`age_s` reads the monotonic one."""

    run_id: str
    source: str = field(default_factory=lambda: uuid.uuid4().hex[:16])
    seq: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def encode(self, msg: Message) -> bytes:
        """``msg`` stamped as this sender's next message, encoded (one thread only; a sender
        used by several threads sends with :meth:`send`)."""
        self.seq += 1
        msg.seq, msg.stamp, msg.mono, msg.host = self.seq, time.time(), time.monotonic(), HOST
        msg.run_id, msg.source = self.run_id, self.source
        return encode(msg)

    def send(self, put: Callable[[bytes], None], msg: Message) -> None:
        """Stamp, encode and ``put`` ``msg`` under one lock, so that messages leave in the
        order of their sequence numbers whatever threads send them (a receiver refuses a
        lower number after a higher one: two camera callbacks of the triangulation lost a
        tip that way)."""
        with self._lock:
            put(self.encode(msg))


@dataclass
class SenderGuard:
    """The application-level check of a receiver's inputs (docs/security.md).

    A message is refused when it belongs to another run (``run_id``), when its sequence
    number does not increase over the last one accepted from its source (a replay, or out of
    order), and, with ``single_source``, when it comes from another source than the first one
    accepted (a second controller). Call :meth:`check` once per message, in arrival order.
    """

    run_id: str
    single_source: bool = False
    source: str = ""   # the source adopted (single_source), "" until the first message
    _last: dict[str, int] = field(default_factory=dict)

    def check(self, msg: Message) -> str:
        """"" if ``msg`` is accepted (and recorded), else why it is refused."""
        if msg.run_id != self.run_id:
            return f"message of run {msg.run_id!r}, not of this run ({self.run_id!r})"
        if not msg.source:
            return "message without a source"
        if self.single_source and self.source and msg.source != self.source:
            return (f"second source {msg.source!r}: only {self.source!r}, the first, is "
                    "obeyed")
        last = self._last.get(msg.source, -1)
        if msg.seq <= last:
            return f"seq {msg.seq} after {last} from {msg.source!r}: replayed or out of order"
        self._last[msg.source] = msg.seq
        self.source = self.source or msg.source
        return ""


#: payloads a newest-only inbox keeps for its decoder (the newest valid one among them wins)
NEWEST_KEPT = 4


@dataclass
class Inbox:
    """A typed subscriber: decodes and validates every sample, keeps the latest good one.

    Rejected payloads (garbage, wrong type or version, NaN, refused by ``guard`` or
    ``accept``) are counted and reported through ``on_reject(reason)``; the subscriber keeps
    running. ``wait(pred, timeout)`` blocks until a message satisfying ``pred`` has arrived.
    With ``max_transit_s`` (> 0) a message sent from this host that was on its way longer is
    refused as too old to act on (:func:`age_s`).

    With ``newest_only``, Zenoh's delivery thread only keeps the newest payloads (the last
    ``NEWEST_KEPT``), and a thread of the inbox decodes and checks them newest first, acting on
    the first valid one (``on_message`` runs for it alone: a burst never becomes a backlog).
    A payload pushed out of the kept ones before that thread saw it is checked as it leaves,
    and kept aside if valid, so that no burst of bad payloads after a valid one, however long,
    makes it lost: the newest valid payload is always the one acted on next.
    """

    session: zenoh.Session
    key: str
    kind: type[Message]
    on_reject: Callable[[str], None] = lambda reason: None
    on_message: Callable[[Message], None] | None = None
    accept: Callable[[Message], str] | None = None  # returns "" or why the message is refused
    guard: SenderGuard | None = None
    newest_only: bool = False
    max_transit_s: float = 0.0     # > 0: refuse messages longer than this on their way
    latest: Message | None = None
    received_at: float = 0.0       # monotonic clock, for ages
    rejected: int = 0
    count: int = 0
    dropped: int = 0               # newest_only: payloads overtaken before they were decoded
    _cond: threading.Condition = field(default_factory=threading.Condition)
    latency_s: deque = field(default_factory=lambda: deque(maxlen=5000))

    def __post_init__(self) -> None:
        self._raw: deque[tuple[int, bytes]] = deque()  # (arrival number, payload)
        self._arrived = 0        # payloads arrived (newest_only)
        self._acted = -1         # arrival number of the newest payload acted on
        self._aside: tuple[int, Message] | None = None  # newest valid one pushed out
        self._raw_cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None
        if self.newest_only:
            self._thread = threading.Thread(target=self._drain, daemon=True,
                                            name=f"inbox {self.key}")
            self._thread.start()
            self._sub = self.session.declare_subscriber(self.key, self._keep_newest)
        else:
            self._sub = self.session.declare_subscriber(self.key, self._on_sample)

    def _keep_newest(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        out = None
        with self._raw_cond:
            self._raw.append((self._arrived, raw))
            self._arrived += 1
            if len(self._raw) > NEWEST_KEPT:
                out = self._raw.popleft()  # overtaken before the inbox's thread saw it
            self._raw_cond.notify()
        if out is None:
            return
        msg = self._checked(out[1])  # as it leaves: a valid one is kept aside, not lost
        with self._raw_cond:
            if msg is None:
                self.dropped += 1
            elif out[0] > self._acted and (self._aside is None or out[0] > self._aside[0]):
                if self._aside is not None:
                    self.dropped += 1
                self._aside = (out[0], msg)
                # the inbox's thread may have emptied the kept ones and gone back to waiting
                # since the notify above: without this one, the valid payload set aside
                # waited for the next arrival (a lockstep command in a flood, for ever)
                self._raw_cond.notify()
            else:
                self.dropped += 1

    def _drain(self) -> None:
        while True:
            with self._raw_cond:
                while not self._raw and self._aside is None and not self._closed:
                    self._raw_cond.wait()
                if self._closed:
                    return
                pending = list(self._raw)
                self._raw.clear()
                aside, self._aside = self._aside, None
            # newest first; the first valid one is acted on, the older ones are overtaken
            for i, (number, raw) in enumerate(reversed(pending)):
                msg = self._checked(raw)
                if msg is not None:
                    self._act(number, msg, overtaken=len(pending) - 1 - i + (aside is not None))
                    break
            else:
                if aside is not None:
                    self._act(aside[0], aside[1], overtaken=0)

    def _act(self, number: int, msg: Message, overtaken: int) -> None:
        with self._raw_cond:
            if number <= self._acted:  # a newer one was acted on meanwhile
                self.dropped += 1
                return
            self._acted = number
            self.dropped += overtaken
        self._keep(msg)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._on_payload(sample.payload.to_bytes())

    def _on_payload(self, raw: bytes) -> bool:
        """Decode, check and keep one payload; whether it was accepted."""
        msg = self._checked(raw)
        if msg is None:
            return False
        self._keep(msg)
        return True

    def _checked(self, raw: bytes) -> Message | None:
        """The payload decoded and checked (guard, accept), or None with the rejection
        counted and reported."""
        try:
            msg = decode(raw, self.kind)
            why = self.guard.check(msg) if self.guard is not None else ""
            if not why and self.max_transit_s > 0:
                late = age_s(msg, time.monotonic())  # arriving now: its time in transit
                if late > self.max_transit_s:
                    why = (f"{1e3 * late:.0f} ms in transit (more than "
                           f"{1e3 * self.max_transit_s:.0f} ms): too old to act on")
            if not why and self.accept is not None:
                why = self.accept(msg)
        except MessageError as exc:
            why = str(exc)
        except Exception as exc:  # a consumer never dies of a payload
            why = f"undecodable payload: {type(exc).__name__}: {exc}"
        if why:
            with self._cond:
                self.rejected += 1
            self.on_reject(f"{self.key}: rejected: {why}")
            return None
        return msg

    def _keep(self, msg: Message) -> None:
        """Make ``msg`` the latest and hand it to ``on_message``."""
        with self._cond:
            self.latest = msg
            self.received_at = time.monotonic()
            self.count += 1
            # against the sender's wall-clock stamp: same-host clocks only, and a statistic
            # only (a stepped wall clock spoils the samples in flight, decides nothing)
            self.latency_s.append(time.time() - msg.stamp)
            self._cond.notify_all()
        if self.on_message is not None:
            self.on_message(msg)

    def wait(self, pred: Callable[[Message], bool], timeout_s: float) -> Message | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.latest is None or not pred(self.latest):
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self.latest

    def fresh(self, max_age_s: float) -> Message | None:
        """The latest message if it is at most ``max_age_s`` old (:func:`age_s`: since it
        was sent, on this host), else None (stale)."""
        return self.fresh_with_arrival(max_age_s)[0]

    def fresh_with_arrival(self, max_age_s: float) -> tuple[Message | None, float]:
        """Like :meth:`fresh`, with when the message arrived (``time.monotonic()``, s)."""
        with self._cond:
            if self.latest is None or age_s(self.latest, self.received_at) > max_age_s:
                return None, 0.0
            return self.latest, self.received_at

    def latency_ms(self) -> tuple[float, float]:
        """Median and p99 transport latency (publish stamp to delivery, ms; same host)."""
        with self._cond:
            lat = sorted(self.latency_s)
        if not lat:
            return float("nan"), float("nan")
        return 1e3 * lat[len(lat) // 2], 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))]

    def close(self) -> None:
        self._sub.undeclare()
        with self._raw_cond:
            self._closed = True
            self._raw_cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def wait_tick(inboxes: list[Inbox], tick: int, timeout_s: float) -> Message | None:
    """The message of ``tick`` from whichever inbox gets it first (e.g. a tip measurement, or
    the notice that there is none); the first inbox is waited on, the others polled every
    20 ms. None after ``timeout_s``."""
    first, rest = inboxes[0], inboxes[1:]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = first.wait(lambda m: m.tick >= tick, 0.02)
        if m is not None and m.tick == tick:
            return m
        for inbox in rest:
            other = inbox.latest
            if other is not None and other.tick == tick:
                return other
    return None


def wait_first(inboxes: dict[str, Inbox], timeout_s: float, stop: threading.Event) -> str | None:
    """Wait until every inbox has had a message; the name of the first one that had none
    within ``timeout_s`` (from the call), or None. Returns "" if ``stop`` is set first."""
    t0 = time.monotonic()
    for name, inbox in inboxes.items():
        while inbox.wait(lambda m: True, 0.1) is None:
            if stop.is_set():
                return ""
            if time.monotonic() - t0 > timeout_s:
                return name
    return None


def request(session: zenoh.Session, key: str, payload: bytes, timeout_s: float
            ) -> list[bytes]:
    """Send one query and collect every OK reply before the timeout (errors are skipped)."""
    replies = session.get(key, payload=payload, timeout=timeout_s,
                          target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    out = []
    for reply in replies:
        if reply.ok is not None:
            out.append(reply.ok.payload.to_bytes())
    return out


def live_names(session: zenoh.Session, prefix: str, timeout_s: float = 1.0) -> list[str]:
    """Names under ``prefix`` (``ctr/<robot>/alive/model_worker``) with a live token."""
    names = []
    for reply in session.liveliness().get(prefix + "/**", timeout=timeout_s):
        if reply.ok is not None:
            key = str(reply.ok.key_expr)
            names.append(key[len(prefix) + 1:])
    return sorted(set(names))
