"""Simulation without hardware: the perturbed plant that really snaps, the deterministic
single-process closed loop, the paper's Sec. V study and its figures (docs/model.md §7)."""
