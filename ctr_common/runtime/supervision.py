"""A service process does not outlive its launcher (docs/security.md, "Supervision").

Two mechanisms, one for each way a launcher can go:

* on the same host, :func:`die_with_parent` asks Linux to send this process SIGTERM when its
  parent dies (``prctl(PR_SET_PDEATHSIG)``), SIGKILL of the launcher included;
* on any host, the service watches the launcher's liveliness token
  (:meth:`ctr_common.runtime.keys.Keys.launcher_alive`) and stops when it goes
  (:func:`watch_launcher`): Zenoh drops the token when the launcher's session ends or its
  link times out.

Each alone stops the service and thereby its commands: the driver's watchdog then holds the
axes.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Callable

import zenoh

__all__ = ["die_with_parent", "watch_launcher"]

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int | None) -> bool:
    """SIGTERM to this process when its parent dies; exits at once if the parent (the
    launcher, pid ``parent_pid``) is already gone. False where the OS has no such call."""
    if parent_pid is None or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent_pid:  # it died before the call above
        os.kill(os.getpid(), signal.SIGTERM)
    return True


def watch_launcher(session: zenoh.Session, key: str, on_gone: Callable[[], None]
                   ) -> zenoh.Subscriber:
    """Call ``on_gone()`` when the launcher's token ``key`` is deleted (after it was seen).
    Returns the liveliness subscriber (undeclare it when done)."""
    seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()
        elif seen.is_set():
            on_gone()

    return session.liveliness().declare_subscriber(key, on_sample, history=True)
