"""The robot and its mechanics: designs (TOML), the shooting kernel, the Cosserat model, J and C.

``robot`` (tube designs, joint limits, the start configuration), ``shooting`` (the numba
kernel), ``mechanics`` (:class:`~ctr_common.model.mechanics.Model`: solves, warm starts,
stability margin, snaps), ``kinematics`` (Jacobian and compliance by central differences),
``reference`` (an independent scipy solver used to check the kernel). docs/model.md §1-4.
"""
