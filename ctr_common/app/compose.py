"""What a run builds from a deploy file: the desired trajectory, the pose schedule, and the
checks that build them.

The deploy file is loaded and checked key by key in the runtime layer
(:func:`ctr_common.runtime.config.load_deploy`), which imports nothing from control,
simulation or vision. The pieces here need those layers: :func:`check_deploy` completes the
checks of a loaded deploy (its robot and start, the trajectory's ``params``) for the launcher
and the CLI, and the services build their trajectory and pose schedule with
:func:`desired_trajectory` and :func:`pose_schedule`.

    deploy = load_deploy("sim")
    robot, q0 = check_deploy(deploy)
    trajectory = desired_trajectory(deploy, robot, q0)
"""

from __future__ import annotations

import numpy as np

from ctr_common.control.poses import PoseSchedule, spread_configurations
from ctr_common.control.poses import pose_schedule as _schedule
from ctr_common.control.trajectories import Trajectory, trajectory_from_dict
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from ctr_common.runtime.config import DeployConfig, DeployError, check_against_robot
from ctr_common.sim.study import study_circle

__all__ = ["check_deploy", "desired_trajectory", "pose_schedule"]


def desired_trajectory(deploy: DeployConfig, robot: Robot | None = None,
                       q0: np.ndarray | None = None) -> Trajectory:
    """The deploy's desired tip trajectory (``[trajectory]``).

    Parameters
    ----------
    deploy : DeployConfig
        A loaded deploy file.
    robot : Robot, optional
        The robot design (default: the deploy's).
    q0 : numpy.ndarray, optional
        The start configuration ``[beta (m), alpha (rad)]`` (default: the deploy's start).

    Returns
    -------
    Trajectory
        World frame, m and s: for ``type = "study_circle"`` the study's circle through the
        nominal tip at ``q0`` of ``robot`` (``radius_m``, ``period_s``), else the trajectory
        ``params`` give.

    Raises
    ------
    ValueError
        ``params`` name a bad field or value.
    """
    tr = deploy.trajectory
    if tr.type != "study_circle":
        return trajectory_from_dict({"type": tr.type, **tr.params})
    robot = robot or deploy.robot_design()
    return study_circle(robot, q0=deploy.start_q() if q0 is None else q0,
                        radius_m=tr.radius_m, period_s=tr.period_s)


def pose_schedule(deploy: DeployConfig, robot: Robot | None = None,
                  q0: np.ndarray | None = None) -> PoseSchedule:
    """The deploy's ``[poses]`` schedule, in joint space.

    Parameters
    ----------
    deploy : DeployConfig
        A loaded deploy file.
    robot : Robot, optional
        The robot design (default: the deploy's).
    q0 : numpy.ndarray, optional
        Where the schedule starts, ``[beta (m), alpha (rad)]`` (default: the deploy's start).

    Returns
    -------
    PoseSchedule
        ``[poses] count`` seeded configurations, visited at the control period and the
        controller's speed limits, each settled and held as ``[poses]`` says; guarded by the
        nominal model with the plant's known springs at ``[controller] min_margin`` (0:
        unguarded).
    """
    robot = robot or deploy.robot_design()
    p, c = deploy.poses, deploy.controller
    configs = spread_configurations(robot, p.count, p.seed, clearance_m=p.clearance_m)
    return _schedule(robot, deploy.start_q() if q0 is None else q0, configs,
                     period_s=deploy.run.control_period_s,
                     max_speed_beta_m_s=c.max_speed_beta_m_s,
                     max_speed_alpha_rad_s=c.max_speed_alpha_rad_s,
                     settle_s=p.settle_s, hold_s=p.hold_s,
                     model=Model(robot) if c.min_margin > 0 else None,
                     min_margin=c.min_margin, springs=deploy.plant.springs)


def check_deploy(deploy: DeployConfig) -> tuple[Robot, np.ndarray]:
    """The checks of a loaded deploy that need the layers above the runtime.

    The robot design and the start configuration
    (:func:`ctr_common.runtime.config.check_against_robot`), and a trajectory other than the
    study circle built from its ``params``. The launcher and the CLI call it after
    :func:`ctr_common.runtime.config.load_deploy`.

    Parameters
    ----------
    deploy : DeployConfig
        A loaded deploy file.

    Returns
    -------
    robot : Robot
        The deploy's robot design.
    q0 : numpy.ndarray
        Its start configuration ``[beta (m), alpha (rad)]``.

    Raises
    ------
    DeployError
        Naming the file and the key that is wrong.
    """
    robot, q0 = check_against_robot(deploy)
    if deploy.trajectory.type != "study_circle":
        try:
            desired_trajectory(deploy, robot, q0)
        except ValueError as exc:
            raise DeployError(f"{deploy.source}: [trajectory] params: {exc}") from None
    return robot, q0
