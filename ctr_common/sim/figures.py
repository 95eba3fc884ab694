"""PNG figures of the simulation study, like Fig. 3 and Fig. 4 of Khadem et al.

A *run log* is a mapping of numpy arrays over K control steps (a dict, or an ``np.load`` of an
``.npz``):

========== ========= ==========================================================
key        shape     meaning
========== ========= ==========================================================
t          (K,)      time (s)
x_desired  (K, 3)    desired tip position (m, robot base frame)
x_true     (K, 3)    true (plant) tip position (m, robot base frame)
q          (K, 2n)   joints [beta_1..beta_n (m), alpha_1..alpha_n (rad)], tube 1 innermost
isotropy   (K,)      isotropy index sigma_min(J) / sigma_max(J) (-)
snapped    (K,)      optional, bool: a snap happened at this step
========== ========= ==========================================================

Figures are drawn with matplotlib's object API on an Agg canvas: no display, no pyplot state,
the process-wide backend is left alone. The PNG is ``figsize_in * dpi`` pixels exactly.
Non-finite samples show as gaps.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

__all__ = [
    "CONTROLLER_LABELS",
    "DEFAULT_DPI",
    "FIG3_SIZE_IN",
    "FIG4_SIZE_IN",
    "controller_label",
    "figure_joints",
    "figure_tracking",
]

CONTROLLER_LABELS: Mapping[str, str] = {
    "reshaping": "Manipulability reshaping",
    "jacobian": "Jacobian-based",
    "dls": "Damped least squares",
}
"""Legend label of each known controller name; unknown names are used as they are."""

DEFAULT_DPI = 100
FIG3_SIZE_IN = (13.0, 5.5)
FIG4_SIZE_IN = (13.0, 6.0)

_KNOWN_STYLE = {
    "reshaping": ("tab:blue", "-"),
    "jacobian": ("tab:red", "--"),
    "dls": ("tab:green", "-."),
}
_COLORS = ("tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
_LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (1, 1)))
_DESIRED_STYLE = {"color": "black", "linestyle": ":", "linewidth": 2.0}

Run = Mapping[str, np.ndarray]


def controller_label(name: str) -> str:
    """Legend label of controller ``name`` (e.g. ``"dls"`` -> ``"Damped least squares"``)."""
    return CONTROLLER_LABELS.get(name, name)


def _ordinal(i: int) -> str:
    suffix = {1: "st", 2: "nd", 3: "rd"}.get(i if i < 20 else i % 10, "th")
    return f"{i}{suffix}"


def _styles(names: list[str]) -> dict[str, tuple[str, object]]:
    """(colour, line style) per controller: fixed for known names, cycled for the others."""
    out: dict[str, tuple[str, object]] = {}
    j = 0
    for name in names:
        if name in _KNOWN_STYLE:
            out[name] = _KNOWN_STYLE[name]
        else:
            out[name] = (_COLORS[j % len(_COLORS)], _LINESTYLES[(j + 3) % len(_LINESTYLES)])
            j += 1
    return out


def _get(run: Run, name: str, key: str, ndim: int, cols: int | None = None) -> np.ndarray:
    """``run[key]`` as a float array of the expected shape; ValueError naming run and key."""
    if key not in run:
        raise ValueError(f"run {name!r} has no {key!r}")
    a = np.asarray(run[key], dtype=float)
    if a.ndim != ndim or (cols is not None and a.shape[1] != cols):
        want = "(K,)" if ndim == 1 else f"(K, {cols if cols is not None else 'm'})"
        raise ValueError(f"run {name!r}: {key!r} has shape {a.shape}, expected {want}")
    return a


def _checked(runs: Mapping[str, Run], keys: dict[str, tuple[int, int | None]]) -> dict:
    """Validate every run: the arrays named in ``keys`` exist with K rows like ``t``."""
    if not runs:
        raise ValueError("no runs to plot")
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, run in runs.items():
        t = _get(run, name, "t", 1)
        arrays = {"t": t}
        for key, (ndim, cols) in keys.items():
            a = _get(run, name, key, ndim, cols)
            if a.shape[0] != t.shape[0]:
                raise ValueError(f"run {name!r}: {key!r} has {a.shape[0]} rows, t has {t.size}")
            arrays[key] = a
        if "snapped" in run:
            s = np.asarray(run["snapped"]).astype(bool).reshape(-1)
            if s.shape != t.shape:
                raise ValueError(f"run {name!r}: 'snapped' has shape {s.shape}, expected (K,)")
            arrays["snapped"] = s
        else:
            arrays["snapped"] = np.zeros(t.shape, dtype=bool)
        out[str(name)] = arrays
    return out


def _new_figure(figsize_in: tuple[float, float], dpi: int) -> Figure:
    fig = Figure(figsize=figsize_in, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path, dpi: int) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, format="png", facecolor="white")
    return out


def _tag(ax: Axes, letter: str) -> None:
    ax.set_title(f"({letter})", loc="left", fontsize=11)


def figure_tracking(
    runs: Mapping[str, Run],
    path: str | Path,
    *,
    figsize_in: tuple[float, float] = FIG3_SIZE_IN,
    dpi: int = DEFAULT_DPI,
) -> Path:
    """Fig. 3: (a) desired vs actual tip trajectory in 3D (mm), snaps marked with crosses;
    (b) isotropy index vs time (s). One colour and line style per controller.

    ``runs`` maps a controller name (``"reshaping"``, ``"jacobian"``, ``"dls"``, or any) to its
    run log (see the module doc). The desired trajectory is drawn once when all runs share it,
    else once per run. Returns the written PNG path (``figsize_in * dpi`` pixels).
    """
    data = _checked(runs, {"x_desired": (2, 3), "x_true": (2, 3), "isotropy": (1, None)})
    names = list(data)
    styles = _styles(names)
    fig = _new_figure(figsize_in, dpi)
    gs = fig.add_gridspec(1, 2, width_ratios=[1.15, 1.0])
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    axi = fig.add_subplot(gs[0, 1])

    first = data[names[0]]["x_desired"]
    shared = all(
        d["x_desired"].shape == first.shape and np.allclose(d["x_desired"], first, equal_nan=True)
        for d in data.values()
    )
    desired = [("Desired trajectory", first)] if shared else [
        (f"Desired ({controller_label(n)})", data[n]["x_desired"]) for n in names
    ]
    for label, xd in desired:
        mm = 1e3 * xd
        ax3.plot(mm[:, 0], mm[:, 1], mm[:, 2], label=label, **_DESIRED_STYLE)

    any_snap = False
    for name in names:
        d = data[name]
        color, ls = styles[name]
        mm = 1e3 * d["x_true"]
        ax3.plot(
            mm[:, 0], mm[:, 1], mm[:, 2],
            color=color, linestyle=ls, linewidth=1.6, label=controller_label(name),
        )
        snap = d["snapped"]
        if snap.any():
            ax3.scatter(
                mm[snap, 0], mm[snap, 1], mm[snap, 2],
                marker="x", s=60, color=color, linewidths=2.0, depthshade=False,
            )
            any_snap = True
    ax3.set_xlabel("X [mm]")
    ax3.set_ylabel("Y [mm]")
    ax3.set_zlabel("Z [mm]")
    handles, labels = ax3.get_legend_handles_labels()
    if any_snap:
        handles.append(Line2D([], [], color="black", marker="x", linestyle="none", mew=2))
        labels.append("Snap")
    ax3.legend(handles, labels, loc="upper left", fontsize=8)
    _tag(ax3, "a")

    for name in names:
        d = data[name]
        color, ls = styles[name]
        axi.plot(d["t"], d["isotropy"], color=color, linestyle=ls, linewidth=1.6,
                 label=controller_label(name))
        snap = d["snapped"]
        if snap.any():
            axi.plot(d["t"][snap], d["isotropy"][snap], "x", color=color, markersize=8, mew=2)
    axi.set_xlabel("Time [sec]")
    axi.set_ylabel("Isotropy index")
    axi.grid(True, alpha=0.3)
    axi.legend(fontsize=8)
    _tag(axi, "b")
    return _save(fig, path, dpi)


def figure_joints(
    runs: Mapping[str, Run],
    path: str | Path,
    *,
    figsize_in: tuple[float, float] = FIG4_SIZE_IN,
    dpi: int = DEFAULT_DPI,
) -> Path:
    """Fig. 4: (a) tube base positions beta_i (mm) vs time (s), all tubes on one axis;
    (b) tube rotations alpha_i (rad) vs time, one axis per tube. One colour and line style per
    controller; tubes are labelled "1st Tube" (innermost) ... .

    ``q`` holds [beta_1..beta_n (m), alpha_1..alpha_n (rad)]; runs may differ in n. Returns the
    written PNG path (``figsize_in * dpi`` pixels).
    """
    data = _checked(runs, {"q": (2, None)})
    names = list(data)
    for name in names:
        if data[name]["q"].shape[1] % 2 or data[name]["q"].shape[1] == 0:
            raise ValueError(f"run {name!r}: 'q' has {data[name]['q'].shape[1]} columns, need 2n")
    n = max(data[name]["q"].shape[1] // 2 for name in names)
    styles = _styles(names)
    fig = _new_figure(figsize_in, dpi)
    gs = fig.add_gridspec(n, 2)
    axb = fig.add_subplot(gs[:, 0])
    axa = [fig.add_subplot(gs[i, 1]) for i in range(n)]
    for ax in axa[1:]:
        ax.sharex(axa[0])

    for name in names:
        d = data[name]
        color, ls = styles[name]
        m = d["q"].shape[1] // 2
        for i in range(m):
            axb.plot(
                d["t"], 1e3 * d["q"][:, i], color=color, linestyle=ls, linewidth=1.6,
                label=controller_label(name) if i == 0 else None,
            )
            axa[i].plot(d["t"], d["q"][:, m + i], color=color, linestyle=ls, linewidth=1.6,
                        label=controller_label(name))

    # tube labels next to the first run's beta curves
    d0 = data[names[0]]
    m0 = d0["q"].shape[1] // 2
    for i in range(m0):
        beta_mm = 1e3 * d0["q"][:, i]
        finite = np.isfinite(beta_mm) & np.isfinite(d0["t"])
        if finite.any():
            j = np.flatnonzero(finite)[len(np.flatnonzero(finite)) // 2]
            axb.annotate(
                f"{_ordinal(i + 1)} Tube", (d0["t"][j], beta_mm[j]),
                textcoords="offset points", xytext=(0, 6), fontsize=9,
            )
    axb.set_xlabel("Time [sec]")
    axb.set_ylabel("Tubes Base Positions [mm]")
    axb.grid(True, alpha=0.3)
    axb.legend(fontsize=8)
    _tag(axb, "a")

    for i, ax in enumerate(axa):
        ax.set_ylabel(f"{_ordinal(i + 1)} Tube\n[rad]", fontsize=9)
        ax.grid(True, alpha=0.3)
        if i < n - 1:
            ax.tick_params(labelbottom=False)
    axa[0].set_title("Tubes Rotation [rad]", fontsize=10)
    axa[-1].set_xlabel("Time [sec]")
    axa[0].legend(fontsize=7, loc="upper right")
    _tag(axa[0], "b")
    return _save(fig, path, dpi)


# ------------------------------------------------------------------ Sec. VI experiments
def figure_step(runs: Mapping[str, Run], path: str | Path, *,
                figsize_in: tuple[float, float] = (13.0, 5.0), dpi: int = DEFAULT_DPI) -> Path:
    """Fig. 6: (a) the first trial's tip coordinates (mm) against time with the desired step
    dashed; (b) every trial's error |x_d - x| (mm) against time."""
    data = _checked(runs, {"x_desired": (2, 3), "x_true": (2, 3)})
    names = list(data)
    fig = _new_figure(figsize_in, dpi)
    axa, axb = fig.subplots(1, 2)
    first = data[names[0]]
    for j, (axis, color) in enumerate(zip("XYZ", ("tab:red", "tab:green", "tab:blue"),
                                          strict=True)):
        axa.plot(first["t"], 1e3 * first["x_true"][:, j], color=color, linewidth=1.8,
                 label=f"{axis} actual")
        axa.plot(first["t"], 1e3 * first["x_desired"][:, j], color=color, linestyle="--",
                 linewidth=1.2, label=f"{axis} desired")
    axa.set_xlabel("Time [sec]")
    axa.set_ylabel("Tip position [mm]")
    axa.grid(True, alpha=0.3)
    axa.legend(fontsize=8, ncol=3)
    _tag(axa, "a")
    for name in names:
        d = data[name]
        axb.plot(d["t"], 1e3 * np.linalg.norm(d["x_desired"] - d["x_true"], axis=1),
                 linewidth=1.2, label=name)
    axb.set_yscale("log")
    axb.set_xlabel("Time [sec]")
    axb.set_ylabel("Error [mm]")
    axb.grid(True, which="both", alpha=0.3)
    axb.legend(fontsize=7, ncol=2)
    _tag(axb, "b")
    return _save(fig, path, dpi)


def figure_track(runs: Mapping[str, Run], path: str | Path, *,
                 figsize_in: tuple[float, float] = (15.0, 5.0), dpi: int = DEFAULT_DPI) -> Path:
    """Fig. 7: one 3D panel per run (a line, a sine, a helix): desired trajectory thin and
    black, actual tip thick (mm)."""
    data = _checked(runs, {"x_desired": (2, 3), "x_true": (2, 3)})
    fig = _new_figure(figsize_in, dpi)
    for i, (name, d) in enumerate(data.items()):
        ax = fig.add_subplot(1, len(data), i + 1, projection="3d")
        xd, xt = 1e3 * d["x_desired"], 1e3 * d["x_true"]
        ax.plot(xd[:, 0], xd[:, 1], xd[:, 2], color="black", linewidth=0.9, label="Desired")
        ax.plot(xt[:, 0], xt[:, 1], xt[:, 2], color="tab:blue", linewidth=2.4, label="Actual")
        ax.set_xlabel("X [mm]")
        ax.set_ylabel("Y [mm]")
        ax.set_zlabel("Z [mm]")
        ax.set_title(name, fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
        _tag(ax, "abcdefgh"[i])
    return _save(fig, path, dpi)


def figure_force(jacobian: Run, reshaping: Run, pull: np.ndarray, path: str | Path, *,
                 capabilities: list[float] | None = None, labels: list[str] | None = None,
                 figsize_in: tuple[float, float] = (15.0, 5.0), dpi: int = DEFAULT_DPI) -> Path:
    """Fig. 9: (a) one trial's desired staircase and the tip of each controller in 3D (mm),
    the spring's pull direction as a red dashed line; (b) the spring force (N) against time;
    (c) the force capability of every trial, per controller."""
    data = _checked({"jacobian": jacobian, "reshaping": reshaping},
                    {"x_desired": (2, 3), "x_true": (2, 3), "force": (2, 3)})
    styles = _styles(list(data))
    fig = _new_figure(figsize_in, dpi)
    gs = fig.add_gridspec(1, 3, width_ratios=[1.2, 1.0, 1.0])
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    axf = fig.add_subplot(gs[0, 1])
    axc = fig.add_subplot(gs[0, 2])
    xd = 1e3 * data["jacobian"]["x_desired"]
    ax3.plot(xd[:, 0], xd[:, 1], xd[:, 2], label="Desired", **_DESIRED_STYLE)
    start = xd[0]
    span = 1e3 * np.nanmax(np.linalg.norm(data["jacobian"]["x_desired"] - xd[0] / 1e3, axis=1))
    tipa = start + max(span, 5.0) * np.asarray(pull, float)
    ax3.plot([start[0], tipa[0]], [start[1], tipa[1]], [start[2], tipa[2]], color="red",
             linestyle="--", linewidth=1.5, label="Spring pull")
    for name, d in data.items():
        color, ls = styles[name]
        mm = 1e3 * d["x_true"]
        ax3.plot(mm[:, 0], mm[:, 1], mm[:, 2], color=color, linestyle=ls, linewidth=1.8,
                 label=controller_label(name))
        axf.plot(d["t"], np.linalg.norm(d["force"], axis=1), color=color, linestyle=ls,
                 linewidth=1.6, label=controller_label(name))
    ax3.set_xlabel("X [mm]")
    ax3.set_ylabel("Y [mm]")
    ax3.set_zlabel("Z [mm]")
    ax3.legend(fontsize=8, loc="upper left")
    _tag(ax3, "a")
    axf.set_xlabel("Time [sec]")
    axf.set_ylabel("Spring force [N]")
    axf.grid(True, alpha=0.3)
    axf.legend(fontsize=8)
    _tag(axf, "b")
    if capabilities is not None and labels is not None:
        for name in ("jacobian", *sorted(set(labels) - {"jacobian"})):
            vals = [c for c, lab in zip(capabilities, labels, strict=True) if lab == name]
            color, _ = styles.get(name, ("tab:blue", "-"))
            axc.plot(range(1, len(vals) + 1), vals, "o-", color=color,
                     label=controller_label(name))
        axc.set_xlabel("Trial")
        axc.set_ylabel("Force capability [N]")
        axc.grid(True, alpha=0.3)
        axc.legend(fontsize=8)
    _tag(axc, "c")
    return _save(fig, path, dpi)
