"""The UAV family: the multirotor of seed §IV-B (eqs. 18-19, Fig. 6), its settings in one place.

The vehicle, controller (19) and the loop are :mod:`fpjax.loops.uav`; this module declares
every setting once (:data:`TABLE`: name = config key = sweep-axis name, default, range, unit,
label), maps one scenario's values to :class:`~fpjax.loops.uav.UAVParams` (:func:`make_params`,
jnp only, so ``jax.vmap`` builds a batch) and checks them (:func:`check_uav_params`).

Every number of the vehicle, its disturbances, its reference and its position/attitude gains is
a knob under ``plant.*`` (``plant.h``, ``plant.mass_rel``, ``plant.disturbance.scale``,
``plant.reference.x_amp``, ``plant.control.k2p``); the model delay and observer pole share the
scalar family's names ``controller.h`` (absent: ĥ = h) and ``controller.p0``. Controllers:
``proposed`` (19) and ``sanz2017`` (the [7] baseline: r = 0, current references)::

    from fpjax import families
    loop, params = families.get("uav").make("proposed", {"plant.h": 0.5}, dt=0.01)
"""
from __future__ import annotations

import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.families.base import Family, common_structure
from fpjax.knobs import RULE, Knob, KnobTable
from fpjax.loops.uav import (AXES, G, N_STATE, OUTPUT_NAMES, UAVGains, UAVParams, UAVPhys,
                             UAVRef, hover_input, uav_loop)
from fpjax.nonlinear import NLPlantParams
from fpjax.observer import DISTURBANCE_METHODS, GAIN_RULES, LEVANT_LAMBDA, ObserverParams
from fpjax.validate import UnknownSetting

TABLE = KnobTable(family="uav", knobs=(
    Knob('plant.h', 1.0, unit='s', label='true delay h', lo=0.0, place="UAVParams"),
    Knob('plant.g', G, unit='m/s²', label='gravity', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('plant.drag', 0.01, unit='1/s', label='damping c_1..c_6', place="UAVParams"),
    Knob('plant.Ixx', 0.032, unit='kg m²', label='inertia Ixx', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('plant.Iyy', 0.032, unit='kg m²', label='inertia Iyy', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('plant.Izz', 0.064, unit='kg m²', label='inertia Izz', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('plant.mass_rel', 0.0, label='mass error (true = (1 + rel) m̂)', lo=-1.0, open_lo=True, place="UAVParams"),
    Knob('plant.inertia_rel', 0.0, label='inertia error (true = (1 + rel) Î)', lo=-1.0, open_lo=True, place="UAVParams"),
    Knob('plant.x0', 0.0, unit='m', label='initial x', place="UAVParams"),
    Knob('plant.y0', 0.0, unit='m', label='initial y', place="UAVParams"),
    Knob('plant.z0', 10.0, unit='m', label='initial z', place="UAVParams"),
    Knob('plant.disturbance.x', -0.3, unit='m/s², rad/s²', label='disturbance on x', place="UAVParams"),
    Knob('plant.disturbance.y', -0.3, unit='m/s², rad/s²', label='disturbance on y', place="UAVParams"),
    Knob('plant.disturbance.z', -0.3, unit='m/s², rad/s²', label='disturbance on z', place="UAVParams"),
    Knob('plant.disturbance.phi', -0.2, unit='m/s², rad/s²', label='disturbance on phi', place="UAVParams"),
    Knob('plant.disturbance.theta', -0.2, unit='m/s², rad/s²', label='disturbance on theta', place="UAVParams"),
    Knob('plant.disturbance.psi', -0.2, unit='m/s², rad/s²', label='disturbance on psi', place="UAVParams"),
    Knob('plant.disturbance.scale', 1.0, label='disturbance scale', place="UAVParams"),
    Knob('plant.reference.x_amp', 5.0, unit='m', label='x reference amplitude', place="UAVParams"),
    Knob('plant.reference.x_omega', 0.1 * math.pi, unit='rad/s', label='x reference frequency', place="UAVParams"),
    Knob('plant.reference.x_phase', 0.0, unit='rad', label='x reference phase', place="UAVParams"),
    Knob('plant.reference.y_amp', 5.0, unit='m', label='y reference amplitude', place="UAVParams"),
    Knob('plant.reference.y_omega', 0.05 * math.pi, unit='rad/s', label='y reference frequency', place="UAVParams"),
    Knob('plant.reference.y_phase', 0.0, unit='rad', label='y reference phase', place="UAVParams"),
    Knob('plant.reference.z', 10.0, unit='m', label='z reference', place="UAVParams"),
    Knob('plant.control.k1p', 0.3, label='position gain k1p', place="UAVParams"),
    Knob('plant.control.k1d', 1.0, label='position gain k1d', place="UAVParams"),
    Knob('plant.control.k2p', 6.0, label='attitude gain k2p', place="UAVParams"),
    Knob('plant.control.k2d', 3.0, label='attitude gain k2d', place="UAVParams"),
    Knob('plant.control.rate_ff', 1.0, label='setpoint-rate feedforward weight', place="UAVParams"),
    Knob('plant.control.rate_tau', 0.05, unit='s', label='setpoint-rate filter time constant', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('controller.p0', 10.0, unit='1/s', label='observer pole p0', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('controller.ft.L', 10.0, label='finite-time gain scale L', place="UAVParams"),
    Knob('controller.ft.eps', 0.001, label='finite-time regularisation ε', place="UAVParams"),
    Knob('sim.bound', 1000.0, label='divergence bound on |state|', lo=0.0, open_lo=True, place="UAVParams"),
    Knob('sim.tail_fraction', 1.0 / 3.0, label='tail window', lo=0.0, hi=1.0, open_lo=True, place="UAVParams"),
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

# the numeric knobs' defaults (controller.h, absent from them, follows plant.h), and their names
DEFAULTS = TABLE.defaults()
KNOBS = TABLE.numeric


def complete(values) -> dict:
    """Fill defaults and check names: unknown knobs are an error that lists the known ones."""
    unknown = sorted(set(values) - set(KNOBS))
    if unknown:
        raise UnknownSetting(f"unknown UAV scenario setting(s) {unknown}; known settings: {list(KNOBS)}")
    out = dict(DEFAULTS)
    out.update(values)
    return out


def make_params(values, dtype=jnp.float64) -> UAVParams:
    """:class:`UAVParams` of one scenario from knob values (jnp only; vmap it for a batch).

    ``values`` must be :func:`complete`; ``controller.h`` absent means ĥ = h."""
    g = lambda k: jnp.asarray(values[k], dtype)  # noqa: E731
    h = g("plant.h")
    hm = g("controller.h") if "controller.h" in values else h
    grav = g("plant.g")
    inertia = jnp.stack([g("plant.Ixx"), g("plant.Iyy"), g("plant.Izz")])
    one_ir = 1.0 + g("plant.inertia_rel")
    sc = g("plant.disturbance.scale")
    d = sc * jnp.stack([g(f"plant.disturbance.{a}") for a in AXES])
    phys = UAVPhys(grav, jnp.broadcast_to(g("plant.drag"), (6,)), inertia * one_ir,
                   1.0 / (1.0 + g("plant.mass_rel")), jnp.broadcast_to(1.0 / one_ir, (3,)), d)
    x0 = jnp.zeros((N_STATE,), dtype).at[0].set(g("plant.x0")).at[1].set(g("plant.y0"))
    x0 = x0.at[2].set(g("plant.z0"))
    plant = NLPlantParams(phys, h, x0, hover_input(grav, dtype))
    z = jnp.zeros((), dtype)
    rf = "plant.reference."
    ref = UAVRef(jnp.stack([z, z, g(rf + "z")]), jnp.stack([g(rf + "x_amp"), g(rf + "y_amp"), z]),
                 jnp.stack([g(rf + "x_omega"), g(rf + "y_omega"), z]),
                 jnp.stack([g(rf + "x_phase"), g(rf + "y_phase"), z]))
    ct = "plant.control."
    gains = UAVGains(g(ct + "k1p"), g(ct + "k1d"), g(ct + "k2p"), g(ct + "k2d"))
    obs = ObserverParams(g("controller.p0"), g("controller.ft.L"), g("controller.ft.eps"),
                         jnp.asarray(LEVANT_LAMBDA, dtype))
    return UAVParams(plant, hm, grav, gains, obs, ref,
                     g(ct + "rate_ff"), g(ct + "rate_tau"), g("sim.bound"),
                     g("sim.tail_fraction"))


def uav_params(dtype=jnp.float64, **overrides) -> UAVParams:
    """Params of the seed's §IV-B scenario; overrides by knob name with dots as ``__``
    (``uav_params(plant__h=0.5, controller__p0=5.0)``)."""
    vals = complete({k.replace("__", "."): v for k, v in overrides.items()})
    return make_params(vals, dtype)


def check_uav_params(params: UAVParams, *, dt: float, capacity: int, batched: bool = False,
                     disturbance: str = "sanz", r: int = 2, block: int = 0):
    """Concrete checks before compiling; messages name the knob and the fix (with
    ``disturbance="finite_time"`` also the finite-time predictor's gains; with ``block = D``
    every delay at least ``(D + 1) dt``, :func:`fpjax.validate.check_block`)."""
    from fpjax.validate import FpjaxInputError, check_block, check_delay, check_finite_time

    if disturbance == "finite_time":
        ob = params.observer
        check_finite_time(ob.L, ob.eps, ob.lam, r=r, names={
            "observer.L": "controller.ft.L", "observer.eps": "controller.ft.eps",
            "observer.lam": "controller.ft.lam", "r": "controller.r"})

    # the gains 1 / (1 + rel) first: rel = -1 makes them infinite, named by the knob
    for gain, knob, what in ((params.plant.f.thrust_gain, "plant.mass_rel", "mass"),
                             (params.plant.f.torque_gain, "plant.inertia_rel", "I")):
        g = np.asarray(gain)
        if np.any(~np.isfinite(g) | (g <= 0)):
            raise FpjaxInputError(f"{knob} must be > -1 (true {what} = (1 + {knob[6:]}) × "
                                  "nominal)")
    flat, _ = jax.tree_util.tree_flatten_with_path(params)
    for path, leaf in flat:
        arr = np.asarray(leaf)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            raise FpjaxInputError(f"UAV parameter {jax.tree_util.keystr(path)} is not finite: "
                                  "every numeric setting must be a finite number")
    for name, h in (("plant.h", params.plant.h), ("controller.h", params.h_model)):
        check_delay(name, h, dt=dt, capacity=capacity)
        check_block(int(block) if int(block) > 1 else 0, h, dt=dt, key=name)
    checks = (("controller.p0", params.observer.p0, "the observer poles sit at -p0"),
              ("plant.control.rate_tau", params.rate_tau, "the rate filter's time constant"),
              ("sim.bound", params.bound, "the divergence bound"),
              ("plant.Ixx/Iyy/Izz", params.plant.f.inertia, "inertias"),
              ("plant.g", params.plant.f.g, "gravity"))
    for name, v, what in checks:
        if np.any(np.asarray(v) <= 0):
            raise FpjaxInputError(f"{name} must be > 0 ({what}), got {np.asarray(v).min()}")
    tf = np.asarray(params.tail_fraction)
    if np.any((tf <= 0) | (tf > 1)):
        raise FpjaxInputError(f"sim.tail_fraction must lie in (0, 1], got {tf}")


class UAVFamily(Family):
    """The multirotor of seed §IV-B (the loop: :mod:`fpjax.loops.uav`)."""

    name = "uav"
    table = TABLE
    output_names = OUTPUT_NAMES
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
        return make_params(values, dtype)

    def complete(self, values: Mapping, structure: Mapping | None = None) -> dict:
        return complete(values)

    def system(self, scheme: str, structure: Mapping, block: int = 0):
        s = self.structure(structure)
        return uav_loop(scheme, dt=s["dt"], capacity=self.capacity(s),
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
        check_uav_params(params, dt=s["dt"], capacity=self.capacity(s), batched=batched,
                         disturbance=s["controller.disturbance"],
                         r=self.observer_order(scheme, s), block=int(block))


FAMILY = UAVFamily()


def make_batch(columns: Mapping, dtype=jnp.float64):
    """Batched UAV params from knob columns ((S,) arrays or scalars, broadcast):
    :meth:`fpjax.families.base.Family.make_batch` of the UAV family."""
    return FAMILY.make_batch(columns, dtype)
