"""The UAV family: the multirotor of seed §IV-B (eqs. 18-19, Fig. 6; :mod:`fpjax.uav`).

Every number of the vehicle, its disturbances, its reference and its position/attitude gains is
a knob under ``plant.*`` (``plant.h``, ``plant.mass_rel``, ``plant.disturbance.scale``,
``plant.reference.x_amp``, ``plant.control.k2p``); the model delay and observer pole share the
scalar family's names ``controller.h`` (absent: ĥ = h) and ``controller.p0``. Controllers:
``proposed`` (19) and ``sanz2017`` (the [7] baseline: r = 0, current references).
"""
from __future__ import annotations

from typing import Mapping

import jax.numpy as jnp

from fpjax import uav
from fpjax.families.base import Family, common_structure
from fpjax.knobs import RULE, Knob, KnobTable
from fpjax.observer import DISTURBANCE_METHODS, GAIN_RULES

_LABELS = {
    "plant.h": ("true delay h", "s"), "plant.g": ("gravity", "m/s²"),
    "plant.drag": ("damping c_1..c_6", "1/s"), "plant.Ixx": ("inertia Ixx", "kg m²"),
    "plant.Iyy": ("inertia Iyy", "kg m²"), "plant.Izz": ("inertia Izz", "kg m²"),
    "plant.mass_rel": ("mass error (true = (1 + rel) m̂)", ""),
    "plant.inertia_rel": ("inertia error (true = (1 + rel) Î)", ""),
    "plant.x0": ("initial x", "m"), "plant.y0": ("initial y", "m"),
    "plant.z0": ("initial z", "m"),
    "plant.disturbance.scale": ("disturbance scale", ""),
    "plant.reference.x_amp": ("x reference amplitude", "m"),
    "plant.reference.x_omega": ("x reference frequency", "rad/s"),
    "plant.reference.x_phase": ("x reference phase", "rad"),
    "plant.reference.y_amp": ("y reference amplitude", "m"),
    "plant.reference.y_omega": ("y reference frequency", "rad/s"),
    "plant.reference.y_phase": ("y reference phase", "rad"),
    "plant.reference.z": ("z reference", "m"),
    "plant.control.k1p": ("position gain k1p", ""), "plant.control.k1d": ("position gain k1d", ""),
    "plant.control.k2p": ("attitude gain k2p", ""), "plant.control.k2d": ("attitude gain k2d", ""),
    "plant.control.rate_ff": ("setpoint-rate feedforward weight", ""),
    "plant.control.rate_tau": ("setpoint-rate filter time constant", "s"),
    "controller.p0": ("observer pole p0", "1/s"),
    "controller.ft.L": ("finite-time gain scale L", ""),
    "controller.ft.eps": ("finite-time regularisation ε", ""),
    "sim.bound": ("divergence bound on |state|", ""), "sim.tail_fraction": ("tail window", ""),
}
_RANGES = {"plant.h": dict(lo=0.0), "plant.g": dict(lo=0.0, open_lo=True),
           "plant.Ixx": dict(lo=0.0, open_lo=True), "plant.Iyy": dict(lo=0.0, open_lo=True),
           "plant.Izz": dict(lo=0.0, open_lo=True),
           "plant.mass_rel": dict(lo=-1.0, open_lo=True),
           "plant.inertia_rel": dict(lo=-1.0, open_lo=True),
           "plant.control.rate_tau": dict(lo=0.0, open_lo=True),
           "controller.p0": dict(lo=0.0, open_lo=True),
           "sim.bound": dict(lo=0.0, open_lo=True),
           "sim.tail_fraction": dict(lo=0.0, hi=1.0, open_lo=True)}


def _label(name):
    if name in _LABELS:
        return _LABELS[name]
    if name.startswith("plant.disturbance."):
        return (f"disturbance on {name.rsplit('.', 1)[1]}", "m/s², rad/s²")
    return ("", "")


TABLE = KnobTable(family="uav", knobs=(
    *(Knob(name, float(v), label=_label(name)[0], unit=_label(name)[1],
           place="UAVParams", **_RANGES.get(name, {})) for name, v in uav.DEFAULTS.items()),
    Knob("controller.h", RULE, unit="s", label="model delay ĥ", lo=0.0,
         place="h_model (absent: = plant.h)"),
    *common_structure(),
    Knob("plant.substeps", 1, kind="int", structural=True, lo=1, hi=64,
         label="RK4 sub-steps per piece of a control step"),
    Knob("controller.r", 2, kind="int", structural=True, lo=0, hi=8,
         label="disturbance-predictor order r (proposed)",
         fix="set controller.r to a whole number in 0..8 (the seed uses r=2)"),
    Knob("controller.gain_rule", "binomial", kind="choice", choices=GAIN_RULES,
         structural=True, label="observer gain rule"),
    Knob("controller.disturbance", "sanz", kind="choice", choices=DISTURBANCE_METHODS,
         structural=True, label="disturbance predictor"),
))


class UAVFamily(Family):
    """The multirotor of seed §IV-B (see :mod:`fpjax.uav`)."""

    name = "uav"
    table = TABLE
    output_names = uav.OUTPUT_NAMES
    config_groups = ("plant", "sim")
    plant_config = "uav"
    # fpjax-sim: variants run beside each compared scheme's base run; a scalar-plant controller
    # named with plant=uav runs the proposed one; per-axis metrics and the Fig. 6 figures
    experiment_variants = "extend"
    default_scheme = "proposed"
    experiment_writer = "vehicle"
    # its loops take block-mode delay lines (system(..., block=D)), equal to the per-step lines
    # to round-off but not bit for bit (the window sums restart instead of re-syncing), so the
    # studies keep per-step lines for the UAV and reproduce the same rows as ever
    block_lines = False

    def make_params(self, values, dtype=jnp.float64):
        return uav.make_params(values, dtype)

    def complete(self, values: Mapping, structure: Mapping | None = None) -> dict:
        return uav.complete(values)

    def system(self, scheme: str, structure: Mapping, block: int = 0):
        s = self.structure(structure)
        return uav.uav_loop(scheme, dt=s["dt"], capacity=self.capacity(s),
                            substeps=s["plant.substeps"], r=s["controller.r"],
                            gain_rule=s["controller.gain_rule"],
                            disturbance=s["controller.disturbance"], block=int(block))

    def observer_order(self, scheme: str, structure: Mapping) -> int:
        fixed = self.scheme(scheme).observer_order
        return int(fixed if fixed is not None else self.structure(structure)["controller.r"])

    def check_values(self, values: Mapping, structure: Mapping, where: str = "") -> None:
        from fpjax.validate import check_values

        check_values(values, where)

    def check_params(self, params, structure: Mapping, scheme: str, *, batched: bool = False,
                     block: int = 0, names: Mapping | None = None) -> None:
        s = self.structure(structure)
        uav.check_uav_params(params, dt=s["dt"], capacity=self.capacity(s), batched=batched,
                             disturbance=s["controller.disturbance"],
                             r=self.observer_order(scheme, s), block=int(block))


FAMILY = UAVFamily()


def make_batch(columns: Mapping, dtype=jnp.float64):
    """Batched UAV params from knob columns ((S,) arrays or scalars, broadcast):
    :meth:`fpjax.families.base.Family.make_batch` of the UAV family."""
    return FAMILY.make_batch(columns, dtype)
