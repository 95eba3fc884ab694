"""The key space of one robot on the bus: CRTK-style verbs (docs/architecture.md, "Key space")."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Keys"]


@dataclass(frozen=True)
class Keys:
    """Key expressions of one robot, CRTK-style verbs (docs/architecture.md)."""

    robot: str = "ctr1"

    def _k(self, *parts: str) -> str:
        return "/".join(("ctr", self.robot, *parts))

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

    @property
    def truth(self) -> str:
        return self._k("plant", "truth")

    @property
    def clock(self) -> str:
        return self._k("clock")

    @property
    def run_control(self) -> str:
        return self._k("run", "control")

    def solve(self, worker: str) -> str:
        return self._k("model", worker, "solve")

    def status(self, service: str) -> str:
        return self._k("status", service)

    def alive(self, service: str) -> str:
        return self._k("alive", service)

    @property
    def alive_all(self) -> str:
        return self._k("alive", "**")

    def worker_alive(self, worker: str) -> str:
        return self._k("alive", "model_worker", worker)
