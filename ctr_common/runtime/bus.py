"""Zenoh plumbing: sessions from config, the key space, typed inboxes, liveliness, queries.

Facts this is built on (docs/architecture.md, measured here): loopback has no multicast, so every
session gets explicit endpoints and multicast scouting is off unless asked for; one session
listens (the launcher's, or a router) and the others connect. Queryables on one key all get
every query, so work is split by the requester across per-worker keys found through
liveliness tokens. Sessions are closed by their owners (``with open_session(cfg) as s:``).
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ctr_common.runtime.messages import Message, MessageError, decode

__all__ = [
    "BusConfig",
    "Inbox",
    "live_names",
    "open_session",
    "request",
    "service_bus",
    "wait_first",
    "wait_tick",
]

MODES = ("peer", "client", "router")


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


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session (use it as a context manager so that it is closed)."""
    return zenoh.open(cfg.zenoh_config())


@dataclass
class Inbox:
    """A typed subscriber: decodes and validates every sample, keeps the latest good one.

    Rejected payloads (garbage, wrong type or version, NaN) are counted and reported through
    ``on_reject(reason)``; the subscriber keeps running. ``wait(pred, timeout)`` blocks until
    a message satisfying ``pred`` has arrived.
    """

    session: zenoh.Session
    key: str
    kind: type[Message]
    on_reject: Callable[[str], None] = lambda reason: None
    on_message: Callable[[Message], None] | None = None
    accept: Callable[[Message], str] | None = None  # returns "" or why the message is refused
    latest: Message | None = None
    received_at: float = 0.0       # monotonic clock, for ages
    received_stamp: float = 0.0    # wall clock, to compare with the sender's stamp
    rejected: int = 0
    count: int = 0
    _cond: threading.Condition = field(default_factory=threading.Condition)
    latency_s: deque = field(default_factory=lambda: deque(maxlen=5000))

    def __post_init__(self) -> None:
        self._last_seq = -1
        self._sub = self.session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.kind)
            why = self.accept(msg) if self.accept is not None else ""
        except MessageError as exc:
            why = str(exc)
        except Exception as exc:  # a consumer never dies of a payload
            why = f"undecodable payload: {type(exc).__name__}: {exc}"
        if why:
            with self._cond:
                self.rejected += 1
            self.on_reject(f"{self.key}: rejected: {why}")
            return
        with self._cond:
            self.latest = msg
            self.received_at = time.monotonic()
            self.received_stamp = time.time()
            self.count += 1
            self.latency_s.append(self.received_stamp - msg.stamp)  # same-host clocks only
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
        """The latest message if it arrived within ``max_age_s``, else None (stale)."""
        return self.fresh_with_stamp(max_age_s)[0]

    def fresh_with_stamp(self, max_age_s: float) -> tuple[Message | None, float]:
        """Like :meth:`fresh`, with the wall-clock time the message was received."""
        with self._cond:
            if self.latest is None or time.monotonic() - self.received_at > max_age_s:
                return None, 0.0
            return self.latest, self.received_stamp

    def latency_ms(self) -> tuple[float, float]:
        """Median and p99 transport latency (publish stamp to delivery, ms; same host)."""
        with self._cond:
            lat = sorted(self.latency_s)
        if not lat:
            return float("nan"), float("nan")
        return 1e3 * lat[len(lat) // 2], 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))]

    def close(self) -> None:
        self._sub.undeclare()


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
