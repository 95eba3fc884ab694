"""The simulated robot: follows ``joints/measured_js``, publishes ``plant/truth`` and, when no
camera measures the tip (none in ``[services] start``), an ideal tip sensor on
``tip/measured_cp`` (seeded Gaussian noise).

lockstep: tick k+1 is published after the joints of tick k arrive (tick 0 at start);
realtime: the plant runs at ``[plant] rate_hz`` on the latest joints. A plant that follows no
motion for ``MAX_FAULT_S`` of simulated time (no equilibrium on its branch, or joints the
model refuses) exits 1 with the reason, which ends the run: its robot would stand frozen
while the axes move on.
"""

from __future__ import annotations

import sys

import numpy as np

from ctr_common.runtime.clock import make_clock
from ctr_common.runtime.messages import JointState, PlantTruth, TipMeasurement
from ctr_common.runtime.service import Context, ServiceSpec, main
from ctr_common.sim.plant import SimulatedPlant, TipSensor

#: what this process needs of runtime.service.main: nothing beyond its name
SERVICE = ServiceSpec("plant")

#: simulated time (s) a plant may fail every motion before it stops the run
MAX_FAULT_S = 1.0


class PlantLoop:
    """The plant's state between ticks: the simulated robot, its ideal sensor, the next tick
    to publish and how long every motion has failed."""

    def __init__(self, ctx: Context):
        cfg = ctx.deploy.plant
        self.ctx = ctx
        self.plant = SimulatedPlant(ctx.robot, ctx.q0, seed=cfg.seed,
                                    perturbation=cfg.perturbation, springs=cfg.springs)
        self.sensor = TipSensor(cfg.noise_std_m, cfg.sensor_seed)
        self.ideal_sensor = not ctx.deploy.uses_cameras  # no camera measures the tip
        self.period_s = ctx.deploy.run.control_period_s
        self.next_tick = 0                     # lockstep: the next tick this plant publishes
        self.fault_since: float | None = None  # simulated time since every motion failed
        self.failed = False                    # ... for MAX_FAULT_S: the run is being stopped

    def failed_for_too_long(self, t_sim: float) -> bool:
        """A plant that has followed no motion for MAX_FAULT_S stops the run: its robot
        stands frozen while the axes move, and whatever measures it would lie."""
        st = self.plant.state
        if not st.fault:
            self.fault_since = None
            return False
        if self.fault_since is None:
            self.fault_since = t_sim
        if t_sim - self.fault_since < MAX_FAULT_S:
            return False
        self.ctx.log.error("plant stopped: no motion followed for %.1f s (%s); the simulated "
                           "robot cannot follow its joints", t_sim - self.fault_since, st.fault)
        self.ctx.stop.set()
        self.failed = True
        return True

    def publish(self, tick: int, t_sim: float) -> None:
        """The truth of ``tick`` (and the ideal sensor's tip), its log lines and recording."""
        ctx, st = self.ctx, self.plant.state
        ends = np.array([len(b) for b in st.backbones], dtype=np.int64)
        ctx.publish(ctx.keys.truth, PlantTruth(tip=st.tip, q=st.q, backbone=st.backbones[0],
                                               tube_ends=ends, tick=tick, t_sim=t_sim,
                                               margin=st.margin, snapped=st.snapped,
                                               tip_jump_m=st.tip_jump_m, fault=st.fault,
                                               force=st.force_n))
        if self.ideal_sensor:
            x = self.sensor.measure(st)
            ctx.publish(ctx.keys.measured_cp, TipMeasurement(tip=x, tick=tick,
                                                             capture_time=t_sim, quality=1.0,
                                                             sensor="ideal"))
        if st.snapped:
            ctx.log.warning("snap at t = %.3f s: tip jumped %.2f mm", t_sim, 1e3 * st.tip_jump_m)
        if st.fault:
            ctx.log.error("plant fault: %s", st.fault)
        if ctx.recorder is not None:
            events = []
            if st.snapped:
                events.append(("WARN", f"snap: tip jumped {1e3 * st.tip_jump_m:.2f} mm"))
            ctx.recorder.log_step(tick, t_sim, tip_true=st.tip, backbones=st.backbones,
                                  scalars={"margin": st.margin,
                                           "tip_force_n": float(np.linalg.norm(st.force_n))},
                                  events=events)

    def on_joints(self, msg: JointState) -> None:
        """lockstep: the joints of tick k move the plant to t = (k + 1) T; publish tick k+1."""
        if msg.tick < 0 or msg.tick + 1 <= self.next_tick - 1:
            return  # the driver's initial state, or a replay
        t_next = (msg.tick + 1) * self.period_s
        self.plant.move_to(msg.q, t_next)
        if self.failed or self.failed_for_too_long(t_next):
            return
        self.next_tick = msg.tick + 2
        self.publish(msg.tick + 1, t_next)

    def run_lockstep(self) -> int:
        ctx = self.ctx
        inbox = ctx.inbox(ctx.keys.measured_js, JointState, on_message=self.on_joints)
        if not ctx.wait_for_start():
            return 0
        self.publish(0, 0.0)
        self.next_tick = 1
        ctx.stop.wait()
        inbox.close()
        return 1 if self.failed else 0

    def run_realtime(self) -> int:
        ctx = self.ctx
        inbox = ctx.inbox(ctx.keys.measured_js, JointState)
        if not ctx.wait_for_start():
            return 0
        clock = make_clock("realtime", 1.0 / ctx.deploy.plant.rate_hz, ctx.stop)
        clock.start()
        k = 0
        while not ctx.stop.is_set():
            k = clock.next_tick(k)  # after a stall: the newest tick, not a burst of old ones
            t = clock.now()
            js = inbox.latest
            if js is not None and js.tick >= 0:
                self.plant.move_to(js.q, t)
            if self.failed_for_too_long(t):
                break
            self.publish(k, t)
            k += 1
        ctx.log.info("loop: %s", clock.summary())
        inbox.close()
        return 1 if self.failed else 0


def run(ctx: Context) -> int:
    loop = PlantLoop(ctx)
    return loop.run_lockstep() if ctx.mode == "lockstep" else loop.run_realtime()


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
