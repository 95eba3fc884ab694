"""Composition: the pieces that make a run from a deploy file, above control, sim, vision and
runtime."""
