"""The servo lifecycle's parameters (the daemon's ``[lifecycle]``; the simulated robots'
too): one typed node, decoded by the one validator (``minihumanoid.schema``). No
``from __future__ import annotations``: msgspec reads the annotations as objects."""

import msgspec

from minihumanoid.schema import Number


class LifecycleParams(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """[lifecycle] configure, enable, stand up, stop."""

    answer_timeout_s: Number(0.01, 600.0, "configure: every servo answers within") = 5.0
    ramp_s: Number(0.0, 10.0, "gains in (enable) and out (stop)") = 0.3
    stand_up_s: Number(0.0, 30.0, "measured pose -> initial stance") = 2.0
    d_z_m: Number(0.15, 0.40, "the initial stance's COM height") = 0.26
