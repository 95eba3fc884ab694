"""The ``ctr`` command line: one sub-command per job, each a small function registered below.

This is the application side: it parses what the user typed, calls the library
(``ctr_common``) and the launcher (``services.launcher``), and prints. Nothing here is logic a
test needs to reach through the command line.

Errors in what the user gave (a bad robot file, a malformed joint vector, ...) end the command
with exit status 2 and one line naming the problem; nothing is commanded.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

from ctr_common.model.robot import Robot, RobotFileError
from ctr_common.runtime.config import DeployError

Command = Callable[[argparse.Namespace], int]
_COMMANDS: dict[str, tuple[Command, Callable[[argparse.ArgumentParser], None], str]] = {}


def command(name: str, help_text: str, configure: Callable[[argparse.ArgumentParser], None]):
    """Register a sub-command: ``configure`` adds its arguments, the function runs it."""

    def deco(fn: Command) -> Command:
        _COMMANDS[name] = (fn, configure, help_text)
        return fn

    return deco


def run_folder(path: str) -> Path:
    """``path`` as a run folder that exists and can be written; ValueError naming it (one
    line, exit 2) if it is a file or cannot be created or written."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"run folder {p} is a file, not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / ".ctr-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"run folder {p} cannot be written: {exc.strerror or exc}") from exc
    return p


def load_robot(path: str | None) -> Robot:
    return Robot.default() if path is None else Robot.from_toml(path)


# ---------------------------------------------------------------------------- fk
def _fk_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--q", nargs="+", type=float, required=True, metavar="Q",
                   help="joint values beta_1..n (m) then alpha_1..n (rad)")
    p.add_argument("--force", nargs=3, type=float, default=(0.0, 0.0, 0.0),
                   metavar=("FX", "FY", "FZ"), help="tip force in N, world frame")
    p.add_argument("--spring", nargs=4, type=float, action="append", default=[],
                   metavar=("AX", "AY", "AZ", "K"),
                   help="a linear spring at the tip: anchor (m, world frame) and stiffness "
                        "(N/m; the paper's 0.154 N/mm is 154); repeat for several")
    p.add_argument("--robot", default=None, help="robot design TOML (default: khadem2019)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def springs_from_args(values: list[list[float]]):
    """``--spring AX AY AZ K`` values as springs (ValueError naming a bad one)."""
    from ctr_common.model.springs import springs_from_config

    return springs_from_config({"anchor_m": v[:3], "stiffness_n_per_m": v[3]} for v in values)


@command("fk", "forward kinematics: equilibrium shape and tip of one configuration", _fk_args)
def _fk(args: argparse.Namespace) -> int:
    from ctr_common.model.mechanics import Model
    from ctr_common.model.springs import solve_with_springs

    robot = load_robot(args.robot)
    springs = springs_from_args(args.spring)
    model = Model(robot)
    if springs:
        sol = solve_with_springs(model, args.q, springs, force=args.force)
    else:
        sol = model.solve(args.q, args.force)
    out = sol.summary()
    if springs:
        # force_n: the springs' total force on the tip at equilibrium; tip_force_n adds --force
        out["tip_force_n"] = out["force_n"]
        out["force_n"] = (sol.details["springs"]["force_n"] if sol.converged
                          else [float("nan")] * 3)
        out["springs"] = [sp.to_dict() for sp in springs]
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        if sol.converged:
            x, y, z = (1e3 * sol.tip).tolist()
            print(f"tip       [{x:9.4f} {y:9.4f} {z:9.4f}] mm")
            if springs:
                fx, fy, fz = out["force_n"]
                print(f"springs   [{fx:9.5f} {fy:9.5f} {fz:9.5f}] N on the tip")
            print(f"converged yes ({sol.iterations} Newton iterations, residual "
                  f"{sol.residual:.1e} 1/m)")
            print(f"margin    {sol.margin:.4f}  (1 = aligned; -> 0 at a snap)")
            print(f"energy    {sol.energy:.6f} J elastic, {sol.potential:.6f} J with the load")
        else:
            print(f"converged no: {sol.reason}")
    return 0 if sol.converged else 1


# ---------------------------------------------------------------------------- simulate
def _simulate_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.control.trajectories import TRAJECTORIES

    p.add_argument("--controller", choices=("reshaping", "jacobian", "dls"), default="reshaping")
    p.add_argument("--trajectory", choices=sorted(set(TRAJECTORIES) - {"path"}), default="circle",
                   help="circle: the study's circle; others: around the start tip")
    p.add_argument("--duration", type=float, default=18.0, metavar="S")
    p.add_argument("--period", type=float, default=0.05, metavar="S", help="control period T")
    p.add_argument("--upsilon", type=float, default=0.05, help="null-space gain (eq. 8)")
    p.add_argument("--noise-mm", type=float, default=0.0, help="tip sensor noise (std, mm)")
    p.add_argument("--seed", type=int, default=1, help="plant perturbation seed")
    p.add_argument("--spring", nargs=4, type=float, action="append", default=[],
                   metavar=("AX", "AY", "AZ", "K"),
                   help="a spring at the plant's tip: anchor (m, world frame), stiffness (N/m)")
    p.add_argument("--run-dir", default=None, help="folder for results.json and run.rrd")
    p.add_argument("--robot", default=None, help="robot design TOML (default: khadem2019)")
    p.add_argument("--no-progress", action="store_true")


def trajectory_for(name: str, robot):
    """A trajectory of the given kind that starts at the robot's start tip. Its timing is its
    own: a run's duration only decides how much of it is run."""
    import numpy as np

    from ctr_common.control.trajectories import TRAJECTORIES
    from ctr_common.model.mechanics import Model
    from ctr_common.sim.study import study_circle

    if name == "circle":
        return study_circle(robot)
    x0 = Model(robot).solve(robot.start_q).tip
    cls = TRAJECTORIES[name]
    presets = {
        "line": dict(start=x0, end=x0 + np.array([-0.010, 0.010, 0.005]), duration_s=10.0),
        "step": dict(start=x0, target=x0 + np.array([-0.010, 0.008, 0.004]), t_step=0.0),
        "sinusoid": dict(center=x0, amplitude=np.array([0.0, 0.010, 0.0]),
                         period_s=9.0, velocity=np.array([-0.0005, 0.0, 0.0])),
        "helix": dict(center=x0 + np.array([0.0, 0.008, 0.0]), radius=0.008,
                      normal=np.array([0.0, 0.0, 1.0]), period_s=9.0,
                      pitch=0.002, phase=-np.pi / 2),
    }
    return cls(**presets[name])


@command("simulate", "single-process closed-loop simulation on the perturbed plant",
         _simulate_args)
def _simulate(args: argparse.Namespace) -> int:
    import json
    import uuid
    from dataclasses import replace

    from ctr_common.control.laws import ControlGains
    from ctr_common.control.steering import SteeringConfig
    from ctr_common.runtime.telemetry import RunRecorder
    from ctr_common.sim.closed_loop import Scenario, run_closed_loop, text_progress
    from ctr_common.sim.run_log import summarize

    if not (args.duration > 0 and args.period > 0 and args.noise_mm >= 0):
        raise ValueError("--duration and --period must be > 0, --noise-mm >= 0")
    robot = load_robot(args.robot)
    traj = trajectory_for(args.trajectory, robot)
    cfg = SteeringConfig(law=args.controller, period_s=args.period,
                         gains=ControlGains(K=5.0, upsilon=args.upsilon, dls_lambda=0.5))
    sc = Scenario(trajectory=traj, controller=cfg, duration_s=args.duration,
                  plant_seed=args.seed, noise_std_m=1e-3 * args.noise_mm,
                  springs=springs_from_args(args.spring))
    run_dir = run_folder(args.run_dir) if args.run_dir else None
    recorder = None
    if run_dir is not None:
        recorder = RunRecorder(run_dir / "run.rrd", recording_id=str(uuid.uuid4()),
                               tube_radii_m=[t.outer_diameter_m / 2 for t in robot.tubes])
    try:
        log = run_closed_loop(replace(sc), robot, recorder=recorder,
                              progress=None if args.no_progress else text_progress(
                                  args.controller))
    finally:
        if recorder is not None:
            recorder.close()
    summary = summarize(log)
    if run_dir is not None:
        (run_dir / "results.json").write_text(json.dumps(
            {"controllers": {args.controller: summary}}, indent=2))
    print(f"{args.controller}: RMSE {summary['rmse_mm']:.3f} mm, max {summary['max_error_mm']:.3f}"
          f" mm, isotropy min {summary['isotropy_min']:.4f} mean {summary['isotropy_mean']:.4f},"
          f" snaps {summary['snaps']}, limit clamps {summary['limit_clamps']}, step "
          f"{summary['step_ms_median']:.2f} ms (median)")
    if summary["stopped"]:
        print(summary["stopped"])
    return 0


# ---------------------------------------------------------------------------- study
def _study_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("which", choices=("circle",), help="the paper's Section V study")
    p.add_argument("--run-dir", default="runs/study-circle")
    p.add_argument("--duration", type=float, default=18.0, metavar="S")
    p.add_argument("--seed", type=int, default=1, help="plant perturbation seed")
    p.add_argument("--upsilon", type=float, default=0.05)
    p.add_argument("--also-upsilon", type=float, nargs="*", default=[0.005],
                   help="extra reshaping runs with these null-space gains")
    p.add_argument("--metric", choices=("si", "speed"), default=None,
                   help="the safe rows' joint metric (default speed; the literal rows, the "
                        "paper's laws as published, always run in si)")
    p.add_argument("--no-record", action="store_true", help="skip the Rerun recordings")
    p.add_argument("--no-progress", action="store_true")


@command("study", "the paper's simulation study (Sec. V): three controllers, one plant",
         _study_args)
def _study(args: argparse.Namespace) -> int:
    from ctr_common.sim.study import results_markdown, run_study

    res = run_study(run_folder(args.run_dir), duration_s=args.duration, plant_seed=args.seed,
                    upsilon=args.upsilon, record=not args.no_record, metric=args.metric,
                    progress=not args.no_progress, extra_upsilon=tuple(args.also_upsilon))
    print(results_markdown(res))
    print(f"written to {args.run_dir}")
    return 0


# ---------------------------------------------------------------------------- experiment
def _experiment_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.sim.study import ROWS

    p.add_argument("which", choices=("step", "track", "force", "snap", "estimate"),
                   help="step: 3D steps (Fig. 6); track: lines, sines, helices (Fig. 7); "
                        "force: springs at the tip (Fig. 9); snap: the snapping experiment "
                        "(Fig. 8); estimate: the online estimate of the moduli converging "
                        "over runs (docs/model.md §9)")
    p.add_argument("--run-dir", default=None, help="default: runs/<experiment>")
    p.add_argument("--trials", type=int, default=None,
                   help="trials (track: per kind; snap: plants per row; estimate: plants); "
                        "default 10 (snap 3)")
    p.add_argument("--seed", type=int, default=1, help="first seed (plants and draws)")
    p.add_argument("--controller", nargs="+", default=None,
                   help="step, track: the law (reshaping, jacobian, dls; default reshaping); "
                        "force: the law compared with the Jacobian one (reshaping); snap: "
                        f"rows among {', '.join(ROWS)} (default all)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="step, track: seconds per trial (default 5, 10); estimate: per run "
                        "(default 18 study, 40 snap)")
    p.add_argument("--levels", type=int, default=12, help="force: staircase levels (1 mm each)")
    p.add_argument("--hold", type=float, default=5.0, metavar="S",
                   help="force: seconds each level is held")
    p.add_argument("--laps", type=float, default=2.0, help="snap: laps of the circle (20 s each)")
    p.add_argument("--metric", choices=("si", "speed"), default=None,
                   help="the safe laws' joint metric (default: speed, joint speeds in units "
                        "of the speed limits; docs/model.md §6.2); snap's literal rows, the "
                        "paper's laws as published, always run in si")
    p.add_argument("--min-margin", type=float, default=None, metavar="M",
                   help="the safe laws' stability filter (default 0.1; 0: off)")
    p.add_argument("--perturbation", type=float, default=None, metavar="F",
                   help="snap, estimate: the plants' E and G within +- F of the design's "
                        "(default [plant] perturbation, 0.10)")
    p.add_argument("--uncertainty", type=float, default=None, metavar="U",
                   help="snap: the safe laws' robust margin over plants within +- U "
                        "(default [controller] uncertainty, 0.15; 0: the nominal model's)")
    p.add_argument("--deploy", default=None, metavar="FILE",
                   help="step, track, force: run each trial as a launch of this deploy file "
                        "(sim: through the cameras; hil: through the serial emulator; a rig's "
                        "file with --mode realtime: on the hardware); default: in this process")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                   help="with --deploy: the deploy's timing mode (default: the file's)")
    p.add_argument("--trajectory", choices=("study", "snap"), default="study",
                   help="estimate: the study circle (18 s) or the snap circle (2 laps)")
    p.add_argument("--no-record", action="store_true", help="skip the Rerun recordings")
    p.add_argument("--no-progress", action="store_true")


def _one_law(values: list[str] | None, which: str) -> str:
    laws = ("reshaping",) if which == "force" else ("reshaping", "jacobian", "dls")
    if values is None:
        return "reshaping"
    if len(values) != 1 or values[0] not in laws:
        raise ValueError(f"--controller for {which} takes one of {', '.join(laws)}, got "
                         f"{' '.join(values)}")
    return values[0]


@command("experiment", "the paper's Sec. VI experiments in simulation", _experiment_args)
def _experiment(args: argparse.Namespace) -> int:
    run_dir = run_folder(args.run_dir or f"runs/{args.which}")
    if args.trials is not None and args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    if args.which == "snap":
        from ctr_common.sim.experiments import run_snap_experiment, snap_markdown
        from ctr_common.sim.study import ROWS

        rows = tuple(args.controller or ROWS)
        bad = [r for r in rows if r not in ROWS]
        if bad or not args.laps > 0:
            raise ValueError(f"snap: --controller rows must be among {', '.join(ROWS)} and "
                             f"--laps > 0 (got {' '.join(bad) or args.laps})")
        res = run_snap_experiment(run_dir, trials=args.trials or 3, seed=args.seed, rows=rows,
                                  laps=args.laps, record=not args.no_record,
                                  progress=not args.no_progress, metric=args.metric,
                                  min_margin=args.min_margin,
                                  perturbation=args.perturbation,
                                  uncertainty=args.uncertainty)
        print(snap_markdown(res))
    elif args.which == "estimate":
        from ctr_common.sim.estimate_experiment import estimate_markdown, run_estimate_experiment

        if args.uncertainty is not None:
            raise ValueError("--uncertainty is an option of the snap experiment")
        from ctr_common.runtime.settings import PlantConfig, declared_default

        perturbation = (declared_default(PlantConfig, "perturbation")
                        if args.perturbation is None else args.perturbation)
        res = run_estimate_experiment(run_dir, plants=args.trials or 10, seed=args.seed,
                                      perturbation=perturbation,
                                      trajectory=args.trajectory, duration_s=args.duration,
                                      progress=not args.no_progress)
        print(estimate_markdown(res))
    else:
        if args.perturbation is not None or args.uncertainty is not None:
            raise ValueError("--perturbation is an option of the snap and estimate "
                             "experiments, --uncertainty of the snap experiment")
        from ctr_common.sim.sec6 import markdown, run_experiment

        kw: dict = {}
        if args.which == "force":
            if not (args.levels >= 1 and args.hold >= 0.1):
                raise ValueError("--levels must be >= 1 and --hold at least two control "
                                 "periods (0.1 s)")
            kw = {"levels": args.levels, "hold_s": args.hold}
        elif args.duration is not None:
            if not args.duration > 0:
                raise ValueError(f"--duration must be > 0, got {args.duration}")
            kw = {"duration_s": args.duration}
        runner, robot = None, None
        if args.deploy is not None:
            from dataclasses import replace as dc_replace
            from functools import partial

            from ctr_common.app.compose import check_deploy
            from ctr_common.runtime.config import load_deploy
            from services.launcher import run_trials_through

            deploy = load_deploy(args.deploy)
            design, q0 = check_deploy(deploy)
            # the trials start where the deploy's robot starts
            robot = dc_replace(design, start_q=tuple(float(v) for v in q0))
            runner = partial(run_trials_through, deploy, mode=args.mode)
        elif args.mode is not None:
            raise ValueError("--mode goes with --deploy")
        res = run_experiment(args.which, run_dir, robot=robot, trials=args.trials or 10,
                             seed=args.seed, controller=_one_law(args.controller, args.which),
                             record=not args.no_record, progress=not args.no_progress,
                             runner=runner, metric=args.metric, min_margin=args.min_margin,
                             **kw)
        print(markdown(res))
    print(f"written to {run_dir}")
    return 0


# ---------------------------------------------------------------------------- launch
def _launch_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("deploy", nargs="?", default=None,
                   help="deploy file, or a built-in one by name: sim (default), hil, multihost")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--run-dir", default=None, help="default: runs/<date-time>")
    p.add_argument("--viewer", action="store_true", help="open the Rerun viewer at the end")
    p.add_argument("--quiet", action="store_true", help="no live status line")


@command("launch", "run the multiprocess system of a deploy file", _launch_args)
def _launch(args: argparse.Namespace) -> int:
    from ctr_common.app.compose import check_deploy
    from ctr_common.runtime.config import load_deploy
    from services.launcher import Launcher, merge_run_recordings

    if args.duration is not None and not args.duration > 0:
        raise ValueError("--duration must be > 0")
    spec = load_deploy(args.deploy).with_run(mode=args.mode, duration_s=args.duration)
    check_deploy(spec)
    run_dir = run_folder(args.run_dir or time.strftime("runs/%Y%m%d-%H%M%S"))
    deploy_arg = (str(Path(args.deploy).resolve())
                  if args.deploy and not spec.source.startswith("<") else args.deploy)
    launcher = Launcher(spec, run_dir, deploy_arg, status_line=not args.quiet)
    rc, res = launcher.run(spec.run.duration_s)
    merged = None
    if spec.run.recording:
        try:
            merged = merge_run_recordings(run_dir)
        except (RuntimeError, ImportError) as exc:
            print(f"ctr launch: could not merge the recordings: {exc}", file=sys.stderr)
    law = spec.controller_name
    s = res["controllers"][law]
    if s.get("steps"):
        rows = [("controller", f"{law} ({res['mode']})"), ("steps", s["steps"]),
                ("RMSE (mm)", f"{s['rmse_mm']:.3f}"), ("max error (mm)",
                                                       f"{s['max_error_mm']:.3f}"),
                ("isotropy min / mean", f"{s['isotropy_min']:.4f} / {s['isotropy_mean']:.4f}"),
                ("snaps", s["snaps"]), ("limit clamps", s["limit_clamps"]),
                ("step (ms, median)", f"{s['step_ms_median']:.2f}"),
                ("measurement RMSE (mm)", f"{s['measurement_rmse_mm']:.3f}"),
                ("deadline misses", s["deadline_misses"]),
                ("rate (Hz)", f"{s.get('achieved_rate_hz', float('nan')):.1f}")]
        width = max(len(k) for k, _ in rows)
        for k, v in rows:
            print(f"{k:<{width}}  {v}")
    if res["message"]:
        print(res["message"], file=sys.stderr if rc else sys.stdout)
    print(f"run folder: {run_dir}" + (f" (recording {merged})" if merged else ""))
    if args.viewer and merged:
        import subprocess

        from ctr_common.runtime.recordings import rerun_executable

        exe = rerun_executable()
        if exe is None:
            print("ctr launch: no rerun viewer found (pip install rerun-sdk)", file=sys.stderr)
        else:
            subprocess.run([exe, str(merged)], check=False)
    return rc


# ---------------------------------------------------------------------------- driver
def _driver_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("reset",),
                   help="reset: clear the motor driver's latched FAULT")
    p.add_argument("--run-dir", required=True,
                   help="the running run's folder (its secrets/ and deploy.toml)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="wait this long for the driver to confirm (s)")
    p.add_argument("--tls-host", default=None,
                   help="this host's certificate name (with [bus] tls_dir; default tls_host)")


@command("driver", "talk to a running run's motor driver (reset a latched FAULT)",
         _driver_args)
def _driver(args: argparse.Namespace) -> int:
    from ctr_common.runtime.bus import Inbox, Sender, open_session, service_bus
    from ctr_common.runtime.config import load_deploy
    from ctr_common.runtime.keys import Keys
    from ctr_common.runtime.messages import DriverReset, DriverStatus
    from ctr_common.runtime.security import RunSecrets
    from ctr_common.runtime.service import with_tls

    run_dir = Path(args.run_dir)
    if not (run_dir / "deploy.toml").is_file():
        raise ValueError(f"{run_dir} is not a run folder (no deploy.toml)")
    spec = load_deploy(str(run_dir / "deploy.toml"))
    bus = service_bus(spec.bus_config)
    bus = with_tls(type(bus)(mode="client", connect=bus.connect), spec, args.tls_host)
    if spec.bus.security == "password":
        secrets = RunSecrets.load(run_dir / "secrets")
        run_id = secrets.run_id
        bus = bus.with_settings(secrets.zenoh_settings("operator"))
    else:
        run_id = json.loads((run_dir / "run.json").read_text())["run_id"]
    keys = Keys(spec.run.robot_key, run_id)
    try:
        session_cm = open_session(bus)
    except Exception as exc:
        raise RuntimeError(f"cannot reach the run's bus ({', '.join(bus.connect)}): "
                           f"{str(exc).split(' at ')[0]}") from exc
    with session_cm as session:
        status = Inbox(session, keys.status("motor_driver"), DriverStatus)
        time.sleep(0.3)
        session.put(keys.driver_reset, Sender(run_id).encode(DriverReset(by="ctr driver reset")))
        st = status.wait(lambda m: m.state != "FAULT", args.timeout)
        last = status.latest
        status.close()
    if st is None:
        why = f"it still reports FAULT: {last.reason}" if last else "no driver status heard"
        print(f"ctr driver reset: the driver did not reset within {args.timeout:g} s ({why})",
              file=sys.stderr)
        return 1
    print(f"motor driver {st.state}: {st.reason or 'reset'}")
    return 0


# ---------------------------------------------------------------------------- keys
def _keys_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("generate",),
                   help="generate: a lab CA (kept if the folder has one) and host certificates")
    p.add_argument("--out", required=True, help="the certificate folder ([bus] tls_dir)")
    p.add_argument("--host", action="append", required=True, metavar="NAME[=ADDR,...]",
                   help="a host and the addresses (IPs, DNS names) it is reached at; repeat")
    p.add_argument("--days", type=int, default=825, help="validity (days)")


@command("keys", "certificates for mutual TLS between the run's hosts", _keys_args)
def _keys(args: argparse.Namespace) -> int:
    from ctr_common.runtime.tls import generate_keys

    if not 1 <= args.days <= 36500:
        raise ValueError(f"--days {args.days}: must be in [1, 36500]")
    hosts = {}
    for h in args.host:
        name, _, addrs = h.partition("=")
        hosts[name.strip()] = [a.strip() for a in addrs.split(",") if a.strip()]
    for path in generate_keys(Path(args.out), hosts, args.days):
        print(path)
    print(f"copy ca.pem and <host>.pem/.key to each host; keep {Path(args.out) / 'ca.key'} "
          "off the robot's network")
    return 0


# ---------------------------------------------------------------------------- view
def _view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR",
                   help="run folder (its run.rrd, or its .rrd parts merged into run.rrd), "
                        "or an .rrd file")
    p.add_argument("--screenshot", metavar="PNG", default=None,
                   help="render headless to this PNG instead of opening the viewer")
    p.add_argument("--width", type=int, default=1600, help="screenshot width in pixels")
    p.add_argument("--height", type=int, default=900, help="screenshot height in pixels")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S",
                   help="give up on the screenshot after S seconds")


@command("view", "open a run's Rerun recording, or render it headless to a PNG", _view_args)
def _view(args: argparse.Namespace) -> int:
    """Bad input (missing folder, no recording, bad sizes, no display for the viewer) is a
    ValueError; a failed screenshot prints one ``ctr view: error: ...`` line and returns 1."""
    import os
    import subprocess

    from ctr_common.runtime.recordings import rerun_executable, run_recording, screenshot

    rrd = run_recording(args.run_dir)
    if args.screenshot:
        for name in ("width", "height"):
            v = getattr(args, name)
            if not 64 <= v <= 8192:
                raise ValueError(f"--{name} must be in [64, 8192] pixels, got {v}")
        try:
            out = screenshot(rrd, args.screenshot, width=args.width, height=args.height,
                             timeout_s=args.timeout)
        except RuntimeError as e:
            print(f"ctr view: error: {e}", file=sys.stderr)
            return 1
        print(out)
        return 0
    if sys.platform == "linux" and not any(
            os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")):
        raise ValueError(
            "no display (DISPLAY / WAYLAND_DISPLAY unset) for the Rerun viewer: use "
            f"--screenshot PNG, or copy {rrd} to a machine with one and run `rerun {rrd.name}`")
    exe = rerun_executable()
    if exe is None:
        raise ValueError("the `rerun` viewer was not found: pip install 'rerun-sdk>=0.41,<0.42'")
    # foreground: returns when the user closes the viewer (or it hands the file to a running one)
    return subprocess.call([exe, str(rrd)])


# ---------------------------------------------------------------------------- service
def _service_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.runtime.config import SERVICES

    p.add_argument("service", choices=SERVICES)
    p.add_argument("rest", nargs=argparse.REMAINDER,
                   help="the service's own arguments (--deploy, --bus, --name, --mode, ...)")


@command("service", "run one service in this process (what the launcher starts)",
         _service_args)
def _service(args: argparse.Namespace) -> int:
    import importlib

    mod = importlib.import_module(f"services.{args.service}")
    from ctr_common.runtime.service import main as service_main

    return service_main(getattr(mod, "SERVICE", args.service), mod.run, args.rest)


# ---------------------------------------------------------------------------- hardware
def _passthrough(p: argparse.ArgumentParser) -> None:
    p.add_argument("argv", nargs=argparse.REMAINDER, help="see --help of the command")


@command("firmware-emulator", "emulate the motor-controller board on a pseudo-terminal",
         _passthrough)
def _firmware_emulator(args: argparse.Namespace) -> int:
    from services.firmware_emulator import main as emulator_main

    return emulator_main(args.argv)


def _find_port_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("ports", nargs="*", help="extra ports to consider (e.g. an emulator's pty)")
    p.add_argument("--probe", action="store_true", help="ask each port for the board's STATE")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--json", action="store_true")


@command("find-port", "list serial ports (and probe them for a motor board)", _find_port_args)
def _find_port(args: argparse.Namespace) -> int:
    """Exit 0 if a port (with ``--probe``: a board) was found, 1 if not."""
    from ctr_common.hardware.serial_axes import list_ports

    rows = list_ports(args.ports, args.baud if args.probe else None)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            mark = ("  BOARD" if r.get("board") else "  -") if args.probe else ""
            print(f"{r['device']}\t{r['description']}\t{r['hwid']}{mark}")
        if not rows:
            print("no serial ports found", file=sys.stderr)
    found = [r for r in rows if r.get("board")] if args.probe else rows
    return 0 if found else 1


# ---------------------------------------------------------------------------- cameras
def _calibrate_args(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", required=True)
    q = sub.add_parser("intrinsics", help="K and distortion from images or a video of the grid")
    q.add_argument("sources", nargs="+", metavar="IMAGES|VIDEO",
                   help="image files and/or video files showing the circle grid")
    q.add_argument("--out", required=True, help="camera model JSON to write")
    q.add_argument("--camera-id", default="0", help="camera id stored in the file")
    q.add_argument("--cols", type=int, default=4, help="circles per row (default 4)")
    q.add_argument("--rows", type=int, default=11, help="rows of circles (default 11)")
    q.add_argument("--spacing-m", type=float, default=0.010,
                   help="grid spacing in m (half the distance of circles in one row)")
    q.add_argument("--every", type=int, default=15, help="use every N-th video frame")
    q.add_argument("--min-views", type=int, default=8, help="fewest frames with the grid")
    c = sub.add_parser("collect", help="backbone shapes of the deploy's robot at seeded "
                                       "configurations, for 'ctr calibrate model'")
    c.add_argument("--deploy", default=None, metavar="FILE",
                   help="deploy file (default: the built-in sim): its services, cameras, "
                        "design, [plant] and [poses]")
    c.add_argument("--configs", type=int, default=25, help="configurations (default 25)")
    c.add_argument("--seed", type=int, default=1, help="seed of the configurations")
    c.add_argument("--run-dir", default=None, metavar="DIR",
                   help="the collection run's folder (default runs/collect-<time>)")
    c.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                   help="the run's mode (default: the deploy's)")
    c.add_argument("--in-process", action="store_true",
                   help="pose the simulated plant and render the cameras in this process, "
                        "without the services (faster; takes --load)")
    c.add_argument("--load", nargs=3, type=float, default=(0.0, 0.0, 0.0),
                   metavar=("FX", "FY", "FZ"), help="--in-process: known tip load of the "
                   "loaded samples (N); through the system the loads are [plant] springs")
    c.add_argument("--loaded-every", type=int, default=0, metavar="K",
                   help="--in-process: every K-th sample carries --load (0: none)")
    c.add_argument("--out", required=True, metavar="SHAPES.json")
    m = sub.add_parser("model", help="fit each tube's E and G to measured backbone shapes")
    m.add_argument("shapes", metavar="SHAPES.json", help="ctr-shapes/1 file")
    m.add_argument("--out", required=True, metavar="FITTED.toml", help="fitted robot design")
    m.add_argument("--report", default=None, metavar="REPORT.json")
    m.add_argument("--robot", default=None, metavar="BASE",
                   help="design to start from (default: the file's 'robot')")
    m.add_argument("--loss", choices=("linear", "soft_l1", "huber", "cauchy"),
                   default="soft_l1", help="robust loss, scale 1 mm (default soft_l1: camera "
                   "backbones have outliers; linear: plain least squares)")
    m.add_argument("--skip-bad", action="store_true",
                   help="leave out bad samples with a warning instead of stopping")


@command("calibrate", "camera calibration from asymmetric circle-grid images or a video",
         _calibrate_args)
def _calibrate(args: argparse.Namespace) -> int:
    """0 on success, 2 on bad input."""
    if args.what == "model":
        return _calibrate_model(args)
    if args.what == "collect":
        return _calibrate_collect(args)
    from ctr_common.vision.calibrate import (
        CalibrationError,
        CircleGrid,
        calibrate_intrinsics,
        read_frames,
    )

    try:
        grid = CircleGrid(cols=args.cols, rows=args.rows, spacing_m=args.spacing_m,
                          circle_diameter_m=0.5 * args.spacing_m)
        res = calibrate_intrinsics(read_frames(args.sources, max(1, args.every)), grid,
                                   min_views=args.min_views)
    except (CalibrationError, ValueError) as exc:
        print(f"ctr calibrate: {exc}", file=sys.stderr)
        return 2
    path = res.camera(args.camera_id).save(args.out)
    print(f"views     {res.n_used} used, {res.n_skipped} without the grid")
    print(f"rms       {res.rms_px:.3f} px reprojection error")
    print(f"coverage  {100 * res.coverage:.0f} % of the image (10 x 10 cells)")
    print(f"focal     fx {res.K[0, 0]:.1f} px, fy {res.K[1, 1]:.1f} px; "
          f"centre ({res.K[0, 2]:.1f}, {res.K[1, 2]:.1f}) px")
    print(f"wrote     {path} (pose: identity; extrinsics come from the start-up grid)")
    return 0


def _calibrate_collect(args: argparse.Namespace) -> int:
    from ctr_common.runtime.config import load_deploy

    if args.configs < 1:
        raise ValueError(f"--configs {args.configs}: give at least 1")
    deploy = load_deploy(args.deploy)
    doc = _collect_in_process(args, deploy) if args.in_process else \
        _collect_through_system(args, deploy)
    if doc is None:
        return 1
    for why in doc["skipped"]:
        print(f"ctr calibrate collect: skipped {why}", file=sys.stderr)
    Path(args.out).write_text(json.dumps(doc))
    loaded = sum(any(s["force_n"]) for s in doc["samples"])
    print(f"wrote {args.out}: {len(doc['samples'])} shapes ({loaded} loaded), "
          f"{len(doc['skipped'])} configurations skipped"
          + (" (the run failed: these are the shapes taken before)"
             if doc["source"].get("run_failed") else "")
          + (" (the run was degraded: see its results.json)"
             if doc["source"].get("run_degraded") else ""))
    if not doc["samples"] or doc["source"].get("run_failed"):
        return 1
    return 3 if doc["source"].get("run_degraded") else 0


def _collect_in_process(args: argparse.Namespace, deploy) -> dict:
    from ctr_common.sim.shape_collection import collect_shapes

    def show(k: int, total: int, what: str) -> None:
        print(f"\rconfiguration {k}/{total}: {what}   ", end="", file=sys.stderr, flush=True)

    doc = collect_shapes(deploy, args.configs, seed=args.seed, loaded_every=args.loaded_every,
                         load_n=args.load, progress=show)
    print(file=sys.stderr)
    doc["robot"] = deploy.design_path
    return doc


def _collect_through_system(args: argparse.Namespace, deploy) -> dict | None:
    """Launch the deploy's services with the poses task and the shape collector; the shapes
    are what the collector wrote (None, with the reason printed, when the run failed)."""
    from ctr_common.runtime.config import load_deploy
    from services.launcher import Launcher, collection_deploy

    if args.loaded_every or any(args.load):
        raise ValueError("--load and --loaded-every are for --in-process; through the system "
                         "the tip loads are the deploy's [plant] springs")
    spec = collection_deploy(deploy, args.configs, args.seed, args.mode)
    run_dir = run_folder(args.run_dir or time.strftime("runs/collect-%Y%m%d-%H%M%S"))
    path = run_dir / "collect.toml"
    path.write_text(spec.to_toml())
    print(f"ctr calibrate collect: {args.configs} configurations through the system, "
          f"{spec.run.duration_s:.1f} s of run ({spec.run.mode}); run folder {run_dir}",
          file=sys.stderr)
    launcher = Launcher(load_deploy(path), run_dir, str(path), status_line=False)
    rc, res = launcher.run(spec.run.duration_s)
    shapes = run_dir / "shapes.json"
    what = res.get("message", "") or f"exit {rc}"
    if rc not in (0, 3):
        print(f"ctr calibrate collect: the collection run failed (exit {rc}): {what}",
              file=sys.stderr)
    elif rc == 3:
        print(f"ctr calibrate collect: the collection run was degraded (exit 3): {what}",
              file=sys.stderr)
    if not shapes.exists():
        return None
    doc = json.loads(shapes.read_text())
    doc["source"]["run_dir"] = str(run_dir)
    # what was taken is kept either way, and the document and the exit say how the run went
    if rc == 3:
        doc["source"]["run_degraded"] = what
    elif rc != 0:
        doc["source"]["run_failed"] = what
    return doc


def _calibrate_model(args: argparse.Namespace) -> int:
    from ctr_common.model.calibration import (
        check_samples,
        fit_moduli,
        load_shapes,
        robot_to_toml,
    )

    ref, samples, warnings = load_shapes(args.shapes, skip_bad=args.skip_bad)
    base_ref = args.robot or ref
    if base_ref.endswith(".toml"):
        p = Path(base_ref)
        base = Robot.from_toml(p if p.is_absolute() or args.robot else
                               Path(args.shapes).parent / p)
    else:
        base = Robot.builtin(base_ref)
    samples, more = check_samples(base, samples, skip_bad=args.skip_bad)
    warnings += more
    for w in warnings:
        print(f"ctr calibrate model: {w}", file=sys.stderr)
    fitted, report = fit_moduli(base, samples, loss=args.loss)
    report["warnings"] = warnings
    Path(args.out).write_text(robot_to_toml(fitted, comment=(
        f"E and G fitted by ctr calibrate model to {len(samples)} shapes of {args.shapes}; "
        f"geometry of {base.name}")))
    Robot.from_toml(args.out)  # what was written loads
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2))
    for p in report["parameters"]:
        name = f"tube {p['tube']} {p['parameter'].split('_')[0]}"
        if p["value"] is not None:
            lo, hi = p["interval_95"]
            poor = "" if p["identifiable"] else "  POORLY DETERMINED"
            print(f"{name:<14} {p['value']:.4e} Pa  (95 %: {lo:.4e} .. {hi:.4e}; x{p['factor']:.4f}"
                  f" of the start){poor}")
        else:
            print(f"{name:<14} not determined by these shapes (held at {p['held_at']:.4e} Pa)")
    b, a = report["before"], report["after"]
    print(f"tip error      max {b['max_tip_error_mm']:.2f} -> {a['max_tip_error_mm']:.2f} mm "
          f"(paper 17.4 mm); per length {b['mean_error_per_length_pct']:.2f} -> "
          f"{a['mean_error_per_length_pct']:.2f} % (paper 9 %)")
    print(f"residual RMS   {report['residual_rms_mm']:.3f} mm over {len(samples)} samples "
          f"({report['loaded_samples']} loaded), {report['wall_s']:.1f} s")
    for note in report["notes"]:
        print(f"note: {note}")
    print(f"wrote {args.out}" + (f" and {args.report}" if args.report else ""))
    return 0


def _find_cameras_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-index", type=int, default=8, help="highest device index to try")


@command("find-cameras", "list the cameras OpenCV can open (index, resolution, fps)",
         _find_cameras_args)
def _find_cameras(args: argparse.Namespace) -> int:
    import cv2

    found = 0
    for i in range(args.max_index + 1):
        cap = cv2.VideoCapture(i)
        try:
            if cap.isOpened():
                w, h = cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)
                print(f"device {i}: {w:.0f}x{h:.0f} at {cap.get(cv2.CAP_PROP_FPS):.0f} fps")
                found += 1
        finally:
            cap.release()
    if not found:
        print(f"no camera opened at indices 0..{args.max_index}")
    return 0


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ctr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_fn, configure, help_text) in sorted(_COMMANDS.items()):
        configure(sub.add_parser(name, help=help_text, description=help_text))
    return parser


PASSTHROUGH = {"firmware-emulator", "service"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in PASSTHROUGH:  # these parse their own arguments
        args = argparse.Namespace(command=argv[0], argv=argv[1:])
        if argv[0] == "service":
            from ctr_common.runtime.config import SERVICES

            if len(argv) < 2 or argv[1] not in SERVICES:
                parser.error(f"ctr service needs one of {', '.join(SERVICES)}")
            args = argparse.Namespace(command="service", service=argv[1], rest=argv[2:])
    else:
        args = parser.parse_args(argv)
    fn = _COMMANDS[args.command][0]
    try:
        return fn(args)
    except (RobotFileError, DeployError, ValueError) as exc:
        print(f"ctr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"ctr {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"ctr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
