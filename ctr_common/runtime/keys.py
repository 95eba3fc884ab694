"""The key space of one robot on the bus: CRTK-style verbs (docs/architecture.md, "Key space")."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Keys"]


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot, CRTK-style verbs (docs/architecture.md)."""

    robot: str = "ctr1"
    run_id: str = ""  # liveliness tokens of a run live under alive/<run_id>/

    def _k(self, *parts: str) -> str:
        return "/".join(("ctr", self.robot, *parts))

    def _alive(self, *parts: str) -> str:
        return self._k("alive", *((self.run_id,) if self.run_id else ()), *parts)

    @property
    def all(self) -> str:
        """Every key of this robot."""
        return self._k("**")

    @property
    def servo_jp(self) -> str:
        return self._k("joints", "servo_jp")

    @property
    def measured_js(self) -> str:
        return self._k("joints", "measured_js")

    @property
    def measured_cp(self) -> str:
        return self._k("tip", "measured_cp")

    @property
    def setpoint_cp(self) -> str:
        return self._k("tip", "setpoint_cp")

    @property
    def tip_unavailable(self) -> str:
        return self._k("tip", "unavailable")

    def detection(self, camera_id: str) -> str:
        return self._k("camera", camera_id, "detection")

    def camera_info(self, camera_id: str) -> str:
        return self._k("camera", camera_id, "info")

    def centreline(self, camera_id: str) -> str:
        return self._k("camera", camera_id, "centreline")

    @property
    def pose_reached(self) -> str:
        return self._k("calibration", "pose")

    @property
    def truth(self) -> str:
        return self._k("plant", "truth")

    @property
    def clock(self) -> str:
        return self._k("clock")

    @property
    def run_control(self) -> str:
        return self._k("run", "control")

    @property
    def run_started(self) -> str:
        """The launcher's token once it has sent the start: the start as a state, which a
        service that missed the ``run_control`` message asks for (``Context.wait_for_start``)."""
        return self._k("run", "started", *((self.run_id,) if self.run_id else ()))

    @property
    def driver_reset(self) -> str:
        return self._k("driver", "reset")

    def solve(self, worker: str) -> str:
        return self._k("model", worker, "solve")

    def status(self, service: str) -> str:
        return self._k("status", service)

    def alive(self, service: str) -> str:
        return self._alive(service)

    @property
    def alive_prefix(self) -> str:
        """The prefix of this run's liveliness tokens (for ``bus.live_names``)."""
        return self._alive()

    @property
    def workers_alive(self) -> str:
        """The prefix of the model workers' tokens."""
        return self._alive("model_worker")

    def worker_alive(self, worker: str) -> str:
        return self._alive("model_worker", worker)

    @property
    def launcher_alive(self) -> str:
        """The launcher's token: services stop when it goes (its process died)."""
        return self._alive("launcher")
