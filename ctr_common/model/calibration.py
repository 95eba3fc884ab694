"""Identify each tube's Young's and shear moduli from measured backbone shapes
(``ctr calibrate model``; docs/model.md §8).

Input (``ctr-shapes/1``, JSON): ``{"format": "ctr-shapes/1", "robot": <built-in design name or
TOML path>, "samples": [{"q": [beta_1..n (m), alpha_1..n (rad)], "force_n": [fx, fy, fz],
"backbone_m": [[x, y, z], ...]}]}``. Each backbone is ordered from the entry point to the tip
(world frame, m); the points are noisy and at unknown, arbitrary arc lengths; ``force_n`` is a
known tip load (zero for most samples). The design gives the geometry, its moduli the start.

The fit: parameters ``theta = (ln e_1..n, ln g_1..n)``, the factors on the design's E and G;
residuals, for every measured point, the vector to the closest point of the model's backbone
(a polyline of its integration nodes, 1 mm apart), by ``scipy.optimize.least_squares``
(trust region, forward differences, robust loss ``soft_l1`` by default). Each sample is
solved cold once (continuation from the aligned configuration) and warm from its last
solution afterwards, without snap recovery: a trial step on which a sample loses its branch
gets large residuals, so the trust region refuses it.

Identifiability. An unloaded shape depends only on ratios of the stiffnesses: scaling every E
and G by one factor leaves it unchanged, so the overall scale needs loaded samples. Without
any, the fit runs in the directions orthogonal to that scale, which stays the design's (its
difference quotients are not exactly flat, so an unconstrained optimiser would drift along it;
docs/benchmarks.md, Mechanics). The fit reports the singular
values of its Jacobian; a further direction the data do not determine (relative singular
value below 1e-4) is held at the design's value by a weak prior (1e-7 m per unit of ln), and
every parameter taking part in one is reported ``identifiable: false`` with no value and no
interval (``held_at``: what the design file carries). A parameter whose 95 % interval
is wider than a factor 2 is fitted but reported ``identifiable: false`` (poorly determined),
with its value and interval. Intervals: ``cov = s^2 (J^T J)^+`` over the determined
directions, J the loss-weighted Jacobian at the solution and ``s^2`` the loss-weighted
residual sum over ``2 points - 2n`` degrees of freedom (a point-to-curve residual has no
component along the curve).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ctr_common.model.mechanics import Guess, Model, Solution
from ctr_common.model.robot import Robot

__all__ = ["SHAPES_FORMAT", "ShapeFileError", "ShapeSample", "check_samples", "fit_moduli",
           "load_shapes", "robot_to_toml", "shape_residuals"]

SHAPES_FORMAT = "ctr-shapes/1"
#: the paper's model error after its identification (Sec. VI)
PAPER_CALIBRATION = {"max_tip_error_mm": 17.4, "mean_error_per_length_pct": 9.0}
_PRIOR_M = 1e-7        # weak prior: metres of residual per unit of ln(factor)
_WEAK_SV = 1e-4        # relative singular value below which a direction is not determined
                       # (the forward differences of the fit are good to ~1e-6)
_WEAK_FACTOR = 2.0     # a 95 % interval wider than x/÷ this is not a determination
_LOST_M = 0.05         # residual (m) of every point of a sample whose solve fails in a trial step


def _loss_weight(loss: str, r: np.ndarray, f_scale: float) -> np.ndarray:
    """rho'(z) of scipy's losses at z = (r / f_scale)^2, per residual: the weight that makes
    the residual variance consistent with the loss-weighted Jacobian."""
    z = (r / f_scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z**2)
    return np.ones_like(r)


class ShapeFileError(ValueError):
    """A shapes file is malformed; the message names the sample index and the field."""


@dataclass(frozen=True)
class ShapeSample:
    """One measured configuration: joints (m, rad), tip load (N), backbone points (M, 3) m,
    and its index in the file (for messages)."""

    q: np.ndarray
    force_n: np.ndarray
    points_m: np.ndarray
    index: int = 0


def _vector(v: Any, n: int | None, where: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise ShapeFileError(f"{where} must be numbers, got {v!r:.80}") from None
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        raise ShapeFileError(f"{where} must be {n} numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ShapeFileError(f"{where} has non-finite values")
    return a


def load_shapes(source: str | Path | Mapping, *, skip_bad: bool = False
                ) -> tuple[str, list[ShapeSample], list[str]]:
    """(robot reference, samples, warnings) of a ``ctr-shapes/1`` file or dict. A bad sample
    raises :class:`ShapeFileError` naming its index and field, or, with ``skip_bad``, is
    left out with a warning. The joint count is checked against the design in the fit."""
    if isinstance(source, Mapping):
        data, name = source, "<shapes>"
    else:
        name = str(source)
        try:
            data = json.loads(Path(source).read_text())
        except OSError as exc:
            raise ShapeFileError(f"{name}: cannot read: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ShapeFileError(f"{name}: not valid JSON: {exc}") from None
    if not isinstance(data, Mapping) or data.get("format") != SHAPES_FORMAT:
        raise ShapeFileError(f"{name}: 'format' must be {SHAPES_FORMAT!r}")
    robot = data.get("robot")
    if not isinstance(robot, str) or not robot:
        raise ShapeFileError(f"{name}: 'robot' must name a design (built-in name or TOML path)")
    raw = data.get("samples")
    if not isinstance(raw, list) or not raw:
        raise ShapeFileError(f"{name}: 'samples' must be a non-empty list")
    samples, warnings = [], []
    for i, s in enumerate(raw):
        try:
            if not isinstance(s, Mapping):
                raise ShapeFileError(f"samples[{i}] must be a table")
            unknown = set(s) - {"q", "force_n", "backbone_m"}
            if unknown:
                raise ShapeFileError(f"samples[{i}]: unknown field(s) {sorted(unknown)}")
            if "q" not in s or "backbone_m" not in s:
                raise ShapeFileError(f"samples[{i}]: needs 'q' and 'backbone_m'")
            q = _vector(s["q"], None, f"samples[{i}].q")
            if q.shape[0] % 2 or q.shape[0] == 0:
                raise ShapeFileError(f"samples[{i}].q must be 2n numbers [beta, alpha]")
            f = _vector(s.get("force_n", [0.0, 0.0, 0.0]), 3, f"samples[{i}].force_n")
            try:
                pts = np.array(s["backbone_m"], dtype=float)
            except (TypeError, ValueError):
                raise ShapeFileError(f"samples[{i}].backbone_m must be [[x, y, z], ...] in "
                                     "m") from None
            if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3:
                raise ShapeFileError(f"samples[{i}].backbone_m must hold at least 3 points "
                                     f"[x, y, z], got shape {pts.shape}")
            if not np.all(np.isfinite(pts)):
                raise ShapeFileError(f"samples[{i}].backbone_m has non-finite values")
            samples.append(ShapeSample(q, f, pts, i))
        except ShapeFileError as exc:
            if not skip_bad:
                raise ShapeFileError(f"{name}: {exc}") from None
            warnings.append(f"skipped: {exc}")
    if not samples:
        raise ShapeFileError(f"{name}: no usable sample")
    return robot, samples, warnings


def check_samples(base: Robot, samples: list[ShapeSample], *, skip_bad: bool = False
                  ) -> tuple[list[ShapeSample], list[str]]:
    """The samples the design can take: q of the right length, inside what the model accepts,
    and solvable from the aligned configuration with the design's moduli. A bad one raises
    :class:`ShapeFileError` naming it, or with ``skip_bad`` is left out with a warning."""
    model = Model(base)
    kept, warnings = [], []
    for s in samples:
        why = ""
        if s.q.shape[0] != 2 * base.n:
            why = (f"samples[{s.index}].q has {s.q.shape[0]} values; the design {base.name!r} "
                   f"has {base.n} tubes ({2 * base.n} joints)")
        else:
            try:
                sol = model.solve(s.q, s.force_n)
                if not sol.converged:
                    why = f"samples[{s.index}]: the model does not solve it: {sol.reason}"
            except ValueError as exc:
                why = f"samples[{s.index}].q: {exc}"
        if not why:
            kept.append(s)
        elif skip_bad:
            warnings.append(f"skipped: {why}")
        else:
            raise ShapeFileError(why)
    if not kept:
        raise ShapeFileError("no usable sample")
    return kept, warnings


def shape_residuals(points: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """Vectors (M, 3) from each point to its closest point on the polyline ``curve`` (N, 3),
    m."""
    a, b = curve[:-1], curve[1:]
    d = b - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-30)
    rel = points[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("mij,ij->mi", rel, d) / dd, 0.0, 1.0)
    closest = a[None, :, :] + t[..., None] * d[None, :, :]
    gap = points[:, None, :] - closest
    k = np.argmin(np.einsum("mij,mij->mi", gap, gap), axis=1)
    return gap[np.arange(points.shape[0]), k]


class _Evaluator:
    """The model's shapes for a parameter vector, warm-started from the last evaluation."""

    def __init__(self, base: Robot, samples: list[ShapeSample]):
        self.base, self.samples = base, samples
        self.guesses: list[Guess | None] = [None] * len(samples)
        self.calls = 0

    def robot(self, theta: np.ndarray) -> Robot:
        n = self.base.n
        return self.base.with_moduli(np.exp(theta[:n]), np.exp(theta[n:]),
                                     name=f"{self.base.name}-fitted")

    def solve(self, theta: np.ndarray, *, strict: bool = True) -> list[Solution | None]:
        """Every sample's equilibrium; warm solves do not recover from a lost branch (the
        branch is the one the first, cold solve found). A failure raises with ``strict``,
        else gives None for that sample."""
        model = Model(self.robot(theta), step_m=1e-3, recover=False)
        sols: list[Solution | None] = []
        for i, s in enumerate(self.samples):
            sol = model.solve(s.q, s.force_n, guess=self.guesses[i])
            if not sol.converged:
                if strict:
                    raise ValueError(f"samples[{s.index}]: the model does not solve at q = "
                                     f"{s.q.tolist()}: {sol.reason}")
                sols.append(None)
                continue
            self.guesses[i] = sol.guess
            sols.append(sol)
        self.calls += 1
        return sols

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        sols = self.solve(theta, strict=False)
        parts = [shape_residuals(s.points_m, sol.backbone).ravel() if sol is not None
                 else np.full(s.points_m.size, _LOST_M)
                 for s, sol in zip(self.samples, sols, strict=True)]
        return np.concatenate([*parts, _PRIOR_M * theta])


def _errors(samples: list[ShapeSample], sols: list[Solution]) -> list[dict]:
    out = []
    for s, sol in zip(samples, sols, strict=True):
        r = shape_residuals(s.points_m, sol.backbone)
        tip = float(np.linalg.norm(s.points_m[-1] - sol.tip))
        length = float(sol.s[-1])
        out.append({"tip_error_mm": 1e3 * tip, "rms_mm": 1e3 * float(np.sqrt(np.mean(
            np.sum(r**2, axis=1)))), "error_per_length_pct": 100.0 * tip / length,
            "loaded": bool(np.any(s.force_n))})
    return out


def fit_moduli(base: Robot, samples: list[ShapeSample], *, loss: str = "soft_l1",
               f_scale_m: float = 1e-3, max_nfev: int = 60) -> tuple[Robot, dict]:
    """Fit E and G of every tube of ``base`` to the samples; returns the fitted design and the
    report (docs/model.md §8). ValueError if a sample does not fit the design or the model
    cannot solve it."""
    from scipy.optimize import least_squares

    n = base.n
    samples, _ = check_samples(base, samples)
    t0 = time.perf_counter()
    ev = _Evaluator(base, samples)
    loaded = sum(bool(np.any(s.force_n)) for s in samples)
    # Without a loaded sample the common scale is flat by the physics, not only numerically:
    # the fit then runs in the directions orthogonal to it (theta = U phi), so that neither
    # the optimiser nor the noise of its difference quotients can move it.
    scale = np.full(2 * n, 1.0 / math.sqrt(2 * n))
    U = (np.linalg.svd(np.eye(2 * n) - np.outer(scale, scale))[0][:, :2 * n - 1] if not loaded
         else np.eye(2 * n))
    theta0 = np.zeros(2 * n)
    before = _errors(samples, ev.solve(theta0))
    res = least_squares(lambda phi: ev.residuals(U @ phi), np.zeros(U.shape[1]),
                        method="trf", loss=loss, f_scale=f_scale_m, x_scale=1.0,
                        diff_step=1e-6, max_nfev=max_nfev)
    theta = U @ res.x
    fitted = ev.robot(theta)
    after_sols = ev.solve(theta)
    after = _errors(samples, after_sols)
    m = sum(s.points_m.size for s in samples)
    J = res.jac[:m]  # loss-weighted (scipy scales it by the loss' derivative); d r / d phi
    r = res.fun[:m]
    w = _loss_weight(loss, r, f_scale_m)
    dof = max(2 * (m // 3) - U.shape[1], 1)  # no residual component along the curve
    s2 = float(np.sum(w * r * r)) / dof
    _, sv, Vt = np.linalg.svd(J, full_matrices=False)
    rel = sv / sv[0] if sv[0] > 0 else np.zeros_like(sv)
    inv = np.where(rel > _WEAK_SV, 1.0 / np.maximum(sv, 1e-300) ** 2, 0.0)
    cov = U @ ((Vt.T * inv) @ Vt) @ U.T * s2
    sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
    half = 1.96 * sigma
    weak_dirs = [U @ Vt[k] for k in range(len(sv)) if rel[k] <= _WEAK_SV]
    if not loaded:  # the exact invariance first, with a relative singular value of 0
        weak_dirs.insert(0, scale)
        rel = np.append(rel, 0.0)
    held = np.zeros(2 * n, dtype=bool)
    for v in weak_dirs:
        held |= np.abs(v) > 0.2
    poor = ~held & (half > math.log(_WEAK_FACTOR))
    params = []
    for j in range(2 * n):
        tube = base.tubes[j % n]
        kind = "young_modulus_pa" if j < n else "shear_modulus_pa"
        start = getattr(tube, kind)
        entry: dict[str, Any] = {"tube": j % n + 1, "parameter": kind, "start": start,
                                 "identifiable": not bool(held[j] or poor[j])}
        if held[j]:
            entry.update({"value": None, "interval_95": None,
                          "held_at": start * math.exp(theta[j]),
                          "why": "in a direction the shapes do not determine"})
        else:
            entry.update({"value": start * math.exp(theta[j]),
                          "interval_95": [start * math.exp(theta[j] - half[j]),
                                          start * math.exp(theta[j] + half[j])],
                          "factor": math.exp(theta[j])})
            if poor[j]:
                entry["why"] = f"poorly determined: its 95 % interval is wider than a factor " \
                               f"{_WEAK_FACTOR:g}"
        params.append(entry)
    notes = []
    if weak_dirs and not loaded:
        notes.append("no loaded sample: an unloaded shape depends only on stiffness ratios, "
                     "so the common scale of all moduli is not determined (held at the "
                     "design's); add samples with a known tip load")
    elif held.any():
        notes.append("the shapes do not determine some directions of the moduli: the "
                     "parameters in them are held at the design's values (held_at)")
    if poor.any():
        notes.append("some parameters are poorly determined (95 % interval wider than a "
                     f"factor {_WEAK_FACTOR:g}): fitted, but do not rely on them")
    if res.status == 0:
        notes.append(f"the fit stopped at its budget of {max_nfev} evaluations before "
                     "converging")

    def summary(errs: list[dict]) -> dict:
        return {"max_tip_error_mm": max(e["tip_error_mm"] for e in errs),
                "mean_error_per_length_pct": float(np.mean([e["error_per_length_pct"]
                                                            for e in errs])),
                "rms_mm": float(np.sqrt(np.mean([e["rms_mm"] ** 2 for e in errs])))}

    report = {
        "robot": base.name, "samples": len(samples), "loaded_samples": loaded,
        "parameters": params, "residual_rms_mm": 1e3 * math.sqrt(float(r @ r) / m * 3),
        "before": summary(before), "after": summary(after), "paper": PAPER_CALIBRATION,
        "sample_errors": [{"before": b, "after": a} for b, a in zip(before, after, strict=True)],
        "singular_values_relative": rel.tolist(), "notes": notes, "loss": loss,
        # each direction of ln(factors) (E_1..n, G_1..n) the data do not determine
        "undetermined_directions": [v.tolist() for v in weak_dirs],
        "evaluations": int(res.nfev), "model_solves": ev.calls * len(samples),
        "optimizer": res.message, "wall_s": time.perf_counter() - t0,
    }
    return fitted, report


def robot_to_toml(robot: Robot, comment: str = "") -> str:
    """A design file of ``robot`` that :meth:`Robot.from_toml` loads."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines.append(f'name = "{robot.name}"')
    for t in robot.tubes:
        lines += ["", "[[tubes]]"]
        for key in ("length_m", "curved_length_m", "inner_diameter_m", "outer_diameter_m",
                    "young_modulus_pa", "shear_modulus_pa", "precurvature_per_m"):
            lines.append(f"{key} = {float(getattr(t, key))!r}")
    lines += ["", "[limits]", f"beta_min_m = {robot.limits.beta_min_m!r}",
              f"eps_m = {robot.limits.eps_m!r}"]
    if robot.start_q is not None:
        n = robot.n
        lines += ["", "[start]", f"beta_m = {list(map(float, robot.start_q[:n]))}",
                  f"alpha_rad = {list(map(float, robot.start_q[n:]))}"]
    return "\n".join(lines) + "\n"
