"""The deploy settings, each declared once: its table, key, type, default, unit and range.

A deploy file (ctr_common/runtime/config.py loads it) has one table per dataclass below, and
every key is one field made by :func:`_key`: its default, what it means with its unit (the
unit also in its name: ``_s``, ``_m``, ``_hz``, ...), and the values it allows. The library's
own dataclasses that a deploy table feeds (``SteeringConfig`` and ``ControlGains`` from
``[controller]``, ``DriverSafety`` from ``[motor_driver]``) take their defaults from here
through :func:`mirror` and read a table with :func:`table_values`, so that each default is one
literal, here. The names a choice allows (laws, metrics, gradients) are declared here too, and
the control registries check themselves against them at import.

This module sits at the bottom of the runtime layer: it imports the model layer only.
"""

from __future__ import annotations

from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any

from ctr_common.model.kinematics import METHODS
from ctr_common.model.springs import Spring

__all__ = [
    "GRADIENT_CHOICES",
    "KINEMATICS_CHOICES",
    "LAW_CHOICES",
    "METRIC_CHOICES",
    "SERVICES",
    "TABLES",
    "BusTable",
    "CamerasConfig",
    "ControllerConfig",
    "EstimatorTable",
    "MotorDriverConfig",
    "PlantConfig",
    "PosesConfig",
    "RobotTable",
    "RunConfig",
    "ServicesConfig",
    "TrajectoryConfig",
    "declared_default",
    "mirror",
    "mirrored_key",
    "table_values",
]

#: the services a deploy file may start, in the order the launcher starts them
SERVICES = ("model_worker", "motor_driver", "plant", "camera", "triangulation",
            "shape_collector", "controller")
#: the control laws by name; the control layer's law registry (``LAWS``) has exactly these keys
LAW_CHOICES: tuple[str, ...] = ("reshaping", "jacobian", "dls")
#: the laws' joint metrics; the steering step's ``METRICS`` is this tuple
METRIC_CHOICES: tuple[str, ...] = ("si", "speed")
#: the derivatives of the reshaping cost; the steering step's ``GRADIENTS`` is this
GRADIENT_CHOICES: tuple[str, ...] = ("null_space", "joints")
#: how J and C are computed: the model's methods (``ctr_common.model.kinematics.METHODS``)
KINEMATICS_CHOICES: tuple[str, ...] = METHODS


def _key(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False, choices: tuple | None = None, length: int | None = None,
         item: type | tuple[type, ...] | None = None) -> Any:
    """A deploy key: its default, what it means (with its unit), and what values it allows
    (a closed range ``[lo, hi]``, ``(lo, hi]`` with ``lo_open``, a set of ``choices``; lists:
    a ``length`` and an ``item`` type, the range applying to each item)."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices,
            "length": length, "item": item}
    if isinstance(default, list | tuple):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    if isinstance(default, dict):
        return field(default_factory=lambda d=default: dict(d), metadata=meta)
    return field(default=default, metadata=meta)


def _declared(table: type, key: str) -> Field:
    for f in fields(table):
        if f.name == key:
            return f
    raise KeyError(f"{table.__name__} declares no key {key!r}")


def declared_default(table: type, key: str) -> Any:
    """The default a deploy table declares for one key.

    Parameters
    ----------
    table : type
        A deploy table's dataclass (:data:`TABLES`), e.g. :class:`ControllerConfig`.
    key : str
        One of its keys, e.g. ``"max_speed_beta_m_s"``.

    Returns
    -------
    Any
        The declared default, in the key's unit (a fresh copy for lists and tables).
    """
    f = _declared(table, key)
    return f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]


def mirror(table: type, key: str) -> Any:
    """A field of a library dataclass that a deploy key feeds: its default is the declared one.

    Parameters
    ----------
    table : type
        The deploy table's dataclass that feeds the field.
    key : str
        The key of that table; the field's value has the key's unit and meaning.

    Returns
    -------
    dataclasses.Field
        A field whose default is :func:`declared_default` and whose metadata names the key
        (read by :func:`table_values` and :func:`mirrored_key`).
    """
    f = _declared(table, key)
    meta = {"deploy": (table, key)}
    if f.default is not MISSING:
        return field(default=f.default, metadata=meta)
    return field(default_factory=f.default_factory, metadata=meta)  # type: ignore[arg-type]


def mirrored_key(f: Field) -> tuple[type, str] | None:
    """The deploy key a library dataclass field mirrors.

    Parameters
    ----------
    f : dataclasses.Field
        A field of a library dataclass.

    Returns
    -------
    tuple or None
        ``(table, key)`` as given to :func:`mirror`, or None for a field of its own.
    """
    return f.metadata.get("deploy")


def table_values(cls: type, table: Any) -> dict[str, Any]:
    """A deploy table's values for the fields of a library dataclass that mirror its keys.

    Parameters
    ----------
    cls : type
        A library dataclass whose fields were declared with :func:`mirror`.
    table : object
        A deploy table (an instance of one of :data:`TABLES`).

    Returns
    -------
    dict
        ``{field name: the table's value of the key it mirrors}``, for the fields of ``cls``
        that mirror a key of ``type(table)`` (the others are left to the caller).
    """
    out = {}
    for f in fields(cls):
        src = mirrored_key(f)
        if src is not None and src[0] is type(table):
            out[f.name] = getattr(table, src[1])
    return out


# ---------------------------------------------------------------------------------- tables
@dataclass(frozen=True)
class RunConfig:
    """``[run]``: the run as a whole."""

    robot_key: str = _key("ctr1", "key space ctr/<robot_key>/...")
    mode: str = _key("lockstep", "lockstep (deterministic, simulated time) or realtime "
                     "(wall clock)", choices=("lockstep", "realtime"))
    duration_s: float = _key(18.0, "length of the run (s)", lo=0.0, hi=86400.0, lo_open=True)
    control_period_s: float = _key(0.05, "control period T (s)", lo=0.0, hi=1.0, lo_open=True)
    start_timeout_s: float = _key(90.0, "time every service has to come alive (s; a fresh "
                                  "install compiles the model first)",
                                  lo=0.0, hi=3600.0, lo_open=True)
    recording: bool = _key(True, "each service writes <run_dir>/<service>.rrd")
    max_deadline_miss_fraction: float = _key(0.05, "realtime: a run that misses more of its "
                                             "deadlines than this fraction exits 3 (degraded)",
                                             lo=0.0, hi=1.0)
    realtime_priority: int = _key(10, "realtime: SCHED_FIFO priority of the controller, driver "
                                  "and workers (0: normal scheduling)", lo=0, hi=99)


@dataclass(frozen=True)
class BusTable:
    """``[bus]``: how the processes meet (the launcher's session is the router)."""

    mode: str = _key("client", "all through the router (client) or services link directly "
                     "(peer)", choices=("peer", "client"))
    listen: tuple[str, ...] = _key(("tcp/127.0.0.1:7447",), "the launcher's router endpoints",
                                   item=str)
    connect: tuple[str, ...] = _key((), "endpoints the services dial (default: listen)",
                                    item=str)
    multicast: bool = _key(False, "multicast scouting (loopback has none)")
    tls_dir: str = _key("", "folder of ctr keys generate (relative to the deploy file): "
                        "mutual TLS on every link, with tls/ endpoints")
    tls_host: str = _key("", "this host's certificate name in tls_dir (services started "
                         "elsewhere pass --tls-host)")
    security: str = _key("password", "password: per-run credentials and access control on "
                         "every link (docs/security.md); none: an open bus, for debugging",
                         choices=("password", "none"))


@dataclass(frozen=True)
class RobotTable:
    """``[robot]``: the design and where the run starts."""

    design: str = _key("khadem2019", "a built-in design or a path to a design .toml "
                       "(relative to the deploy file)")
    start_beta_m: tuple[float, ...] = _key((), "start translations beta_1..n (m); empty: the "
                                           "design's [start]", item=float, lo=-10.0, hi=0.0)
    start_alpha_rad: tuple[float, ...] = _key((), "start rotations alpha_1..n (rad); empty: "
                                              "the design's [start]", item=float,
                                              lo=-1e4, hi=1e4)


@dataclass(frozen=True)
class ServicesConfig:
    """``[services]``: which processes the launcher starts."""

    start: tuple[str, ...] = _key(("plant", "model_worker", "controller", "motor_driver",
                                   "camera", "triangulation"),
                                  "services to start (camera and triangulation go together; "
                                  "without them the plant's ideal sensor measures the tip)",
                                  item=str, choices=SERVICES)
    model_workers: int = _key(0, "model worker processes (0: one per core)", lo=0, hi=256)
    remote_workers: tuple[str, ...] = _key((), "names of workers other hosts start "
                                           "(worker-...): the run draws their credentials, "
                                           "does not start them nor wait for them", item=str)


@dataclass(frozen=True)
class PlantConfig:
    """``[plant]``: the simulated robot that replaces the hardware."""

    seed: int = _key(1, "seed of the E and G perturbation", lo=0, hi=2**63 - 1)
    perturbation: float = _key(0.10, "E and G perturbed within +- this fraction", lo=0.0,
                               hi=0.5)
    noise_std_m: float = _key(0.0, "ideal tip sensor noise (std, m)", lo=0.0, hi=0.01)
    sensor_seed: int = _key(2, "seed of the ideal sensor's noise", lo=0, hi=2**63 - 1)
    rate_hz: float = _key(100.0, "realtime: plant update rate (Hz)", lo=0.0, hi=1000.0,
                          lo_open=True)
    springs: tuple[Spring, ...] = _key((), "linear springs at the tip, solved with the "
                                       "equilibrium: [{anchor_m = [x, y, z] (m, world frame), "
                                       "stiffness_n_per_m = K (N/m)}, ...]", item=Spring)


@dataclass(frozen=True)
class CamerasConfig:
    """``[cameras]``: the two cameras that measure the tip marker."""

    ids: tuple[str, ...] = _key(("0", "1"), "one process per camera", item=str, length=2)
    source: str = _key("rendered", "rendered (from the plant's truth), device or video",
                       choices=("rendered", "device", "video"))
    fps: float = _key(30.0, "realtime frame rate (Hz)", lo=0.0, hi=240.0, lo_open=True)
    phase_s: tuple[float, ...] = _key((0.0, 0.0137), "each shutter's phase (s): "
                                      "unsynchronised, as in the paper", item=float, length=2,
                                      lo=0.0, hi=1.0)
    noise_std_grey: float = _key(2.0, "rendered sensor noise (std, grey levels)", lo=0.0,
                                 hi=64.0)
    seed: int = _key(3, "seed of the rendered noise", lo=0, hi=2**63 - 1)
    marker: str = _key("green", "colour of the tip marker",
                       choices=("green", "red", "blue", "orange"))
    calibrate_at_start: bool = _key(True, "world pose from the circle grid at start-up")
    calibration_poses: int = _key(30, "grid poses averaged at start-up", lo=1, hi=1000)
    max_age_s: float = _key(0.1, "the other camera's detection may be this old (s)", lo=0.0,
                            hi=10.0, lo_open=True)
    interpolate: bool = _key(True, "bring it to the new frame's capture time")
    devices: tuple[int | str, ...] = _key((0, 1), "device: cv2.VideoCapture index or URL; "
                                          "video: file paths", item=(int, str), length=2)
    record_every_n: int = _key(5, "record every n-th frame in the run's recording (0: none)",
                               lo=0, hi=100000)
    record_jpeg_quality: int = _key(75, "JPEG quality of recorded frames (1-100)", lo=1,
                                    hi=100)
    width_px: int = _key(1920, "frame width (px)", lo=16, hi=16384)
    height_px: int = _key(1080, "frame height (px)", lo=16, hi=16384)
    camera_dir: str = _key("", "device/video: folder of camera_<id>.json (ctr calibrate)")


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: the control law and its gains."""

    law: str = _key("reshaping", "reshaping (eq. 7-8), jacobian (eq. 6) or dls (eq. 16)",
                    choices=LAW_CHOICES)
    task: str = _key("track", "track: the law follows [trajectory]; poses: the robot is taken "
                     "through [poses] in joint space (no law; ctr calibrate collect)",
                     choices=("track", "poses"))
    K: float = _key(5.0, "proportional gain K (1/s)", lo=0.0, hi=1000.0, lo_open=True)
    upsilon: float = _key(0.05, "null-space gain of eq. 8", lo=0.0, hi=1e6)
    dls_lambda: float = _key(0.5, "damping of eq. 16", lo=0.0, hi=1e3)
    max_speed_beta_m_s: float = _key(0.025, "translation speed limit (m/s)", lo=0.0, hi=1.0,
                                     lo_open=True)
    max_speed_alpha_rad_s: float = _key(1.5, "rotation speed limit (rad/s)", lo=0.0, hi=100.0,
                                        lo_open=True)
    max_measurement_age_s: float = _key(0.1, "realtime: older measurements are not acted on "
                                        "(s)", lo=0.0, hi=10.0, lo_open=True)
    max_blind_s: float = _key(1.0, "realtime: the controller holds while its tip is stale, and "
                              "FAULTs once it has been for this long (s)", lo=0.0, hi=60.0,
                              lo_open=True)
    first_input_timeout_s: float = _key(90.0, "realtime: the first tip measurement and joint "
                                        "state must come within this of the start, else FAULT "
                                        "(s)", lo=0.0, hi=3600.0, lo_open=True)
    min_margin: float = _key(0.1, "a step the model predicts below this stability margin is "
                             "shortened or held (0: off)", lo=0.0, hi=0.99)
    uncertainty: float = _key(0.15, "relative uncertainty of the tubes' moduli (E and G within "
                              "+- this fraction of the design's): the stability filter sees the "
                              "least margin over plausible plants within it (0: the nominal "
                              "model's margin only); the estimator's prior (uniform +- this, "
                              "std u / sqrt 3 in log space)", lo=0.0, hi=0.5)
    query_timeout_s: float = _key(2.0, "a worker's share is re-sent after this (s)", lo=0.0,
                                  hi=60.0, lo_open=True)
    max_workers: int = _key(0, "most model workers a step is spread over (0: all live)",
                            lo=0, hi=256)
    min_remote_rows: int = _key(256, "a batch is spread over the workers from this much work "
                                "on, in rows solved for their tip (a row with J and C counts "
                                "8); smaller batches are solved in the controller", lo=1,
                                hi=100000)
    metric: str = _key("speed", "the laws' joint metric: speed (joint speeds in units of the "
                       "speed limits; upsilon is the null-space motion's largest share of them, "
                       "dls_lambda relative to J's largest singular value) or si (the paper: "
                       "1 m counts as 1 rad)", choices=METRIC_CHOICES)
    kinematics: str = _key("analytic", "J and C: analytic (the shooting sensitivities) or "
                           "differences (central differences, the reference)",
                           choices=KINEMATICS_CHOICES)
    gradient: str = _key("null_space", "the reshaping cost's derivatives: along the null space "
                         "of J (what eq. 7 uses) or along every joint",
                         choices=GRADIENT_CHOICES)
    force_direction: tuple[float, ...] = _key((), "force task of eq. 13 along this world "
                                              "direction (empty: the isotropic ellipsoid)",
                                              item=float, lo=-1e6, hi=1e6)
    nu: float = _key(0.15, "minor axis of the force task's ellipsoid (eq. 13; below 1)",
                     lo=0.0, hi=0.999, lo_open=True)
    stiffness_n_per_m: float = _key(0.0015, "Lambda = s I of eq. 10 (N/m)", lo=0.0, hi=1e6,
                                    lo_open=True)


@dataclass(frozen=True)
class TrajectoryConfig:
    """``[trajectory]``: the desired tip path."""

    type: str = _key("study_circle", "study_circle: the circle of the Sec. V study; circle, "
                     "line, sinusoid, helix, step, path: the trajectory of that kind given by "
                     "params", choices=("study_circle", "circle", "line", "sinusoid", "helix",
                                        "step", "path"))
    params: dict = _key({}, "the trajectory's fields for a type other than study_circle "  # noqa: RUF009 (a default_factory)
                        "(an inline table: vectors in m, times in s, angles in rad)")
    radius_m: float = _key(0.02, "circle radius (m)", lo=0.0, hi=0.2, lo_open=True)
    period_s: float = _key(18.0, "one lap of the circle (s; the study's STUDY_LAP_S); a shorter "
                           "run is this circle cut "
                           "short, a longer one goes round again", lo=0.0, hi=86400.0,
                           lo_open=True)


@dataclass(frozen=True)
class PosesConfig:
    """``[poses]``: with ``[controller] task = "poses"``, the configurations the robot is
    taken through (ctr_common/control/poses.py), at the controller's speed limits."""

    count: int = _key(25, "configurations, seeded, spread inside eq. 17", lo=1, hi=10_000)
    seed: int = _key(1, "seed of the configurations", lo=0, hi=2**63 - 1)
    clearance_m: float = _key(0.005, "each configuration this far inside eq. 17 and the tip "
                              "order (m)", lo=0.0, hi=0.05)
    settle_s: float = _key(0.5, "wait at each configuration before it is announced (s)",
                           lo=0.0, hi=60.0)
    hold_s: float = _key(0.5, "then hold it this long while the cameras take its shape (s)",
                         lo=0.0, hi=60.0, lo_open=True)


@dataclass(frozen=True)
class MotorDriverConfig:
    """``[motor_driver]``: the axes' driver and its safety limits."""

    backend: str = _key("sim", "sim (ideal axes) or serial (the board of "
                        "docs/serial-protocol.md)", choices=("sim", "serial"))
    loop_period_s: float = _key(0.005, "realtime driver loop period (s)", lo=0.0, hi=0.1,
                                lo_open=True)
    watchdog_s: float = _key(0.25, "no valid command for this long: hold, FAULT (latched) "
                             "(s; 5 control periods)", lo=0.0,
                             hi=10.0, lo_open=True)
    max_speed_beta_m_s: float = _key(0.05, "translation speed limit (m/s)", lo=0.0, hi=1.0,
                                     lo_open=True)
    max_speed_alpha_rad_s: float = _key(3.0, "rotation speed limit (rad/s)", lo=0.0, hi=100.0,
                                        lo_open=True)
    max_accel_beta_m_s2: float = _key(2.0, "set-point acceleration limit of the translations "
                                      "(m/s^2; the emulated board's)", lo=0.0, hi=100.0,
                                      lo_open=True)
    max_accel_alpha_rad_s2: float = _key(100.0, "set-point acceleration limit of the rotations "
                                         "(rad/s^2; the emulated board's)", lo=0.0, hi=1e4,
                                         lo_open=True)
    clearance_m: float = _key(0.0005, "set-points stay this far inside eq. 17 and the tip "
                              "order (m)", lo=0.0, hi=0.01)
    following_error_m: float = _key(0.002, "measured translation this far from the driver's "
                                    "set-point: FAULT (m)", lo=0.0, hi=0.1, lo_open=True)
    following_error_rad: float = _key(0.1, "measured rotation this far from the driver's "
                                      "set-point: FAULT (rad)", lo=0.0, hi=10.0, lo_open=True)
    tip_warn_m: float = _key(0.01, "the measured tip this far from the model's tip at the "
                             "measured joints: warn (m)", lo=0.0, hi=1.0, lo_open=True)
    tip_hold_m: float = _key(0.02, "... this far for 3 measurements in a row: FAULT (m; 0: no "
                             "check)", lo=0.0, hi=1.0)
    port: str = _key("", "serial: the board's device, or 'emulator'")
    baud: int = _key(460800, "serial baud rate", lo=1200, hi=20_000_000)
    counts_per_m: tuple[float, ...] = _key((1e6, 1e6, 1e6), "encoder counts per metre of each "
                                           "translation axis (negative flips an axis)",
                                           item=float, length=3)
    counts_per_rad: tuple[float, ...] = _key((32594.93,) * 3, "encoder counts per radian of "
                                             "each rotation axis", item=float, length=3)
    response_timeout_s: float = _key(0.02, "serial: wait for a reply (s)", lo=0.0, hi=5.0,
                                     lo_open=True)
    retries: int = _key(2, "serial: retransmissions of a request", lo=0, hi=20)


@dataclass(frozen=True)
class EstimatorTable:
    """``[estimator]``: the online estimate of the tubes' moduli (docs/model.md §9); its prior
    is ``[controller] uncertainty``."""

    max_deviation: float = _key(0.3, "the estimate stays within [ln(1 - this), ln(1 + this)] "
                                "per log multiplier", lo=0.0, hi=0.9, lo_open=True)
    noise_std_m: float = _key(5e-4, "tip measurement noise the filter assumes (std per axis, "
                              "m)", lo=0.0, hi=0.01, lo_open=True)
    process_std: float = _key(1e-4, "random walk of each log multiplier per update (std)",
                              lo=0.0, hi=0.1)
    step: float = _key(1e-3, "central-difference step of the sensitivities (log multiplier)",
                       lo=0.0, hi=0.1, lo_open=True)
    gate_nis: float = _key(16.27, "Mahalanobis gate on the innovation (NIS, 3 dof; 16.27: "
                           "99.9 %)", lo=0.0, hi=1e6, lo_open=True)
    jump_m: float = _key(0.01, "a tip jump beyond the model's motion by more than this is a "
                         "glitch or a snap (m)", lo=0.0, hi=1.0, lo_open=True)
    max_rejections: int = _key(20, "rejections in a row that reset the estimate to nominal",
                               lo=1, hi=100000)
    window: int = _key(20, "accepted updates over which the mean NIS is watched", lo=1,
                       hi=100000)
    diverged_nis: float = _key(12.0, "mean NIS over the window above which the estimate "
                               "resets to nominal (expectation 3)", lo=0.0, hi=1e6,
                               lo_open=True)
    confident_std: float = _key(0.02, "a direction is determined when its std is below this "
                                "(log multiplier)", lo=0.0, hi=1.0, lo_open=True)
    confident_directions: int = _key(4, "confident when this many directions are determined "
                                     "(the others keep the prior's covariance)", lo=1, hi=6)
    hold_scale: bool = _key(True, "hold the uniform scale of all moduli at the design's "
                            "(unobservable without a tip load)")


#: the deploy tables by name, in the order a deploy file writes them
TABLES: dict[str, type] = {
    "run": RunConfig, "bus": BusTable, "robot": RobotTable, "services": ServicesConfig,
    "plant": PlantConfig, "cameras": CamerasConfig, "controller": ControllerConfig,
    "trajectory": TrajectoryConfig, "motor_driver": MotorDriverConfig, "poses": PosesConfig,
    "estimator": EstimatorTable,
}
