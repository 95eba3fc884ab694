"""Builders for tests: small robot designs with known analytic behaviour."""

from __future__ import annotations

import math

from ctr_common.model.robot import Robot

KHADEM = Robot.default()


def tube_dict(tube, **over) -> dict:
    d = {
        "length_m": tube.length_m,
        "curved_length_m": tube.curved_length_m,
        "inner_diameter_m": tube.inner_diameter_m,
        "outer_diameter_m": tube.outer_diameter_m,
        "young_modulus_pa": tube.young_modulus_pa,
        "shear_modulus_pa": tube.shear_modulus_pa,
        "precurvature_per_m": tube.precurvature_per_m,
    }
    d.update(over)
    return d


def robot_from_tubes(tubes: list[dict], name: str = "test") -> Robot:
    return Robot.from_dict(
        {"name": name, "tubes": tubes, "limits": {"beta_min_m": 0.3, "eps_m": 0.0}}
    )


def two_tube_lambda(kb1, kb2, kt1, kt2, kappa1, kappa2, L) -> float:
    """Bifurcation parameter of two fully overlapping curved tubes (docs/model.md §3)."""
    return L**2 * kappa1 * kappa2 * (kb1 * kb2 / (kb1 + kb2)) * (1 / kt1 + 1 / kt2)


def two_tube_robot(lam: float, L: float = 0.1) -> Robot:
    """Khadem tubes 1 and 2, both fully curved with equal kappa chosen to give lambda."""
    t1, t2 = KHADEM.tubes[0], KHADEM.tubes[1]
    unit = two_tube_lambda(t1.bending_stiffness, t2.bending_stiffness, t1.torsional_stiffness,
                           t2.torsional_stiffness, 1.0, 1.0, L)
    kappa = math.sqrt(lam / unit)
    return robot_from_tubes([
        tube_dict(t, length_m=L, curved_length_m=L, precurvature_per_m=kappa) for t in (t1, t2)
    ], name=f"two-tube-lambda-{lam:.3f}")
