"""The controller's settings for a robot with whole-body dynamics: the PyBullet robot
behind CAN (``sim fig8|fig10``, ``hil``) and the daemon's defaults for the robot itself.

The values of the parameter tree's ``whole_body`` preset (``controllers/params.py``), and
why. The paper's simplified-dynamics defaults (``ControllerConfig()``: poles at -1.5 zeta,
w_z = 10 rad/s, 0.1 s double support, stiff ankles) assume the robot's COM follows the
model's the moment it is asked to. A robot on compliant servos and slipping soles lags,
and with the VLF that lag is fed back: substituting the robot = model - delta into
(7), (8) and (13) adds ((1 + q1 q2) zeta^2 - K) delta to the model's horizontal
acceleration and (w_z^2 - K_z) delta_z to its vertical one. With K = 10 (paper Fig. 9-10)
both are positive: the lag is fed back, not damped. These settings make the horizontal
term small and the vertical one negative:

* horizontal poles at -0.5 zeta (``pole_factors``): (1 + q1 q2) zeta^2 drops from ~122 to
  ~47 s^-2, and the feedback's gain at the robot's sway resonance (~2.8 Hz) with it;
* the vertical bandwidth from the VLF's vertical stiffness, w_z^2 = 0.4 K_z (K_z = 10:
  w_z = 2 rad/s; K_z = 300: 11 rad/s). The ratio decides both ends of the height range.
  At the height limit the model settles (w_z^2 / K_z) = 0.4x the robot's shortfall above
  the robot; at w_z = 10 with K_z = 10 it floated 10x above (0.38-0.47 m for a 0.29 m
  robot) and ran away. Below the limit the robot sags under its weight (servo
  compliance) and the VLF pulls the model down with it until the feedback's w_z^2 times
  the height error balances K_z times the sag: the robot then stands (K_z / w_z^2) = 2.5x
  its sag short of d_z; at w_z = 2 with K_z = 300 that was 75x, and fig8 walked at 0.24 m
  where it was asked for 0.30 m;
* 0.3 s double support: the ZMP crosses between the soles in three times as long;
* ankle damping control of the stance soles (controllers/ankle_damping.py, D = 7 Nm s/rad):
  the soles yield to the torque the model's ZMP implies instead of rocking about an edge.

Measured with these (docs/walking.md, "The whole body behind CAN"): fig10 (K = 10, C = 4) walks
its 16 s at the limit with knees stretched; fig8 (K = 300, C = 40) walks too. Plain
numbers here, so the parameter tree can quote them without importing Pinocchio.
"""

from __future__ import annotations

import math

POLE_FACTORS = (0.5, 0.5)
VERTICAL_BANDWIDTH_SQUARED_PER_K = 0.4  # w_z^2 / K_z
DOUBLE_SUPPORT_S = 0.3
ANKLE_DAMPING_NM_S_RAD = 7.0
ANKLE_RECOVERY_S = 0.5
# the estimate's COM velocity filter behind real encoders (quantised, differentiated)
COM_VELOCITY_CUTOFF_HZ = 20.0


def coupled_vertical_bandwidth_rad_s(coupling: str, k_z: float, otherwise_rad_s: float) -> float:
    """w_z = sqrt(0.4 K_z) when the model is coupled to the robot by VLF with K_z > 0;
    ``otherwise_rad_s`` when it is not (``reset``, ``none``, K_z = 0: no vertical spring for
    the feedback to be matched to)."""
    if coupling == "vlf" and k_z > 0.0:
        return math.sqrt(VERTICAL_BANDWIDTH_SQUARED_PER_K * k_z)
    return otherwise_rad_s
