"""One experiment: a few closed-loop runs side by side, from plain values (``fpjax-sim``'s work).

An :class:`ExperimentSpec` names a plant family (:mod:`fpjax.families`), the schemes to compare,
the base scenario's knob values and structural settings (the family's knob names), and
variants (``{"label": ..., "schemes": [...], "values": {...}, "structure": {...}}``: the listed
schemes run again with those knobs changed; a ``None`` value removes the base's value, so the
table's default or rule applies). :func:`plan_runs` expands schemes × variants the way the
family says (:attr:`fpjax.families.base.Family.experiment_variants`); :func:`prepare` checks
every run and builds its params before anything compiles; :func:`run_experiment` simulates them
(one compiled program per structure: all traced first, in order, while XLA compiles them on
background threads, :func:`fpjax.batch.compile_ahead`) and writes into ``outdir``:

- ``metrics.json``: ``{"experiment", "plant", "reference", "metric_names", "runs": [{"label",
  "controller", "description", "settings", "metrics", "wall_s"}]}`` (metric names of
  :data:`fpjax.simulate.METRIC_NAMES`; a family with several outputs gives per-output lists;
  ``wall_s``: the run's simulation, its program already compiled);
- ``trajectory.npz`` (with ``record_every``): ``t``, ``x``, ``u``, ``x_r``, ``prediction``, ...
  with a leading run axis, and ``labels``;
- ``summary.md`` and, with ``plots``, PNG figures.

What is written, and how, is the family's writer (:data:`WRITERS`, picked by the family's
``experiment_writer``): ``"tracking"`` for the LTI families (scalar, state space: the tracking,
error, disturbance, input and delay figures), ``"vehicle"`` for the UAV (per-axis metrics, the
3-D path and the per-axis tracking figures). A family with its own outputs registers a writer
here (:func:`register_writer`). Example::

    from fpjax.studies.experiment import ExperimentSpec, run_experiment
    spec = ExperimentSpec(
        family="scalar", schemes=["proposed"], T=20.0, record_every=10,
        values={"plant.a": -0.909, "plant.b": 812.7, "plant.h": 1.0, "plant.db_rel": 0.2,
                "disturbance.d": 5.0, "reference.levels": [700.0], "reference.amp": 100.0,
                "reference.omega": 0.3, "controller.p0": 1.0},
        structure={"dt": 0.01, "h_max": 2.0, "controller.r": 1},
        variants=[{"label": "p0=2", "values": {"controller.p0": 2.0}}])
    entries = run_experiment(spec, "out/sim")      # or run_experiment({...the fields...})

Errors speak in the spec's field names and the knob names; a front-end passes ``names`` to
name its own settings (``fpjax-sim``: ``compare``, ``sim.stability``, ...).
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from fpjax.validate import FpjaxInputError

# How the spec's fields are named in messages by default (a front-end passes its own).
NAMES = {f: f for f in ("family", "schemes", "values", "structure", "variants", "T",
                        "record_every", "stability", "dtype", "plots")}

STABILITY = (True, False, "auto", "full", "trajectory", "spectrum")
DTYPES = ("float64", "float32")


@dataclasses.dataclass
class ExperimentSpec:
    """One experiment (see the module docstring). ``schemes``: one scheme name or a list
    (compared side by side). ``values`` / ``structure``: the base scenario's numeric knobs and
    structural settings. ``variants``: ``[{"label", "schemes", "values", "structure"}]``.
    ``T``: the horizon [s]; ``record_every``: keep every n-th step of the trajectory (0: metrics
    only, no trajectory or figures). ``stability``: the growth rate σ per run (``"auto"``: where
    ``T`` allows for the run's delays, else said and skipped; ``True`` refuses a short ``T``;
    ``"full"``, ``"trajectory"``, ``"spectrum"`` pick the method; ``False``). ``plots``: write
    the figures. ``name``, ``notes``, ``describe`` (``{"plant.name": ..., "reference.name":
    ...}``) only label the outputs. ``carried``: knobs a front-end's preset carries for every
    scheme (:attr:`fpjax.families.base.Family.preset_knobs`), not refused where unused."""

    family: Any = "scalar"  # a registered family name, or a fpjax.families.Family
    schemes: Any = "lechappe"
    values: Mapping = dataclasses.field(default_factory=dict)
    structure: Mapping = dataclasses.field(default_factory=dict)
    variants: Sequence = ()
    T: float = 100.0
    record_every: int = 10
    stability: Any = "auto"
    dtype: str = "float64"
    plots: bool = True
    name: str | None = None
    notes: str | None = None
    describe: Mapping = dataclasses.field(default_factory=dict)
    carried: tuple = ()


def _note(msg: str) -> None:
    print(msg, file=sys.stderr)


def as_spec(settings) -> ExperimentSpec:
    """An :class:`ExperimentSpec` from itself or a plain dict of its fields."""
    if isinstance(settings, ExperimentSpec):
        return settings
    if not isinstance(settings, Mapping):
        raise FpjaxInputError(f"an experiment is an ExperimentSpec or a dict of its fields, got "
                              f"{type(settings).__name__}")
    known = {f.name for f in dataclasses.fields(ExperimentSpec)}
    extra = sorted(set(settings) - known)
    if extra:
        raise FpjaxInputError(f"unknown experiment setting(s) {extra}; known: {sorted(known)}")
    return ExperimentSpec(**settings)


# ---------------------------------------------------------------------------------------------
# Planning: schemes × variants
# ---------------------------------------------------------------------------------------------
def _family(spec: ExperimentSpec):
    from fpjax import families

    return families.get(spec.family)


def scheme_list(spec: ExperimentSpec, names: Mapping | None = None, log=_note) -> list:
    """The compared schemes. One scheme that does not run on the family is replaced by the
    family's ``default_scheme`` where it has one (said through ``log``); a list is taken as
    given (the family's checks refuse what it cannot run)."""
    n = {**NAMES, **(names or {})}
    fam = _family(spec)
    sch = spec.schemes
    if isinstance(sch, str):
        if sch not in fam.schemes and getattr(fam, "default_scheme", None):
            log(f"fpjax-sim: controller {sch} is not a {fam.name} controller; plant family "
                f"{fam.name} runs {fam.default_scheme!r} (choose {n['schemes']} from "
                f"{sorted(fam.schemes)})")
            sch = fam.default_scheme
        return [sch]
    if (not isinstance(sch, (list, tuple)) or not sch
            or not all(isinstance(s, str) for s in sch)):
        raise FpjaxInputError(f"{n['schemes']}={sch!r} must be a scheme name or a non-empty "
                              "list of them, e.g. [lechappe,du,proposed]")
    twice = sorted({s for s in sch if list(sch).count(s) > 1})
    if twice:
        raise FpjaxInputError(f"the compared schemes {list(sch)} name {twice} twice (the same "
                              f"run, two lines): give each scheme once in {n['schemes']}")
    return [str(s) for s in sch]


def _variants(spec: ExperimentSpec, n) -> list:
    var = list(spec.variants or ())
    for v in var:
        if not isinstance(v, Mapping) or not isinstance(v.get("label", None), str):
            raise FpjaxInputError(f"{n['variants']} entries need a label and overrides, e.g. "
                                  f"{{label: slow, controller: {{p0: 1}}}}; got {v!r}")
        extra = sorted(set(v) - {"label", "schemes", "values", "structure"})
        if extra:
            raise FpjaxInputError(f"variant {v['label']!r}: unknown key(s) {extra}; a variant "
                                  "sets label, schemes, values, structure")
    labels = [v["label"] for v in var]
    twice = sorted({lb for lb in labels if labels.count(lb) > 1})
    if twice:
        raise FpjaxInputError(f"{n['variants']}: label(s) {twice} used twice (their runs could "
                              "not be told apart): give each variant its own label")
    return var


def _merge(base: Mapping, over: Mapping | None) -> dict:
    out = dict(base)
    for k, v in (over or {}).items():
        if v is None:
            out.pop(k, None)
        else:
            out[k] = v
    return out


def plan_runs(spec, names: Mapping | None = None, log=_note) -> list[dict]:
    """The runs of ``spec``: each compared scheme with the variants that target it, as the
    family plans them (:attr:`~fpjax.families.base.Family.experiment_variants`):
    ``"replace"``: a variant without ``schemes`` targets the observer-based schemes, and a
    scheme some variant targets runs with its variants only; ``"extend"``: a variant without
    ``schemes`` targets every compared scheme, each of which runs first with the base
    settings. Each run: ``{"scheme", "label", "variant" (its index or None), "values",
    "structure"}`` (as given, merged; nothing completed yet)."""
    from fpjax import schemes as registry

    spec = as_spec(spec)
    n = {**NAMES, **(names or {})}
    fam = _family(spec)
    compared = scheme_list(spec, n, log)
    variants = _variants(spec, n)
    extend = getattr(fam, "experiment_variants", "replace") == "extend"
    if extend:
        targets = tuple(compared)
    else:
        targets = tuple(s for s in fam.schemes
                        if registry.get(s).uses_disturbance_predictor) if variants else ()
    runs = []

    def run(scheme, i):
        v = None if i is None else variants[i]
        return {"scheme": scheme, "variant": i,
                "label": scheme if v is None else f"{scheme} [{v['label']}]",
                "values": _merge(spec.values, None if v is None else v.get("values")),
                "structure": _merge(spec.structure, None if v is None else v.get("structure"))}

    for scheme in compared:
        mine = [i for i, v in enumerate(variants)
                if scheme in [str(s) for s in (v.get("schemes", None) or targets)]]
        if extend:
            runs.append(run(scheme, None))
            runs += [run(scheme, i) for i in mine]
        else:
            runs += [run(scheme, i) for i in mine] or [run(scheme, None)]
    ran = {r["variant"] for r in runs}
    for i, v in enumerate(variants):  # said once, never dropped in silence
        if i not in ran:
            aims = [str(s) for s in (v.get("schemes", None) or targets)]
            log(f"variant {v['label']!r} runs none of the compared schemes {list(compared)} "
                f"(it runs {aims or 'the schemes with a disturbance predictor, none of them here'}"
                "): not run (compare one of those, or add a compared scheme to its "
                "schemes)")
    return runs


# ---------------------------------------------------------------------------------------------
# Checks and params, before anything compiles
# ---------------------------------------------------------------------------------------------
def check_settings(spec, names: Mapping | None = None) -> dict:
    """The run settings of ``spec`` checked (not coerced): ``T``, ``record_every``,
    ``stability``, ``dtype``, ``plots``."""
    from fpjax.validate import positive_number, whole_number

    n = {**NAMES, **(names or {})}
    T = positive_number(spec.T)
    if T is None:
        raise FpjaxInputError(f"{n['T']} must be a finite number > 0, got {spec.T!r}: set e.g. "
                              f"{n['T']}=100")
    rec = spec.record_every
    if (isinstance(rec, bool) or whole_number(rec) is None or int(rec) < 0):
        raise FpjaxInputError(f"{n['record_every']}={rec} must be a whole number >= 0 (0 "
                              "records nothing, n keeps every n-th step)")
    st = spec.stability
    if not any(st is o or (isinstance(o, str) and st == o) for o in STABILITY):
        raise FpjaxInputError(f"{n['stability']}={st} must be true, false, auto, full, "
                              "trajectory or spectrum")
    if str(spec.dtype) not in DTYPES:
        raise FpjaxInputError(f"{n['dtype']}={spec.dtype} is not supported; use "
                              f"{n['dtype']}=float64 or {n['dtype']}=float32")
    if not isinstance(spec.plots, bool):
        raise FpjaxInputError(f"{n['plots']}={spec.plots} must be true or false")
    return {"T": T, "record_every": int(rec), "stability": st, "dtype": str(spec.dtype)}


def _ordered(table, values: Mapping) -> dict:
    """``values`` in the knob table's order (names it does not know last, for its message)."""
    known = [k.name for k in table if k.name in values]
    return {**{k: values[k] for k in known}, **{k: v for k, v in values.items()
                                               if k not in set(known)}}


def prepare(spec, names: Mapping | None = None, log=_note):
    """Check every run of ``spec`` and build its params (nothing compiles): ``(family, runs,
    settings)``; each run gains ``family`` (with the scheme's own knobs), ``structure``
    (completed), ``values`` (completed), ``params``, ``dtype`` and ``stability``."""
    import jax.numpy as jnp

    spec = as_spec(spec)
    n = {**NAMES, **(names or {})}
    st = check_settings(spec, n)
    fam = _family(spec)
    runs = plan_runs(spec, n, log)
    dtype = jnp.float64 if st["dtype"] == "float64" else jnp.float32
    for run in runs:
        scheme = run["scheme"]
        sch = fam.scheme(scheme, n["schemes"])
        rf = fam.for_scheme(sch) if sch.knobs else fam
        structure = rf.check_structure(rf.structure(run["structure"]), [scheme])
        try:
            values = rf.complete(_ordered(rf.table, run["values"]), structure)
        except KeyError as err:
            raise FpjaxInputError(str(err.args[0]) if err.args else str(err)) from None
        where = f" [in run {run['label']}]" if len(runs) > 1 else ""
        try:
            rf.check_values(values, structure)
        except FpjaxInputError as err:
            if where:
                raise FpjaxInputError(f"{err}{where}") from None
            raise
        from fpjax.validate import check_record_every

        check_record_every(st["record_every"], st["T"], structure["dt"], key=n["record_every"],
                           T_key=n["T"], dt_key="dt")
        params = rf.make_params(values, dtype)
        rf.check_params(params, structure, scheme)
        if st["stability"] == "spectrum":
            from fpjax.simulate import spectral_loop

            if not spectral_loop(rf.system(scheme, structure)):
                raise FpjaxInputError(
                    f"{n['stability']}=spectrum needs a linear time-invariant loop, but the "
                    f"loop of {scheme}{where or ''} is nonlinear or its true delay varies in "
                    f"time: use {n['stability']}=trajectory (or true: the trajectory estimate "
                    "for such loops)")
        run.update(family=rf, structure=structure, values=values, params=params,
                   dtype=jnp.dtype(dtype).name,
                   stability=_stability_for(st, structure, values, n, log))
    _check_used(runs, spec.carried)
    return fam, runs, st


def _check_used(runs, carried) -> None:
    """A setting no run reads is refused (:meth:`fpjax.families.base.Family.unused`); one some
    run of a comparison reads is not, nor one in ``carried``."""
    from fpjax.families.base import refuse_unused

    refuse_unused([r["family"].unused(r["values"], r["structure"], r["scheme"]) for r in runs],
                  {**runs[0]["structure"], **runs[0]["values"]} if runs else {}, carried)


def _stability_for(st, structure, values, n, log):
    """Whether this run measures σ: ``stability`` true or full (refuse a horizon too short for
    it; full: the twin from the start), auto (measure when the horizon allows for the run's
    delays, else say so) or false."""
    mode = st["stability"]
    if mode is False or mode == "spectrum":  # the spectrum needs no horizon
        return mode
    from fpjax.validate import check_horizon

    hs = [float(np.max(values[k])) for k in ("plant.h", "controller.h") if k in values]
    top = (max(hs) if hs else 0.0) + abs(float(np.max(values.get("plant.delay.amp", 0.0))))
    lv = values.get("plant.delay.levels", None)
    if lv is not None and np.size(lv):
        top = max(top, float(np.max(lv)))
    try:
        check_horizon(float(st["T"]), top, dt=float(structure["dt"]), key=n["T"],
                      off=f"{n['stability']}=false (or auto)")
    except FpjaxInputError as err:
        if mode != "auto":
            raise
        log(f"fpjax-sim: growth rate not measured: {str(err).split(':')[0]} "
            f"({n['stability']}=auto)")
        return False
    return mode if mode in ("full", "trajectory") else True


# ---------------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------------
def run_experiment(settings, outdir=None, *, names: Mapping | None = None, log=print,
                   note=_note) -> list[dict]:
    """Check, simulate and (with ``outdir``) write the experiment ``settings`` (an
    :class:`ExperimentSpec` or a dict of its fields); returns the ``metrics.json`` run entries.
    ``log`` gets one line per run, ``note`` the notices (a growth rate not measured)."""
    import jax

    from fpjax.batch import cancel_on_error, compile_ahead

    spec = as_spec(settings)
    fam, runs, st = prepare(spec, names, note)
    writer = get_writer(getattr(fam, "experiment_writer", "tracking"))
    rec, T = st["record_every"], st["T"]
    entries, traces = [], []
    # one program per structure (and shapes), reused across variants: every program is traced
    # here first, in order, and XLA compiles them on background threads meanwhile, so the runs
    # below wait only for what is still compiling
    programs, keys, pending = {}, [], []
    with cancel_on_error(pending):  # an error, or Ctrl-C: the compiles not started are dropped
        for run in runs:
            leaves, tree = jax.tree_util.tree_flatten(run["params"])
            key = (run["scheme"],
                   tuple(sorted((k, str(v)) for k, v in run["structure"].items())),
                   str(run["stability"]), str(tree), tuple(str(jax.typeof(x)) for x in leaves))
            keys.append(key)
            if key not in programs:
                system = run["family"].system(run["scheme"], run["structure"])
                fn = jax.jit(lambda p, system=system, rf=run["family"], s=run["stability"]:
                             rf.simulate(system, p, T, record_every=rec, stability=s))
                programs[key] = (system, compile_ahead(fn.trace(run["params"]).lower()))
                pending.append(programs[key][1])
        for run, key in zip(runs, keys):
            system, program = programs[key]
            fn = program.result()
            t0 = time.perf_counter()
            res = jax.block_until_ready(fn(run["params"]))
            wall = time.perf_counter() - t0
            entry = writer.entry(run, res, system, st)
            entry["wall_s"] = round(wall, 3)
            entries.append(entry)
            log(writer.line(entry))
            traces.append(res.trace)
    if outdir is not None:
        out = Path(outdir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(writer.header(spec, fam, entries),
                                                     indent=2))
        if rec:
            writer.trajectories(out, runs, entries, traces)
            if spec.plots:
                writer.figures(out, runs, entries, traces)
        (out / "summary.md").write_text(writer.summary(spec, fam, st, entries))
    return entries


def json_num(v):
    """A metric as metrics.json holds it: a number (None where not finite) for one value, a
    list for several; flags as booleans."""
    v = np.asarray(v)
    if v.dtype == bool:
        return bool(v) if v.ndim == 0 else v.tolist()
    out = [None if not math.isfinite(float(x)) else float(x) for x in v.ravel()]
    return out[0] if len(out) == 1 else out


def fmt(v):
    """A metric as the runner prints it (4 significant digits; lists in brackets; None as -)."""
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, list):
        return "[" + ",".join(fmt(x) for x in v) + "]"
    return f"{v:.4g}"


def _base_metrics(res) -> dict:
    from fpjax.simulate import METRIC_NAMES
    from fpjax.stability import note_names, verdict_names

    met = {name: json_num(getattr(res.metrics, name)) for name in METRIC_NAMES}
    return met, (str(verdict_names(np.asarray(res.metrics.verdict))),
                 str(note_names(np.asarray(res.metrics.growth_note))))


# ---------------------------------------------------------------------------------------------
# Writers: what an experiment of a family writes
# ---------------------------------------------------------------------------------------------
class TrackingWriter:
    """The LTI families' outputs (scalar, state space): metrics of the first output, with the
    delay estimate's metrics where an estimator or a time-varying delay runs; the trajectory of
    the loop's signals; tracking, error, disturbance, input (and delay) figures."""

    reference_label = None  # the reference's name: from ``describe``

    @staticmethod
    def _estimator(run) -> str:
        return str(run["structure"].get("estimator.name", "none"))

    @staticmethod
    def _varying(run) -> bool:
        return bool(run["structure"].get("plant.delay.varying", False))

    def entry(self, run, res, system, st) -> dict:
        from fpjax import schemes as registry
        from fpjax.simulate import ESTIMATOR_METRIC_NAMES

        met, (verdict, note) = _base_metrics(res)
        met["verdict"], met["growth_note"] = verdict, note
        est = self._estimator(run)
        if est != "none":
            met.update({name: json_num(getattr(res.metrics, name))
                        for name in ESTIMATOR_METRIC_NAMES})
        if st["record_every"] and (est != "none" or self._varying(run)):
            met.update(_delay_metrics(res.trace, run, st["T"]))
        sch = registry.get(run["scheme"])
        s = run["structure"]
        settings = {k: (v if isinstance(v, (int, float)) else list(np.ravel(v).tolist()))
                    for k, v in run["values"].items()}
        settings.update({"controller.r": int(s["controller.r"]),
                         "controller.disturbance": str(s["controller.disturbance"]),
                         "controller.gain_rule": str(s["controller.gain_rule"]),
                         "dt": float(s["dt"]), "T": float(st["T"]), "dtype": run["dtype"]})
        settings["estimator"] = est
        return {"label": run["label"], "controller": run["scheme"],
                "description": sch.description, "settings": settings, "metrics": met}

    def line(self, e) -> str:
        met = e["metrics"]
        return f"{e['label']:<34} " + "  ".join(
            f"{k}={fmt(met[k])}" for k in ("rms_e_tail", "rms_e1_tail", "diverged",
                                            "t_diverge", "growth_rate", "growth_freq",
                                            "verdict"))

    def header(self, spec, fam, entries) -> dict:
        from fpjax.simulate import METRIC_NAMES

        d = dict(spec.describe or {})
        return {"experiment": spec.name, "plant": str(d.get("plant.name", fam.name)),
                "reference": str(d.get("reference.name", "")),
                "metric_names": list(METRIC_NAMES), "runs": entries}

    def trajectories(self, outdir, runs, entries, traces) -> None:
        t = np.asarray(traces[0].t)
        arr = lambda name: np.stack([np.asarray(getattr(tr, name)) for tr in traces])  # noqa
        np.savez_compressed(
            outdir / "trajectory.npz", t=t, x=arr("x"), u=arr("u"), x_r=arr("x_r"),
            x_r_ahead=arr("x_r_ahead"), x_r_delayed=arr("x_r_delayed"), prediction=arr("X"),
            prediction_base=arr("P"), d1=arr("d1"), d1hat=arr("dhat"), h=arr("h"),
            h_hat=np.stack([_h_hat(tr, run["values"]) for tr, run in zip(traces, runs)]),
            labels=np.array([e["label"] for e in entries]))

    def figures(self, outdir, runs, entries, traces) -> None:
        from fpjax import plots
        from fpjax import schemes as registry

        t = np.asarray(traces[0].t)
        prun = []
        for run, e, tr in zip(runs, entries, traces):
            sch = registry.get(run["scheme"])
            x, xr = np.asarray(tr.x)[:, 0], np.asarray(tr.x_r)[:, 0]
            td = e["metrics"]["t_diverge"]
            prun.append({
                "title": (f"DIVERGED at t = {td:.2f} s — " if e["metrics"]["diverged"]
                          else "") + f"{e['label']}: {sch.description}",
                "x": x, "x_r": xr, "x_r_ahead": np.asarray(tr.x_r_ahead)[:, 0],
                "prediction": np.asarray(tr.X)[:, 0], "pred_name": sch.predicts,
                "preview": sch.preview, "e": x - xr,
                "e1": x - np.asarray(tr.x_r_delayed)[:, 0], "u": np.asarray(tr.u)[:, 0],
                "d1": np.asarray(tr.d1)[:, 0], "dhat": np.asarray(tr.dhat)[:, 0],
                "uses_observer": sch.uses_disturbance_predictor,
                "t_diverge": td if e["metrics"]["diverged"] else None,
                "h_model": float(run["values"].get("controller.h", run["values"]["plant.h"]))})
        plots.tracking_figure(t, prun, outdir / "tracking.png")
        plots.error_figure(t, prun, outdir / "errors.png")
        plots.disturbance_figure(t, prun, outdir / "disturbance.png", lambda r: r["h_model"])
        plots.input_figure(t, prun, outdir / "input.png")
        if any(self._varying(r) or e["settings"]["estimator"] != "none"
               for r, e in zip(runs, entries)):
            plots.delay_figure(t, [{"label": e["label"], "group": r["scheme"],
                                    "h": np.asarray(tr.h), "h_hat": _h_hat(tr, r["values"]),
                                    "e": p["e"], "t_diverge": p["t_diverge"]}
                                   for r, e, tr, p in zip(runs, entries, traces, prun)],
                               outdir / "delay.png")

    def summary(self, spec, fam, st, entries) -> str:
        d = dict(spec.describe or {})
        tail = float(entries[0]["settings"]["sim.tail_fraction"]) if entries else 1.0 / 3.0
        lines = [f"# fpjax-sim: {spec.name or 'simulation'}", "",
                 f"plant `{d.get('plant.name', fam.name)}`, reference "
                 f"`{d.get('reference.name', '')}`, dt = {_shown(spec, 'dt')} s, "
                 f"T = {spec.T} s, tail = last {tail:.3g} of the horizon", "",
                 "| run | rms_e_tail | rms_e1_tail | max_abs_e_tail | iae | diverged | t_diverge "
                 "| σ [1/s] | ω [rad/s] | verdict |",
                 "|---|---|---|---|---|---|---|---|---|---|"]
        for e in entries:
            m = e["metrics"]
            lines.append(f"| {e['label']} | " + " | ".join(fmt(m[k]) for k in (
                "rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "diverged", "t_diverge",
                "growth_rate", "growth_freq")) + f" | {m['verdict']} |")
        lines += ["", "σ: growth rate of the loop's free response seen in x (its spectral "
                  "abscissa for an LTI loop), ω its frequency; verdict from σ against its own "
                  "uncertainty (fpjax.stability)."]
        if spec.notes:
            lines += ["", str(spec.notes).strip()]
        return "\n".join(lines) + "\n"


class VehicleWriter:
    """The UAV's outputs (seed §IV-B, Fig. 6): per-output metric lists (x, y, z) with the
    control effort; the 12-state trajectory; the 3-D path, per-axis tracking and error
    figures."""

    def entry(self, run, res, system, st) -> dict:
        met, (verdict, note) = _base_metrics(res)
        met["effort"] = json_num(res.acc.effort)
        met["verdict"], met["growth_note"] = verdict, note
        s = run["structure"]
        settings = dict(run["values"])
        settings.update({"controller.r": system.r, "plant.substeps": int(s["plant.substeps"]),
                         "dt": float(s["dt"]), "T": float(st["T"]), "dtype": run["dtype"]})
        return {"label": run["label"], "controller": run["scheme"],
                "description": run["family"].scheme(run["scheme"]).describe(
                    run["family"].name),
                "settings": settings, "metrics": met}

    def line(self, e) -> str:
        met = e["metrics"]
        return (f"{e['label']:<40} rms_e_tail[x,y,z]={fmt(met['rms_e_tail'])}  "
                f"rms_e1_tail={fmt(met['rms_e1_tail'])}  diverged={met['diverged']}  "
                f"growth_rate={fmt(met['growth_rate'])}  verdict={met['verdict']}")

    def header(self, spec, fam, entries) -> dict:
        from fpjax.simulate import METRIC_NAMES

        d = dict(spec.describe or {})
        return {"experiment": spec.name, "plant": str(d.get("plant.name") or fam.name),
                "reference": "figure-eight", "metric_names": list(METRIC_NAMES),
                "output_names": list(fam.output_names), "runs": entries}

    def trajectories(self, outdir, runs, entries, traces) -> None:
        arr = lambda name: np.stack([np.asarray(getattr(tr, name)) for tr in traces])  # noqa
        np.savez_compressed(
            outdir / "trajectory.npz", t=np.asarray(traces[0].t), x=arr("x"), u=arr("u"),
            x_r=arr("x_r"), x_r_ahead=arr("x_r_ahead"), x_r_delayed=arr("x_r_delayed"),
            prediction=arr("X"), d1hat=arr("dhat"), eta_d=arr("eta_d"),
            labels=np.array([e["label"] for e in entries]),
            state_names=np.array(["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p",
                                  "q", "r"]))

    def figures(self, outdir, runs, entries, traces) -> None:
        from fpjax import plots

        t = np.asarray(traces[0].t)
        pr = []
        for e, tr in zip(entries, traces):
            m = e["metrics"]
            pr.append({"label": e["label"], "t": t, "x": np.asarray(tr.x),
                       "x_r": np.asarray(tr.x_r), "x_r_delayed": np.asarray(tr.x_r_delayed),
                       "t_diverge": m["t_diverge"] if m["diverged"] else None,
                       "rms_e_tail": m["rms_e_tail"]})
        plots.uav_path_figure(pr, outdir / "uav_path.png")
        plots.uav_tracking_figure(t, pr, outdir / "uav_tracking.png")
        plots.uav_error_figure(t, pr, outdir / "uav_errors.png")

    def summary(self, spec, fam, st, entries) -> str:
        tail = float(entries[0]["settings"]["sim.tail_fraction"]) if entries else 1.0 / 3.0
        lines = [f"# fpjax-sim: {spec.name or 'UAV simulation'}", "",
                 f"plant `uav` (seed §IV-B), dt = {_shown(spec, 'dt')} s, T = {spec.T} s, RMS "
                 f"over the last {tail:.3g} of the horizon; per axis x / y / z in m", "",
                 "| run | rms_e_tail | rms_e1_tail | max_abs_e_tail | diverged | t_diverge "
                 "| σ [1/s] | ω [rad/s] | verdict |",
                 "|---|---|---|---|---|---|---|---|---|"]
        for e in entries:
            m = e["metrics"]
            lines.append(f"| {e['label']} | " + " | ".join(
                fmt(m[k]) for k in ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "diverged",
                                     "t_diverge", "growth_rate", "growth_freq"))
                + f" | {m['verdict']} |")
        lines += ["", "σ: growth rate of the loop's free response (from the trajectory: the "
                  "UAV loop is nonlinear), ω its frequency; verdict from σ against its own "
                  "uncertainty (fpjax.stability)."]
        if spec.notes:
            lines += ["", str(spec.notes).strip()]
        return "\n".join(lines) + "\n"


def _shown(spec, key):
    """A structural setting as the user gave it (``dt = 0.01``), else its default."""
    v = dict(spec.structure or {}).get(key, None)
    if v is None:
        v = _family(spec).structure({})[key]
    return v


def _h_hat(trace, values):
    """ĥ(t) of a recorded run: the estimate, or the constant model delay."""
    hh = getattr(trace, "h_hat", ())
    if isinstance(hh, tuple):
        hm = float(np.ravel(values.get("controller.h", values["plant.h"]))[0])
        return np.full(np.shape(trace.t), hm)
    return np.asarray(hh)


def _delay_metrics(trace, run, T):
    """Delay-estimate metrics from the recorded trajectory: RMS of ĥ - h over the tail (also
    for a fixed ĥ) and the settling time to 2 % after each switching time of the profile."""
    from fpjax.estimator import settling_times

    t, h = np.asarray(trace.t), np.asarray(trace.h)
    hh = _h_hat(trace, run["values"])
    tail = t >= (1.0 - float(run["values"]["sim.tail_fraction"])) * T
    out = {"rms_hhat_tail_rec": float(np.sqrt(np.mean((hh - h)[tail] ** 2)))}
    times = np.ravel(run["values"].get("plant.delay.times", []))
    if len(times):
        st = settling_times(t, h, hh, [float(x) for x in times])
        out["settle_h_after_steps"] = [None if not math.isfinite(x) else x for x in st]
    return out


WRITERS: dict = {"tracking": TrackingWriter(), "vehicle": VehicleWriter()}


def register_writer(name: str, writer, *, replace: bool = False):
    """Make ``writer`` (an object with ``entry``, ``line``, ``header``, ``trajectories``,
    ``figures`` and ``summary``, as :class:`TrackingWriter`) available to families whose
    ``experiment_writer`` is ``name``."""
    if name in WRITERS and not replace and WRITERS[name] is not writer:
        raise ValueError(f"experiment writer {name!r} is registered already")
    WRITERS[name] = writer
    return writer


def get_writer(name: str):
    if name not in WRITERS:
        raise FpjaxInputError(f"experiment writer {name!r} is unknown; known: {sorted(WRITERS)}")
    return WRITERS[name]
