"""minihumanoid: hardware-interface runtime for a 58 cm miniature humanoid.

Subpackages (DESIGN §3): ``controllers`` (pure, deterministic control: robot model,
kinematics, IK, walking), ``drivers`` (CAN), ``runtime`` (loop, CLI, telemetry),
``sim`` (kinematic and PyBullet simulation).
"""

__version__ = "0.1.0"
