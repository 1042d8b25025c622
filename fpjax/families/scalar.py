"""The scalar family: first-order LTI plants ``x' = (a+Δa) x + (b+Δb) u(t-h) + d`` (the DC
motor of Table II, seed §IV-A, and its kin), with every scheme of the registry
(:mod:`fpjax.schemes`) that names it; its loop is the LTI one, :mod:`fpjax.loops.lti`.

:data:`TABLE` declares every setting once (name = config key = sweep-axis name, default, type,
range, unit, label, where it lands in :class:`fpjax.loops.lti.Params`). :func:`make_params`
maps one completed scenario to Params with jnp operations only, so a sweep builds a whole batch
with ``jax.vmap(make_params)(columns)``: every numeric knob is a leaf, no value is baked into the
program. ``controller.kp`` / ``controller.ki`` absent: the double-pole rule with
``controller.lam`` [1]; ``controller.h`` absent: ĥ = h.
"""
from __future__ import annotations

from typing import Mapping

import jax.numpy as jnp
import numpy as np

from fpjax.loops.lti import DelayProfile, Params, closed_loop
from fpjax.controller import PIParams
from fpjax.estimator import DEFAULT_CANDIDATES, DEFAULTS as EST_DEFAULTS, KINDS as EST_KINDS, \
    SIZED as EST_SIZED, EstimatorParams, check_bank
from fpjax.families.base import Family, check_lti_structure, check_reference_steps, \
    common_structure, controller_structure
from fpjax.knobs import REQUIRED, RULE, Knob, KnobTable
from fpjax.observer import LEVANT_LAMBDA, ObserverParams
from fpjax.plant import PlantParams
from fpjax.predictor import ModelParams
from fpjax.reference import RefParams

_EST_LABELS = {"gamma": "gradient adaptation rate", "eps": "gradient normalisation floor",
               "l": "parallel-model output injection", "lz": "disturbance integrator gain",
               "k1": "super-twisting gain k1", "k2": "super-twisting gain k2",
               "reg": "super-twisting regularisation", "lag": "time-stamp transport lag",
               "quantum": "time-stamp quantum", "h_min": "estimate's lower bound",
               "h_max": "estimate's upper bound", "lam": "bank: least-squares forgetting factor",
               "mu": "bank: error-window forgetting factor", "hyst": "bank: hysteresis",
               "floor": "bank: error floor (share of mean |Δx|²)",
               "ridge": "bank: regularisation toward the last estimate",
               "info_min": "bank: excitation threshold", "fit_tol": "bank: fit tolerance"}
_EST_UNITS = {"gamma": "1/s", "l": "1/s", "lz": "1/s²", "lag": "s", "quantum": "s",
              "h_min": "s", "h_max": "s"}

TABLE = KnobTable(family="scalar", knobs=(
    # -- the plant's truth ---------------------------------------------------------------
    Knob("plant.a", REQUIRED, unit="1/s", label="nominal a", place="plant.A, model.A",
         example=-0.909),
    Knob("plant.b", REQUIRED, label="nominal b", place="plant.B, model.B", example=812.7),
    Knob("plant.da_rel", 0.0, label="Δa / a", place="plant.dA = da_rel·a"),
    Knob("plant.db_rel", 0.0, label="Δb / b", place="plant.dB = db_rel·b"),
    Knob("disturbance.d", 0.0, label="disturbance d", place="plant.d"),
    Knob("plant.h", REQUIRED, unit="s", label="true delay h", lo=0.0, place="plant.h",
         example=1.0),
    Knob("plant.x0", 0.0, label="initial state", place="plant.x0"),
    Knob("plant.u_hist", 0.0, label="input held before t = 0", place="plant.u_hist"),
    # -- the controller's model and gains -------------------------------------------------
    Knob("controller.h", RULE, unit="s", label="model delay ĥ", lo=0.0,
         place="model.h (absent: = plant.h)"),
    Knob("controller.kp", RULE, label="PI gain kp", place="pi.kp (absent: (2 lam + a)/b)"),
    Knob("controller.ki", RULE, label="PI gain ki", place="pi.ki (absent: lam²/b)"),
    Knob("controller.lam", 1.0, unit="1/s", label="double-pole rate λ",
         place="pi.kp, pi.ki by the rule"),
    Knob("controller.p0", 10.0, unit="1/s", label="observer pole p0", place="observer.p0"),
    Knob("controller.ft.L", 10.0, label="finite-time gain scale L", place="observer.L"),
    Knob("controller.ft.eps", 1.0e-3, label="finite-time regularisation ε",
         place="observer.eps"),
    Knob("controller.ft.lam", tuple(LEVANT_LAMBDA), kind="vector",
         label="Levant's λ_0..λ_5", place="observer.lam"),
    # -- the reference ---------------------------------------------------------------------
    Knob("reference.levels", REQUIRED, kind="vector", label="reference level",
         place="ref.levels", example=[700.0]),
    Knob("reference.times", (), kind="vector", unit="s", label="reference step time",
         place="ref.times"),
    Knob("reference.amp", 0.0, label="sine amplitude", place="ref.amp"),
    Knob("reference.omega", 0.0, unit="rad/s", label="sine frequency", place="ref.omega"),
    Knob("reference.phase", 0.0, unit="rad", label="sine phase", place="ref.phase"),
    # -- a time-varying true delay (plant.delay.varying=true) ------------------------------
    Knob("plant.delay.amp", 0.0, unit="s", label="delay oscillation amplitude", group="delay",
         activates=True, place="delay.amp"),
    Knob("plant.delay.period", 1.0, unit="s", label="delay oscillation period", lo=0.0,
         open_lo=True, group="delay", place="delay.period"),
    Knob("plant.delay.phase", 0.0, unit="rad", label="delay oscillation phase", group="delay",
         place="delay.phase"),
    Knob("plant.delay.jitter", 0.0, unit="s", label="delay jitter half-width", lo=0.0,
         group="delay", activates=True, place="delay.jitter"),
    Knob("plant.delay.seed", 0, kind="seed", label="delay jitter / walk seed", lo=0,
         hi=2 ** 32 - 1, group="delay", place="delay.key"),
    Knob("plant.delay.levels", (), kind="vector", unit="s", label="delay step level", lo=0.0,
         group="delay", activates=True, place="delay.levels"),
    Knob("plant.delay.times", (), kind="vector", unit="s", label="delay step time",
         group="delay", place="delay.times"),
    Knob("plant.delay.rate", 0.0, unit="s/s", label="delay ramp rate", group="delay",
         activates=True, place="delay.rate"),
    Knob("plant.delay.ramp_start", 0.0, unit="s", label="delay ramp start", group="delay",
         place="delay.ramp_start"),
    Knob("plant.delay.ramp_end", 0.0, unit="s", label="delay ramp end", group="delay",
         place="delay.ramp_end"),
    Knob("plant.delay.walk", 0.0, unit="s/√s", label="delay random-walk intensity", lo=0.0,
         group="delay", activates=True, place="delay.walk"),
    Knob("plant.delay.walk_bound", 0.0, unit="s", label="delay random-walk bound", lo=0.0,
         group="delay", place="delay.walk_bound"),
    # -- an online delay estimator (estimator=<kind>) --------------------------------------
    *(Knob(f"estimator.{k}", float(v), unit=_EST_UNITS.get(k, ""), label=_EST_LABELS[k],
           group="estimator", place=f"estimator.{k}", activates=True)
      for k, v in EST_DEFAULTS.items()),
    # -- run settings that are leaves ------------------------------------------------------
    Knob("sim.bound", 1.0e4, label="divergence bound on |x|", lo=0.0, open_lo=True,
         place="bound"),
    Knob("sim.tail_fraction", 1.0 / 3.0, label="tail window", lo=0.0, hi=1.0, open_lo=True,
         place="tail_fraction"),
    # -- structure (a new value compiles anew) ---------------------------------------------
    *common_structure(),
    *controller_structure(),
    Knob("estimator.name", "none", kind="choice", choices=EST_KINDS, structural=True,
         label="online delay estimator"),
    Knob("estimator.candidates", DEFAULT_CANDIDATES, kind="int", structural=True, lo=3,
         hi=10 ** 4, label="bank: candidate delays",
         fix="set estimator.candidates to a whole number >= 3, e.g. estimator.candidates=101"),
    Knob("plant.delay.varying", False, kind="bool", structural=True,
         label="time-varying true delay"),
))

ESTIMATOR_KNOBS = TABLE.group("estimator")
DELAY_KNOBS = TABLE.group("delay")
VECTOR_KNOBS = tuple(k.name for k in TABLE if k.kind == "vector")
SCALAR_KNOBS = tuple(n for n in TABLE.numeric if n not in VECTOR_KNOBS)
KNOBS = TABLE.numeric
DEFAULTS = TABLE.defaults(("delay", "estimator"))


def groups(varying_delay: bool = False, estimator: bool = False) -> tuple:
    return (("delay",) if varying_delay else ()) + (("estimator",) if estimator else ())


def complete(values: Mapping, *, varying_delay: bool = False, estimator: bool = False) -> dict:
    """Fill defaults and check names: unknown knobs are an error that lists the known ones."""
    return TABLE.complete(values, groups(varying_delay, estimator))


def make_params(values: Mapping, dtype=jnp.float64) -> Params:
    """Params of one scalar-plant scenario from knob values (jnp only; vmap it for a batch).

    ``values`` must be :func:`complete`; gains absent from it come from the double-pole rule
    with ``controller.lam``; ``controller.h`` absent means ĥ = h.
    """
    g = lambda k: jnp.asarray(values[k], dtype)  # noqa: E731
    m11 = lambda v: jnp.reshape(v, (1, 1))  # noqa: E731
    v1 = lambda v: jnp.reshape(v, (1,))  # noqa: E731
    a, b = g("plant.a"), g("plant.b")
    lam = g("controller.lam")
    kp = g("controller.kp") if "controller.kp" in values else (2.0 * lam + a) / b
    ki = g("controller.ki") if "controller.ki" in values else lam * lam / b
    h = g("plant.h")
    hm = g("controller.h") if "controller.h" in values else h
    plant = PlantParams(m11(a), m11(b), m11(g("plant.da_rel") * a), m11(g("plant.db_rel") * b),
                        v1(g("disturbance.d")), h, v1(g("plant.x0")), v1(g("plant.u_hist")))
    levels = jnp.reshape(g("reference.levels"), (1, -1))
    times = jnp.reshape(g("reference.times"), (-1,))
    ref = RefParams(levels, times, v1(g("reference.amp")), v1(g("reference.omega")),
                    v1(g("reference.phase")))
    dp = ()
    if "plant.delay.amp" in values:
        seed = jnp.asarray(values["plant.delay.seed"]).astype(jnp.uint32)
        dp = DelayProfile(g("plant.delay.amp"), g("plant.delay.period"), g("plant.delay.phase"),
                          g("plant.delay.jitter"), jnp.stack([jnp.zeros_like(seed), seed]),
                          jnp.reshape(g("plant.delay.levels"), (-1,)),
                          jnp.reshape(g("plant.delay.times"), (-1,)), g("plant.delay.rate"),
                          g("plant.delay.ramp_start"), g("plant.delay.ramp_end"),
                          g("plant.delay.walk"), g("plant.delay.walk_bound"))
    ep = ()
    if "estimator.gamma" in values:
        ep = EstimatorParams(*(g(f"estimator.{k}") for k in EstimatorParams._fields))
    return Params(plant, ModelParams(m11(a), m11(b), hm), PIParams(m11(kp), m11(ki)),
                  ObserverParams(g("controller.p0"), g("controller.ft.L"), g("controller.ft.eps"),
                                 jnp.reshape(g("controller.ft.lam"), (-1,))),
                  ref, g("sim.bound"),
                  g("sim.tail_fraction"), dp, ep)


class ScalarFamily(Family):
    """Scalar LTI plants (the DC motor of Table II and its kin); every scheme."""

    name = "scalar"
    table = TABLE
    output_names = ("x",)
    config_groups = ("plant", "controller", "reference", "disturbance", "estimator", "sim")
    estimators = True
    varying_delay = True
    block_lines = True
    rule_knobs = {"controller.lam": (("controller.kp", "controller.ki"),
                                     "the PI gains by the double-pole rule")}

    def groups(self, structure: Mapping) -> tuple:
        return groups(bool(structure.get("plant.delay.varying", False)),
                      str(structure.get("estimator.name", "none")) != "none")

    def make_params(self, values, dtype=jnp.float64):
        return make_params(values, dtype)

    def system(self, scheme: str, structure: Mapping, block: int = 0):
        s = self.structure(structure)
        return closed_loop(scheme, n=1, m=1, dt=s["dt"], capacity=self.capacity(s),
                           r=s["controller.r"], gain_rule=s["controller.gain_rule"],
                           varying_delay=s["plant.delay.varying"], block=int(block),
                           disturbance=self.disturbance_predictor(scheme, s) or "sanz",
                           estimator=s["estimator.name"],
                           estimator_candidates=s["estimator.candidates"])

    def check_structure(self, structure: Mapping, schemes=()) -> dict:
        s = super().check_structure(structure, schemes)
        check_lti_structure(self, s)
        return s

    def check_values(self, values: Mapping, structure: Mapping, where: str = "") -> None:
        from fpjax.validate import check_scalar_values

        s = self.structure(structure)
        check_scalar_values(values, dt=s["dt"], capacity=self.capacity(s), where=where)
        if s["estimator.name"] in EST_SIZED and "estimator.h_min" in values:
            check_bank({k.split(".", 1)[1]: v for k, v in values.items()
                        if k.startswith("estimator.")}, s["estimator.candidates"], s["dt"],
                       names=_BANK_NAMES, where=where)
        self.table.check(values, where)
        for key in ("reference.levels",):
            if key in values and np.size(values[key]) == 0:
                raise self.error(f"{key} is empty: give at least one level, e.g. "
                                 f"{key}=[700]{where}")
        lv = values.get("reference.levels", ())
        check_reference_steps(np.shape(lv)[-1] if np.ndim(lv) else 1,
                              values.get("reference.times", ()), where)

    def check_params(self, params, structure: Mapping, scheme: str, *, batched: bool = False,
                     block: int = 0, names: Mapping | None = None) -> None:
        from fpjax.validate import check_params

        s = self.structure(structure)
        uses = self.scheme(scheme).uses_disturbance_predictor
        check_params(params, dt=s["dt"], capacity=self.capacity(s), batched=batched,
                     block=block, names={**FT_NAMES, **(names or {})},
                     disturbance=s["controller.disturbance"] if uses else "sanz",
                     r=s["controller.r"])
        if s["estimator.name"] in EST_SIZED and getattr(params, "estimator", ()) != ():
            check_bank(params.estimator, s["estimator.candidates"], s["dt"], names=_BANK_NAMES)


_BANK_NAMES = {"candidates": "estimator.candidates", "h_min": "estimator.h_min",
               "h_max": "estimator.h_max", "dt": "dt"}

# setting names of the finite-time predictor's gains, for the library's messages
FT_NAMES = {"observer.L": "controller.ft.L", "observer.eps": "controller.ft.eps",
            "observer.lam": "controller.ft.lam", "r": "controller.r"}

FAMILY = ScalarFamily()


def make_batch(columns: Mapping, dtype=jnp.float64) -> Params:
    """Batched Params from columns (:meth:`fpjax.families.base.Family.make_batch`): scalar
    knobs as (S,) arrays (or scalars, broadcast), vector knobs as (S, L) or (L,) arrays."""
    return FAMILY.make_batch(columns, dtype)
