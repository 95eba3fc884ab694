"""A frozen camera (the same frame again and again) is told from a live one on rendered
frames: a live sensor's noise changes pixels even when nothing in the scene moves."""

from __future__ import annotations

import numpy as np

from ctr_common.vision.camera import two_orthogonal_cameras
from ctr_common.vision.freeze import FreezeWatch
from ctr_common.vision.render import render_frame

TIP = np.array([0.0, 0.0, 0.12])


def test_a_still_scene_is_live_and_a_repeated_frame_is_frozen():
    cam = two_orthogonal_cameras()[0]
    live = FreezeWatch(limit=3)
    # nothing moves, but each frame has its own sensor noise: never frozen
    assert not any(live.update(render_frame(cam, tip_m=TIP, noise_std=2.0, rng=k))
                   for k in range(8))
    frozen = FreezeWatch(limit=3)
    frame = render_frame(cam, tip_m=TIP, noise_std=2.0, rng=1)
    seen = [frozen.update(frame.copy()) for _ in range(6)]
    assert seen == [False, False, False, True, True, True]  # the 4th identical frame on
    # and a live frame again ends it
    assert not frozen.update(render_frame(cam, tip_m=TIP, noise_std=2.0, rng=99))
    assert frozen.repeats == 0
