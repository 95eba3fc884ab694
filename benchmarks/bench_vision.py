"""Speed of the vision pipeline (issue targets in brackets). Run by hand, on an idle machine:

    python benchmarks/bench_vision.py [--frames N] [--json]

Renders N 1080p frames of a tip moving on a 20 mm circle (with the robot, the circle grid and
sensor noise), then times marker detection on each of them (median and p99 over the N frames),
rendering, two-view triangulation, one update of the unsynchronised tracker, one start-up grid
pose, and one automatic backbone extraction. Single-threaded OpenCV, as one core per camera.

The unit tests do not time anything; the speed targets are checked here: rendering a frame
within 1/30 s (30 fps), detecting the marker within 8 ms on an idle core (25 ms on a loaded
machine, the bound tests/test_vision_detect.py used to assert).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable

import cv2
import numpy as np

from ctr_common.vision.backbone import backbone_from_images
from ctr_common.vision.calibrate import grid_pose_in_camera
from ctr_common.vision.camera import default_grid_pose, two_orthogonal_cameras
from ctr_common.vision.detect import MarkerDetector
from ctr_common.vision.render import example_robot, render_frame
from ctr_common.vision.triangulate import UnsynchronisedTriangulator, triangulate


def _times(fn: Callable[[int], object], n: int) -> np.ndarray:
    out = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        fn(k)
        out[k] = time.perf_counter() - t0
    return out


def _summary(name: str, seconds: np.ndarray, target_ms: float | None,
             loaded_ms: float | None = None) -> dict:
    """Print and return the median and p99; against ``target_ms`` (idle core) and, if given,
    ``loaded_ms`` (the bound the unit tests used to assert on a loaded machine)."""
    med, p99 = 1e3 * float(np.median(seconds)), 1e3 * float(np.percentile(seconds, 99))
    tgt = ""
    if target_ms is not None:
        tgt = f"  [target <= {target_ms:.3g} ms: {'met' if med <= target_ms else 'MISSED'}"
        if loaded_ms is not None:
            tgt += f"; loaded-machine bound {loaded_ms:g} ms: " + (
                "met" if med <= loaded_ms else "MISSED")
        tgt += "]"
    print(f"{name:34s} median {med:8.3f} ms   p99 {p99:8.3f} ms{tgt}")
    out = {"median_ms": med, "p99_ms": p99, "target_ms": target_ms, "n": len(seconds)}
    if target_ms is not None:
        out["target_met"] = med <= target_ms
    if loaded_ms is not None:
        out["loaded_bound_ms"] = loaded_ms
        out["loaded_bound_met"] = med <= loaded_ms
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100, help="frames to render and detect")
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    args = p.parse_args()
    cv2.setNumThreads(1)
    cams = two_orthogonal_cameras()
    cam = cams[0]
    backbones, diameters, tip0 = example_robot()
    grid_pose = default_grid_pose()

    def tip_at(k: int) -> np.ndarray:
        a = 2 * math.pi * k / (30 * 18)
        return tip0 + 0.02 * np.array([math.cos(a) - 1, math.sin(a), 0.0])

    def render(k: int, c=cam) -> np.ndarray:
        shift = tip_at(k) - tip0
        return render_frame(c, backbones=[b + shift for b in backbones],
                            tube_diameters_m=diameters, tip_m=tip_at(k), grid_pose=grid_pose,
                            noise_std=2.0, rng=k)

    render(0)                                   # noise bank, caches
    results: dict[str, dict] = {}
    results["render_1080p"] = _summary("render 1080p frame", _times(render, args.frames),
                                       1e3 / 30)
    frames = [render(k) for k in range(args.frames)]
    det = MarkerDetector()
    det.detect(frames[0])
    found = [det.detect(f) for f in frames]
    n_ok = sum(d.ok for d in found)
    results["detect_1080p"] = _summary("detect marker in 1080p frame",
                                       _times(lambda k: det.detect(frames[k]), args.frames), 8.0,
                                       loaded_ms=25.0)
    results["detect_1080p"]["ok_frames"] = n_ok
    px = [c.project(tip0[None])[0] for c in cams]
    results["triangulate"] = _summary("two-view triangulation", _times(
        lambda k: triangulate(cams[0], px[0], cams[1], px[1]), 1000), None)
    tri = UnsynchronisedTriangulator(cams)
    results["tracker_update"] = _summary("unsynchronised tracker update", _times(
        lambda k: tri.update(str(k % 2), k / 60.0, px[k % 2]), 1000), None)
    results["grid_pose"] = _summary("start-up grid pose (per frame)", _times(
        lambda k: grid_pose_in_camera(cam, frames[k]), min(30, args.frames)), None)
    empty = [render_frame(c, grid_pose=grid_pose, noise_std=2.0, rng=1) for c in cams]
    views = [render(0, c) for c in cams]
    results["backbone_auto"] = _summary("automatic backbone (two views)", _times(
        lambda k: backbone_from_images(cams[0], views[0], empty[0], cams[1], views[1],
                                       empty[1]), 5), None)
    print(f"marker found in {n_ok}/{len(frames)} frames")
    if args.json:
        print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
