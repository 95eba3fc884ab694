"""A frozen camera: one that keeps delivering the same frame (a stuck driver or buffer).

A frozen camera is dangerous because its detections look fine. The triangulated tip stands
still while the robot moves, and the controller would steer against a tip that does not
move. A real sensor never gives two identical frames: its noise alone changes some pixels.
:class:`FreezeWatch` compares a sparse grid of pixels of each frame with the frame before,
and reports the camera frozen once ``limit`` frames in a row are identical.
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["FreezeWatch"]


class FreezeWatch:
    """Counts identical consecutive frames; ``update`` is True while the camera is frozen."""

    def __init__(self, limit: int = 3, stride_px: int = 8):
        if limit < 1 or stride_px < 1:
            raise ValueError("FreezeWatch: limit and stride_px must be >= 1")
        self.limit, self.stride = limit, stride_px
        self._last: bytes | None = None
        self.repeats = 0

    def update(self, image: np.ndarray) -> bool:
        """Take the next frame; True if it and the ``limit`` frames before it are identical."""
        digest = hashlib.blake2b(np.ascontiguousarray(
            image[::self.stride, ::self.stride]).tobytes(), digest_size=16).digest()
        self.repeats = self.repeats + 1 if digest == self._last else 0
        self._last = digest
        return self.repeats >= self.limit
