"""Desired tip trajectories: ``at(t) -> (x (3,) m, x_dot (3,) m/s)``, world frame, t in s.

Circle, Helix, Line, Sinusoid, Step and Path (sampled points), registered by name in
:data:`TRAJECTORIES`, and built from a table with :func:`trajectory_from_dict`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from types import MappingProxyType
from typing import Any

import numpy as np

__all__ = [
    "TRAJECTORIES",
    "Circle",
    "Helix",
    "Line",
    "Path",
    "Sinusoid",
    "Step",
    "Trajectory",
    "trajectory_from_dict",
    "trajectory_to_dict",
]

# ------------------------------------------------------------------------------- trajectories
class Trajectory:
    """A desired tip trajectory: ``at(t) -> (x (3,) m, x_dot (3,) m/s)``, world frame, t in s."""

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    # helpers for the dataclass subclasses
    def _vec(self, name: str, nonzero: bool = False) -> np.ndarray:
        v = np.asarray(getattr(self, name), dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{type(self).__name__}: {name} must be a finite 3-vector (m), "
                             f"got {getattr(self, name)!r}")
        if nonzero and not np.any(v):
            raise ValueError(f"{type(self).__name__}: {name} must be non-zero")
        v = v.copy()
        v.setflags(write=False)
        object.__setattr__(self, name, v)
        return v

    def _num(self, name: str, positive: bool = False, nonnegative: bool = False) -> float:
        v = getattr(self, name)
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise ValueError(f"{type(self).__name__}: {name} must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise ValueError(f"{type(self).__name__}: {name} must be > 0, got {v!r}")
        if nonnegative and v < 0:
            raise ValueError(f"{type(self).__name__}: {name} must be >= 0, got {v!r}")
        object.__setattr__(self, name, float(v))
        return float(v)


def _time(t: float) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"trajectory time must be finite, got {t}")
    return t


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-handed orthonormal ``(u, v, n)`` with n along ``normal``.

    ``u`` is the world axis least aligned with n (lowest index on ties), made perpendicular to
    n; ``v = n x u``.
    """
    n = normal / np.linalg.norm(normal)
    e = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = e - (e @ n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u), n


@dataclass(frozen=True, eq=False)
class Circle(Trajectory):
    """``x = center + radius (cos(w t + phase) u + sin(w t + phase) v)``, ``w = 2 pi / period_s``.

    ``center`` (m), ``radius`` (m, > 0), ``normal`` (plane normal, any length; the motion is
    counter-clockwise about it), ``period_s`` (s, > 0), ``phase`` (rad). ``(u, v, normal)`` is
    the right-handed basis of ``_plane_basis``: with normal = z, u = x and v = y.
    """

    center: np.ndarray
    radius: float
    normal: np.ndarray
    period_s: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        self._vec("center")
        self._vec("normal", nonzero=True)
        self._num("radius", positive=True)
        self._num("period_s", positive=True)
        self._num("phase")
        u, v, _ = _plane_basis(self.normal)
        object.__setattr__(self, "_uv", (u, v))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        w = 2.0 * math.pi / self.period_s
        th = w * _time(t) + self.phase
        u, v = self._uv
        x = self.center + self.radius * (math.cos(th) * u + math.sin(th) * v)
        x_dot = self.radius * w * (-math.sin(th) * u + math.cos(th) * v)
        return x, x_dot


@dataclass(frozen=True, eq=False)
class Helix(Circle):
    """A :class:`Circle` advancing along its normal by ``pitch`` (m) per turn.

    ``x = circle(t) + pitch * (t / period_s) * n_hat``; ``pitch`` may be negative (descending).
    """

    pitch: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()  # checks and stores the circle's fields
        self._num("pitch")
        object.__setattr__(self, "_axis", _plane_basis(self.normal)[2])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        x, x_dot = super().at(t)
        rate = self.pitch / self.period_s
        return x + rate * t * self._axis, x_dot + rate * self._axis


@dataclass(frozen=True, eq=False)
class Line(Trajectory):
    """Constant-velocity straight line from ``start`` to ``end`` (m) in ``duration_s`` (s).

    Holds ``start`` for ``t < 0`` and ``end`` for ``t >= duration_s`` (velocity zero there).
    """

    start: np.ndarray
    end: np.ndarray
    duration_s: float

    def __post_init__(self) -> None:
        self._vec("start")
        self._vec("end")
        self._num("duration_s", positive=True)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        vel = (self.end - self.start) / self.duration_s
        if t < 0.0:
            return self.start.copy(), np.zeros(3)
        if t >= self.duration_s:
            return self.end.copy(), np.zeros(3)
        return self.start + vel * t, vel


@dataclass(frozen=True, eq=False)
class Sinusoid(Trajectory):
    """``x = center + velocity t + amplitude sin(2 pi t / period_s + phase)``.

    ``center`` (m), ``amplitude`` (m, a 3-vector: direction and size of the oscillation),
    ``period_s`` (s, > 0), ``phase`` (rad), ``velocity`` (m/s, drift, default zero): with a drift
    perpendicular to the amplitude this is a planar sine wave.
    """

    center: np.ndarray
    amplitude: np.ndarray
    period_s: float
    phase: float = 0.0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self._vec("center")
        self._vec("amplitude")
        self._vec("velocity")
        self._num("period_s", positive=True)
        self._num("phase")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        w = 2.0 * math.pi / self.period_s
        th = w * t + self.phase
        x = self.center + self.velocity * t + self.amplitude * math.sin(th)
        return x, self.velocity + self.amplitude * (w * math.cos(th))


@dataclass(frozen=True, eq=False)
class Step(Trajectory):
    """``start`` (m) before ``t_step`` (s), ``target`` (m) from then on; velocity zero.

    The velocity is the derivative almost everywhere (the jump itself is left to the
    proportional term of the law).
    """

    start: np.ndarray
    target: np.ndarray
    t_step: float = 0.0

    def __post_init__(self) -> None:
        self._vec("start")
        self._vec("target")
        self._num("t_step")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        x = self.target if _time(t) >= self.t_step else self.start
        return x.copy(), np.zeros(3)


@dataclass(frozen=True, eq=False)
class Path(Trajectory):
    """A sampled path: points ``points_m`` (K x 3, m) at the times ``times_s`` (K, s,
    increasing), linearly interpolated; the velocity is the slope of the current segment. Holds
    the first point before the first time and the last after the last (velocity zero)."""

    times_s: np.ndarray
    points_m: np.ndarray

    def __post_init__(self) -> None:
        ts = np.asarray(self.times_s, dtype=float)
        ps = np.asarray(self.points_m, dtype=float)
        if ts.ndim != 1 or ts.size < 2 or not np.all(np.isfinite(ts)) or np.any(np.diff(ts) <= 0):
            raise ValueError("Path: times_s must be at least 2 finite, increasing times (s)")
        if ps.shape != (ts.size, 3) or not np.all(np.isfinite(ps)):
            raise ValueError(f"Path: points_m must be {ts.size} x 3 finite points (m), got "
                             f"shape {ps.shape}")
        for name, a in (("times_s", ts), ("points_m", ps)):
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        ts, ps = self.times_s, self.points_m
        if t <= ts[0]:
            return ps[0].copy(), np.zeros(3)
        if t >= ts[-1]:
            return ps[-1].copy(), np.zeros(3)
        i = int(np.searchsorted(ts, t, side="right")) - 1
        w = (t - ts[i]) / (ts[i + 1] - ts[i])
        vel = (ps[i + 1] - ps[i]) / (ts[i + 1] - ts[i])
        return ps[i] + w * (ps[i + 1] - ps[i]), vel


#: Trajectory classes by the ``type`` key of a scenario entry.
TRAJECTORIES: Mapping[str, type[Trajectory]] = MappingProxyType(
    {"circle": Circle, "line": Line, "sinusoid": Sinusoid, "helix": Helix, "step": Step,
     "path": Path}
)


def trajectory_from_dict(d: Mapping[str, Any]) -> Trajectory:
    """Build a trajectory from ``{"type": <name>, <field>: <value>, ...}``.

    The fields are the constructor arguments of the class in :data:`TRAJECTORIES` (vectors as
    lists of 3 numbers, m; times in s; angles in rad). Errors list the valid types or keys.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"a trajectory must be a table with a 'type' key, got {d!r}")
    kind = d.get("type")
    if kind not in TRAJECTORIES:
        raise ValueError(
            f"unknown trajectory type {kind!r}; valid types: {', '.join(TRAJECTORIES)}"
        )
    cls = TRAJECTORIES[kind]
    flds = [f for f in fields(cls) if f.init]
    valid = [f.name for f in flds]
    required = [f.name for f in flds if f.default is MISSING and f.default_factory is MISSING]
    given = {k: v for k, v in d.items() if k != "type"}
    unknown = sorted(set(given) - set(valid))
    if unknown:
        raise ValueError(
            f"trajectory {kind!r}: unknown key(s) {unknown}; valid keys: {', '.join(valid)}"
        )
    missing = [k for k in required if k not in given]
    if missing:
        raise ValueError(
            f"trajectory {kind!r}: missing key(s) {missing}; required: {', '.join(required)}"
        )
    try:
        return cls(**given)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"trajectory {kind!r}: {exc}") from exc


def trajectory_to_dict(traj: Trajectory) -> dict[str, Any]:
    """The table :func:`trajectory_from_dict` builds ``traj`` from (plain lists and floats, so
    that it can go into a deploy file): ``{"type": <name>, <field>: <value>, ...}``."""
    names = {cls: name for name, cls in TRAJECTORIES.items()}
    kind = names.get(type(traj))
    if kind is None:
        raise ValueError(f"{type(traj).__name__} is not a registered trajectory type")
    out: dict[str, Any] = {"type": kind}
    for f in fields(traj):
        if not f.init:
            continue
        v = getattr(traj, f.name)
        out[f.name] = np.asarray(v).tolist() if isinstance(v, np.ndarray) else float(v)
    return out
