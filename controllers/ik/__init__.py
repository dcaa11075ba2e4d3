"""Robust prioritized inverse kinematics (paper §II.B, DESIGN §6)."""
