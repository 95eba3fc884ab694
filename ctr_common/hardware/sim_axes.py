"""Ideal axes for simulation: the ``sim`` backend of the motor driver.

They are exactly where they were last sent (ros2_control's mock hardware, which mirrors
commands into states): the motion limits are those of the driver's safety, which moves the
set-point at its speed limits, and the driver's checks of the measured joints (eq. 17,
following error) always pass. They have no link to lose and nothing to enable. A simulated
plant follows the joint states they produce.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SimAxes"]


class SimAxes:
    """:class:`~ctr_common.hardware.driver.AxesBackend` of ideal axes starting at ``q0``
    (m, rad)."""

    def __init__(self, q0: np.ndarray) -> None:
        self._q = np.array(q0, dtype=float)
        self.reach_tolerance = np.zeros_like(self._q)

    def open(self) -> np.ndarray:
        return self._q.copy()

    def enable(self) -> np.ndarray:
        return self._q.copy()

    def write(self, q: np.ndarray | None) -> None:
        if q is not None:
            self._q = np.array(q, dtype=float)

    def read(self) -> np.ndarray:
        return self._q.copy()

    def reconnect(self) -> np.ndarray:
        """Nothing to re-open; the axes are where they were (not re-enabled: nothing is)."""
        return self._q.copy()

    def close(self) -> None:
        pass

    def summary(self) -> str:
        return ""
