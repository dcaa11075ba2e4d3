"""The COM-ZMP model (paper eqs. 1-4), its feedback rules (7)-(9), the constraints
(10)(11) and the virtual leader-follower coupling (13)(14). Pure and deterministic.

Which state enters where (DESIGN §4) is what makes the method work:

* the feedback rules (7)-(9) use the robot's **actual** COM ``p_G``, ``dp_G`` (the state
  estimate; in the kinematic simulation the FK of the applied joints): the ZMP and the
  vertical force are fed back through the robot;
* the model's own state (``ref p_G``, ``ref dp_G``) enters only its dynamics (13), through
  ``zeta^2 (ref x - ref x_Z)`` and ``zeta^2 = ref f_z / (m ref z_G)``, and is integrated;
* coupling ``vlf`` subtracts ``u_t = K (ref p_G - p_G) + C (ref dp_G - dp_G)`` (14) from the
  model acceleration; ``reset`` re-initialises the model from the actual COM every cycle
  (the previous work, paper Fig. 3); ``none`` leaves the model open — at the kinematic limit
  it winds up and diverges (paper §II.C), the failure VLF fixes.
* the vertical virtual force may be asymmetric (the paper's future work, §V):
  ``vlf_z_above_scale`` scales it (K_z and C_z alike) while the model is above the robot —
  at the height limit, where the robot cannot follow — and leaves it whole below; 0 makes
  it one-sided (the model is only ever pulled up to the robot, never down).

Gain convention. With the paper's form ``x~_Z = d_x + k (d_xG - x_G) + c (d_dxG - dx_G)``
and ``ddx = zeta^2 (x - x_Z)``, the tracking error obeys ``dde = zeta^2 ((1 + k) e + c de)``:
stable only for ``1 + k < 0`` and ``c < 0``. The horizontal gains are set by pole
placement, ``k = -(1 + q1 q2)``, ``c = -(q1 + q2) / zeta``, which puts the closed-loop poles
at ``-q1 zeta`` and ``-q2 zeta`` (q1, q2 > 0). Vertically ``k_z, c_z > 0`` and the error obeys
``dde_z = -(k_z/m) e_z - (c_z/m) de_z``: ``k_z/m = w_z^2``, ``c_z/m = 2 w_z`` (critical damping).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from minihumanoid.controllers.frozen import quick_init
from minihumanoid.controllers.support import nearest_point

if TYPE_CHECKING:
    from minihumanoid.controllers.params import ControllerConfig

GRAVITY_M_S2 = 9.8  # the paper's g


@dataclass(frozen=True)
class ComZmpParams:
    """Constant parameters of the model and its controller: the robot's mass and the
    parameter tree's model values (``controllers/params.py``, where their defaults, ranges
    and checks are), built by ``com_zmp_params``."""

    mass_kg: float
    pole_factors: tuple[float, float]  # q1, q2: horizontal poles at -q zeta
    vertical_bandwidth_rad_s: float  # w_z: k_z/m = w_z^2, c_z/m = 2 w_z
    K: tuple[float, float, float]  # VLF stiffness, diagonal, s^-2
    C: tuple[float, float, float]  # VLF damping, diagonal, s^-1
    coupling: str
    vlf_z_above_scale: float  # the vertical u_t's factor while ref z_G > z_G (0..1)

    def __post_init__(self) -> None:
        if not self.mass_kg > 0:
            raise ValueError(f"mass must be > 0, got {self.mass_kg!r}")


def com_zmp_params(config: ControllerConfig, mass_kg: float) -> ComZmpParams:
    """The model's parameters: ``config``'s (checked by the tree) for a robot of ``mass_kg``."""
    return ComZmpParams(
        mass_kg=mass_kg,
        pole_factors=tuple(config.pole_factors),
        vertical_bandwidth_rad_s=config.vertical_bandwidth_rad_s,
        K=tuple(config.K),
        C=tuple(config.C),
        coupling=config.coupling,
        vlf_z_above_scale=config.vlf_z_above_scale,
    )


@quick_init
@dataclass(frozen=True)
class ComState:
    """Position (m) and velocity (m/s) of a COM: the model's or the robot's."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray


@quick_init
@dataclass(frozen=True)
class ComDesired:
    """The pattern generator's desired values: d p_G, d dp_G and the ZMP d_x, d_y."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    zmp_m: np.ndarray  # [d_x, d_y]
    zeta_rad_s: float  # sqrt(g / d_z): the pendulum the reference was planned with


@quick_init
@dataclass(frozen=True)
class ComZmpStep:
    """Everything one model step computes (all of it goes to telemetry)."""

    state: ComState  # the model's new state, ref p_G and ref dp_G
    zmp_cmd_m: np.ndarray  # p~_Z, before (10)
    zmp_ref_m: np.ndarray  # ref p_Z, after (10)
    fz_cmd_n: float  # f~_z, before (11)
    fz_ref_n: float  # ref f_z, after (11)
    vlf_accel_m_s2: np.ndarray  # u_t of (14), zero unless coupling is vlf
    acceleration_m_s2: np.ndarray  # ref ddp_G of (13)


def horizontal_gains(params: ComZmpParams, zeta_rad_s: float) -> tuple[float, float]:
    """(k, c) of (7)(8) by pole placement (see the module docstring)."""
    q1, q2 = params.pole_factors
    return -(1.0 + q1 * q2), -(q1 + q2) / zeta_rad_s


def zmp_feedback(params: ComZmpParams, desired: ComDesired, actual: ComState) -> tuple[np.ndarray, float]:
    """Eqs. (7)-(9): the commanded ZMP p~_Z (x, y) and vertical force f~_z from the robot's
    actual COM."""
    k, c = horizontal_gains(params, desired.zeta_rad_s)
    pos_err = desired.position_m - actual.position_m
    vel_err = desired.velocity_m_s - actual.velocity_m_s
    zmp = desired.zmp_m + k * pos_err[:2] + c * vel_err[:2]
    w = params.vertical_bandwidth_rad_s
    m = params.mass_kg
    fz = m * GRAVITY_M_S2 + m * w * w * pos_err[2] + m * 2.0 * w * vel_err[2]
    return zmp, float(fz)


def constrain(
    zmp_cmd_m: np.ndarray, fz_cmd_n: float, support_polygon: np.ndarray
) -> tuple[np.ndarray, float]:
    """Eqs. (10)(11): the ZMP onto the support region, the vertical force non-negative."""
    return nearest_point(support_polygon, zmp_cmd_m), max(fz_cmd_n, 0.0)


def vlf_acceleration(params: ComZmpParams, model: ComState, actual: ComState) -> np.ndarray:
    """Eq. (14): u_t = K (ref p_G - p_G) + C (ref dp_G - dp_G), K and C diagonal; its
    vertical component times ``vlf_z_above_scale`` while the model is above the robot."""
    stiffness, damping = np.asarray(params.K), np.asarray(params.C)
    u_t = stiffness * (model.position_m - actual.position_m) + damping * (
        model.velocity_m_s - actual.velocity_m_s
    )
    if model.position_m[2] > actual.position_m[2]:
        u_t[2] *= params.vlf_z_above_scale
    return u_t


def model_acceleration(
    params: ComZmpParams, model: ComState, zmp_ref_m: np.ndarray, fz_ref_n: float
) -> np.ndarray:
    """Eqs. (1)-(4) on the model's state: ddx = zeta^2 (x - x_Z), ddz = f_z/m - g, with
    zeta^2 = ref f_z / (m ref z_G) and z_Z = 0."""
    height = max(float(model.position_m[2]), 1e-3)  # the model never reaches the ground
    zeta2 = fz_ref_n / (params.mass_kg * height)
    horizontal = zeta2 * (model.position_m[:2] - zmp_ref_m)
    return np.array([horizontal[0], horizontal[1], fz_ref_n / params.mass_kg - GRAVITY_M_S2])


def com_zmp_step(
    params: ComZmpParams,
    model: ComState,
    actual: ComState,
    desired: ComDesired,
    support_polygon: np.ndarray,
    dt_s: float,
) -> ComZmpStep:
    """One control period of the model: feedback (7)-(9), constraints (10)(11), coupling
    (13)(14), then semi-implicit Euler integration to the next ref p_G, ref dp_G."""
    if params.coupling == "reset":  # previous work: the integrator restarts from the robot
        model = actual
    zmp_cmd, fz_cmd = zmp_feedback(params, desired, actual)
    zmp_ref, fz_ref = constrain(zmp_cmd, fz_cmd, support_polygon)
    acceleration = model_acceleration(params, model, zmp_ref, fz_ref)
    if params.coupling == "vlf":
        u_t = vlf_acceleration(params, model, actual)
        acceleration = acceleration - u_t  # (13)
    else:
        u_t = np.zeros(3)
    velocity = model.velocity_m_s + acceleration * dt_s
    position = model.position_m + velocity * dt_s
    return ComZmpStep(
        state=ComState(position, velocity),
        zmp_cmd_m=zmp_cmd,
        zmp_ref_m=zmp_ref,
        fz_cmd_n=fz_cmd,
        fz_ref_n=fz_ref,
        vlf_accel_m_s2=u_t,
        acceleration_m_s2=acceleration,
    )


def pendulum_zeta(height_m: float) -> float:
    """zeta = sqrt(g / z) of the linear inverted pendulum at height z."""
    return math.sqrt(GRAVITY_M_S2 / max(height_m, 1e-3))


# The model's loop per axis — the VLF spring-damper (13)(14), and vertically also the
# feedback (9), k_z/m = w_z^2 and c_z/m = 2 w_z (horizontally the feedback (7)(8) acts on the
# ZMP from the robot's COM, not on the model) — is integrated by semi-implicit Euler
# (com_zmp_step), stable for K dt^2 + 2 C dt < 4 with K, C the axis' total stiffness and
# damping; configurations and scenarios keep a factor 2 of margin.
VLF_STABILITY_MARGIN = 2.0


def vlf_instability(
    stiffness: tuple[float, ...], damping: tuple[float, ...], bandwidth_rad_s: float, rate_hz: float
) -> str | None:
    """Why the model's loop would diverge under VLF gains K = ``stiffness``, C = ``damping``
    (x, y, z; eq. (14)) with the vertical feedback's w_z at ``rate_hz`` — a message naming
    the axis, ``K[i]`` or ``C[i]`` — or None when every axis is within the margin."""
    dt = 1.0 / rate_hz
    w = bandwidth_rad_s
    for i, (k, c) in enumerate(zip(stiffness, damping, strict=True)):
        total_k, total_c = (float(k) + w * w, float(c) + 2.0 * w) if i == 2 else (float(k), float(c))
        index = total_k * dt * dt + 2.0 * total_c * dt
        if index >= VLF_STABILITY_MARGIN:
            culprit = "K" if total_k * dt * dt > 2.0 * total_c * dt else "C"
            feedback = " (with the feedback)" if i == 2 else ""
            return (
                f"{culprit}[{i}]: VLF gains K = {k:g}, C = {c:g} are unstable at rate_hz = {rate_hz:g}: "
                f"K dt^2 + 2 C dt{feedback} = {index:.3f} must be below {VLF_STABILITY_MARGIN:g}; "
                "lower them or raise rate_hz"
            )
    return None
