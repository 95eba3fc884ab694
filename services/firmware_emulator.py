"""The emulated motor board as a process: ``ctr firmware-emulator [--deploy FILE] [--baud N]``.

It serves :class:`ctr_common.hardware.firmware_emulator.FirmwareEmulator` on a pseudo-terminal,
prints the device path on the first line of stdout (the launcher hands it to the motor
driver), and runs until Ctrl-C or SIGTERM. With ``--deploy``, the encoder scales are that
deploy's ``[motor_driver] counts_per_m`` / ``counts_per_rad`` and the axes power up at its
start configuration.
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
    p.add_argument("--launcher-pid", type=int, default=None,
                   help="stop when this process (the launcher) dies")
    args = p.parse_args(argv)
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
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda _sig, _frm: done.set())
    # like the driver it serves: an orderly stop first (the driver holds through it), then 1 s
    die_with_parent(args.launcher_pid, hard=False)
    try:
        emu_cm = FirmwareEmulator(scales, q0=q0, baud=args.baud, require_home=not args.no_home)
    except ValueError as exc:
        print(f"ctr firmware-emulator: {exc}", file=sys.stderr)
        return 2
    with emu_cm as emu:
        print(emu.device_path, flush=True)
        print(f"# scales counts/m {emu.scales.counts_per_m} counts/rad "
              f"{emu.scales.counts_per_rad}; Ctrl-C to stop", file=sys.stderr, flush=True)
        while not done.wait(0.5):
            pass
        print(f"# served {sum(emu.requests.values())} requests, {emu.received_total} targets, "
              f"NAKs {dict(emu.naks)}, parser crc errors {emu.parser.crc_errors}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
