"""Figures: Fig. 3 / Fig. 4 PNGs from synthetic run logs exist, have the right size, show data."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from ctr_common.sim.figures import (
    DEFAULT_DPI,
    FIG3_SIZE_IN,
    FIG4_SIZE_IN,
    controller_label,
    figure_joints,
    figure_tracking,
)

K = 181


def _run(wobble_m: float, snap_at: int | None = None, n: int = 3) -> dict[str, np.ndarray]:
    """Synthetic run log: circle of radius 20 mm at z = 110 mm tracked with some wobble."""
    t = np.linspace(0.0, 18.0, K)
    th = 2 * np.pi * t / 18.0
    x_desired = np.c_[0.05 + 0.02 * np.cos(th), 0.05 + 0.02 * np.sin(th), np.full(K, 0.11)]
    x_true = x_desired + wobble_m * np.c_[np.sin(3 * th), np.cos(2 * th), np.sin(th)]
    beta0 = np.array([-0.2858, -0.2025, -0.0945, -0.05, -0.02])[:n]
    beta = beta0[None, :] + 0.005 * np.sin(th)[:, None] * (1 + 100 * wobble_m)
    alpha = np.pi / 2 + np.outer(t, np.linspace(0.01, 0.05, n)) * (1 + 100 * wobble_m)
    snapped = np.zeros(K, dtype=bool)
    if snap_at is not None:
        snapped[snap_at] = True
    return {
        "t": t,
        "x_desired": x_desired,
        "x_true": x_true,
        "q": np.c_[beta, alpha],
        "isotropy": 0.03 + 0.01 * np.sin(th + 300 * wobble_m),
        "snapped": snapped,
    }


@pytest.fixture()
def runs() -> dict[str, dict[str, np.ndarray]]:
    return {
        "reshaping": _run(0.0005),
        "jacobian": _run(0.003, snap_at=100),
        "dls": _run(0.002, snap_at=130),
    }


def _assert_picture(path, size_in: tuple[float, float], dpi: int = DEFAULT_DPI) -> None:
    assert path.exists() and path.stat().st_size > 10_000
    img = imread(path)
    assert img.shape[:2] == (round(size_in[1] * dpi), round(size_in[0] * dpi))
    rgb = np.round(img[..., :3] * 255).astype(np.uint8)
    non_white = np.any(rgb < 245, axis=-1).mean()
    assert non_white > 0.03, non_white
    colours = np.unique(rgb.reshape(-1, 3), axis=0)
    assert len(colours) > 200, len(colours)
    # the controllers' colours (tab:blue, tab:red, tab:green) are all drawn
    for ref in ((31, 119, 180), (214, 39, 40), (44, 160, 44)):
        close = np.all(np.abs(rgb.astype(int) - ref) < 12, axis=-1).sum()
        assert close > 200, (ref, close)


def test_figure_tracking(runs, tmp_path):
    out = figure_tracking(runs, tmp_path / "fig3.png")
    assert out == tmp_path / "fig3.png"
    _assert_picture(out, FIG3_SIZE_IN)


def test_figure_joints(runs, tmp_path):
    out = figure_joints(runs, tmp_path / "sub" / "fig4.png")
    _assert_picture(out, FIG4_SIZE_IN)


def test_custom_size_unknown_controller_and_no_snapped_key(runs, tmp_path):
    runs = dict(runs)
    other = _run(0.001, n=2)
    del other["snapped"]
    other["isotropy"][50:60] = np.nan  # gaps are fine
    runs["my_controller"] = other
    out = figure_joints(runs, tmp_path / "j.png", figsize_in=(8.0, 4.0), dpi=80)
    assert imread(out).shape[:2] == (320, 640)
    out = figure_tracking(runs, tmp_path / "t.png", figsize_in=(8.0, 4.0), dpi=80)
    assert imread(out).shape[:2] == (320, 640)


def test_labels():
    assert controller_label("reshaping") == "Manipulability reshaping"
    assert controller_label("jacobian") == "Jacobian-based"
    assert controller_label("dls") == "Damped least squares"
    assert controller_label("mine") == "mine"


def test_bad_run_logs_raise(runs, tmp_path):
    with pytest.raises(ValueError, match="no runs"):
        figure_tracking({}, tmp_path / "x.png")
    bad = dict(runs["reshaping"])
    del bad["isotropy"]
    with pytest.raises(ValueError, match="isotropy"):
        figure_tracking({"reshaping": bad}, tmp_path / "x.png")
    bad = dict(runs["reshaping"])
    bad["x_true"] = bad["x_true"][:, :2]
    with pytest.raises(ValueError, match="x_true"):
        figure_tracking({"reshaping": bad}, tmp_path / "x.png")
    bad = dict(runs["reshaping"])
    bad["q"] = bad["q"][:, :5]
    with pytest.raises(ValueError, match="2n"):
        figure_joints({"reshaping": bad}, tmp_path / "x.png")
    bad = dict(runs["reshaping"])
    bad["q"] = bad["q"][:-1]
    with pytest.raises(ValueError, match="rows"):
        figure_joints({"reshaping": bad}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
