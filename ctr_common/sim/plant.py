"""The simulated robot that replaces the hardware: a model with wrong moduli that really snaps.

The plant is the mechanics model of a robot whose Young's and shear moduli are perturbed by up
to +-10 % (seeded, docs/model.md §7), so that the controller's nominal model is wrong as in the
paper. It follows its joints quasi-statically, branch by branch; when its equilibrium
disappears it snaps to the stable equilibrium it lands on and records a snap event. Its tip
carries a fixed force and any number of springs (docs/model.md §3.8), solved with each
equilibrium. Its tip can be read by an ideal sensor with Gaussian noise (seeded).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ctr_common.model.mechanics import Guess, Model, Solution
from ctr_common.model.robot import Robot
from ctr_common.model.springs import Spring, solve_with_springs, springs_from_config

__all__ = ["PlantState", "SimulatedPlant", "SnapEvent", "TipSensor"]


@dataclass(frozen=True)
class SnapEvent:
    t_s: float
    tip_jump_m: float
    q: tuple[float, ...]
    tip_before_m: tuple[float, float, float]
    tip_after_m: tuple[float, float, float]


@dataclass(frozen=True)
class PlantState:
    """The plant's true state at time t (world frame, SI)."""

    t_s: float
    q: np.ndarray
    tip: np.ndarray
    backbones: tuple[np.ndarray, ...]   # exposed centreline of each tube, innermost first
    margin: float
    snapped: bool
    tip_jump_m: float
    fault: str                          # "" or why the last motion could not be followed
    force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))  # tip force (N)


@dataclass
class SimulatedPlant:
    """Perturbed-model plant. ``move_to(q, t)`` follows the joints to q at time t.

    ``force_n``: a fixed tip force (N, world frame); ``springs``: springs at the tip (their
    force is solved with each equilibrium and reported in ``state.force_n``, the total)."""

    robot: Robot
    q0: np.ndarray
    seed: int = 0
    perturbation: float = 0.10
    force_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    springs: tuple[Spring, ...] = ()
    events: list[SnapEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.true_robot = (self.robot.perturbed(self.seed, self.perturbation)
                           if self.perturbation > 0 else self.robot)
        self.model = Model(self.true_robot, recover=True)
        self.force_n = Model.check_force(self.force_n)
        self.springs = springs_from_config(self.springs)
        q0 = self.model.check_q(self.q0)
        sol = self._solve(q0, None)
        if not sol.converged:
            raise ValueError(f"the plant has no stable equilibrium at q0: {sol.reason}")
        self._sol = sol
        self.state = self._state(0.0, sol, snapped=False, jump=0.0, fault="")

    def _state(self, t: float, sol: Solution, *, snapped: bool, jump: float,
               fault: str) -> PlantState:
        return PlantState(t_s=t, q=sol.q.copy(), tip=sol.tip.copy(),
                          backbones=tuple(sol.tube_backbone(i).copy()
                                          for i in range(self.robot.n)),
                          margin=float(sol.margin), snapped=snapped, tip_jump_m=jump,
                          fault=fault, force_n=sol.force.copy())

    def _solve(self, q: np.ndarray, guess: Guess | None) -> Solution:
        if self.springs:
            return solve_with_springs(self.model, q, self.springs, guess, force=self.force_n)
        return self.model.solve(q, self.force_n, guess=guess)

    def move_to(self, q, t_s: float) -> PlantState:
        """Quasi-static motion from the current joints to q; snaps if the branch ends."""
        try:
            qa = self.model.check_q(q)
        except ValueError as exc:
            self.state = replace(self.state, t_s=t_s, snapped=False, tip_jump_m=0.0,
                                 fault=f"refused: {exc}")
            return self.state
        sol = self._solve(qa, self._sol.guess)
        if not sol.converged:
            self.state = replace(self.state, t_s=t_s, snapped=False, tip_jump_m=0.0,
                                 fault=f"no equilibrium followed: {sol.reason}")
            return self.state
        if sol.snapped:
            before = sol.details.get("tip_before", self._sol.tip.tolist())
            self.events.append(SnapEvent(t_s, sol.tip_jump, tuple(qa.tolist()),
                                         tuple(before), tuple(sol.tip.tolist())))
        self._sol = sol
        self.state = self._state(t_s, sol, snapped=sol.snapped, jump=sol.tip_jump, fault="")
        return self.state


@dataclass
class TipSensor:
    """An ideal tip sensor: the true tip plus isotropic Gaussian noise (m, seeded)."""

    noise_std_m: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.noise_std_m >= 0.0):
            raise ValueError(f"noise_std_m must be >= 0, got {self.noise_std_m}")
        self._rng = np.random.default_rng(self.seed)

    def measure(self, state: PlantState) -> np.ndarray:
        if self.noise_std_m == 0.0:
            return state.tip.copy()
        return state.tip + self._rng.normal(0.0, self.noise_std_m, 3)
