"""Synthetic training data rendered with Blender: procedural rooms and object groups,
RE10K-like walk-throughs and DL3DV-like orbits. See generate.py for how to run it."""
