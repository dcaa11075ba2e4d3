"""Simulation: the kinematic simulation (paper IV.A) and PyBullet whole-body dynamics."""

# the soles' Coulomb friction coefficient on the ground, by default (the ground's own is 1;
# PyBullet combines the two by their product); a scenario's ``friction`` changes it
SOLE_FRICTION = 0.8

# A simulation's clock on the wall: its controller time from this fixed epoch,
# 2000-01-01T00:00:00Z — its recordings' log times and its CAN logs' timestamps (Foxglove
# then shows a date that is plainly not a real one, and never 1970; the daemon's are the
# wall clock)
SIM_EPOCH_NS = 946_684_800 * 1_000_000_000
