"""The README's Python examples run as written, against the public API of the package top."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_readme_python_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert len(blocks) >= 2
    scope: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), scope)
    sol, rep = scope["sol"], scope["rep"]
    assert sol.converged and sol.margin > 0
    assert scope["J"].shape == (3, 6) and np.allclose(scope["C"], scope["C"].T, atol=1e-12)
    assert rep.q_cmd.shape == (6,) and np.all(np.isfinite(rep.q_cmd))


def test_public_api_is_importable_from_the_package_top():
    import ctr_common
    from ctr_common import (  # noqa: F401 (the contract is that these import)
        Model,
        Robot,
        Steering,
        SteeringConfig,
        compliance,
        jacobian,
        study_circle,
    )

    assert set(ctr_common.__all__) >= {"Robot", "Model", "jacobian", "compliance", "Steering",
                                       "SteeringConfig", "study_circle"}
    from ctr_common.model import mechanics

    assert Model is mechanics.Model
