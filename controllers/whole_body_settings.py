"""The controller's settings for a robot with whole-body dynamics: the PyBullet robot
behind CAN (``sim fig8|fig10``, ``hil``) and the daemon's defaults for the robot itself.

The paper's simplified-dynamics defaults (``ControllerConfig()``: poles at -1.5 zeta,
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
numbers here, so the daemon's configuration schema can quote them without importing
Pinocchio (the ankle damping's module needs it).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from minihumanoid.controllers.controller import ControllerConfig

POLE_FACTORS = (0.5, 0.5)
VERTICAL_BANDWIDTH_SQUARED_PER_K = 0.4  # w_z^2 / K_z
DOUBLE_SUPPORT_S = 0.3
ANKLE_DAMPING_NM_S_RAD = 7.0
ANKLE_RECOVERY_S = 0.5
# the estimate's COM velocity filter behind real encoders (quantised, differentiated)
COM_VELOCITY_CUTOFF_HZ = 20.0


def coupled_vertical_bandwidth_rad_s(coupling: str, vlf_stiffness_z: float, otherwise_rad_s: float) -> float:
    """w_z = sqrt(0.4 K_z) when the model is coupled to the robot by VLF with K_z > 0;
    ``otherwise_rad_s`` when it is not (``reset``, ``none``, K_z = 0: no vertical spring for
    the feedback to be matched to)."""
    if coupling == "vlf" and vlf_stiffness_z > 0.0:
        return math.sqrt(VERTICAL_BANDWIDTH_SQUARED_PER_K * vlf_stiffness_z)
    return otherwise_rad_s


def whole_body_config(config: ControllerConfig) -> ControllerConfig:
    """``config`` with the whole-body settings above in place of the paper's
    simplified-dynamics defaults (w_z from ``config``'s K_z when it couples by VLF; its own
    w_z otherwise)."""
    from minihumanoid.controllers.ankle_damping import AnkleDampingParams

    w_z = coupled_vertical_bandwidth_rad_s(
        config.coupling, config.vlf_stiffness[2], config.vertical_bandwidth_rad_s
    )
    return replace(
        config,
        pole_factors=POLE_FACTORS,
        vertical_bandwidth_rad_s=w_z,
        com_velocity_cutoff_hz=COM_VELOCITY_CUTOFF_HZ,
        ankle_damping=AnkleDampingParams(ANKLE_DAMPING_NM_S_RAD, ANKLE_RECOVERY_S),
        gait=replace(config.gait, double_support_s=DOUBLE_SUPPORT_S),
    )
