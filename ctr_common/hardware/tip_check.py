"""The camera against the encoders: the driver's check that the tip the cameras see is where the
model puts it at the joints the encoders read (the way the dVRK checks its potentiometers
against its encoders).

Two independent sensors of one robot must agree within what the model's own error allows.
When they do not, one of them is wrong: a slipped or mis-homed axis, a camera knocked out of
its calibration, a marker that came loose, a tube that is not the one in the design file.
Whichever it is, the controller would steer with a false picture. :class:`TipConsistency`
solves the model at the measured joints for each tip measurement and compares (world frame,
m). Beyond ``warn_m`` it warns, at most once a second. Beyond ``hold_m`` for ``persist``
measurements in a row it asks for a FAULT. A single outlier of the triangulation does not
stop the robot; a disagreement that lasts does. Known springs at the tip (``[plant] springs``
of the deploy: the rig's, or the simulated plant's) are part of the model it solves: without
them a 3 N/m spring stretched 60 mm bends the robot 20 mm away from the unloaded model, and
the check held a healthy robot (seen collecting calibration shapes with a spring).

The bounds must lie above the model's own error on the real robot. With the design's moduli
off by up to 10 % (the simulated plant's default), the model and the plant differ by at most
a few mm over the study's workspace. The defaults are 10 mm to warn and 20 mm to hold.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ctr_common.model.mechanics import Model
from ctr_common.model.springs import solve_with_springs

__all__ = ["TipConsistency", "TipVerdict"]


@dataclass(frozen=True)
class TipVerdict:
    """One comparison: ``distance_m`` between the measured and the model tip (NaN when the
    model cannot solve the measured joints), and what to do: ``ok``, ``warn`` or ``hold``."""

    action: str
    distance_m: float
    reason: str = ""


@dataclass
class TipConsistency:
    """Compares each measured tip with the model's tip at the measured joints (see module)."""

    model: Model
    warn_m: float = 0.01
    hold_m: float = 0.02
    persist: int = 3
    force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    springs: tuple = ()          # :class:`ctr_common.model.springs.Spring` at the tip
    beyond: int = 0              # measurements in a row beyond hold_m
    worst_m: float = 0.0
    checked: int = 0
    _guess: object | None = None
    _last_warn: float = -1e9

    def __post_init__(self) -> None:
        if not (0 < self.warn_m <= self.hold_m and self.persist >= 1):
            raise ValueError(f"TipConsistency: need 0 < warn_m <= hold_m and persist >= 1, "
                             f"got {self.warn_m}, {self.hold_m}, {self.persist}")

    def warm(self, q: np.ndarray) -> None:
        """Solve once at ``q`` (m, rad): the compiled code loaded, the next check warm."""
        sol = self._solve(np.asarray(q, float))
        self._guess = sol.guess if sol.converged else None

    def check(self, q_measured: np.ndarray, tip_measured: np.ndarray) -> TipVerdict:
        """Compare one measured tip (m, world) with the model at ``q_measured`` (m, rad)."""
        sol = self._solve(np.asarray(q_measured, float))
        if not sol.converged:
            self._guess = None
            return TipVerdict("ok", float("nan"), f"model: {sol.reason}")
        self._guess = sol.guess
        d = float(np.linalg.norm(np.asarray(tip_measured, float) - sol.tip))
        self.checked += 1
        self.worst_m = max(self.worst_m, d)
        text = (f"the measured tip is {1e3 * d:.1f} mm from the model's tip at the measured "
                "joints")
        if d > self.hold_m:
            self.beyond += 1
            if self.beyond >= self.persist:
                return TipVerdict("hold", d, f"{text} ({self.beyond} measurements beyond "
                                             f"{1e3 * self.hold_m:g} mm): camera and "
                                             "encoders disagree")
        else:
            self.beyond = 0
        if d > self.warn_m and time.monotonic() - self._last_warn >= 1.0:
            self._last_warn = time.monotonic()
            return TipVerdict("warn", d, f"{text} (warning beyond {1e3 * self.warn_m:g} mm)")
        return TipVerdict("ok", d)

    def _solve(self, q: np.ndarray):
        """The model (with the springs, if any) at q, warm from the last check."""
        return solve_with_springs(self.model, q, self.springs, self._guess, force=self.force_n)
