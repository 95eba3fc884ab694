"""Simulation without hardware: the perturbed plant that really snaps, the deterministic
single-process closed loop, the paper's Sec. V study, the Sec. VI snapping experiment
(experiments.py) and their figures (docs/model.md §7)."""
