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


def run(ctx: Context) -> int:
    cfg = ctx.deploy.plant
    period = ctx.deploy.run.control_period_s
    ideal_sensor = not ctx.deploy.uses_cameras  # no camera measures the tip: the plant does
    plant = SimulatedPlant(ctx.robot, ctx.q0, seed=cfg.seed, perturbation=cfg.perturbation,
                           springs=cfg.springs)
    sensor = TipSensor(cfg.noise_std_m, cfg.sensor_seed)
    k_pub = [0]
    fault_since = [None]  # simulated time since which every motion has failed
    failed = [False]      # ... for MAX_FAULT_S: the run is being stopped

    def failed_for_too_long(t_sim: float) -> bool:
        """A plant that has followed no motion for MAX_FAULT_S stops the run: its robot
        stands frozen while the axes move, and whatever measures it would lie."""
        st = plant.state
        if not st.fault:
            fault_since[0] = None
            return False
        if fault_since[0] is None:
            fault_since[0] = t_sim
        if t_sim - fault_since[0] < MAX_FAULT_S:
            return False
        ctx.log.error("plant stopped: no motion followed for %.1f s (%s); the simulated robot "
                      "cannot follow its joints", t_sim - fault_since[0], st.fault)
        ctx.stop.set()
        failed[0] = True
        return True

    def publish(tick: int, t_sim: float) -> None:
        st = plant.state
        bb = st.backbones[0]
        ends = np.array([len(b) for b in st.backbones], dtype=np.int64)
        ctx.publish(ctx.keys.truth, PlantTruth(tip=st.tip, q=st.q, backbone=bb, tube_ends=ends,
                                               tick=tick, t_sim=t_sim, margin=st.margin,
                                               snapped=st.snapped, tip_jump_m=st.tip_jump_m,
                                               fault=st.fault, force=st.force_n))
        if ideal_sensor:
            x = sensor.measure(st)
            ctx.publish(ctx.keys.measured_cp, TipMeasurement(tip=x, tick=tick,
                                                             capture_time=t_sim, quality=1.0,
                                                             sensor="ideal"))
        if st.snapped:
            ctx.log.warning("snap at t = %.3f s: tip jumped %.2f mm", t_sim, 1e3 * st.tip_jump_m)
        if st.fault:
            ctx.log.error("plant fault: %s", st.fault)
        rec = ctx.recorder
        if rec is not None:
            events = []
            if st.snapped:
                events.append(("WARN", f"snap: tip jumped {1e3 * st.tip_jump_m:.2f} mm"))
            rec.log_step(tick, t_sim, tip_true=st.tip, backbones=st.backbones,
                         scalars={"margin": st.margin,
                                  "tip_force_n": float(np.linalg.norm(st.force_n))},
                         events=events)

    if ctx.mode == "lockstep":
        def on_joints(msg: JointState) -> None:
            if msg.tick < 0 or msg.tick + 1 <= k_pub[0] - 1:
                return  # the driver's initial state, or a replay
            t_next = (msg.tick + 1) * period
            plant.move_to(msg.q, t_next)
            if failed[0] or failed_for_too_long(t_next):
                return
            k_pub[0] = msg.tick + 2
            publish(msg.tick + 1, t_next)

        inbox = ctx.inbox(ctx.keys.measured_js, JointState, on_message=on_joints)
        if not ctx.wait_for_start():
            return 0
        publish(0, 0.0)
        k_pub[0] = 1
        ctx.stop.wait()
        inbox.close()
        return 1 if failed[0] else 0

    inbox = ctx.inbox(ctx.keys.measured_js, JointState)
    if not ctx.wait_for_start():
        return 0
    clock = make_clock("realtime", 1.0 / cfg.rate_hz, ctx.stop)
    clock.start()
    k = 0
    while not ctx.stop.is_set():
        k = clock.next_tick(k)  # after a stall: the newest tick, not a burst of old ones
        t = clock.now()
        js = inbox.latest
        if js is not None and js.tick >= 0:
            plant.move_to(js.q, t)
        if failed_for_too_long(t):
            break
        publish(k, t)
        k += 1
    ctx.log.info("loop: %s", clock.summary())
    inbox.close()
    return 1 if failed[0] else 0


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
