"""The asymmetric circle grid of the calibration board: its layout and its points.

Frames and units: the grid frame has its origin at the first circle, x along the columns, y
along the rows, z the grid normal (OpenCV's object-point convention), metres. The renderer
draws it (:mod:`ctr_common.vision.render`) and the calibration finds it
(:mod:`ctr_common.vision.calibrate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CircleGrid"]


@dataclass(frozen=True)
class CircleGrid:
    """An OpenCV asymmetric circle grid.

    ``cols`` circles per row (4), ``rows`` rows (11); neighbouring circles of one row are
    ``2 * spacing_m`` apart, rows are ``spacing_m`` apart and every other row is shifted by
    ``spacing_m``. ``circle_diameter_m`` is the printed circle size; ``margin_m`` the white
    border around the outer circle centres.
    """

    cols: int = 4
    rows: int = 11
    spacing_m: float = 0.010
    circle_diameter_m: float = 0.005
    margin_m: float = 0.008

    def __post_init__(self) -> None:
        if self.cols < 2 or self.rows < 3:
            raise ValueError(f"circle grid {self.cols} x {self.rows}: too small")
        if not 0 < self.circle_diameter_m < math.sqrt(2) * self.spacing_m:
            raise ValueError("circle_diameter_m must be positive and smaller than the "
                             "distance between neighbouring circles (sqrt(2) spacing_m)")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV ``patternSize`` (circles per row, rows)."""
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """(cols*rows, 3) circle centres in the grid frame, m, in findCirclesGrid's order."""
        s = self.spacing_m
        return np.array([((2 * j + i % 2) * s, i * s, 0.0)
                         for i in range(self.rows) for j in range(self.cols)], dtype=float)

    def board_corners(self) -> np.ndarray:
        """(4, 3) corners of the white board in the grid frame, m."""
        s, m = self.spacing_m, self.margin_m
        x1 = (2 * (self.cols - 1) + 1) * s
        y1 = (self.rows - 1) * s
        return np.array([[-m, -m, 0], [x1 + m, -m, 0], [x1 + m, y1 + m, 0], [-m, y1 + m, 0]],
                        dtype=float)
