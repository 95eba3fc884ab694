"""Telemetry: a short synthetic run is recorded to an .rrd and read back with RrdReader."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rerun.chunk import RrdReader

from ctr_common.runtime.telemetry import (
    ENTITY,
    TIMELINE_SIM_TIME,
    TIMELINE_TICK,
    RunRecorder,
    ellipsoid_from_mu,
    joint_entity,
    joint_names,
    read_entities,
    read_text_log,
    read_timelines,
    scalar_entity,
    tube_entity,
)

K = 20
N_TUBES = 3
PERIOD_S = 0.05
TUBE_RADII_M = (0.00058, 0.00081, 0.00117)
SNAP_TICK = 12


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K_ = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K_ + (1 - math.cos(angle)) * K_ @ K_


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _circle(k: int) -> np.ndarray:
    """Tip on a 20 mm radius circle at z = 0.1 m (m, base frame)."""
    th = 2 * math.pi * k / K
    return np.array([0.02 * math.cos(th), 0.02 * math.sin(th), 0.1])


def _backbones(tip: np.ndarray) -> list[np.ndarray]:
    """Three nested straight-ish backbones from the base to the tip (m)."""
    s = np.linspace(0.0, 1.0, 15)[:, None]
    full = s * tip[None, :]
    return [full, full[:11], full[:6]]


def _record(path, *, bad_every_step: bool = False) -> None:
    R = _rotation(np.array([1.0, 2.0, 0.5]), 0.7)
    mu = R @ np.diag([4.0, 1.0, 0.25]) @ R.T
    with RunRecorder(path, recording_id="test-run", tube_radii_m=TUBE_RADII_M) as rec:
        rec.log_static_path(np.array([_circle(k) for k in range(K + 1)]))
        for k in range(K):
            tip = _circle(k)
            events = [("WARN", "snap: tip jumped 12.3 mm")] if k == SNAP_TICK else []
            q = np.r_[-0.28, -0.20, -0.09, 1.5, 1.6, 1.7] + 0.001 * k
            rec.log_step(
                k,
                k * PERIOD_S,
                tip_true=tip,
                tip_measured=tip + 1e-4,
                tip_desired=_circle(k + 1),
                backbones=_backbones(tip),
                mu=mu,
                mu_scale_m=0.01,
                scalars={
                    "tip_error_mm": 0.1 * k,
                    "isotropy": 0.03,
                    "cost": 1.0 / (k + 1),
                    "margin": 0.5,
                    "step_ms": 4.0,
                },
                joints=q,
                events=events,
            )


@pytest.fixture(scope="module")
def good_rrd(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    _record(path)
    return path


def _values(path, entity: str, column: str) -> dict[int, object]:
    """tick -> the value of ``column`` in the temporal rows of ``entity`` (read from the file)."""
    out: dict[int, object] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static or str(chunk.entity_path).lstrip("/") != entity:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ticks = batch.column(names.index(TIMELINE_TICK)).to_pylist()
        values = batch.column(names.index(column)).to_pylist()
        out.update(zip(ticks, values, strict=True))
    return out


def test_recording_holds_the_steps_under_the_documented_paths(good_rrd):
    """The paths the viewer blueprint and tools rely on, spelled out, hold what was logged."""
    ticks = set(range(K))
    f32 = dict(rtol=0, atol=1e-7)  # Rerun stores positions and radii as float32

    def points(entity):
        v = _values(good_rrd, entity, "Points3D:positions")
        assert set(v) == ticks, entity
        return np.array([v[k][0] for k in range(K)])

    circle = np.array([_circle(k) for k in range(K + 1)])
    np.testing.assert_allclose(points("world/tip/true"), circle[:K], **f32)
    np.testing.assert_allclose(points("world/tip/measured"), circle[:K] + 1e-4, **f32)
    np.testing.assert_allclose(points("world/tip/desired"), circle[1:], **f32)
    sim_time = _values(good_rrd, "world/tip/true", TIMELINE_SIM_TIME)
    np.testing.assert_allclose([sim_time[k].total_seconds() for k in range(K)],
                               PERIOD_S * np.arange(K), rtol=0, atol=1e-9)
    # the ellipsoid is drawn at the true tip, largest half-axis mu_scale_m
    centres = _values(good_rrd, "world/ume", "Ellipsoids3D:centers")
    halves = _values(good_rrd, "world/ume", "Ellipsoids3D:half_sizes")
    assert set(centres) == set(halves) == ticks
    for k in range(K):
        np.testing.assert_allclose(centres[k][0], circle[k], **f32)
        np.testing.assert_allclose(sorted(halves[k][0]), [0.0025, 0.005, 0.01], **f32)
    # one strip per tube, the given backbone, drawn with the tube's radius
    for i in range(1, N_TUBES + 1):
        strips = _values(good_rrd, f"world/tubes/{i}", "LineStrips3D:strips")
        radii = _values(good_rrd, f"world/tubes/{i}", "LineStrips3D:radii")
        assert set(strips) == set(radii) == ticks
        for k in (0, 7, K - 1):
            np.testing.assert_allclose(strips[k][0], _backbones(_circle(k))[i - 1], **f32)
            np.testing.assert_allclose(radii[k], [TUBE_RADII_M[i - 1]], **f32)
    # scalars and joints: their values, per tick
    for entity, expected in (
        ("plots/tip_error_mm", 0.1 * np.arange(K)),
        ("plots/cost", 1.0 / (np.arange(K) + 1)),
        ("plots/isotropy", np.full(K, 0.03)),
        ("plots/margin", np.full(K, 0.5)),
        ("plots/step_ms", np.full(K, 4.0)),
        ("plots/joints/beta_1", -0.28 + 0.001 * np.arange(K)),
        ("plots/joints/beta_3", -0.09 + 0.001 * np.arange(K)),
        ("plots/joints/alpha_1", 1.5 + 0.001 * np.arange(K)),
        ("plots/joints/alpha_3", 1.7 + 0.001 * np.arange(K)),
    ):
        v = _values(good_rrd, entity, "Scalars:scalars")
        assert set(v) == ticks, entity
        np.testing.assert_allclose([v[k][0] for k in range(K)], expected, rtol=1e-12,
                                   err_msg=entity)
    # the desired path is one static strip of the points given
    assert read_entities(good_rrd, static=True)["world/desired_path"] == 1
    (strip,) = [c for c in RrdReader(good_rrd).stream()
                if c.is_static and str(c.entity_path) == "/world/desired_path"]
    batch = strip.to_record_batch()
    path_pts = batch.column(batch.schema.names.index("LineStrips3D:strips")).to_pylist()[0][0]
    np.testing.assert_allclose(path_pts, circle, **f32)
    # the snap is a WARN on the text log
    assert read_text_log(good_rrd, "log/events") == [
        (SNAP_TICK, "WARN", "snap: tip jumped 12.3 mm")]
    # the helpers build the same paths
    assert tube_entity(2) == "world/tubes/2" and scalar_entity("cost") == ENTITY["cost"]
    assert joint_names(3) == ["beta_1", "beta_2", "beta_3", "alpha_1", "alpha_2", "alpha_3"]
    assert joint_entity("alpha_3") == "plots/joints/alpha_3"
    with pytest.raises(TypeError):
        ENTITY["x"] = "y"  # type: ignore[index]


def test_recording_has_one_row_per_step(good_rrd):
    temporal = read_entities(good_rrd, static=False)
    per_step = [
        ENTITY["tip_true"],
        ENTITY["tip_measured"],
        ENTITY["tip_desired"],
        ENTITY["ume"],
        *(tube_entity(i) for i in range(1, N_TUBES + 1)),
        *(scalar_entity(n) for n in ("tip_error_mm", "isotropy", "cost", "margin", "step_ms")),
        *(joint_entity(n) for n in joint_names(N_TUBES)),
    ]
    for entity in per_step:
        assert temporal.get(entity) == K, (entity, temporal.get(entity))
    assert temporal[ENTITY["events"]] == 1  # the snap, and no WARN for bad input
    static = read_entities(good_rrd, static=True)
    assert static[ENTITY["desired_path"]] == 1
    assert ENTITY["desired_path"] not in temporal


def test_timelines_present(good_rrd):
    timelines = read_timelines(good_rrd)
    for entity in (ENTITY["tip_true"], tube_entity(2), ENTITY["isotropy"], ENTITY["events"]):
        assert {TIMELINE_TICK, TIMELINE_SIM_TIME} <= timelines[entity]


def test_snap_event_and_tick(good_rrd):
    assert read_text_log(good_rrd) == [(SNAP_TICK, "WARN", "snap: tip jumped 12.3 mm")]


def test_recording_id_and_blueprint_stored(good_rrd):
    reader = RrdReader(good_rrd)
    (recording,) = reader.recordings()
    assert recording.recording_id == "test-run"
    assert recording.application_id == "ctr"
    # the default layout at the start, then the same framed on the path once it is known
    stores = [list(reader.stream(store=bp)) for bp in reader.blueprints()]
    assert len(stores) == 2
    eyes = []
    for chunks in stores:
        eye = {}
        for c in chunks:
            batch = c.to_record_batch()
            for name in batch.schema.names:
                if name.startswith("EyeControls3D:"):
                    eye[name.split(":")[1]] = np.array(batch.column(name).to_pylist()[0][0])
        eyes.append(eye)
    assert sum(bool(e) for e in eyes) == 1
    chunks = stores[0] if eyes[0] else stores[1]
    eye = eyes[0] or eyes[1]
    bp_entities = {str(c.entity_path) for c in chunks}
    assert "/viewport" in bp_entities
    # 3D scene, tip error, tip force, isotropy, cost, margin, beta, alpha, loop step, text log
    assert sum(p.startswith("/view/") and p.count("/") == 2 for p in bp_entities) == 10
    # the eye looks at the middle of the box around the base and the path, from outside it
    pts = np.vstack([np.zeros((1, 3)), [_circle(k) for k in range(K + 1)]])
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    np.testing.assert_allclose(eye["look_target"], centre, atol=1e-6)
    assert np.linalg.norm(eye["position"] - centre) > np.linalg.norm(pts.max(0) - pts.min(0))
    queries = []
    for c in chunks:
        batch = c.to_record_batch()
        if "ViewContents:query" in batch.schema.names:
            queries += batch.column(batch.schema.names.index("ViewContents:query")).to_pylist()[0]
    assert {f"/{joint_entity(n)}" for n in joint_names(N_TUBES)} <= set(queries)


def test_file_has_footer(good_rrd):
    # LazyStore needs the footer written on close
    assert "chunks" in repr(RrdReader(good_rrd).store())


def test_nan_and_bad_shapes_are_skipped_with_warn(tmp_path):
    path = tmp_path / "bad.rrd"
    with RunRecorder(path, recording_id="bad-run", tube_radii_m=TUBE_RADII_M) as rec:
        rec.log_static_path(np.full((5, 3), np.nan))
        for k in range(4):
            tip = _circle(k)
            rec.log_step(
                k,
                k * PERIOD_S,
                tip_true=tip,
                tip_measured=np.array([np.nan, 0.0, 0.0]),
                tip_desired=np.zeros(2),
                backbones=[_backbones(tip)[0], np.zeros((4, 2)), _backbones(tip)[2]],
                mu=np.diag([1.0, np.nan, 1.0]),
                scalars={"isotropy": float("nan"), "cost": 2.0},
                joints=np.array([-0.2, np.nan, -0.1, 0.0, 0.1, 0.2]),
            )
        rec.log_step(4, 0.2, tip_true=_circle(4), mu=-np.eye(3), joints=np.zeros(5))
        rec.log_step(5, float("nan"), tip_true=_circle(5))
    temporal = read_entities(path, static=False)
    # good items still logged
    assert temporal[ENTITY["tip_true"]] == 6
    assert temporal[tube_entity(1)] == 4
    assert temporal[tube_entity(3)] == 4
    assert temporal[ENTITY["cost"]] == 4
    assert temporal[joint_entity("beta_1")] == 4
    assert temporal[joint_entity("alpha_3")] == 4
    # bad ones skipped
    for entity in (
        ENTITY["tip_measured"],
        ENTITY["tip_desired"],
        ENTITY["ume"],
        ENTITY["isotropy"],
        tube_entity(2),
        joint_entity("beta_2"),
    ):
        assert entity not in temporal, entity
    assert ENTITY["desired_path"] not in read_entities(path, static=True)
    # ... each with a WARN naming it
    log = read_text_log(path)
    assert all(level == "WARN" for _, level, _ in log)
    texts = [text for _, _, text in log]
    for name in (
        "desired_path",
        "tip_measured",
        "tip_desired",
        "tubes/2",
        "ume",
        "isotropy",
        "joints/beta_2",
        "joints skipped",
        "sim_time",
    ):
        hits = [t for t in texts if name in t]
        assert hits, f"no WARN naming {name}: {texts}"
    assert sum("tip_measured" in t for t in texts) == 4
    assert any("positive definite" in t for t in texts)


def test_close_is_idempotent_and_blocks_logging(tmp_path):
    rec = RunRecorder(tmp_path / "c.rrd", recording_id="c")
    rec.log_step(0, 0.0, scalars={"cost": 1.0})
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(RuntimeError):
        rec.log_step(1, 0.05)
    assert read_entities(tmp_path / "c.rrd", static=False)[ENTITY["cost"]] == 1


def test_ellipsoid_axes_and_orientation():
    R = _rotation(np.array([0.3, -1.0, 2.0]), 2.1)
    w = np.array([9.0, 4.0, 1.0])
    mu = R @ np.diag(w) @ R.T
    half, quat = ellipsoid_from_mu(mu, 0.02)
    assert np.isclose(np.linalg.norm(quat), 1.0)
    assert np.isclose(half.max(), 0.02)
    np.testing.assert_allclose(np.sort(half), np.sort(np.sqrt(w) / 3.0 * 0.02), rtol=1e-9)
    Q = _quat_to_matrix(quat)
    assert np.isclose(np.linalg.det(Q), 1.0)
    # the drawn ellipsoid's shape matrix is mu up to scale
    shape = Q @ np.diag(half**2) @ Q.T
    np.testing.assert_allclose(shape / shape.max(), mu / mu.max(), atol=1e-9)


@pytest.mark.parametrize(
    "mu",
    [np.eye(2), np.diag([1.0, -1.0, 1.0]), np.array([[1.0, 1.0, 0], [0, 1.0, 0], [0, 0, 1.0]])],
)
def test_ellipsoid_rejects_bad_mu(mu):
    with pytest.raises(ValueError):
        ellipsoid_from_mu(mu)


def test_steps_are_sent_as_column_chunks_and_close_sends_the_rest(tmp_path):
    """Rows kept until they are flush_s old go out as one chunk per entity, all of them: a long
    flush_s keeps a whole run in one chunk, which close() still sends, values and ticks whole."""
    path = tmp_path / "cols.rrd"
    with RunRecorder(path, recording_id="cols", flush_s=1e6) as rec:
        for k in range(K):
            rec.log_step(k, k * PERIOD_S, tip_measured=_circle(k), scalars={"cost": float(k)},
                         events=[("INFO", f"step {k}")] if k % 5 == 0 else ())
    chunks = [c for c in RrdReader(path).stream()
              if not c.is_static and str(c.entity_path).lstrip("/") == ENTITY["cost"]]
    assert [int(c.num_rows) for c in chunks] == [K]
    v = _values(path, ENTITY["cost"], "Scalars:scalars")
    assert {k: x[0] for k, x in v.items()} == {k: float(k) for k in range(K)}
    assert [t for t, _, _ in read_text_log(path)] == [0, 5, 10, 15]
    assert read_timelines(path)[ENTITY["tip_measured"]] >= {TIMELINE_TICK, TIMELINE_SIM_TIME}


def test_due_rows_are_sent_while_the_run_goes_on(tmp_path):
    """With flush_s tiny, every step finds the rows of the steps before due: the entity's rows
    arrive in several chunks, none lost."""
    path = tmp_path / "due.rrd"
    with RunRecorder(path, recording_id="due", flush_s=1e-9, flush_budget_s=1.0) as rec:
        for k in range(K):
            rec.log_step(k, k * PERIOD_S, scalars={"cost": float(k)})
    chunks = [int(c.num_rows) for c in RrdReader(path).stream()
              if not c.is_static and str(c.entity_path).lstrip("/") == ENTITY["cost"]]
    assert len(chunks) > 1 and sum(chunks) == K


def test_a_chunk_that_cannot_be_sent_is_a_warn_naming_it(tmp_path, monkeypatch):
    """A send that fails (caused here by hand: nothing valid fails) loses that entity's rows
    only, and says so on the event log; the other entities are whole."""
    path = tmp_path / "fail.rrd"
    with RunRecorder(path, recording_id="fail", flush_s=1e6) as rec:
        real = rec.rec.send_columns

        def send(entity, **kw):
            if entity == ENTITY["cost"]:
                raise RuntimeError("sink refused")
            return real(entity, **kw)

        monkeypatch.setattr(rec.rec, "send_columns", send)
        for k in range(4):
            rec.log_step(k, k * PERIOD_S, scalars={"cost": 1.0, "margin": 0.5})
    temporal = read_entities(path, static=False)
    assert ENTITY["cost"] not in temporal and temporal[ENTITY["margin"]] == 4
    texts = [t for _, _, t in read_text_log(path)]
    assert any("plots/cost: 4 rows (ticks 0-3) skipped: RuntimeError: sink refused" in t
               for t in texts), texts


@pytest.mark.parametrize("kw", [{"flush_s": 0.0}, {"flush_s": float("nan")},
                                {"flush_budget_s": -1.0}])
def test_bad_flush_settings_are_refused(tmp_path, kw):
    with pytest.raises(ValueError, match="flush"):
        RunRecorder(tmp_path / "x.rrd", recording_id="x", **kw)


def test_rows_keep_their_timelines_and_a_copy_of_the_values(tmp_path):
    """A row carries tick, sim_time and Rerun's log_time (a step without a finite time only
    tick and log_time), and the value as it was at log time, whatever the caller does to its
    array afterwards."""
    path = tmp_path / "t.rrd"
    buf = np.array([0.01, 0.02, 0.03])
    with RunRecorder(path, recording_id="t", flush_s=1e6) as rec:
        rec.log_step(0, 0.0, tip_true=buf)
        buf[:] = 9.0  # the caller reuses its buffer
        rec.log_step(1, float("nan"), tip_true=np.array([0.0, 0.0, 0.1]))
    v = _values(path, ENTITY["tip_true"], "Points3D:positions")
    np.testing.assert_allclose(v[0][0], [0.01, 0.02, 0.03], rtol=0, atol=1e-7)
    by_chunk = [set(c.timeline_names) for c in RrdReader(path).stream()
                if not c.is_static and str(c.entity_path).lstrip("/") == ENTITY["tip_true"]]
    assert {TIMELINE_TICK, TIMELINE_SIM_TIME, "log_time"} in by_chunk
    assert {TIMELINE_TICK, "log_time"} in by_chunk


def test_rows_no_step_sends_are_sent_by_the_recorder_itself(tmp_path):
    """A process that logs once and then nothing (a driver's rare ERROR): its row does not wait
    for close(); the recorder's thread sends it once it is 2 flush_s old."""
    import time

    with RunRecorder(tmp_path / "r.rrd", recording_id="r", flush_s=0.05) as rec:
        rec.log_step(0, 0.0, events=[("ERROR", "fault")])
        assert rec._rows  # kept
        deadline = time.monotonic() + 10.0
        while rec._rows and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not rec._rows
    assert read_text_log(tmp_path / "r.rrd") == [(0, "ERROR", "fault")]


def test_camera_frames_are_sent_in_columns_and_read_back_as_the_frames(tmp_path):
    """30 rendered-like frames, a marker on every third: one chunk per entity (a chunk per
    frame kept ~1 kB each in the SDK until close), each frame's JPEG decodes to the frame at
    a quarter of its size, and the markers sit on their own ticks at a quarter of their
    pixels. A misshaped marker is a WARN, and the frame is kept."""
    import cv2

    path = tmp_path / "cam.rrd"
    rng = np.random.default_rng(4)
    frames = [np.full((240, 320, 3), 8 * k, np.uint8) for k in range(30)]
    with RunRecorder(path, recording_id="cam", flush_s=1e6, send_blueprint=False) as rec:
        for k, f in enumerate(frames):
            px = rng.uniform(0, 320, 2) if k % 3 == 0 else None
            rec.log_camera_frame("0", k, f, px if k != 9 else np.zeros(3))
            if px is not None and k != 9:
                frames[k] = (f, px)
    image = [c for c in RrdReader(path).stream()
             if str(c.entity_path).lstrip("/") == "cameras/0/image"]
    assert [int(c.num_rows) for c in image] == [30]
    blobs = _values(path, "cameras/0/image", "EncodedImage:blob")
    assert sorted(blobs) == list(range(30))
    for k in (0, 17, 29):
        jpeg = np.frombuffer(bytes(blobs[k][0]), np.uint8)
        img = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        assert img.shape == (60, 80, 3) and abs(int(img.mean()) - 8 * k) <= 2
    markers = _values(path, "cameras/0/image/marker", "Points2D:positions")
    want = {k: v[1] for k, v in enumerate(frames) if isinstance(v, tuple)}
    assert sorted(markers) == sorted(want) == [0, 3, 6, 12, 15, 18, 21, 24, 27]
    for k, px in want.items():
        np.testing.assert_allclose(markers[k][0], px / 4, rtol=0, atol=1e-4)
    assert any("marker skipped" in t for _, _, t in read_text_log(path))


def test_a_long_recording_goes_on_in_new_files_that_merge_into_one(tmp_path):
    """Every ``segment_s`` the recorder closes its file (the SDK then frees the file's chunk
    index, which otherwise grows with every chunk sent) and goes on in ``<stem>.part<k>.rrd``.
    Each file is complete (its footer written), and merged they hold every step once, as
    one file would."""
    import time

    from ctr_common.runtime.recordings import merge_recordings

    path = tmp_path / "long.rrd"
    n = 60
    with RunRecorder(path, recording_id="long", flush_s=0.05, segment_s=0.3) as rec:
        for k in range(n):
            rec.log_step(k, k * PERIOD_S, tip_measured=_circle(k), scalars={"cost": float(k)})
            time.sleep(0.02)
    assert len(rec.paths) >= 3, rec.paths
    assert rec.paths[0] == path and rec.paths[1].name == "long.part1.rrd"
    per_file = [read_entities(p, static=False).get(ENTITY["cost"], 0) for p in rec.paths]
    assert sum(per_file) == n and sum(1 for c in per_file if c) >= 2, per_file
    for p in rec.paths:
        assert "chunks" in repr(RrdReader(p).store())  # the footer of a closed file
    merged = merge_recordings(rec.paths, tmp_path / "merged.rrd")
    v = _values(merged, ENTITY["cost"], "Scalars:scalars")
    assert {k: x[0] for k, x in v.items()} == {k: float(k) for k in range(n)}
    assert read_entities(merged, static=True) == read_entities(path, static=True)


def test_segment_s_is_checked():
    with pytest.raises(ValueError, match="segment_s must be a positive"):
        RunRecorder("/tmp/never.rrd", recording_id="x", segment_s=0.0)
    with pytest.raises(ValueError, match="without a live viewer"):
        RunRecorder("/tmp/never.rrd", recording_id="x", viewer_url="rerun+http://127.0.0.1:1/proxy",
                    segment_s=10.0)
