"""The controller's parameters: one typed tree, with named presets (DESIGN §10).

``ControllerConfig`` is the tree's root: the COM-ZMP model and its coupling (the paper's
K and C of eq. (14), the poles of (7)(8), w_z of (9)), the estimate's filter and latency
compensation, the IK's acceleration limit, the ankle damping and the pattern generator
(``gait``). Every quantity has one name, the same in the TOML configuration
(``[controller]``, ``[controller.gait]``, ``[controller.ankle_damping]``), scenario files'
``[controller]`` table, ``sim --set KEY=VALUE`` and recording metadata; the paper's gains
keep the paper's names, ``K`` and ``C``, as the ``--K``/``--C`` flags do.

The Structs' annotations are the rules (ranges by ``Meta``, choices by ``Literal``, one
``__post_init__`` per Struct for what spans fields), so the daemon's configuration, the
scenario files and ``--set`` decode through ``minihumanoid.schema.convert`` against the
same types and share its errors. Their defaults are the paper's simplified-dynamics
values; a *preset* is a named set of changes to them (``PRESETS``):

* ``paper`` — the defaults: the kinematic simulation (fig6, fig7), as in the paper;
* ``whole_body`` — a robot with whole-body dynamics behind servos: the PyBullet robot
  (fig8, fig10, ``hil``) and the real one (the daemon's default). Why each value is what
  it is: ``controllers/whole_body_settings.py``.

``resolve(preset, given)`` builds a tree: the preset's values under what ``given`` sets.
Plain data and msgspec only, so the configuration's schema reads it without Pinocchio.
"""

import functools
import math
import typing
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta

from minihumanoid.controllers import whole_body_settings as whole_body
from minihumanoid.schema import Integer, Number, convert

Coupling = Literal["vlf", "reset", "none"]  # VLF (13)(14); the previous work's reset; none
COUPLING_MODES: tuple[str, ...] = ("vlf", "reset", "none")
PresetName = Literal["paper", "whole_body"]


Gains3 = Annotated[tuple[Number(0.0, 1e5), Number(0.0, 1e5), Number(0.0, 1e5)], Meta(description="x, y, z")]
Damping3 = tuple[Number(0.0, 1e4), Number(0.0, 1e4), Number(0.0, 1e4)]


class Params(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A node of the tree: immutable, every key known."""


PLANNING_HEIGHTS_OF_THE_ROBOT = (0.0, math.inf)  # not given: the robot's reachable range


class GaitParams(Params):
    """The pattern generator (``controllers/gait.py``)."""

    stance_width_m: Number(0.01, 1.0, "the soles' lateral distance") = 0.08
    single_support_s: Number(0.05, 5.0, "one sole on the ground") = 0.40
    double_support_s: Number(0.02, 5.0, "both: the ZMP crosses between the soles") = 0.10
    shift_s: Number(0.02, 10.0, "first weight transfer onto the first support sole") = 0.50
    close_s: Number(0.02, 10.0, "last transfer back to the stance centre") = 0.50
    swing_height_m: Number(0.0, 0.2) = 0.025
    # The straight knee is the leg's singularity: a sole cannot be lifted from it (d foot
    # height / d knee = 0), so the IK would lean the stance leg instead. The leg about to
    # swing is asked (softly: a weighted IK task, below the soles) to bend its knee towards
    # ``swing_knee_bend_rad``: the request fades in over the transfer before lift-off and
    # fades out over the last ``swing_release`` of the swing, so the leg can stretch to land.
    swing_knee_bend_rad: Number(0.0, 2.5) = 0.6
    swing_release: Number(0.0, 1.0) = 0.4
    # steps planned ahead for the DCM (e^{-zeta 2 s} ~ 1e-5)
    preview_steps: Integer(1, 64) = 4
    # the generator's own DCM follows the plan's, its error shrinking as e^{-dcm_gain zeta t}
    # (a plan change — walk start, new command, new height — moves the ZMP, never the COM's
    # velocity)
    dcm_gain: Number(0.0, 100.0) = 3.0
    # the pendulum is planned at d_z clamped into this range (the robot's reachable COM
    # heights): a height beyond reach would plan a pendulum the robot cannot be. The
    # default, (0, inf), is replaced by the robot's own range when the controller is built.
    planning_height_m: tuple[float, float] = PLANNING_HEIGHTS_OF_THE_ROBOT
    max_step_m: tuple[Number(0.0, 1.0), Number(0.0, 1.0)] = (0.08, 0.06)  # |dx|, |dy| per step
    max_step_yaw_rad: Number(0.0, math.pi) = 0.3
    # the desired COM height: at most ``height_ceiling_m`` (None: the command, even beyond
    # reach, as the paper asks) and moving toward the command at most ``height_rate_m_s``
    # (None: a step when the command steps, which no pendulum follows)
    height_ceiling_m: Number(0.01, 2.0) | None = None
    height_rate_m_s: Number(1e-4, 10.0) | None = None

    def __post_init__(self) -> None:
        # (swing_release: the fade's length, divided by: 0 was a ZeroDivisionError mid-swing)
        for name in (
            "single_support_s",
            "double_support_s",
            "shift_s",
            "close_s",
            "stance_width_m",
            "swing_release",
        ):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"gait {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("height_ceiling_m", "height_rate_m_s"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:
                raise ValueError(f"gait {name} must be > 0 (or None), got {value!r}")
        if self.preview_steps < 1:
            raise ValueError(f"gait preview_steps must be >= 1, got {self.preview_steps!r}")
        low, high = self.planning_height_m
        if (low, high) != PLANNING_HEIGHTS_OF_THE_ROBOT and not 0.0 < low <= high <= 2.0:  # (NaN fails)
            raise ValueError(
                f"gait planning_height_m must be 0 < low <= high <= 2 m, got [{low!r}, {high!r}]"
            )

    @property
    def step_s(self) -> float:
        return self.single_support_s + self.double_support_s


class AnkleDampingParams(Params):
    """Gains and bounds of the ankle damping law (``controllers/ankle_damping.py``)."""

    damping_nm_s_rad: Number(1e-3, 1e4, "D: torque error per offset rate") = whole_body.ANKLE_DAMPING_NM_S_RAD
    recovery_s: Number(0.01, 100.0, "T_recover: an offset returns to zero this fast") = (
        whole_body.ANKLE_RECOVERY_S
    )
    limit_rad: Number(0.0, 1.0, "|offset| bound") = 0.15
    cop_margin: Number(1e-3, 1.0, "desired CoP kept inside this fraction of the sole") = 0.9
    gain_scale_pitch: Number(0.0, 100.0, "per-axis scaling of 1/D") = 1.0
    gain_scale_roll: Number(0.0, 100.0) = 1.0
    # whose ZMP the soles are to carry: "model" (the COM-ZMP model's ref p_Z) or "plan"
    # (the pattern generator's desired ZMP, free of the coupling's feedback)
    zmp_source: Literal["model", "plan"] = "model"

    def __post_init__(self) -> None:
        if not (self.damping_nm_s_rad > 0.0 and self.recovery_s > 0.0 and self.limit_rad >= 0.0):
            raise ValueError("ankle damping D and T_recover must be > 0, the limit >= 0")
        if not 0.0 < self.cop_margin <= 1.0:
            raise ValueError(f"ankle damping cop_margin must be in (0, 1], got {self.cop_margin!r}")
        if self.zmp_source not in ("model", "plan"):
            raise ValueError(f"ankle damping zmp_source must be 'model' or 'plan', got {self.zmp_source!r}")


class ControllerConfig(Params):
    """The tree's root: every parameter of the controller (module docstring)."""

    rate_hz: Number(1.0, 2000.0, "the control rate") = 250.0
    coupling: Coupling = "vlf"
    K: Gains3 = (300.0, 300.0, 300.0)  # VLF stiffness, s^-2, eq. (14)
    C: Damping3 = (50.0, 50.0, 50.0)  # VLF damping, s^-1, eq. (14)
    # the vertical virtual force's factor while the model is above the robot (asymmetric
    # VLF, controllers/com_zmp.py; 1: symmetric, as the paper; 0: one-sided)
    vlf_z_above_scale: Number(0.0, 1.0) = 1.0
    pole_factors: tuple[Number(0.1, 10.0), Number(0.1, 10.0)] = (1.5, 1.5)  # q1, q2 of (7)(8)
    vertical_bandwidth_rad_s: Number(0.1, 100.0, "w_z of (9)") = 10.0
    # what the IK may ask of a joint: servos accelerate no faster (DESIGN §8, servo model)
    joint_acceleration_limit_rad_s2: Number(1.0, 1e5) | None = 200.0
    # low-pass of the estimated COM velocity (None: raw finite difference, for exact simulations)
    com_velocity_cutoff_hz: Number(0.1, 1000.0) | None = None
    # the robot's COM as the model sees it, predicted this far ahead (p + v tau): the time
    # between the measurement and the command taking effect, beyond one period (a real-time
    # loop's compute time and the bus); 0 in a lockstep whose plant waits for the controller
    latency_compensation_s: Number(0.0, 0.05) = 0.0
    # ankle damping control of the loaded soles (None: stiff ankles, the IK's angles)
    ankle_damping: AnkleDampingParams | None = None
    gait: GaitParams = msgspec.field(default_factory=GaitParams)

    def __post_init__(self) -> None:
        if self.coupling not in COUPLING_MODES:
            raise ValueError(f"coupling must be one of {', '.join(COUPLING_MODES)}, got {self.coupling!r}")
        if not (min(self.pole_factors) > 0 and self.vertical_bandwidth_rad_s > 0):
            raise ValueError("pole factors and vertical bandwidth must be > 0")
        if min(self.K) < 0 or min(self.C) < 0:
            raise ValueError("VLF stiffness K and damping C must be >= 0")
        if not 0.0 <= self.vlf_z_above_scale <= 1.0:  # softer above: the stability test holds
            raise ValueError(f"vlf_z_above_scale must be within [0, 1], got {self.vlf_z_above_scale!r}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


DEFAULTS = ControllerConfig()  # the paper's

# A preset: the tree's values that differ from the defaults (the paper's), as the TOML
# would write them. whole_body's w_z is derived from K_z unless given (``resolve``).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "whole_body": {
        "C": [40.0, 40.0, 40.0],  # fig8's, with K = 300
        "pole_factors": list(whole_body.POLE_FACTORS),
        "com_velocity_cutoff_hz": whole_body.COM_VELOCITY_CUTOFF_HZ,
        # a robot behind a real-time loop: compute and the bus, beyond a period
        "latency_compensation_s": 0.0025,
        "ankle_damping": {},
        "gait": {"double_support_s": whole_body.DOUBLE_SUPPORT_S},
    },
}


def merged(base: Mapping[str, Any], given: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``given`` over it, tables merged key by key. A table that may be left
    off (the ankle damping) takes ``True`` (on: its values in ``base``, or its defaults) and
    ``False`` or None (off); the tree has no other boolean."""
    out = dict(base)
    for key, value in given.items():
        if value is True:
            value = {}
        elif value is False:
            value = None
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merged(out[key], value)
        else:
            out[key] = dict(value) if isinstance(value, Mapping) else value
    return out


def resolve(preset: str, given: Mapping[str, Any] = (), where: str = "") -> ControllerConfig:
    """The tree of ``preset`` (a name of ``PRESETS``) with ``given`` (plain data, as parsed
    TOML or JSON: ``{"K": [10, 10, 10], "gait": {"double_support_s": 0.2}}``) over it.

    ``whole_body`` derives w_z from the merged K_z (``whole_body_settings``) unless
    ``given`` sets it. ``minihumanoid.schema.SchemaError`` names a bad key, prefixed by
    ``where``."""
    if preset not in PRESETS:
        raise ValueError(f"preset: {preset!r} is not one of {', '.join(PRESETS)}")
    given = dict(given or {})
    data = merged(PRESETS[preset], given)
    if preset == "whole_body" and "vertical_bandwidth_rad_s" not in given:
        coupling, k = data.get("coupling", DEFAULTS.coupling), data.get("K", DEFAULTS.K)
        k_z = k[2] if isinstance(k, list | tuple) and len(k) == 3 else None
        if isinstance(k_z, int | float) and not isinstance(k_z, bool):  # else: the schema says why
            data["vertical_bandwidth_rad_s"] = whole_body.coupled_vertical_bandwidth_rad_s(
                coupling, float(k_z), DEFAULTS.vertical_bandwidth_rad_s
            )
    return convert(data, ControllerConfig, where)


def _node(annotation: Any) -> tuple[type[Params] | None, bool]:
    """The tree node inside a field's annotation, and whether the field may be None."""
    args = typing.get_args(annotation)
    may_be_none = type(None) in args
    for candidate in (annotation, *args):
        if isinstance(candidate, type) and issubclass(candidate, Params):
            return candidate, may_be_none
    return None, may_be_none


@functools.cache
def given_type(node: type[Params] = ControllerConfig, exclude: tuple[str, ...] = ()) -> type:
    """A Struct of the same keys as ``node`` where each may be left out (None: "the
    preset's"), with the same types and ranges: what a TOML table or a scenario's
    ``[controller]`` gives, decoded and checked before ``resolve``. A node that may be
    None (the ankle damping) also takes ``true`` (on, the preset's values) or ``false``
    (off)."""
    fields = []
    for info in msgspec.structs.fields(node):
        if info.name in exclude:
            continue
        inner, may_be_none = _node(info.type)
        annotation = info.type
        if inner is not None:
            annotation = given_type(inner) | bool if may_be_none else given_type(inner)
        fields.append((info.name, annotation | None, None))
    given = msgspec.defstruct(
        f"Given{node.__name__}",
        fields,
        kw_only=True,
        forbid_unknown_fields=True,
        frozen=True,
        module=__name__,
    )
    given.__doc__ = f"{node.__doc__} Each key may be left out: the preset's value."  # the schema's
    return given


def given_data(given: msgspec.Struct) -> dict[str, Any]:
    """What a ``given_type`` Struct sets, as plain data for ``resolve``: the keys left out
    dropped."""
    out: dict[str, Any] = {}
    for name in given.__struct_fields__:
        value = getattr(given, name)
        if value is not None:
            out[name] = given_data(value) if isinstance(value, msgspec.Struct) else msgspec.to_builtins(value)
    return out


def as_data(config: ControllerConfig) -> dict[str, Any]:
    """The tree as plain data (JSON, recording metadata), every field by its name."""
    return msgspec.to_builtins(config)
