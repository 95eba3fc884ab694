"""The ``ctr`` command line: one sub-command per job, each a small function registered below.

Errors in what the user gave (a bad robot file, a malformed joint vector, ...) end the command
with exit status 2 and one line naming the problem; nothing is commanded.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

from ctr_common.robot import Robot, RobotFileError

Command = Callable[[argparse.Namespace], int]
_COMMANDS: dict[str, tuple[Command, Callable[[argparse.ArgumentParser], None], str]] = {}


def command(name: str, help_text: str, configure: Callable[[argparse.ArgumentParser], None]):
    """Register a sub-command: ``configure`` adds its arguments, the function runs it."""

    def deco(fn: Command) -> Command:
        _COMMANDS[name] = (fn, configure, help_text)
        return fn

    return deco


def load_robot(path: str | None) -> Robot:
    return Robot.default() if path is None else Robot.from_toml(path)


# ---------------------------------------------------------------------------- fk
def _fk_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--q", nargs="+", type=float, required=True, metavar="Q",
                   help="joint values beta_1..n (m) then alpha_1..n (rad)")
    p.add_argument("--force", nargs=3, type=float, default=(0.0, 0.0, 0.0),
                   metavar=("FX", "FY", "FZ"), help="tip force in N, world frame")
    p.add_argument("--robot", default=None, help="robot design TOML (default: khadem2019)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


@command("fk", "forward kinematics: equilibrium shape and tip of one configuration", _fk_args)
def _fk(args: argparse.Namespace) -> int:
    from ctr_common.mechanics import Model

    robot = load_robot(args.robot)
    sol = Model(robot).solve(args.q, args.force)
    if args.json:
        print(json.dumps(sol.summary(), indent=2))
    else:
        if sol.converged:
            x, y, z = (1e3 * sol.tip).tolist()
            print(f"tip       [{x:9.4f} {y:9.4f} {z:9.4f}] mm")
            print(f"converged yes ({sol.iterations} Newton iterations, residual "
                  f"{sol.residual:.1e} 1/m)")
            print(f"margin    {sol.margin:.4f}  (1 = aligned; -> 0 at a snap)")
            print(f"energy    {sol.energy:.6f} J elastic, {sol.potential:.6f} J with the load")
        else:
            print(f"converged no: {sol.reason}")
    return 0 if sol.converged else 1


# ---------------------------------------------------------------------------- simulate
def _simulate_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.control import TRAJECTORIES

    p.add_argument("--controller", choices=("reshaping", "jacobian", "dls"), default="reshaping")
    p.add_argument("--trajectory", choices=sorted(TRAJECTORIES), default="circle",
                   help="circle: the study's circle; others: around the start tip")
    p.add_argument("--duration", type=float, default=18.0, metavar="S")
    p.add_argument("--period", type=float, default=0.05, metavar="S", help="control period T")
    p.add_argument("--upsilon", type=float, default=0.05, help="null-space gain (eq. 8)")
    p.add_argument("--noise-mm", type=float, default=0.0, help="tip sensor noise (std, mm)")
    p.add_argument("--seed", type=int, default=1, help="plant perturbation seed")
    p.add_argument("--run-dir", default=None, help="folder for results.json and run.rrd")
    p.add_argument("--robot", default=None, help="robot design TOML (default: khadem2019)")
    p.add_argument("--no-progress", action="store_true")


def trajectory_for(name: str, robot, duration: float):
    """A trajectory of the given kind that starts at the paper's initial tip."""
    import numpy as np

    from ctr_common.control import TRAJECTORIES
    from ctr_common.mechanics import Model
    from ctr_common.simulation import PAPER_Q0
    from ctr_common.study import study_circle

    if name == "circle":
        return study_circle(robot, period_s=duration)
    x0 = Model(robot).solve(PAPER_Q0).tip
    cls = TRAJECTORIES[name]
    presets = {
        "line": dict(start=x0, end=x0 + np.array([-0.010, 0.010, 0.005]), duration_s=duration),
        "step": dict(start=x0, target=x0 + np.array([-0.010, 0.008, 0.004]), t_step=0.0),
        "sinusoid": dict(center=x0, amplitude=np.array([0.0, 0.010, 0.0]),
                         period_s=duration / 2, velocity=np.array([-0.0005, 0.0, 0.0])),
        "helix": dict(center=x0 + np.array([0.0, 0.008, 0.0]), radius=0.008,
                      normal=np.array([0.0, 0.0, 1.0]), period_s=duration / 2,
                      pitch=0.002, phase=-np.pi / 2),
    }
    return cls(**presets[name])


@command("simulate", "single-process closed-loop simulation on the perturbed plant",
         _simulate_args)
def _simulate(args: argparse.Namespace) -> int:
    import json
    import uuid
    from dataclasses import replace
    from pathlib import Path

    from ctr_common.control import ControlGains
    from ctr_common.simulation import Scenario, run_closed_loop, summarize, text_progress
    from ctr_common.steering import SteeringConfig
    from ctr_common.telemetry import RunRecorder

    if not (args.duration > 0 and args.period > 0 and args.noise_mm >= 0):
        raise ValueError("--duration and --period must be > 0, --noise-mm >= 0")
    robot = load_robot(args.robot)
    traj = trajectory_for(args.trajectory, robot, args.duration)
    cfg = SteeringConfig(law=args.controller, period_s=args.period,
                         gains=ControlGains(K=5.0, upsilon=args.upsilon, dls_lambda=0.5))
    sc = Scenario(trajectory=traj, controller=cfg, duration_s=args.duration,
                  plant_seed=args.seed, noise_std_m=1e-3 * args.noise_mm)
    run_dir = Path(args.run_dir) if args.run_dir else None
    recorder = None
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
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
    p.add_argument("--no-record", action="store_true", help="skip the Rerun recordings")
    p.add_argument("--no-progress", action="store_true")


@command("study", "the paper's simulation study (Sec. V): three controllers, one plant",
         _study_args)
def _study(args: argparse.Namespace) -> int:
    from ctr_common.study import results_markdown, run_study

    res = run_study(args.run_dir, duration_s=args.duration, plant_seed=args.seed,
                    upsilon=args.upsilon, record=not args.no_record,
                    progress=not args.no_progress, extra_upsilon=tuple(args.also_upsilon))
    print(results_markdown(res))
    print(f"written to {args.run_dir}")
    return 0


# ---------------------------------------------------------------------------- launch
def _launch_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("deploy", nargs="?", default=None, help="deploy TOML (default: deploy/sim)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--run-dir", default=None, help="default: runs/<date-time>")
    p.add_argument("--viewer", action="store_true", help="open the Rerun viewer at the end")
    p.add_argument("--quiet", action="store_true", help="no live status line")


@command("launch", "run the multiprocess system of a deploy file", _launch_args)
def _launch(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from ctr_common.deploy import load_deploy
    from services.launcher import Launcher, merge_run_recordings

    if args.duration is not None and not args.duration > 0:
        raise ValueError("--duration must be > 0")
    spec = load_deploy(args.deploy).with_overrides(mode=args.mode, duration_s=args.duration)
    run_dir = Path(args.run_dir or time.strftime("runs/%Y%m%d-%H%M%S"))
    launcher = Launcher(spec, run_dir, str(Path(args.deploy).resolve()) if args.deploy else None,
                        status_line=not args.quiet)
    rc, res = launcher.run(spec.tables["run"]["duration_s"])
    merged = None
    if spec.tables["run"]["recording"]:
        try:
            merged = merge_run_recordings(run_dir)
        except (RuntimeError, ImportError) as exc:
            print(f"ctr launch: could not merge the recordings: {exc}", file=sys.stderr)
    law = spec.tables["controller"]["law"]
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

        from ctr_common.recordings import rerun_executable

        exe = rerun_executable()
        if exe is None:
            print("ctr launch: no rerun viewer found (pip install rerun-sdk)", file=sys.stderr)
        else:
            subprocess.run([exe, str(merged)], check=False)
    return rc


# ---------------------------------------------------------------------------- view
def _view_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.recordings import view_args

    view_args(p)


@command("view", "open a run's Rerun recording, or render it headless to a PNG", _view_args)
def _view(args: argparse.Namespace) -> int:
    from ctr_common.recordings import view_command

    return view_command(args)


# ---------------------------------------------------------------------------- service
def _service_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.deploy import SERVICES

    p.add_argument("service", choices=SERVICES)
    p.add_argument("rest", nargs=argparse.REMAINDER,
                   help="the service's own arguments (--deploy, --bus, --name, --mode, ...)")


@command("service", "run one service in this process (what the launcher starts)",
         _service_args)
def _service(args: argparse.Namespace) -> int:
    import importlib

    mod = importlib.import_module(f"services.{args.service}")
    from services.runtime import main as service_main

    return service_main(args.service, mod.run, args.rest)


# ---------------------------------------------------------------------------- hardware
def _passthrough(p: argparse.ArgumentParser) -> None:
    p.add_argument("argv", nargs=argparse.REMAINDER, help="see --help of the command")


@command("firmware-emulator", "emulate the motor-controller board on a pseudo-terminal",
         _passthrough)
def _firmware_emulator(args: argparse.Namespace) -> int:
    from ctr_common.firmware_emulator import emulator_main

    return emulator_main(args.argv)


@command("find-port", "list serial ports (and probe them for a motor board)", _passthrough)
def _find_port(args: argparse.Namespace) -> int:
    from ctr_common.motor_serial import find_port_main

    return find_port_main(args.argv)


# ---------------------------------------------------------------------------- cameras
def _calibrate_args(p: argparse.ArgumentParser) -> None:
    from ctr_common.vision.calibrate import add_calibrate_arguments

    add_calibrate_arguments(p)


@command("calibrate", "camera calibration from asymmetric circle-grid images or a video",
         _calibrate_args)
def _calibrate(args: argparse.Namespace) -> int:
    from ctr_common.vision.calibrate import run_calibrate

    return run_calibrate(args)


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


PASSTHROUGH = {"firmware-emulator", "find-port", "service"}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in PASSTHROUGH:  # these parse their own arguments
        args = argparse.Namespace(command=argv[0], argv=argv[1:])
        if argv[0] == "service":
            from ctr_common.deploy import SERVICES

            if len(argv) < 2 or argv[1] not in SERVICES:
                parser.error(f"ctr service needs one of {', '.join(SERVICES)}")
            args = argparse.Namespace(command="service", service=argv[1], rest=argv[2:])
    else:
        args = parser.parse_args(argv)
    fn = _COMMANDS[args.command][0]
    try:
        return fn(args)
    except (RobotFileError, ValueError) as exc:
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
