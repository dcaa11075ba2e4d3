"""Simulation: the kinematic simulation (paper IV.A) and, later, PyBullet whole-body dynamics."""
