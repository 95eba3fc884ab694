"""Robot designs: the tubes of a concentric tube robot and its joint limits, loaded from TOML.

Units are SI throughout (m, Pa, 1/m). Tube 1 is the innermost. A design file looks like
``ctr_common/model/designs/khadem2019.toml``; every key is checked at load, and an error names
the file, the tube and the key that is wrong.

Joint vector convention (docs/model.md §2): ``q = [beta_1..beta_n, alpha_1..alpha_n]``,
``beta_i <= 0`` the arc-length position (m) of tube i's base relative to the entry point
``s = 0``, ``alpha_i`` the rotation (rad) of tube i's base.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["JointLimits", "Robot", "RobotFileError", "TranslationBounds", "Tube"]


class RobotFileError(ValueError):
    """A robot design file (or dict) is malformed; the message names file, tube and key."""


_TUBE_KEYS = {
    "length_m": "total length L (m)",
    "curved_length_m": "length of the curved distal part Lc (m)",
    "inner_diameter_m": "inner diameter ID (m)",
    "outer_diameter_m": "outer diameter OD (m)",
    "young_modulus_pa": "Young's modulus E (Pa)",
    "shear_modulus_pa": "shear modulus G (Pa)",
    "precurvature_per_m": "precurvature kappa of the curved part (1/m)",
}
_LIMIT_KEYS = {
    "beta_min_m": "furthest the innermost base may be behind the entry point (m)",
    "eps_m": "least gap between neighbouring tube bases (m)",
}


@dataclass(frozen=True, slots=True)
class Tube:
    """One precurved superelastic tube: straight proximal part, circular distal part."""

    length_m: float
    curved_length_m: float
    inner_diameter_m: float
    outer_diameter_m: float
    young_modulus_pa: float
    shear_modulus_pa: float
    precurvature_per_m: float

    @property
    def second_moment_m4(self) -> float:
        """Area moment I = pi (OD^4 - ID^4) / 64 (m^4)."""
        return math.pi * (self.outer_diameter_m**4 - self.inner_diameter_m**4) / 64.0

    @property
    def bending_stiffness(self) -> float:
        """kb = E I (N m^2)."""
        return self.young_modulus_pa * self.second_moment_m4

    @property
    def torsional_stiffness(self) -> float:
        """kt = G J with J = 2 I (N m^2)."""
        return self.shear_modulus_pa * 2.0 * self.second_moment_m4

    @property
    def straight_length_m(self) -> float:
        return self.length_m - self.curved_length_m


@dataclass(frozen=True, slots=True)
class JointLimits:
    """Translation limits of the paper's eq. 17 (the rotations are unbounded).

    ``q_min = [-beta_min, beta_1 + eps, ..., beta_{n-1} + eps]``,
    ``q_max = [beta_2 - eps, ..., beta_n - eps, 0]``: the bases never pass the entry point,
    never come closer than ``eps`` to each other, and tube 1's base stays within ``beta_min``
    of the entry.
    """

    beta_min_m: float
    eps_m: float

    def __post_init__(self) -> None:
        for name in ("beta_min_m", "eps_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"joint limit {name} must be a finite number >= 0 (m), got {v!r}")

    def bounds(self, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (m) of each ``beta_i`` given the others (eq. 17); ``beta``
        has shape (n,) or a stack of them (..., n)."""
        beta = np.asarray(beta, dtype=float)
        lo = np.empty_like(beta)
        hi = np.empty_like(beta)
        lo[..., 0] = -self.beta_min_m
        lo[..., 1:] = beta[..., :-1] + self.eps_m
        hi[..., :-1] = beta[..., 1:] - self.eps_m
        hi[..., -1] = 0.0
        return lo, hi


@dataclass(frozen=True, slots=True)
class TranslationBounds:
    """Eq. 17 tightened by the tip order ``beta_i + L_i >= beta_{i+1} + L_{i+1}``.

    The model is only valid with ordered tips, so these are the bounds a command must keep;
    giving them (instead of eq. 17 alone) to the penalty of eq. 15 lets the controller see the
    tip-order limit coming instead of running into a clamp it cannot anticipate.
    """

    limits: JointLimits
    lengths_m: tuple[float, ...]

    def bounds(self, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (m) of each ``beta_i`` given the others; ``beta`` has shape
        (n,) or a stack of them (..., n)."""
        beta = np.asarray(beta, dtype=float)
        lo, hi = self.limits.bounds(beta)
        L = np.asarray(self.lengths_m)
        # tip order: beta_i <= beta_{i-1} + L_{i-1} - L_i and beta_i >= beta_{i+1} + L_{i+1} - L_i
        hi[..., 1:] = np.minimum(hi[..., 1:], beta[..., :-1] + L[:-1] - L[1:])
        lo[..., :-1] = np.maximum(lo[..., :-1], beta[..., 1:] + L[1:] - L[:-1])
        return lo, hi


@dataclass(frozen=True, slots=True)
class Robot:
    """A concentric tube robot design: tubes (innermost first), joint limits and, optionally,
    the configuration a run starts from (``start_q = [beta (m), alpha (rad)]``, the design
    file's ``[start]`` table; None if it has none)."""

    name: str
    tubes: tuple[Tube, ...]
    limits: JointLimits
    start_q: tuple[float, ...] | None = None

    # ---------------------------------------------------------------- loading
    @classmethod
    def default(cls) -> Robot:
        """The paper's robot, ``khadem2019``, shipped with the package."""
        return cls.builtin("khadem2019")

    @classmethod
    def builtin(cls, name: str) -> Robot:
        """A design shipped in ``ctr_common/model/designs/<name>.toml``."""
        ref = resources.files("ctr_common.model") / "designs" / f"{name}.toml"
        if not ref.is_file():
            choices = sorted(
                p.name.removesuffix(".toml")
                for p in (resources.files("ctr_common.model") / "designs").iterdir()
                if p.name.endswith(".toml")
            )
            raise RobotFileError(f"no built-in robot {name!r}; choices: {', '.join(choices)}")
        with ref.open("rb") as fh:
            return cls.from_dict(_load_toml(fh, f"<built-in {name}>"), source=f"<built-in {name}>")

    @classmethod
    def from_toml(cls, path: str | Path) -> Robot:
        """Load and validate a design file; errors name the file, the tube and the key."""
        path = Path(path)
        try:
            fh = path.open("rb")
        except OSError as exc:
            raise RobotFileError(f"{path}: cannot open robot file: {exc.strerror}") from exc
        with fh:
            data = _load_toml(fh, str(path))
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> Robot:
        """Validate a parsed design (same schema as the TOML file)."""
        if not isinstance(data, dict):
            raise RobotFileError(f"{source}: a robot design must be a table")
        unknown = set(data) - {"name", "tubes", "limits", "start"}
        if unknown:
            raise RobotFileError(
                f"{source}: unknown top-level key(s) {sorted(unknown)}; "
                "expected 'name', '[[tubes]]', '[limits]', '[start]'"
            )
        name = data.get("name", Path(source).stem)
        if not isinstance(name, str) or not name:
            raise RobotFileError(f"{source}: 'name' must be a non-empty string")
        raw_tubes = data.get("tubes")
        if not isinstance(raw_tubes, list) or not raw_tubes:
            raise RobotFileError(
                f"{source}: missing '[[tubes]]' (one table per tube, innermost first)"
            )
        if len(raw_tubes) > 3:
            raise RobotFileError(f"{source}: {len(raw_tubes)} tubes; 1 to 3 are supported")
        tubes = tuple(
            _tube_from_table(t, f"{source}: tube {i + 1}") for i, t in enumerate(raw_tubes)
        )
        for i in range(len(tubes) - 1):
            inner, outer = tubes[i], tubes[i + 1]
            if inner.outer_diameter_m > outer.inner_diameter_m:
                raise RobotFileError(
                    f"{source}: tubes not nested: tube {i + 1} outer_diameter_m "
                    f"{inner.outer_diameter_m} > tube {i + 2} inner_diameter_m "
                    f"{outer.inner_diameter_m}"
                )
        raw_limits = data.get("limits")
        if not isinstance(raw_limits, dict):
            raise RobotFileError(f"{source}: missing '[limits]' table ({', '.join(_LIMIT_KEYS)})")
        vals = _checked_table(raw_limits, _LIMIT_KEYS, f"{source}: [limits]")
        if vals["beta_min_m"] <= 0 or vals["eps_m"] < 0:
            raise RobotFileError(f"{source}: [limits] beta_min_m must be > 0 and eps_m >= 0")
        robot = cls(name=name, tubes=tubes, limits=JointLimits(**vals))
        if "start" not in data:
            return robot
        return replace(robot, start_q=robot._checked_start(data["start"], f"{source}: [start]"))

    def _checked_start(self, table: Any, where: str) -> tuple[float, ...]:
        """``[start] beta_m = [..], alpha_rad = [..]`` (n each) within the limits."""
        if not isinstance(table, dict) or set(table) != {"beta_m", "alpha_rad"}:
            raise RobotFileError(f"{where}: must hold exactly beta_m = [beta_1..{self.n}] (m) "
                                 f"and alpha_rad = [alpha_1..{self.n}] (rad)")
        values: list[float] = []
        for key in ("beta_m", "alpha_rad"):
            v = table[key]
            if (not isinstance(v, list) or len(v) != self.n
                    or not all(isinstance(x, int | float) and not isinstance(x, bool)
                               and math.isfinite(x) for x in v)):
                raise RobotFileError(f"{where}: {key} must be {self.n} finite numbers, got "
                                     f"{v!r}")
            values += [float(x) for x in v]
        if not self.within_limits(np.array(values[: self.n])):
            raise RobotFileError(f"{where}: beta_m = {values[: self.n]} violates the joint "
                                 "limits (eq. 17) or the tip order")
        return tuple(values)

    # ---------------------------------------------------------------- derived
    @property
    def n(self) -> int:
        """Number of tubes."""
        return len(self.tubes)

    @property
    def kb(self) -> np.ndarray:
        """Bending stiffnesses E_i I_i (N m^2), shape (n,)."""
        return np.array([t.bending_stiffness for t in self.tubes])

    @property
    def kt(self) -> np.ndarray:
        """Torsional stiffnesses G_i J_i (N m^2), shape (n,)."""
        return np.array([t.torsional_stiffness for t in self.tubes])

    @property
    def kappa(self) -> np.ndarray:
        """Precurvatures (1/m), shape (n,)."""
        return np.array([t.precurvature_per_m for t in self.tubes])

    @property
    def translation_bounds(self) -> TranslationBounds:
        """Eq. 17 and the tip order together (see :class:`TranslationBounds`)."""
        return TranslationBounds(self.limits, tuple(t.length_m for t in self.tubes))

    def within_limits(self, beta: np.ndarray) -> np.ndarray:
        """Whether ``beta`` (m; shape (n,) or a stack (..., n)) satisfies eq. 17
        (:meth:`JointLimits.bounds`) and the tip order ``beta_i + L_i >= beta_{i+1} +
        L_{i+1}``, with exact float comparisons. This is the project's one limit check: the
        controller's clamp, the driver and the serial backend all ask it."""
        beta = np.asarray(beta, dtype=float)
        if beta.shape == (self.n,):  # one configuration (every command): the same test on
            return np.bool_(self._within(beta.tolist()))  # floats: faster than arrays
        lo, hi = self.limits.bounds(beta)
        tips = beta + self.lengths
        return (np.all(lo <= beta, axis=-1) & np.all(beta <= hi, axis=-1)
                & np.all(tips[..., :-1] >= tips[..., 1:], axis=-1))

    def _within(self, b: list[float]) -> bool:
        """:meth:`within_limits` of one configuration as Python floats: the same IEEE sums
        and comparisons (a NaN fails them all)."""
        eps, n = self.limits.eps_m, len(b)
        if not -self.limits.beta_min_m <= b[0] or not b[n - 1] <= 0.0:
            return False
        L = [t.length_m for t in self.tubes]
        for i in range(n - 1):
            if not (b[i] + eps <= b[i + 1] and b[i] <= b[i + 1] - eps
                    and b[i] + L[i] >= b[i + 1] + L[i + 1]):
                return False
        return True

    @property
    def lengths(self) -> np.ndarray:
        return np.array([t.length_m for t in self.tubes])

    @property
    def curved_lengths(self) -> np.ndarray:
        return np.array([t.curved_length_m for t in self.tubes])

    def with_moduli(self, e_scale: np.ndarray, g_scale: np.ndarray,
                    name: str | None = None) -> Robot:
        """The same design with each tube's E and G multiplied by the given factors."""
        e_scale = np.broadcast_to(np.asarray(e_scale, float), (self.n,))
        g_scale = np.broadcast_to(np.asarray(g_scale, float), (self.n,))
        if not (np.all(e_scale > 0) and np.all(g_scale > 0)):
            raise ValueError("modulus scale factors must be positive")
        tubes = tuple(
            replace(
                t,
                young_modulus_pa=t.young_modulus_pa * float(e),
                shear_modulus_pa=t.shear_modulus_pa * float(g),
            )
            for t, e, g in zip(self.tubes, e_scale, g_scale, strict=True)
        )
        return replace(self, tubes=tubes, name=name or self.name)

    def perturbed(self, seed: int, fraction: float = 0.10) -> Robot:
        """A plant: E and G of each tube scaled by factors uniform in [1-f, 1+f] (seeded)."""
        rng = np.random.default_rng(seed)
        e = rng.uniform(1.0 - fraction, 1.0 + fraction, self.n)
        g = rng.uniform(1.0 - fraction, 1.0 + fraction, self.n)
        return self.with_moduli(e, g, name=f"{self.name}-perturbed-{seed}")


def _load_toml(fh: Any, source: str) -> dict[str, Any]:
    try:
        return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise RobotFileError(f"{source}: not valid TOML: {exc}") from exc


def _checked_table(table: Any, keys: dict[str, str], where: str) -> dict[str, float]:
    if not isinstance(table, dict):
        raise RobotFileError(f"{where}: must be a table")
    unknown = set(table) - set(keys)
    if unknown:
        raise RobotFileError(f"{where}: unknown key(s) {sorted(unknown)}; valid: {', '.join(keys)}")
    out: dict[str, float] = {}
    for key, doc in keys.items():
        if key not in table:
            raise RobotFileError(f"{where}: missing key '{key}' ({doc})")
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise RobotFileError(f"{where}: '{key}' must be a finite number, got {v!r}")
        out[key] = float(v)
    return out


def _tube_from_table(table: Any, where: str) -> Tube:
    v = _checked_table(table, _TUBE_KEYS, where)
    for key in ("length_m", "inner_diameter_m", "outer_diameter_m",
                "young_modulus_pa", "shear_modulus_pa"):
        if key == "inner_diameter_m":
            if v[key] < 0:
                raise RobotFileError(f"{where}: '{key}' must be >= 0, got {v[key]}")
        elif v[key] <= 0:
            raise RobotFileError(f"{where}: '{key}' must be > 0, got {v[key]}")
    if v["curved_length_m"] < 0:
        raise RobotFileError(f"{where}: 'curved_length_m' must be >= 0, got {v['curved_length_m']}")
    if v["curved_length_m"] > v["length_m"]:
        raise RobotFileError(
            f"{where}: 'curved_length_m' {v['curved_length_m']} is longer than the tube "
            f"('length_m' {v['length_m']})"
        )
    if v["inner_diameter_m"] >= v["outer_diameter_m"]:
        raise RobotFileError(
            f"{where}: 'inner_diameter_m' {v['inner_diameter_m']} must be smaller than "
            f"'outer_diameter_m' {v['outer_diameter_m']}"
        )
    return Tube(**v)
