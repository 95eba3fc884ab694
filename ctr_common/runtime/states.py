"""Operating states of the controller and the motor driver, as published in their statuses.

CRTK names (the dVRK's operating states) where they fit: DISABLED, ENABLED, PAUSED, FAULT.
The controller adds DONE, its last status of a run that went to its end. A status message
with any other state is refused when it is decoded.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["ControllerState", "DriverState"]


class ControllerState(StrEnum):
    """What the controller did on a tick (``status/controller``)."""

    ENABLED = "ENABLED"   # it computed and sent a command
    PAUSED = "PAUSED"     # it held the robot on this tick (no fresh tip or joint state)
    FAULT = "FAULT"       # it stopped the run; the status's reason says why
    DONE = "DONE"         # the run went to its end (the last status)


class DriverState(StrEnum):
    """What the motor driver is doing (``status/motor_driver``, ``joints/measured_js``)."""

    DISABLED = "DISABLED"  # no command yet: the axes stay where they are
    ENABLED = "ENABLED"    # following commands
    FAULT = "FAULT"        # holding position (watchdog, lost link); the reason says why
