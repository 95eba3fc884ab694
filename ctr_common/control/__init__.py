"""From a measured tip to a safe joint command (docs/model.md §4-6).

``laws`` (eqs. 6, 7-8, 16 and their gains), ``limits`` (eq. 17 and the tip order made safe),
``trajectories`` (desired tip paths), ``manipulability`` (UME, penalty, log-det cost and its
gradient), ``steering`` (one control step), ``setpoint`` (what a command integrates from).
A step's solves spread over model workers on the bus are
:class:`ctr_common.runtime.worker_pool.WorkerPool`'s, a row solver the steering is handed.
"""
