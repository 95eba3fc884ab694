"""The robot and its mechanics: designs (TOML), the shooting kernel, the Cosserat model, J and C.

``robot`` (tube designs, joint limits, the start configuration), ``shooting`` (the numba
kernels, one module per concern), ``mechanics`` (:class:`~ctr_common.model.mechanics.Model`:
solves, warm starts, stability margin, snaps), ``solution`` (what a solve returns),
``kinematics`` (Jacobian and compliance, analytic or by central differences), ``springs``
(tip springs), ``reference`` (an independent scipy solver used to check the kernel).
docs/model.md §1-4.
"""
