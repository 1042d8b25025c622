"""Tuning from Python: a :class:`TuneSpec` of plain values → :func:`run_tune` / :func:`evaluate`.

No Hydra here. A spec names a plant family (:mod:`fpjax.families`), a scheme, the base
scenario's knob values, the structural settings, the tuned knobs (:class:`fpjax.tune.ParamSpec`
or ``{knob: {transform, init, low, high}}``), the Monte-Carlo uncertainty ``{knob: (low,
high)}``, the optimiser (:class:`OptimizerSpec`) and the objective (``cost``, ``risk``,
``alpha``, ``sigma_weight``, ...); :func:`run_tune` checks everything on concrete values before
anything compiles, runs the optax tuner of :mod:`fpjax.tune` through the whole delayed closed
loop, evaluates the initial and the tuned values on a held-out Monte-Carlo set
(:class:`EvalSpec`) and writes into a directory what ``fpjax-tune`` writes: ``history.json``,
``metrics_before_after.{json,csv}``, ``held_out.npz``, ``tuned/<name>.yaml`` (accepted by
``fpjax-sim --config-dir <dir> +tuned=<name>``) and, with ``plots``, ``loss_curve.png`` and
``before_after.png``::

    from fpjax.studies.tune import TuneSpec, EvalSpec, run_tune

    spec = TuneSpec(family="scalar", scheme="pi", T=4.0,
                    values={"plant.a": -0.909, "plant.b": 812.7, "plant.h": 1.0,
                            "reference.levels": [700.0], "reference.amp": 100.0,
                            "reference.omega": 0.3},
                    structure={"dt": 0.01, "h_max": 2.0},
                    params={"controller.kp": {}, "controller.ki": {}},
                    ranges={"plant.h": (0.8, 1.2), "plant.db_rel": (-0.3, 0.3)},
                    steps=20, batch=16, eval=EvalSpec(n=64))
    result = run_tune(spec, "out/tune_pi")
    result["tuned"]                    # {"controller.kp": ..., "controller.ki": ...}

The numbers are those of ``fpjax-tune`` (which builds a :class:`TuneSpec` from its config and
calls :func:`run_tune`): the same scenarios, objective, scales and optimiser steps.
:func:`objective` is the training objective at given values without gradients (the function a
black-box optimiser minimises; its compiled program is cached across calls).

Errors are :class:`~fpjax.validate.FpjaxInputError` naming the spec's fields (``steps``,
``optimizer.learning_rate``, ``eval.n``...) and, for knobs, the knob names; a front-end passes
``names`` (field → its own key) to have them named its way (the CLI: ``tune.steps``,
``tune.optimizer.learning_rate``, ``eval.n``...).
"""
from __future__ import annotations

import csv
import dataclasses
import inspect
import json
import math
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from fpjax.knobs import GROUP_NEEDS, whole_number as _whole
from fpjax.validate import FpjaxInputError

DTYPES = ("float64", "float32")

# How the spec's fields are named in messages by default (a front-end passes its own).
FIELDS = ("family", "scheme", "values", "structure", "params", "ranges", "hhat_follows_h", "T",
          "steps", "batch", "seed", "fresh", "cost", "risk", "alpha", "tau", "effort_weight",
          "sigma_weight", "sigma_margin", "cap", "cap_factor", "div_weight", "train_bound",
          "grad_mode", "checkpoint_every", "scenario_chunk", "block", "log_every", "dtype",
          "name", "plots")
NAMES = {f: f for f in FIELDS}
NAMES.update({f"optimizer.{k}": f"optimizer.{k}" for k in
              ("name", "learning_rate", "schedule", "schedule_kwargs", "kwargs", "clip_norm")})
NAMES.update({f"eval.{k}": f"eval.{k}" for k in ("n", "seed", "dt", "T", "chunk")})


@dataclasses.dataclass
class OptimizerSpec:
    """Any optax optimiser by name (``optax.<name>(learning_rate=<schedule>, **kwargs)``) with
    any optax schedule by name (``constant``: a fixed rate), optionally behind
    ``optax.clip_by_global_norm(clip_norm)`` (see :func:`fpjax.tune.make_optimizer`). The tuned
    coordinates are log/logit-scaled around the initial values, so ``learning_rate`` is roughly
    the relative change per step."""

    name: str = "adam"
    learning_rate: float = 0.05
    schedule: str = "constant"
    schedule_kwargs: Mapping = dataclasses.field(default_factory=dict)
    kwargs: Mapping = dataclasses.field(default_factory=dict)
    clip_norm: float | None = None


@dataclasses.dataclass
class EvalSpec:
    """The held-out Monte-Carlo set: ``n`` scenarios drawn from the spec's ranges with key
    ``seed``, simulated for ``T`` seconds (``None``: the spec's ``T``) at step ``dt`` (``None``:
    the training step ``structure["dt"]``) in vmapped chunks of ``chunk`` scenarios."""

    n: int = 256
    seed: int = 1000003
    dt: float | None = None
    T: float | None = None
    chunk: int = 256


@dataclasses.dataclass
class TuneSpec:
    """One tuning run. ``values``: the base scenario's numeric knobs (the family's table fills
    the rest; a sampled knob replaces its base value in each scenario, a tuned knob in all).
    ``structure``: the structural settings (``dt`` the training step, ``h_max``,
    ``controller.r``, ...). ``params``: the tuned knobs, ``{knob: {transform, init, low,
    high}}`` (each entry optional; ``init`` absent: the value the scenario gives, the PI gains
    by the double-pole rule) or a sequence of :class:`fpjax.tune.ParamSpec`. ``ranges``:
    ``{knob: (low, high)}`` uniform Monte-Carlo uncertainty; ``hhat_follows_h``: the model delay
    follows a sampled true delay. ``T``: the training horizon. Each optimiser step draws
    ``batch`` scenarios (``fresh``: new ones per step, from ``fold_in(seed, step)``; otherwise
    one fixed batch). The objective: ``risk`` (``mean``, ``cvar`` at ``alpha``, ``lse`` at
    temperature ``tau``) of the per-scenario ``cost`` (``ise``, ``iae``, ``tail_rms``) plus
    ``effort_weight`` ∫u²/T, soft-capped above ``cap`` (``None``: ``cap_factor`` × the median
    initial cost), with a divergence barrier (``div_weight``, at the training bound
    ``train_bound``; ``None``: 1e100 in float64, 1e15 in float32), plus ``sigma_weight`` × the
    growth rate σ (clipped below ``-sigma_margin``). ``block``: delay lines in blocks while
    training (``"auto"``: the longest block every delay training can reach allows; 0: per
    step). ``grad_mode``, ``checkpoint_every``, ``scenario_chunk``: how gradients are taken
    (:class:`fpjax.tune.Problem`). ``eval``: the held-out set. ``name``: the tuned file's name;
    ``plots``: write the figures."""

    family: Any = "scalar"  # a registered family name, or a fpjax.families.Family
    scheme: str = "proposed"
    values: Mapping = dataclasses.field(default_factory=dict)
    structure: Mapping = dataclasses.field(default_factory=dict)
    params: Any = dataclasses.field(default_factory=lambda: {"controller.kp": {},
                                                             "controller.ki": {}})
    ranges: Mapping = dataclasses.field(default_factory=dict)
    hhat_follows_h: bool = True
    T: float = 60.0
    steps: int = 60
    batch: int = 128
    seed: int = 0
    fresh: bool = True
    optimizer: Any = dataclasses.field(default_factory=OptimizerSpec)
    cost: str = "tail_rms"
    risk: str = "cvar"
    alpha: float = 0.9
    tau: float | None = None
    effort_weight: float = 0.0
    sigma_weight: float = 0.0
    sigma_margin: float = 0.0
    cap: float | None = None
    cap_factor: float = 100.0
    div_weight: float = 1.0
    train_bound: float | None = None
    grad_mode: str = "auto"
    checkpoint_every: int = 0
    scenario_chunk: int = 0
    block: Any = "auto"
    log_every: int = 10
    eval: Any = dataclasses.field(default_factory=EvalSpec)
    dtype: str = "float64"
    name: str = "tuned"
    plots: bool = True
    # knobs whose base value a front-end's preset carries for every scheme (see
    # fpjax.families.base.Family.preset_knobs): not refused where the scheme never reads them
    carried: tuple = ()
    # the plant config the tuned file selects (``override /plant: <it>``): a front-end that
    # picked one (fpjax-tune plant=servo); None: the family's own (Family.plant_config), if any
    plant_config: str | None = None
    # the controller config it selects, where the scheme was chosen by name inside another one
    # (fpjax-tune plant=uav controller.name=sanz2017: no config of its own); None: the scheme's
    controller_config: str | None = None


def _log(msg: str) -> None:
    print(msg, flush=True)


# ------------------------------------------------------------------------------------------
# Validation of the spec's own settings (before anything compiles)
# ------------------------------------------------------------------------------------------
def _int(n, field, value, lo, why="", eg=None):
    v = _whole(value)
    if v is None or v < lo:
        eg = lo if eg is None else eg
        raise FpjaxInputError(f"{n[field]}={value!r} must be a whole number >= {lo}"
                              f"{why}: set e.g. {n[field]}={eg}")
    return v


def _num(n, field, value, *, lo=None, open_lo=False, hi=None, open_hi=False, none=False,
         why="", eg=None):
    if value is None and none:
        return None
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        v = float(value)
    except (TypeError, ValueError):
        raise FpjaxInputError(f"{n[field]} must be a number, got {value!r}"
                              + (f": set e.g. {n[field]}={eg}" if eg is not None else "")
                              ) from None
    bad = not math.isfinite(v)
    if lo is not None:
        bad |= v <= lo if open_lo else v < lo
    if hi is not None:
        bad |= v >= hi if open_hi else v > hi
    if bad:
        rng = " and ".join(p for p in (
            None if lo is None else f"{'>' if open_lo else '>='} {lo:g}",
            None if hi is None else f"{'<' if open_hi else '<='} {hi:g}") if p)
        raise FpjaxInputError(f"{n[field]}={value!r} must be a finite number"
                              + (f" {rng}" if rng else "") + why
                              + (f": set e.g. {n[field]}={eg}" if eg is not None else ""))
    return v


def _choice(n, field, value, choices):
    if str(value) not in choices:
        raise FpjaxInputError(f"{n[field]}={value} is unknown; use one of {list(choices)}")
    return str(value)


def _bool(n, field, value):
    if not isinstance(value, (bool, np.bool_)):
        raise FpjaxInputError(f"{n[field]} must be true or false, got {value!r}")
    return bool(value)


def _as(cls, value, field, n):
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        known = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(value) - known)
        if extra:
            raise FpjaxInputError(f"{n.get(field, field)}: unknown setting(s) {extra}; known: "
                                  f"{sorted(known)}")
        return cls(**dict(value))
    raise FpjaxInputError(f"{n.get(field, field)} must be a {cls.__name__} or a mapping, got "
                          f"{value!r}")


def check_settings(spec: TuneSpec, names: Mapping | None = None) -> dict:
    """The spec's own settings (everything but the scenario), each coerced and checked; messages
    name each setting as ``names`` does. Returns them as plain values."""
    from fpjax import tune as tu

    n = {**NAMES, **(names or {})}
    s = {}
    s["dtype"] = _choice(n, "dtype", spec.dtype, DTYPES)
    s["T"] = _num(n, "T", spec.T, lo=0.0, open_lo=True, eg=60)
    s["steps"] = _int(n, "steps", spec.steps, 1, " (optimiser steps)", eg=60)
    s["batch"] = _int(n, "batch", spec.batch, 1, " (training scenarios per step)", eg=128)
    s["seed"] = _int(n, "seed", spec.seed, 0, eg=0)
    s["fresh"] = _bool(n, "fresh", spec.fresh)
    s["hhat_follows_h"] = _bool(n, "hhat_follows_h", spec.hhat_follows_h)
    s["plots"] = _bool(n, "plots", spec.plots)
    s["cost"] = _choice(n, "cost", spec.cost, tu.COSTS)
    s["risk"] = _choice(n, "risk", spec.risk, tu.RISKS)
    s["grad_mode"] = _choice(n, "grad_mode", spec.grad_mode, tu.GRAD_MODES)
    s["alpha"] = _num(n, "alpha", spec.alpha, lo=0.0, hi=1.0, open_hi=True,
                      why=" (the CVaR level: 0.9 is the mean of the worst 10 %)", eg=0.9)
    s["tau"] = _num(n, "tau", spec.tau, lo=0.0, open_lo=True, none=True,
                    why=" (the log-sum-exp temperature in cost units)", eg=1.0)
    s["cap"] = _num(n, "cap", spec.cap, lo=0.0, open_lo=True, none=True, eg=100)
    s["cap_factor"] = _num(n, "cap_factor", spec.cap_factor, lo=0.0, open_lo=True, eg=100)
    s["effort_weight"] = _num(n, "effort_weight", spec.effort_weight, lo=0.0, eg=0)
    s["div_weight"] = _num(n, "div_weight", spec.div_weight, lo=0.0, eg=1)
    s["sigma_weight"] = _num(n, "sigma_weight", spec.sigma_weight or 0.0, lo=0.0, eg=0)
    s["sigma_margin"] = _num(n, "sigma_margin", spec.sigma_margin or 0.0, lo=0.0,
                             why=" (1/s)", eg=0)
    s["train_bound"] = _num(n, "train_bound", spec.train_bound, lo=0.0, open_lo=True,
                            none=True, eg=1e100)
    if s["tau"] is not None and s["risk"] != "lse":  # read by the log-sum-exp risk alone
        raise FpjaxInputError(f"{n['tau']}={s['tau']:g} has no effect with {n['risk']}="
                              f"{s['risk']} (it is the log-sum-exp temperature): set "
                              f"{n['risk']}=lse, or leave {n['tau']} unset (null)")
    if s["sigma_margin"] and not s["sigma_weight"]:
        raise FpjaxInputError(f"{n['sigma_margin']}={s['sigma_margin']:g} has no effect with "
                              f"{n['sigma_weight']}=0 (no stability term in the objective): "
                              f"set {n['sigma_weight']} > 0, or leave {n['sigma_margin']} at 0")
    s["checkpoint_every"] = _int(n, "checkpoint_every", spec.checkpoint_every, 0,
                                 " (0: automatic)", eg=0)
    s["scenario_chunk"] = ch = _int(n, "scenario_chunk", spec.scenario_chunk, 0,
                                    " (0: the whole batch at once)", eg=0)
    if ch and s["batch"] % ch:
        raise FpjaxInputError(f"{n['scenario_chunk']}={ch} must divide {n['batch']}="
                              f"{s['batch']} (or be 0)")
    s["log_every"] = _int(n, "log_every", spec.log_every, 0, " (0: no step log)", eg=10)
    name = str(spec.name)
    if not name or "/" in name or name.startswith("."):
        raise FpjaxInputError(f"{n['name']}={spec.name!r} must be a plain file name, e.g. "
                              f"{n['name']}=tuned")
    s["name"] = name
    for field, eg in (("plant_config", "servo"), ("controller_config", "proposed")):
        pc = getattr(spec, field)
        if pc is not None and (not isinstance(pc, str) or not pc or "/" in pc
                               or pc.startswith(".")):
            raise FpjaxInputError(f"{field}={pc!r} must be None or a config's name, e.g. "
                                  f"{field}={eg!r}")
    blk = spec.block
    if str(blk) != "auto":
        blk = _int(n, "block", blk, 0, " or auto", eg="auto")
    s["block"] = blk

    opt = _as(OptimizerSpec, spec.optimizer, "optimizer", n)
    s["optimizer"] = _check_optimizer(opt, n, s["steps"])
    ev = _as(EvalSpec, spec.eval, "eval", n)
    s["eval"] = dict(
        n=_int(n, "eval.n", ev.n, 1, " (held-out scenarios)", eg=256),
        seed=_int(n, "eval.seed", ev.seed, 0, eg=1000003),
        dt=_num(n, "eval.dt", ev.dt, lo=0.0, open_lo=True, none=True,
                why=" (the held-out simulation step, s)", eg=0.01),
        T=_num(n, "eval.T", ev.T, lo=0.0, open_lo=True, none=True,
               why=" (the held-out horizon, s)", eg=60),
        chunk=_int(n, "eval.chunk", ev.chunk, 1, " (scenarios per vmapped call)", eg=256))
    return s


def _check_optimizer(opt: OptimizerSpec, n, steps) -> dict:
    import optax

    name = str(opt.name)
    fn = getattr(optax, name, None) if name and not name.startswith("_") else None
    ok = callable(fn)
    if ok:
        try:
            ok = "learning_rate" in inspect.signature(fn).parameters
        except (TypeError, ValueError):
            ok = False
    if not ok:
        raise FpjaxInputError(f"{n['optimizer.name']}={name}: optax has no optimiser of that "
                              "name taking a learning rate; use e.g. adam, adamw, sgd, rmsprop, "
                              "lion")
    lr = _num(n, "optimizer.learning_rate", opt.learning_rate, lo=0.0, open_lo=True,
              why=" (a step against the gradient: 0 would not move, a negative rate would "
                  "climb the objective)", eg=0.05)
    sched = str(opt.schedule) if opt.schedule is not None else "constant"
    if sched not in ("constant", "none") and not callable(getattr(optax, sched, None)):
        raise FpjaxInputError(f"{n['optimizer.schedule']}={sched}: optax has no such schedule; "
                              "use constant or e.g. cosine_decay_schedule, exponential_decay, "
                              "warmup_cosine_decay_schedule")
    for key, target in (("schedule_kwargs", getattr(optax, sched, None)), ("kwargs", fn)):
        v = getattr(opt, key)
        if v is not None and not isinstance(v, Mapping):
            raise FpjaxInputError(f"{n['optimizer.' + key]} must be a mapping of keyword "
                                  f"arguments, got {v!r}")
        for k, x in dict(v or {}).items():  # before compiling: not optax's TypeError at run
            if isinstance(x, (int, float)) and not isinstance(x, bool) and not math.isfinite(x):
                raise FpjaxInputError(f"{n['optimizer.' + key]}.{k}={x} must be finite")
            if not callable(target):
                continue
            try:
                ps = inspect.signature(target).parameters
            except (TypeError, ValueError):
                continue
            if k not in ps and not any(p.kind == p.VAR_KEYWORD for p in ps.values()):
                known = [p for p in ps if p not in ("learning_rate", "init_value")]
                raise FpjaxInputError(f"{n['optimizer.' + key]}.{k}: optax.{target.__name__} "
                                      f"takes no argument {k!r}; its arguments: {known}")
    clip = _num(n, "optimizer.clip_norm", opt.clip_norm or None, lo=0.0, open_lo=True,
                none=True, eg=1.0)
    return dict(name=name, learning_rate=lr, schedule=sched,
                schedule_kwargs=dict(opt.schedule_kwargs or {}), kwargs=dict(opt.kwargs or {}),
                clip_norm=clip)


# ------------------------------------------------------------------------------------------
# The family side: tunable / samplable knobs, batches, knobs without effect
# ------------------------------------------------------------------------------------------
def scalar_knobs(family, structure: Mapping) -> list:
    """The knobs a tuning run may tune or sample: the family's numeric scalar knobs (no
    vectors, no seeds) that exist with this structure."""
    groups = set(family.groups(structure))
    return [k.name for k in family.table
            if not k.structural and k.kind == "float" and (not k.group or k.group in groups)]




def _not_here(family, knob: str) -> str:
    from fpjax import schemes

    k = family.table.get(knob)
    if k is None:
        owners = schemes.owners(knob, family.name)
        if owners:  # another scheme's own knob
            return (f"{knob} is a setting of scheme {' and '.join(owners)}, not of the tuned "
                    f"controller: choose controller={owners[0]}, or remove it")
        return f"{knob} is not a setting of plant family {family.name}"
    if k.group and not k.structural and k.kind == "float":
        need = GROUP_NEEDS.get(k.group)
        return f"{knob} exists only with " + (f"{need[0]} ({need[1]})" if need else k.group)
    return (f"{knob} is not a number a tuning run can vary (a {k.kind}"
            + (", structural" if k.structural else "") + " setting)")


def inert_reason(family, scheme: str, structure: Mapping, knob: str) -> str | None:
    """Why tuning ``knob`` could not change the loop of ``scheme`` (``None``: it can)."""
    from fpjax import schemes

    sch = schemes.get(scheme)
    own = [k.name for k in sch.knobs]
    if knob in own and knob not in sch.tunable:
        return (f"scheme {sch.name} does not declare {knob} tunable (its tunable knobs: "
                f"{list(sch.tunable)})")
    obs = family.disturbance_predictor(scheme, structure)
    if knob == "controller.p0":
        if not obs:
            return (f"controller {scheme} has no disturbance observer, so controller.p0 (its "
                    "pole) has no effect: tune it with du or proposed, or leave it out")
        if obs == "finite_time":
            return ("controller.p0 is the pole of the linear disturbance predictor, unused with "
                    "controller.disturbance=finite_time: tune controller.ft.L instead")
    if knob in ("controller.ft.L", "controller.ft.eps"):
        if not obs:
            return (f"controller {scheme} has no disturbance predictor, so {knob} has no "
                    "effect: tune it with du or proposed and controller.disturbance=finite_time")
        if obs != "finite_time":
            return (f"{knob} is a gain of the finite-time predictor, unused with "
                    f"controller.disturbance={obs}: set controller.disturbance=finite_time or "
                    "leave it out")
    return None


def _rule_inert(family, knob: str, base: Mapping, tuned) -> str | None:
    """A rate knob sets others by a rule only where they are not given (the family's
    ``rule_knobs``: the scalar family's controller.lam sets kp and ki)."""
    rule = dict(family.rule_knobs).get(knob)
    if rule is None:
        return None
    sets, what = rule
    if all(k in base or k in tuned for k in sets):
        return (f"{knob} only sets {what}, and {'both' if len(sets) == 2 else 'all of'} "
                f"{' and '.join(sets)} are given or tuned: tune those, or leave them unset "
                "(null) to tune the rule's rate")
    return None


def _default_value(base: Mapping, knob: str) -> float:
    from fpjax import tune as tu

    if knob == "controller.h" and knob not in base:
        return float(base["plant.h"])
    return tu.default_value(base, knob)


def _flat(knob: str) -> str | None:
    """A knob the objective is piecewise constant in (a threshold or a choice, not a gain): its
    gradient is zero wherever it exists, so gradient descent cannot move it."""
    from fpjax.estimator import USES

    only_bank = set(USES["bank"]) - {k for e, r in USES.items() if e != "bank" for k in r}
    if knob.startswith("sim."):
        return (f"{knob} is a run setting (a threshold or a window of the metrics), not a "
                "gain: the objective's gradient in it is zero; remove it from the tuned knobs")
    if knob.startswith("estimator.") and knob[len("estimator."):] in only_bank:
        return (f"{knob} is a setting of the bank estimator, which picks ĥ among candidate "
                "delays: the objective is piecewise constant in it (zero gradient); remove it "
                "from the tuned knobs")
    return None


def _param_specs(spec, family, structure, base, scheme, n) -> tuple:
    from fpjax import tune as tu

    raw = spec.params
    items = []
    if isinstance(raw, Mapping):
        for knob, v in raw.items():
            v = {} if v is None else v
            if isinstance(v, tu.ParamSpec):
                v = v._asdict()
            if not isinstance(v, Mapping) or not set(v) <= {"knob", "transform", "init", "low",
                                                            "high"}:
                raise FpjaxInputError(f"{n['params']}.{knob}: expected {{transform, init, low, "
                                      f"high}} (each optional), got {v!r}")
            items.append((str(knob), dict(v)))
    else:
        for p in raw or ():
            if not isinstance(p, tu.ParamSpec):
                raise FpjaxInputError(f"{n['params']} must be a mapping {{knob: {{transform, "
                                      f"init, low, high}}}} or ParamSpecs, got {p!r}")
            items.append((p.knob, p._asdict()))
    if not items:
        raise FpjaxInputError(f"nothing to tune: give at least one knob in {n['params']}, e.g. "
                              f"{n['params']}.controller.kp")
    known = scalar_knobs(family, structure)
    out = []
    for knob, v in items:
        where = f"{n['params']}.{knob}"
        if knob not in known:
            raise FpjaxInputError(f"{where}: {_not_here(family, knob)}; choose from {known}")
        why = (inert_reason(family, scheme, structure, knob)
               or _rule_inert(family, knob, base, [k for k, _ in items]) or _flat(knob))
        if why:
            raise FpjaxInputError(f"{where}: {why}")
        init = v.get("init")
        init = _default_value(base, knob) if init is None else _num(
            {"i": f"{where}.init"}, "i", init)
        lo = _num({"i": f"{where}.low"}, "i", v.get("low"), none=True)
        hi = _num({"i": f"{where}.high"}, "i", v.get("high"), none=True)
        out.append(tu.ParamSpec(knob, init, str(v.get("transform", "log") or "log"), lo, hi))
    return tuple(out)


def _ranges(spec, family, structure, n) -> dict:
    known = scalar_knobs(family, structure)
    out = {}
    for k, v in dict(spec.ranges or {}).items():
        where = f"{n['ranges']}.{k}"
        if k not in known:
            raise FpjaxInputError(f"{where}: {_not_here(family, k)}; choose from {known}")
        try:
            lo, hi = (float(v[0]), float(v[1]))
            ok = len(v) == 2
        except (TypeError, IndexError, ValueError, KeyError):
            ok = False
        if not ok or not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise FpjaxInputError(f"{where} must be [low, high] with finite low <= high, got "
                                  f"{v!r}")
        if k in family.table:  # both ends inside the knob's own range
            family.table[k].check_array(np.array([lo, hi]), f" (in {where})",
                                        fix=f"change the bounds of {where}")
        out[k] = (lo, hi)
    return out


def _train_block(raw, dt, base, specs, ranges, structure, n) -> int:
    """The block must fit every delay training can reach: the base ones, the low ends of the
    sampled ranges, and the lower bound of a tuned delay (an unbounded tuned delay: per-step
    lines)."""
    hs = {}
    for k in ("plant.h", "controller.h"):
        vals = [float(base[k])] if k in base else []
        if k in ranges:
            vals.append(float(ranges[k][0]))
        for s in specs:
            if s.knob == k:
                if s.low is None:
                    return 0
                vals += [float(s.low), float(s.init)]
        if vals:
            hs[k] = np.asarray(vals)
    from fpjax.validate import resolve_block

    return resolve_block(raw, hs, dt=dt,
                         varying=bool(structure.get("plant.delay.varying", False)),
                         estimator=str(structure.get("estimator.name", "none")) != "none",
                         key=n["block"])


# ------------------------------------------------------------------------------------------
# Setup: everything a run needs, checked before compiling
# ------------------------------------------------------------------------------------------
def prepare(spec: TuneSpec, names: Mapping | None = None) -> dict:
    """Check ``spec`` and lay out the run (family, structure, completed base values, ParamSpecs,
    sampler and ranges, the training loop, the training base); nothing is compiled."""
    import jax.numpy as jnp

    from fpjax import families
    from fpjax import tune as tu

    n = {**NAMES, **(names or {})}
    st = check_settings(spec, n)
    from fpjax import schemes

    scheme = schemes.get(spec.scheme, n.get("scheme", "scheme")).name
    family = families.get(spec.family).bind(spec.values).for_scheme(scheme)
    structure = family.check_structure(dict(spec.structure or {}), [scheme])
    dtype = jnp.float64 if st["dtype"] == "float64" else jnp.float32
    try:
        base = family.complete(dict(spec.values or {}), structure)
    except KeyError as err:
        raise FpjaxInputError(str(err.args[0]) if err.args else str(err)) from None
    family.check_values(base, structure)
    family.check_used(base, structure, [scheme], carried=tuple(spec.carried or ()))
    ranges = _ranges(spec, family, structure, n)
    if st["hhat_follows_h"] and "controller.h" in ranges:  # two rules for one model delay
        raise FpjaxInputError(
            f"{n['ranges']}.controller.h draws the model delay, while {n['hhat_follows_h']}"
            f"=true sets it to each drawn plant.h: set {n['hhat_follows_h']}=false to draw it "
            f"on its own, or remove controller.h from {n['ranges']}")
    specs = _param_specs(spec, family, structure, base, scheme, n)
    knobs = scalar_knobs(family, structure)
    kw = {"knobs": knobs}
    try:
        tu.check_specs(specs, sampled=tuple(ranges), **kw)
    except FpjaxInputError as e:  # fpjax.tune names the CLI's keys: name the spec's fields
        raise FpjaxInputError(str(e).replace("tune.params", n["params"]).replace(
            "tune.uncertainty", n["ranges"])) from None
    for k in ("plant.h", "controller.h"):
        if k in ranges and ranges[k][0] < 0:
            raise FpjaxInputError(f"{n['ranges']}.{k} must be >= 0")
        if k in ranges and ranges[k][1] > float(structure["h_max"]) + 1e-12:
            raise FpjaxInputError(f"{n['ranges']}.{k} reaches {ranges[k][1]} s, beyond "
                                  f"h_max={structure['h_max']}: raise h_max (e.g. h_max="
                                  f"{ranges[k][1]})")
    ev = dict(st["eval"])
    ev["dt"] = float(structure["dt"]) if ev["dt"] is None else ev["dt"]
    ev["T"] = st["T"] if ev["T"] is None else ev["T"]
    dt = float(structure["dt"])
    for key, T_, dt_ in (("T", st["T"], dt), ("eval.T", ev["T"], ev["dt"])):
        if T_ < dt_:
            raise FpjaxInputError(f"{n[key]}={T_:g} is shorter than one step ({dt_:g} s): "
                                  f"raise {n[key]}")
        if T_ / dt_ > 2 ** 31 - 1:
            raise FpjaxInputError(f"{n[key]}={T_:g} at a step of {dt_:g} s is more steps than "
                                  "a run can count (2^31 - 1): shorten it or raise the step")
    sampler, lo, hi = tu.sampler_of(ranges, st["hhat_follows_h"], dtype, knobs=knobs)
    block = _train_block(st["block"], dt, base, specs, ranges, structure, n)
    system = family.system(scheme, structure, block=block)
    # the family's batches, in training and held out
    make_batch = family.make_batch
    init_vals = {s.knob: s.init for s in specs}
    # Concrete check of the ends of the ranges and of the initial values before compiling.
    probe = {k: jnp.stack([lo[k], hi[k]]) for k in sampler.knobs}
    if sampler.hhat_follows_h and "plant.h" in probe and "controller.h" not in probe:
        probe["controller.h"] = probe["plant.h"]
    cols = {**tu.base_arrays(base, dtype), **probe,
            **{k: jnp.asarray(v, dtype) for k, v in init_vals.items()}}
    try:
        family.check_params(make_batch(cols, dtype), structure, scheme, batched=True)
    except FpjaxInputError as e:
        raise FpjaxInputError(f"{e} (checked at the ends of {n['ranges']})") from None
    if st["sigma_weight"] > 0:
        from fpjax.validate import check_horizon

        hs = [float(base["plant.h"]), float(base.get("controller.h", base["plant.h"]))] + [
            float(ranges[g][1]) for g in ("plant.h", "controller.h") if g in ranges]
        check_horizon(st["T"], max(hs), dt=dt, key=n["T"], off=f"{n['sigma_weight']}=0")
    train_base = dict(base)
    train_base["sim.bound"] = st["train_bound"] if st["train_bound"] is not None else (
        1.0e100 if st["dtype"] == "float64" else 1.0e15)
    return dict(settings=st, family=family, scheme=scheme, structure=structure, dtype=dtype,
                base=base, specs=specs, ranges=ranges, sampler=sampler, lo=lo, hi=hi,
                system=system, block=block, train_base=train_base, init_vals=init_vals,
                make_batch=make_batch, eval=ev, names=n,
                plant_config=spec.plant_config or family.plant_config,
                controller_config=spec.controller_config)


def _problem(P):
    from fpjax import tune as tu

    st = P["settings"]
    extra = {} if P["make_batch"] is None else {"make_batch": P["make_batch"]}
    return tu.Problem(P["system"], P["specs"], P["sampler"], st["T"], st["batch"], st["cost"],
                      st["risk"], st["checkpoint_every"], st["scenario_chunk"], P["dtype"],
                      st["grad_mode"], st["sigma_weight"] > 0, **extra)


def _nums(P, cap, tau):
    from fpjax import tune as tu

    st = P["settings"]
    return tu.objective_nums(st["alpha"], tau, st["effort_weight"], cap, st["div_weight"],
                             st["sigma_weight"], st["sigma_margin"], P["dtype"])


def _scales(st, J0, diverged=None):
    """cap and tau from the initial costs where the spec leaves them None: from the median
    cost of the scenarios that did not diverge (a diverged scenario's tracking cost stops at
    its divergence and says nothing of the scale; where most diverge it would make the
    divergence barrier, a multiple of cap, worth nothing)."""
    J0 = np.asarray(J0)
    ok = np.isfinite(J0) & (True if diverged is None else ~np.asarray(diverged, bool))
    fin = J0[ok] if ok.any() else J0[np.isfinite(J0)]
    med = float(np.median(fin)) if fin.size else 1.0
    cap = st["cap_factor"] * med if st["cap"] is None else st["cap"]
    tau = 0.1 * med if st["tau"] is None else st["tau"]
    return cap, tau


# ------------------------------------------------------------------------------------------
# The training objective without gradients (black-box baselines)
# ------------------------------------------------------------------------------------------
_CACHE: dict = {}  # structure key -> compiled objective (survives trials in one process)


def objective(spec: TuneSpec, values: Mapping | None = None, out_dir=None, *,
              names: Mapping | None = None, log: Callable | None = _log) -> float:
    """The training objective (the scenarios of step 0 of a fixed batch, the same barrier) at
    ``values`` of the tuned knobs (``None``: their initial values), without gradients; the
    compiled objective is cached across calls with the same structure. With ``out_dir``,
    ``objective.json`` records it. Needs an explicit ``cap`` (the same soft cap for every
    call). Returns the objective (1e300 where it is not finite)."""
    import jax
    import jax.numpy as jnp

    from fpjax import tune as tu

    P = prepare(spec, names)
    st, n = P["settings"], P["names"]
    if st["cap"] is None:
        raise FpjaxInputError(f"the objective across trials needs an explicit {n['cap']} (the "
                              f"soft cap must be the same for every trial), e.g. {n['cap']}=100")
    vals_in = dict(P["init_vals"])
    for k, v in dict(values or {}).items():
        if k not in vals_in:
            raise FpjaxInputError(f"{k} is not a tuned knob of this spec; tuned: "
                                  f"{sorted(vals_in)}")
        vals_in[k] = float(v)
    key = (P["family"].name, P["scheme"], tuple(sorted(P["structure"].items())),
           getattr(P["system"], "block", 0),
           st["T"], st["batch"], st["cost"], st["risk"], st["checkpoint_every"],
           st["scenario_chunk"], st["grad_mode"], st["sigma_weight"] > 0, str(P["dtype"]),
           tuple(s.knob for s in P["specs"]), P["sampler"])
    if key not in _CACHE:
        _CACHE[key] = jax.jit(tu.objective_fn(_problem(P)))
    f = _CACHE[key]
    vals = {k: jnp.asarray(v, P["dtype"]) for k, v in vals_in.items()}
    tau = st["tau"] if st["tau"] is not None else st["cap"] / 1000.0
    data = tu.Data(tu.base_arrays(P["train_base"], P["dtype"]), _nums(P, st["cap"], tau),
                   P["lo"], P["hi"])
    t0 = time.perf_counter()
    obj, (L, J, div) = f(vals, jax.random.PRNGKey(st["seed"]), data)
    obj = float(obj)
    rec = {"objective": obj, "values": {k: float(v) for k, v in vals_in.items()},
           "n_diverged": int(np.sum(np.asarray(div))), "eval_s": time.perf_counter() - t0,
           "time": time.time()}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "objective.json").write_text(json.dumps(rec, indent=1))
    if log:
        log(f"[evaluate] objective {obj:.6g}  " +
            "  ".join(f"{k}={v:.5g}" for k, v in rec["values"].items()))
    return obj if math.isfinite(obj) else 1e300


# ------------------------------------------------------------------------------------------
# Held-out evaluation
# ------------------------------------------------------------------------------------------
def _held_out_set(P, ahead=None) -> dict:
    """The held-out set's system, sampled columns and base values, and the cache of its
    compiled simulator; with ``ahead`` (a set of knob values) that simulator is traced now and
    compiled on a background thread (:func:`fpjax.tune.evaluate_ahead`)."""
    import jax

    from fpjax import tune as tu

    ev, dtype = P["eval"], P["dtype"]
    es = {**P["structure"], "dt": ev["dt"]}
    held = {"structure": es, "system": P["family"].system(P["scheme"], es),
            "cols": tu.sample_columns(P["sampler"], jax.random.PRNGKey(ev["seed"]), ev["n"],
                                      P["lo"], P["hi"], dtype),
            "base": tu.base_arrays(P["base"], dtype), "cache": {},
            "extra": {} if P["make_batch"] is None else {"make_batch": P["make_batch"]}}
    if ahead is not None:  # its values checked as the evaluation will check them
        _check_held_out(P, held, ahead)
        tu.evaluate_ahead(held["system"], ev["T"], held["base"], held["cols"], ahead,
                          chunk=ev["chunk"], dtype=dtype, cost=P["settings"]["cost"],
                          fn_cache=held["cache"], **held["extra"])
    return held


def _check_held_out(P, held, vals) -> None:
    """The family's check of the held-out set's params with the tuned knobs at ``vals``."""
    import jax.numpy as jnp

    dtype = P["dtype"]
    build = P["make_batch"] or P["family"].make_batch
    P["family"].check_params(build({**held["base"], **held["cols"],
                                    **{k: jnp.asarray(v, dtype) for k, v in vals.items()}},
                                   dtype), held["structure"], P["scheme"], batched=True)


def _held_out(P, value_sets, log=None, held=None):
    """Per-scenario metrics of each set of knob values on the held-out set (one compiled
    simulator for all; ``held``: :func:`_held_out_set`'s, made earlier)."""
    from fpjax import tune as tu

    st, ev, dtype = P["settings"], P["eval"], P["dtype"]
    held = held if held is not None else _held_out_set(P)
    system, cols, base = held["system"], held["cols"], held["base"]
    for vals in value_sets:
        _check_held_out(P, held, vals)
    t0 = time.perf_counter()
    out = [tu.evaluate(system, ev["T"], base, cols, vals, chunk=ev["chunk"], dtype=dtype,
                       cost=st["cost"], fn_cache=held["cache"], **held["extra"])
           for vals in value_sets]
    if log:
        log(f"[tune] held-out: {ev['n']} scenarios x {len(value_sets)} at dt={ev['dt']} in "
            f"{time.perf_counter() - t0:.1f} s")
    return out


def evaluate(spec: TuneSpec, values: Mapping | None = None, *, names: Mapping | None = None
             ) -> tuple:
    """Held-out metrics of ``values`` of the tuned knobs (``None``: the initial values) on the
    spec's held-out set (:class:`EvalSpec`): ``(summary, per_scenario)``, the summary of
    :func:`fpjax.tune.summarise` at ``alpha`` and the per-scenario arrays of
    :func:`fpjax.tune.evaluate`."""
    P = prepare(spec, names)
    vals = dict(P["init_vals"])
    for k, v in dict(values or {}).items():
        if k not in vals:
            raise FpjaxInputError(f"{k} is not a tuned knob of this spec; tuned: {sorted(vals)}")
        vals[k] = float(v)
    from fpjax import tune as tu

    (ev,) = _held_out(P, [vals])
    return tu.summarise(ev, P["settings"]["alpha"]), ev


# ------------------------------------------------------------------------------------------
# The tuning run
# ------------------------------------------------------------------------------------------
def tuned_yaml(P, values: Mapping, note: str) -> str:
    """A ``# @package _global_`` config that pins the controller (and the plant config,
    ``TuneSpec.plant_config`` or else ``Family.plant_config``) and the tuned values, with the
    structure and the controller's other settings (those its loop reads) they were tuned for."""
    import yaml

    from fpjax import schemes

    s = P["structure"]
    # the controller's other settings as they were during tuning (a tuned gain is tuned for
    # them: the observer pole of tune.yaml, not the scheme's own default), those the loop reads;
    # not the model delay (controller.h, h_ratio: the scenario's), not the structure (below)
    fam, base = P["family"], dict(P.get("train_base") or {})
    unread = fam.unused(base, s, P["scheme"], set_only=False) if base else {}
    held = {k: v for k, v in base.items()
            if k.startswith("controller.") and k not in unread
            and k not in fam.table.structural and k not in ("controller.h", "controller.h_ratio")}
    nested: dict = {}
    for knob, v in {**held, **values}.items():
        group, key = knob.split(".", 1)
        d = nested.setdefault(group, {})
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = ([float(x) for x in np.ravel(v)] if np.ndim(v) else float(v))
    ctl = nested.setdefault("controller", {})
    # a scheme the CLI imported (controller._target_) has no controller config to override:
    # the tuned file names it by the same import path
    path = schemes.import_path(P["scheme"])
    if path is not None:
        nested["controller"] = ctl = {"_target_": path, **ctl}
    # The structure the values were tuned for (observer order, gain rule) travels with them.
    ctl.setdefault("r", int(s["controller.r"]))
    ctl.setdefault("gain_rule", str(s["controller.gain_rule"]))
    ctl.setdefault("disturbance", str(s["controller.disturbance"]))
    cc = P.get("controller_config") or P["scheme"]
    if path is None and cc != P["scheme"]:  # chosen by name inside another scheme's config
        nested["controller"] = ctl = {"name": P["scheme"], **ctl}
    body = yaml.dump(nested, default_flow_style=False, allow_unicode=True, sort_keys=False)
    est = str(s.get("estimator.name", "none"))  # an estimator travels with its tuned gains
    extra = f"\n  - override /estimator: {est}" if est != "none" else ""
    plant = P.get("plant_config", P["family"].plant_config)
    if plant:
        extra = f"\n  - override /plant: {plant}" + extra
    head = "" if path is not None else f"\n  - override /controller: {cc}"
    defaults = head + extra
    return (f"# @package _global_\n# {note}\n# use: fpjax-sim --config-dir <this run dir> "
            f"+tuned=<name>   (also fpjax-sweep)\n"
            + (f"defaults:{defaults}\n" if defaults else "") + f"\n{body}")


def run_tune(spec: TuneSpec, out_dir, *, names: Mapping | None = None,
             log: Callable | None = _log) -> dict:
    """Tune, evaluate before/after on the held-out set, and write the outputs into
    ``out_dir`` (see the module docstring). Returns ``{"objective": the training objective at
    the end on the step-0 scenarios, "history", "initial", "tuned", "before", "after"}`` (the
    last two: held-out summaries)."""
    import jax

    from fpjax import tune as tu
    from fpjax.batch import cancel_on_error, compile_ahead

    P = prepare(spec, names)
    st = P["settings"]
    dtype, specs = P["dtype"], P["specs"]
    log = log or (lambda msg: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prob = _problem(P)
    steps = st["steps"]
    oc = st["optimizer"]
    opt = tu.make_optimizer(oc["name"], oc["learning_rate"], oc["schedule"],
                            oc["schedule_kwargs"], oc["kwargs"], oc["clip_norm"], steps)
    tn = tu.tuner(prob, opt)
    key = jax.random.PRNGKey(st["seed"])
    base_arr = tu.base_arrays(P["train_base"], dtype)
    log(f"[tune] {P['scheme']}: {[s.knob for s in specs]} over {st['batch']} scenarios, "
        f"T={spec.T} s, dt={P['structure']['dt']} s, {st['risk']}/{st['cost']}, "
        + (f"delay lines in blocks of {blk} steps" if (blk := getattr(P["system"], "block", 0))
           else "per-step delay lines") + "; compiling...")
    initial = {s.knob: s.init for s in specs}
    # the held-out simulator: traced now, compiled on a background thread while training
    # compiles and runs
    held = _held_out_set(P, ahead=initial)
    t0 = time.perf_counter()
    data0 = tu.Data(base_arr, _nums(P, 1e300, 1.0), P["lo"], P["hi"])
    # the training step (the largest program) traced now and compiled on a background thread
    # while the loss of the initial values is traced, compiled and run here
    step = compile_ahead(tn.step.lower(tn.init(), key, data0))
    with cancel_on_error([step, *held["cache"].values()]):
        _, (_, J0, div0) = tn.loss(tn.init().z, key, data0)
        if np.all(np.asarray(div0)):  # the barrier alone: no gradient to follow
            n = P["names"]
            bound = P["train_base"]["sim.bound"]
            raise FpjaxInputError(
                f"every one of the {np.size(div0)} training scenarios of the first batch leaves "
                f"the training bound ({n['train_bound']}={bound:g}) at the initial values: the "
                f"objective would be its divergence barrier alone, with nothing to follow: "
                f"raise {n['train_bound']} (or leave it null), or start from values that keep "
                "some scenarios bounded")
        cap, tau = _scales(st, J0, div0)
        data = tu.Data(base_arr, _nums(P, cap, tau), P["lo"], P["hi"])
        t_train = time.perf_counter()  # the history's clock: the step's compile (or the rest
        tn = tn._replace(step=step.result())  # of it) is in its first entry, as before
        z, hist = tu.run(tn, data, key, steps, fresh=st["fresh"], log_every=st["log_every"],
                         t0=t_train)
    wall = time.perf_counter() - t0
    # Training objective at the end on the step-0 scenarios, comparable to hist[0] (drawn with
    # fold_in(key, 0) where every step draws fresh ones: with the bare key it was another batch)
    k0 = jax.random.fold_in(key, 0) if st["fresh"] else key
    obj_end = float(tn.loss(z, k0, data)[0])
    final = tn.values(z)
    log(f"[tune] done in {wall:.1f} s; objective on the first batch {hist['loss'][0]:.5g} -> "
        f"{obj_end:.5g}; " + ", ".join(f"{k}: {initial[k]:.5g} -> {v:.5g}"
                                       for k, v in final.items()))
    hist.update(cap=cap, tau=tau, wall_total=wall, objective_first_batch_end=obj_end,
                initial=initial, final=final)
    (out / "history.json").write_text(json.dumps(hist, indent=1))

    # Held-out Monte-Carlo set, at the evaluation step (may be finer than the training one).
    before, after = _held_out(P, [initial, final], log, held)
    alpha = st["alpha"]
    summ = (tu.summarise(before, alpha), tu.summarise(after, alpha))
    ev = P["eval"]
    outs = tuple(getattr(P["family"], "output_names", ("x",)))
    (out / "metrics_before_after.json").write_text(json.dumps(
        {"before": summ[0], "after": summ[1], "initial_values": initial, "tuned_values": final,
         "alpha": alpha, "eval": {k: ev[k] for k in ("n", "seed", "dt", "T", "chunk")},
         "objective": {"risk": st["risk"], "cost": st["cost"]},
         "metrics_of": outs[0], "outputs": list(outs)}, indent=1))
    with open(out / "metrics_before_after.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["metric", "before", "after"])
        for k in summ[0]:
            w.writerow([k, summ[0][k], summ[1][k]])
    np.savez(out / "held_out.npz", **{f"before_{k}": v for k, v in before.items()},
             **{f"after_{k}": v for k, v in after.items()})
    for line in table_lines(summ):
        log(line)
    if len(outs) > 1:  # the cost sums every output; the metric rows are the first one's
        log(f"(rms_e_tail, rms_e1_tail, iae, ise: of {outs[0]}, the first of the outputs "
            f"{', '.join(outs)}; the cost sums over all of them)")
    name = st["name"]
    (out / "tuned").mkdir(exist_ok=True)
    note = (f"fpjax-tune {P['scheme']} {st['risk']}/{st['cost']}, {steps} steps x "
            f"{st['batch']} scenarios; held-out CVaR{alpha:g} "
            f"{summ[0][f'cost_cvar{alpha:g}']:.4g} -> {summ[1][f'cost_cvar{alpha:g}']:.4g}")
    (out / "tuned" / f"{name}.yaml").write_text(tuned_yaml(P, final, note))
    log(f"[tune] tuned values: {out / 'tuned' / (name + '.yaml')}\n"
        f"[tune] next: fpjax-sim --config-dir {out} +tuned={name}")
    if st["plots"]:
        plots(out, hist, before, after, summ, st, P["scheme"])
    return dict(objective=obj_end, history=hist, initial=initial, tuned=final,
                before=summ[0], after=summ[1])


def table_lines(summ) -> list:
    """The before/after table of held-out metrics, as printed by ``fpjax-tune``."""
    lines = [f"{'held-out metric':<22}{'before':>14}{'after':>14}"]
    for k in summ[0]:
        lines.append(f"{k:<22}{summ[0][k]:>14.5g}{summ[1][k]:>14.5g}")
    return lines


def plots(out, hist, before, after, summ, st, scheme):
    """``loss_curve.png`` (objective per step) and ``before_after.png`` (held-out costs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(hist["step"], hist["loss"], lw=1.0, alpha=0.6, label="objective of the step's batch")
    if len(hist["loss"]) >= 10 and st["fresh"]:
        w = 5  # fresh batches are noisy: show a centred running mean too
        sm = np.convolve(hist["loss"], np.ones(w) / w, mode="valid")
        ax.plot(np.asarray(hist["step"][w // 2: w // 2 + sm.size]), sm, lw=1.8,
                label=f"running mean ({w})")
    ax.legend(fontsize=8)
    if np.all(np.asarray(hist["loss"], float) > 0):  # a σ term can make the objective negative
        ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(f"{st['risk']} of {st['cost']}" + (" (fresh batch)" if st["fresh"]
                                                     else " (fixed batch)"))
    ax.set_title(f"fpjax-tune: {scheme}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "loss_curve.png", dpi=120)
    plt.close(fig)

    alpha = st["alpha"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    keys = ["cost_mean", f"cost_cvar{alpha:g}", "cost_max"]
    xs = np.arange(len(keys))
    vb = np.array([summ[0][k] for k in keys], float)
    va = np.array([summ[1][k] for k in keys], float)
    fin = np.concatenate([vb, va])
    top = float(np.max(fin[np.isfinite(fin)])) if np.isfinite(fin).any() else 1.0
    # an infinite value (a diverged scenario in the set) has no bar: its label says so
    a1.bar(xs - 0.2, np.where(np.isfinite(vb), vb, np.nan), 0.4, label="default")
    a1.bar(xs + 0.2, np.where(np.isfinite(va), va, np.nan), 0.4, label="tuned")
    for x, b, a in zip(xs, vb, va):
        for dx, v in ((-0.2, b), (0.2, a)):
            a1.text(x + dx, v if np.isfinite(v) else top, f"{v:.3g}" if np.isfinite(v)
                    else "inf\n(diverged)", ha="center", va="bottom", fontsize=8)
    a1.set_yscale("log")
    a1.set_xticks(xs, ["mean", f"CVaR {alpha:g}", "max"])
    a1.set_ylabel(f"held-out {st['cost']}")
    a1.set_title(f"{summ[0]['n']} held-out scenarios (diverged: {summ[0]['n_diverged']} -> "
                 f"{summ[1]['n_diverged']})", fontsize=9)
    a1.legend()
    for lab, ev in (("default", before), ("tuned", after)):
        c = np.sort(np.asarray(ev["cost"], float))
        n = c.size
        c = c[np.isfinite(c)]  # (the curve stops short of 1 by the diverged share)
        a2.plot(c, np.arange(1, c.size + 1) / max(n, 1), label=lab)
    a2.set_xscale("log")
    a2.set_xlabel(f"held-out {st['cost']} per scenario")
    a2.set_ylabel("CDF")
    a2.grid(alpha=0.3)
    a2.legend()
    fig.tight_layout()
    fig.savefig(out / "before_after.png", dpi=120)
    plt.close(fig)
