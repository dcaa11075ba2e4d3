"""Simulation: the kinematic simulation (paper IV.A) and PyBullet whole-body dynamics."""

# the soles' Coulomb friction coefficient on the ground, by default (the ground's own is 1;
# PyBullet combines the two by their product); a scenario's ``friction`` changes it
SOLE_FRICTION = 0.8
