"""ctr_common: the library of the CTR steering system, grouped by layer along the data flow.

- ``model``: robot designs, the Cosserat model (shooting kernel, ``Model``), J and C;
- ``control``: the laws, joint limits, trajectories, manipulability, one control step;
- ``sim``: the simulated plant, the single-process closed loop, the Sec. V study;
- ``runtime``: bus, keys, messages, clocks, deploy configuration, service base, run log,
  telemetry and recordings;
- ``hardware``: driver safety, the driver loop and its sim / serial axes backends;
- ``vision``: cameras, marker detection, calibration, triangulation.

No process logic lives here, and nothing here imports ``services``. The public API is
importable from the package top (loaded on first use, so ``import ctr_common`` stays cheap)::

    from ctr_common import Robot, Model, jacobian, compliance, Steering, SteeringConfig
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> module that defines it
_API = {
    "Robot": "ctr_common.model.robot",
    "Model": "ctr_common.model.mechanics",
    "Solution": "ctr_common.model.mechanics",
    "jacobian": "ctr_common.model.kinematics",
    "compliance": "ctr_common.model.kinematics",
    "jacobian_and_compliance": "ctr_common.model.kinematics",
    "Steering": "ctr_common.control.steering",
    "SteeringConfig": "ctr_common.control.steering",
    "ControlGains": "ctr_common.control.laws",
    "study_circle": "ctr_common.sim.study",
    "Scenario": "ctr_common.sim.closed_loop",
    "run_closed_loop": "ctr_common.sim.closed_loop",
}

__all__ = [
    "ControlGains",
    "Model",
    "Robot",
    "Scenario",
    "Solution",
    "Steering",
    "SteeringConfig",
    "compliance",
    "jacobian",
    "jacobian_and_compliance",
    "run_closed_loop",
    "study_circle",
]

if TYPE_CHECKING:
    from ctr_common.control.laws import ControlGains
    from ctr_common.control.steering import Steering, SteeringConfig
    from ctr_common.model.kinematics import compliance, jacobian, jacobian_and_compliance
    from ctr_common.model.mechanics import Model, Solution
    from ctr_common.model.robot import Robot
    from ctr_common.sim.closed_loop import Scenario, run_closed_loop
    from ctr_common.sim.study import study_circle


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'ctr_common' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
