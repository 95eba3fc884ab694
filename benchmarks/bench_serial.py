"""Serial motor backend over a pty: command round trip at 200 Hz and the driver's CPU share.

    python benchmarks/bench_serial.py [--cycles 2000] [--rate-hz 200] [--external]

A driver thread runs the loop the motor_driver service runs with the ``serial`` backend:
every period, ``SerialMotorBackend.command`` (DriverSafety filter, SET_TARGETS, wait for the
STATE reply) against :class:`FirmwareEmulator` on a pseudo-terminal in the same process
(``--external``: in its own process, ``services.firmware_emulator``, as a board would be). It
prints the round-trip latency (median, p99, max), the overruns of the period, the link
counters, and the CPU time of the driver thread (``time.thread_time``) and of the whole
process (driver + emulator threads, ``time.process_time``) as a share of one core.
Target: p99 well below the 5 ms period and the 20 ms response timeout, no retries.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np

from ctr_common.hardware.firmware_emulator import FirmwareEmulator
from ctr_common.hardware.safety import DriverSafety
from ctr_common.hardware.serial_axes import SerialMotorBackend
from ctr_common.model.robot import Robot


@contextlib.contextmanager
def _board(external: bool) -> Iterator[tuple[str, FirmwareEmulator | None]]:
    """The device path of an emulated board (and the emulator if it is in this process)."""
    if not external:
        with FirmwareEmulator() as emu:
            yield emu.device_path, emu
        return
    code = "import sys; from services.firmware_emulator import main; sys.exit(main([]))"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        yield proc.stdout.readline().strip(), None
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        proc.stdout.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=2000)
    p.add_argument("--rate-hz", type=float, default=200.0)
    p.add_argument("--external", action="store_true",
                   help="run the emulator in its own process (ctr firmware-emulator)")
    args = p.parse_args()
    robot = Robot.default()
    period = 1.0 / args.rate_hz
    result: dict[str, object] = {}

    with _board(args.external) as (path, emu), SerialMotorBackend(robot) as backend:
        backend.open(path)
        q0 = backend.enable().q
        safety = DriverSafety(robot, q0)

        def driver() -> None:
            lat = np.empty(args.cycles)
            overruns = 0
            cpu0, wall0, proc0 = time.thread_time(), time.monotonic(), time.process_time()
            t0 = time.monotonic()
            wake = t0
            for k in range(args.cycles):
                now = time.monotonic() - t0
                # a slow circle in the rotations and a small in/out of tube 3 (m, rad)
                # (all start at q0: the driver refuses a first command beyond its reach)
                q_cmd = q0 + np.array([0.0, 0.0, 0.005 * math.sin(now), 0.5 * math.sin(now),
                                       0.5 * (1.0 - math.cos(now)), 0.2 * math.sin(2 * now)])
                s = time.perf_counter()
                backend.command(q_cmd, now, safety)  # dt: time since the last step
                lat[k] = time.perf_counter() - s
                wake += period
                slack = wake - time.monotonic()
                if slack < 0:  # missed the period: count it and start again from now
                    overruns += 1
                    wake = time.monotonic()
                else:
                    time.sleep(slack)
            wall = time.monotonic() - wall0
            result.update(lat=lat, overruns=overruns, wall=wall,
                          cpu_driver=time.thread_time() - cpu0,
                          cpu_process=time.process_time() - proc0)

        th = threading.Thread(target=driver, name="driver")
        th.start()
        th.join()
        stats = backend.link_stats()
        received = emu.received_total if emu is not None else backend.stats.requests

    lat = np.asarray(result["lat"]) * 1e3
    wall = float(result["wall"])
    where = "its own process" if args.external else "this process"
    print(f"{args.cycles} commands at {args.rate_hz:.0f} Hz over a pty, emulator in {where} "
          f"({wall:.1f} s)")
    print(f"round trip (DriverSafety + SET_TARGETS + STATE): median {np.median(lat):.3f} ms, "
          f"p99 {np.percentile(lat, 99):.3f} ms, max {lat.max():.3f} ms")
    print(f"period overruns {result['overruns']}, "
          f"{'board accepted' if emu is not None else 'requests answered'} {received}")
    print(f"link: timeouts {stats.timeouts}, retries {stats.retries}, crc errors "
          f"{stats.crc_errors}, resyncs {stats.resyncs}, NAKs {stats.naks}")
    print(f"CPU: driver thread {100 * float(result['cpu_driver']) / wall:.1f}% of a core, "
          f"whole process (driver{'' if args.external else ' + emulator'}) "
          f"{100 * float(result['cpu_process']) / wall:.1f}%")


if __name__ == "__main__":
    main()
