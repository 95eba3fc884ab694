"""The emulated motor board as a process: ``ctr firmware-emulator [--deploy FILE] [--baud N]``.

It serves :class:`ctr_common.hardware.firmware_emulator.FirmwareEmulator` on a pseudo-terminal,
prints the device path on the first line of stdout (the launcher hands it to the motor
driver), and runs until Ctrl-C or SIGTERM. With ``--link PATH`` the device is also reachable
as the symlink PATH, and that name is printed instead: it stays valid across power cycles.
SIGHUP power-cycles the board (``--off-s`` seconds without power; see
``FirmwareEmulator.power_cycle``), the fault of a board that reboots mid-run; so, unlike most
programs, it does not end when its terminal closes (stop it with Ctrl-C or SIGTERM). With
``--deploy``, the encoder scales are that deploy's ``[motor_driver] counts_per_m`` /
``counts_per_rad`` and the axes power up at its start configuration.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

from ctr_common.hardware.firmware_emulator import FirmwareEmulator
from ctr_common.hardware.protocol import Scales
from ctr_common.runtime.config import DeployError, check_against_robot, load_deploy
from ctr_common.runtime.supervision import die_with_parent


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ctr firmware-emulator",
                                description="emulate the motor-controller board on a pty")
    p.add_argument("--deploy", metavar="FILE", default=None,
                   help="deploy file (or built-in name) whose encoder scales and start to use")
    p.add_argument("--baud", type=int, default=115200, help="baud rate set on the pty")
    p.add_argument("--no-home", action="store_true", help="accept targets before HOME")
    p.add_argument("--link", metavar="PATH", default=None,
                   help="keep PATH a symlink to the current device (survives power cycles)")
    p.add_argument("--off-s", type=float, default=1.0,
                   help="seconds without power when SIGHUP power-cycles the board")
    p.add_argument("--launcher-pid", type=int, default=None,
                   help="stop when this process (the launcher) dies")
    args = p.parse_args(argv)
    if not (args.off_s >= 0 and args.off_s < 60):
        p.error(f"--off-s must be in [0, 60) s, got {args.off_s}")
    scales, q0 = Scales(), None
    if args.deploy:
        try:
            cfg = load_deploy(args.deploy)
            _robot, q0 = check_against_robot(cfg)
            scales = Scales(counts_per_m=cfg.motor_driver.counts_per_m,
                            counts_per_rad=cfg.motor_driver.counts_per_rad)
        except (DeployError, ValueError) as exc:
            print(f"ctr firmware-emulator: {exc}", file=sys.stderr)
            return 2
    wake = threading.Event()
    asked = {"stop": False, "cycles": 0}   # set by the signal handlers (main thread)

    def on_signal(sig: int, _frm: object) -> None:
        if sig == signal.SIGHUP:
            asked["cycles"] += 1
        else:
            asked["stop"] = True
        wake.set()

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, on_signal)
    # like the driver it serves: an orderly stop first (the driver holds through it), then 1 s
    die_with_parent(args.launcher_pid, hard=False)
    try:
        emu_cm = FirmwareEmulator(scales, q0=q0, baud=args.baud, require_home=not args.no_home,
                                  link=args.link)
    except ValueError as exc:
        print(f"ctr firmware-emulator: {exc}", file=sys.stderr)
        return 2
    try:
        emu = emu_cm.start()
    except OSError as exc:
        print(f"ctr firmware-emulator: cannot open the device: {exc}", file=sys.stderr)
        return 2
    with emu:
        print(args.link or emu.device_path, flush=True)
        print(f"# scales counts/m {emu.scales.counts_per_m} counts/rad "
              f"{emu.scales.counts_per_rad}; Ctrl-C to stop, SIGHUP to power-cycle",
              file=sys.stderr, flush=True)
        done_cycles = 0
        while not asked["stop"]:
            wake.wait(0.5)
            wake.clear()
            if done_cycles < asked["cycles"] and not asked["stop"]:
                done_cycles += 1
                print(f"# power off for {args.off_s:g} s", file=sys.stderr, flush=True)
                device = emu.power_cycle(args.off_s)
                off = emu.scales.to_q(emu.off_counts)
                print(f"# power on: {device}, flags {emu.flags!r}; the axes stood at "
                      f"{off.round(6)} at power off and read {emu.positions_q().round(6)}",
                      file=sys.stderr, flush=True)
                wake.set()  # another SIGHUP, or a stop, may have come meanwhile
        print(f"# served {sum(emu.requests.values())} requests, {emu.received_total} targets, "
              f"NAKs {dict(emu.naks)}, parser crc errors {emu.parser.crc_errors}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
