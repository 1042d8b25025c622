"""Resumable sweeps from Python: a :class:`SweepSpec` of plain values → :func:`run_sweep`.

No Hydra here. A spec names a plant family (:mod:`fpjax.families`), a scheme, the base scenario's
knob values, the structural settings, the horizon and the axes (the spec format of
:func:`fpjax.sweep.parse_axes`, nested or flat); :func:`run_sweep` plans the study (every check
on concrete values before anything compiles), runs it in atomic, verified chunks into a
directory (:mod:`fpjax.store`: rerun an interrupted call and it resumes, rerun a finished one and
nothing happens) and assembles ``results.csv`` / ``results.npz``, ``summary.json``, ``traj.npz``
(the worst and a seeded random subsample re-run with recording) and ``report.md``::

    from fpjax.studies import SweepSpec, run_sweep

    spec = SweepSpec(family="scalar", scheme="proposed", T=20.0,
                     values={"plant.a": -0.909, "plant.b": 812.7, "plant.h": 1.0,
                             "reference.levels": [700.0]},
                     structure={"dt": 0.001, "h_max": 2.0, "controller.r": 1},
                     axes={"plant.h": ["linspace", 0.5, 1.5, 11],
                           "plant.db_rel": ["uniform", -0.3, 0.3]}, samples=50, seed=1)
    summary = run_sweep(spec, "out/h_db")

The rows depend on the spec's result settings only (never on ``chunk``, ``devices``, ``part``):
its fingerprint, recorded in ``manifest.json`` and in every chunk, guards the directory against
another study. The manifest also records what a report needs (family, scheme, structure, base
values, axis labels from the family's knob table), so :mod:`fpjax.report` reads no config.

Errors are :class:`~fpjax.validate.FpjaxInputError` naming the spec's fields (``samples``,
``chunk``, ``axes``...); a front-end passes ``names`` (field → its own key) to have them named
its way (the CLI: ``sweep.samples``, ``sweep.chunk``, ``sweep.axes``...).
"""
from __future__ import annotations

import dataclasses
import re
import sys
import time
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fpjax import families
from fpjax.knobs import whole_number as _whole
from fpjax.studies.sweep import axes as sw
from fpjax.studies.sweep import tables
from fpjax.studies.sweep.tables import resolve_metric
from fpjax.simulate import STABILITY_OPTIONS
from fpjax.validate import (FpjaxInputError, check_horizon, check_record_every, positive_number,
                            resolve_block)

# A study larger than this is refused before its columns are built (10^8 float64 rows of one
# knob already take 800 MB, and every part of a split study builds all of them): use fewer
# points, or several studies.
MAX_SCENARIOS = 10 ** 8
LARGE_STUDY = 10 ** 6  # from this size the plan says what it is doing (it takes a while)

# Spec fields that do not change a study's rows (left out of its fingerprint).
NON_RESULT_FIELDS = ("chunk", "chunk_mb", "devices", "report", "name", "notes", "describe",
                     "carried")

REPORT_DEFAULTS = {"enabled": True, "format": "md", "metric": "rms_e_tail", "trajectories": 64,
                   "worst": 6, "record_every": None, "overlay": None, "marks": [],
                   "log_color": True}

METRICS = ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "ise", "t_diverge",
           "effort", "growth_rate", "growth_freq", "growth_tol", "verdict")

# How the spec's fields are named in messages by default (a front-end passes its own).
NAMES = {f: f for f in ("axes", "samples", "seed", "chunk", "chunk_mb", "devices", "stability",
                        "block", "dtype", "T", "part", "steal", "progress", "family", "scheme")}
NAMES.update({f"report.{k}": f"report.{k}" for k in REPORT_DEFAULTS})
NAMES["out_dir"] = "out_dir"  # run_sweep's directory argument


@dataclasses.dataclass
class SweepSpec:
    """One study. ``values``: the base scenario's numeric knobs (the family's table fills the
    rest; an axis replaces its knob's base value). ``structure``: the structural settings
    (``dt``, ``h_max``, ``controller.r``, ...; the table's structural knobs). ``axes``: ``{knob:
    spec}`` (nested by dots or flat; a spec is ``[kind, *args]`` or ``{kind: [args]}``:
    ``values``, ``linspace``, ``logspace``; ``uniform``, ``normal``, ``truncnormal``,
    ``loguniform`` with ``samples`` draws per grid point, keyed by ``seed``). ``chunk``:
    scenarios per vmapped call (``"auto"``: sized so one chunk's loop states fill about
    ``chunk_mb`` MiB); ``devices``: ``"all"`` or a count. ``stability``: the growth rate σ per
    scenario (``"auto"``: where ``T`` allows). ``block``: delay lines in blocks (``"auto"``:
    the longest block every delay allows). ``report``: options of the report (see
    :data:`REPORT_DEFAULTS`). ``name``, ``notes``, ``describe`` (``{"plant.name": "dcmotor",
    "reference.name": "sine"}``) only label the report. The fingerprint hashes the resolved
    result settings (family, scheme, structure, the completed base values, ``T``, the parsed
    axes, ``samples``, ``seed``, ``stability``, ``block``, ``dtype``): the same study from any
    front-end has the same fingerprint, and so shares and resumes a directory."""

    family: Any = "scalar"  # a registered family name, or a fpjax.families.Family
    scheme: str = "proposed"
    values: Mapping = dataclasses.field(default_factory=dict)
    structure: Mapping = dataclasses.field(default_factory=dict)
    T: float = 10.0
    axes: Mapping = dataclasses.field(default_factory=dict)
    samples: int = 0
    seed: int = 0
    chunk: Any = "auto"
    chunk_mb: float = 128.0
    devices: Any = "all"
    stability: Any = "auto"
    block: Any = "auto"
    dtype: str = "float64"
    report: Mapping = dataclasses.field(default_factory=dict)
    name: str = "sweep"
    notes: str | None = None
    describe: Mapping = dataclasses.field(default_factory=dict)
    # knobs whose base value a front-end's preset carries for every scheme of a multirun (see
    # fpjax.families.base.Family.preset_knobs): not refused where the scheme never reads them
    carried: tuple = ()


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------
# Validation of the spec's own settings
# ------------------------------------------------------------------------------------------


def _flag(value, key: str, fix: str) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise FpjaxInputError(f"{key}={value!r} must be true or false: {fix}")


def check_settings(spec: SweepSpec, names: Mapping | None = None) -> dict:
    """The spec's sweep and report settings, checked and normalised (``samples``, ``seed``,
    ``chunk``, ``chunk_mb``, ``stability``, ``block``, ``dtype``, ``T`` and the report
    options); messages name each setting as ``names`` does."""
    n = {**NAMES, **(names or {})}
    out = {}
    s = _whole(spec.samples if spec.samples is not None else 0)
    if s is None or s < 0:
        raise FpjaxInputError(f"{n['samples']}={spec.samples!r} must be a whole number >= 0 "
                              f"(Monte-Carlo draws per grid point; 0 for a pure grid): set e.g. "
                              f"{n['samples']}=100")
    out["samples"] = s
    seed = _whole(spec.seed if spec.seed is not None else 0)
    if seed is None or not 0 <= seed < 2 ** 32:
        raise FpjaxInputError(f"{n['seed']}={spec.seed!r} must be a whole number in 0 .. "
                              f"2^32 - 1 (it keys the Monte-Carlo draws): set e.g. {n['seed']}=0")
    out["seed"] = seed
    chunk = spec.chunk
    if str(chunk) != "auto":
        c = _whole(chunk)
        if c is None or c < 1:
            raise FpjaxInputError(f"{n['chunk']}={chunk!r} must be a whole number >= 1 (scenarios "
                                  f"per vmapped call) or auto: set e.g. {n['chunk']}=256 or "
                                  f"{n['chunk']}=auto")
        chunk = c
    out["chunk"] = chunk
    mb = positive_number(spec.chunk_mb)
    if mb is None:
        raise FpjaxInputError(f"{n['chunk_mb']}={spec.chunk_mb!r} must be a number > 0 (MiB of "
                              f"loop state per chunk with {n['chunk']}=auto): set e.g. "
                              f"{n['chunk_mb']}=128")
    out["chunk_mb"] = mb
    if not any(spec.stability is o or (isinstance(o, str) and spec.stability == o)
               for o in STABILITY_OPTIONS):
        raise FpjaxInputError(f"{n['stability']}={spec.stability!r} must be true, false, auto, "
                              "full, trajectory or spectrum")
    out["stability"] = spec.stability
    block = spec.block
    if str(block) != "auto":
        b = _whole(block)
        if b is None or b < 0:
            raise FpjaxInputError(f"{n['block']}={block!r} must be auto or a whole number >= 0")
        block = b
    out["block"] = block
    if str(spec.dtype) not in ("float64", "float32"):
        raise FpjaxInputError(f"{n['dtype']}={spec.dtype} is not supported; use "
                              f"{n['dtype']}=float64 or {n['dtype']}=float32")
    out["dtype"] = str(spec.dtype)
    T = positive_number(spec.T)
    if T is None:
        raise FpjaxInputError(f"{n['T']} must be a finite number > 0, got {spec.T!r}: set e.g. "
                              f"{n['T']}=100")
    out["T"] = T
    rep = {**REPORT_DEFAULTS, **dict(spec.report or {})}
    unknown = sorted(set(rep) - set(REPORT_DEFAULTS))
    if unknown:
        raise FpjaxInputError(f"unknown report option(s) {unknown}; known: "
                              f"{list(REPORT_DEFAULTS)}")
    rep["enabled"] = _flag(rep["enabled"], n["report.enabled"],
                           f"{n['report.enabled']}=false writes no report")
    rep["log_color"] = _flag(rep["log_color"], n["report.log_color"], "true: a log colour scale")
    if str(rep["format"]) not in ("md", "html"):
        raise FpjaxInputError(f"{n['report.format']}={rep['format']} must be md or html")
    for key, lo, what in (("trajectories", 0, "scenarios re-run with recording; 0: none"),
                          ("worst", 0, "worst-case scenarios listed")):
        v = _whole(rep[key] if rep[key] is not None else 0)
        if v is None or v < lo:
            raise FpjaxInputError(f"{n['report.' + key]}={rep[key]!r} must be a whole number "
                                  f">= {lo} ({what})")
        rep[key] = v
    if rep["record_every"] not in (None, 0):
        v = _whole(rep["record_every"])
        if v is None or v < 1:
            raise FpjaxInputError(f"{n['report.record_every']}={rep['record_every']!r} must be a "
                                  "whole number >= 1 (keep every n-th step of the recorded "
                                  "trajectories) or null (about 1000 samples over T)")
        rep["record_every"] = v
    if rep["overlay"] not in (None, False, "small_gain", "delay_margin"):
        raise FpjaxInputError(f"{n['report.overlay']}={rep['overlay']} must be small_gain, "
                              "delay_margin or null")
    out["report"] = rep
    return out


def parse_part(value, key: str = "part") -> tuple[int, int]:
    """``part``: None (the whole sweep, part 0 of 1), ``(i, n)`` or ``"i/n"`` with 0 <= i < n."""
    if value is None or str(value).strip() in ("", "None", "null"):
        return 0, 1
    if isinstance(value, (tuple, list)) and len(value) == 2:
        value = f"{value[0]}/{value[1]}"
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(value))
    if not m or not int(m.group(1)) < int(m.group(2)):
        raise FpjaxInputError(f"{key}={value} must be i/n with 0 <= i < n (part i of n "
                              f"parts: {key}=0/4 ... {key}=3/4), or null for the whole sweep")
    return int(m.group(1)), int(m.group(2))


def _devices(want, key: str) -> int:
    n = jax.local_device_count()
    if str(want) in ("all", "auto", "None"):
        return n
    k = _whole(want)
    if k is None or not 1 <= k <= n:
        raise FpjaxInputError(f"{key}={want}: give all or 1..{n} (this process sees {n} "
                              "device(s); on a CPU fpjax-sweep makes one per core)")
    return k


# ------------------------------------------------------------------------------------------
# Plan: everything a sweep needs, validated on concrete values before anything compiles
# ------------------------------------------------------------------------------------------


def varying_delay_knobs(family) -> tuple:
    """The numeric knobs that exist only in a loop built with a time-varying delay (an axis on
    one of them switches the delay profile on), from the family's table."""
    return tuple(k.name for k in family.table if k.group == "delay" and k.kind == "float")


def _n_scenarios(axes, samples: int) -> int:
    n = 1
    for a in axes:
        if a.is_grid:
            n *= len(a.values)
    return n * max(samples, 1)


def plan_sweep(spec: SweepSpec, *, names: Mapping | None = None, log=_log) -> dict:
    """Validate ``spec`` and lay out its scenarios (no compile of the loop): the family, the
    design, the per-scenario knob columns, the chunk size, devices, block mode, whether the
    growth rate is measured, and the fingerprint."""
    log = log or (lambda m: None)
    n = {**NAMES, **(names or {})}
    st = check_settings(spec, n)
    from fpjax import schemes

    scheme = schemes.get(spec.scheme, n.get("scheme", "scheme")).name
    fam = families.get(spec.family).bind(spec.values).for_scheme(scheme)
    tree = spec.axes or {}
    if not isinstance(tree, Mapping):
        raise FpjaxInputError(f"{n['axes']} must be a mapping of setting paths to specs, got "
                              f"{tree!r}")
    structure = dict(spec.structure or {})
    ax_names = [a for a, _ in sw.flatten_specs(tree)]
    if any(a in varying_delay_knobs(fam) for a in ax_names) and not structure.get(
            "plant.delay.varying", False):
        if "plant.delay.varying" not in fam.table:
            raise FpjaxInputError(f"axes {ax_names} vary the delay in time, but plant family "
                                  f"{fam.name} has no time-varying delay")
        structure["plant.delay.varying"] = True  # a delay-profile axis needs the varying loop
        log("fpjax-sweep: a plant.delay.* axis is present: plant.delay.varying=true")
    structure = fam.check_structure(structure, [scheme])
    dt = float(structure["dt"])
    if st["T"] < dt:
        raise FpjaxInputError(f"{n['T']}={st['T']:g} is shorter than one step dt={dt:g}: raise "
                              f"{n['T']}")
    if st["T"] / dt > 2 ** 31 - 1:
        raise FpjaxInputError(f"{n['T']}={st['T']:g} at dt={dt:g} is {st['T'] / dt:.3g} steps, "
                              f"more than a run can count (2^31 - 1): shorten {n['T']} or "
                              "raise dt")
    for a in ax_names:  # a derived axis sets its knob from another: a value given for it
        tgt = sw.DERIVED.get(a, ("",))[0]  # would be replaced in silence
        if tgt and tgt in (spec.values or {}):
            src = sw.DERIVED[a][1]
            raise FpjaxInputError(
                f"{tgt}={spec.values[tgt]} is replaced by the axis {a} of {n['axes']} ({tgt} "
                f"= ratio × {src} in each scenario): leave {tgt} unset, or sweep {tgt} itself "
                "instead of the ratio")
    try:
        base = fam.complete(dict(spec.values or {}), structure)
    except KeyError as err:
        raise FpjaxInputError(str(err).strip('"')) from None
    try:  # a base value an axis replaces is never run: its axis is checked first (below)
        fam.check_values(base, structure)
        deferred = None
    except FpjaxInputError as err:
        targets = {sw.DERIVED.get(a, (a,))[0] for a in ax_names}
        if not any(re.search(rf"(^|\W){re.escape(k)}\b", str(err)) for k in targets):
            raise  # about a value no axis replaces
        deferred = err
    vec = {k: int(np.size(v)) for k, v in base.items()
           if np.ndim(v) == 1 or isinstance(v, (list, tuple))}
    axes = sw.parse_axes(tree, fam.table.numeric, vec, structural=fam.table.structural)
    total = _n_scenarios(axes, st["samples"])
    if total > MAX_SCENARIOS:
        raise FpjaxInputError(
            f"the sweep has {total:.3g} scenarios, more than one study may hold "
            f"({MAX_SCENARIOS:.0e}): use fewer grid points or fewer {n['samples']}, or split "
            f"the axis ranges into several studies, each under {MAX_SCENARIOS:.0e} scenarios in "
            f"its own directory ({n['part']} only shares one study's chunks among processes)")
    if total >= LARGE_STUDY:
        log(f"fpjax-sweep: {total:,} scenarios: laying out and checking their settings "
            "before anything runs (large studies take a while here; progress follows per "
            "chunk)")
    varying = bool(structure.get("plant.delay.varying", False))
    if st["samples"] > 0 and all(a.is_grid for a in axes) and not varying:
        # (with a time-varying delay each draw has its own jitter and walk)
        raise FpjaxInputError(
            f"{n['samples']}={st['samples']} draws nothing: no axis is a distribution "
            f"({', '.join(sw.MC_KINDS)}), so the {st['samples']} draws of each grid point "
            f"would be the same scenario: set {n['samples']}=0, or make an axis a distribution")
    dsg = sw.design(axes, st["samples"], st["seed"], key=n["samples"])
    follow = {}
    if ("controller.h" in fam.table and "controller.h" not in base
            and fam.table["controller.h"].default is None):
        follow["controller.h"] = "plant.h"  # ĥ = h per scenario: it follows a swept h
    cols = sw.knob_columns(dsg, base, follow=follow, vector_knobs=tuple(vec),
                           jitter_seed=varying)
    for ax in axes:
        if not np.all(np.isfinite(dsg.columns[ax.name])):
            raise FpjaxInputError(f"{n['axes']}: axis {ax.name} produced non-finite values")
    # swept (and drawn) values get the checks a set value gets: the knob table's type and
    # range of every swept knob's column, named by its axis (the delays: check_delays below)
    # (the axes the user's values come from first, then the derived ones, whose values are
    # made of theirs: a negative h is named by the plant.h axis, not by ĥ = ratio · h)
    for ax in sorted(axes, key=lambda a: a.name in sw.DERIVED):
        where = f" (from sweep axis {ax.name}, in {n['axes']})"
        if ax.name in sw.DERIVED:  # a derived axis: the knob it sets
            tgt, column = sw.DERIVED[ax.name][0], cols[sw.DERIVED[ax.name][0]]
        else:
            tgt = next((k for k in vec if ax.name.startswith(k + ".")), ax.name)
            column = dsg.columns[ax.name]  # the values as drawn
        # the fix is the axis's values, not one set value
        fam.table.check({tgt: column}, where=where, fix=f"change the values of axis {ax.name}")
    swept = {sw.DERIVED.get(ax.name, (ax.name,))[0] for ax in axes}
    if deferred is not None:
        cap = fam.capacity(structure)
        sw.check_delays(dsg, cols, dt=dt, capacity=cap)  # a swept delay: named by its axis
        # the base with each swept knob at one of its (checked) values: what still fails is
        # a value no axis replaces
        fam.check_values({**base, **{k: np.asarray(cols[k])[0] for k in swept
                                     if k in cols and k in base}}, structure)
    # a knob no axis sets is checked (and named in a refusal) by its one value, not its column
    fam.check_used({k: base[k] if k in base and k not in swept else v for k, v in cols.items()},
                   structure, [scheme], where=f" (in {n['axes']} or the base values)",
                   carried=tuple(k for k in spec.carried if k not in swept))
    cap = fam.capacity(structure)
    sw.check_delays(dsg, cols, dt=dt, capacity=cap)
    dtype = {"float64": jnp.float64, "float32": jnp.float32}[st["dtype"]]
    # the whole batch built before the loop compiles, and checked like one scenario
    params = fam.batch_params(cols, dtype)
    blocks = fam.block_lines
    block = resolve_block(
        st["block"], {k: cols[k] for k in ("plant.h", "controller.h") if k in cols}, dt=dt,
        varying=bool(structure.get("plant.delay.varying", False)),
        estimator=str(structure.get("estimator.name", "none")) != "none",
        key=n["block"]) if blocks else 0
    try:
        fam.check_params(params, structure, scheme, batched=True)
    except FpjaxInputError as err:  # the params' own checks (e.g. an estimator's gains): a
        hit = [a.name for a in axes  # value that came from an axis is named by it
               if re.search(rf"(^|\W){re.escape(sw.DERIVED.get(a.name, (a.name,))[0])}\b",
                            str(err))]
        if not hit:
            raise
        raise FpjaxInputError(f"{err} (from sweep axis {hit[0]}, in {n['axes']}: change the "
                              "values of that axis)") from None
    rep = st["report"]
    outs = tuple(fam.output_names)
    metric_cols = [m for m in METRICS if m in ("t_diverge", "effort", "growth_rate",
                                               "growth_freq", "growth_tol", "verdict")] + [
        f"{m}.{o}" if len(outs) > 1 else m for m in METRICS[:5] for o in outs]
    metric = str(rep["metric"])
    if metric in tables.CATEGORICAL:
        raise FpjaxInputError(tables.categorical_message(metric, n["report.metric"]))
    if resolve_metric(metric, metric_cols) is None and metric != "effort":
        raise FpjaxInputError(f"{n['report.metric']}={metric} is not a metric; choose one of "
                              f"{list(dict.fromkeys(METRICS + tuple(metric_cols)))}")
    T = st["T"]
    if rep["record_every"]:  # the recorded trajectories (per-step delay lines)
        check_record_every(rep["record_every"], T, dt, key=n["report.record_every"], T_key=n["T"])
    stability = st["stability"]
    if stability and stability != "spectrum":  # (the spectrum needs no horizon)
        # the delays: swept (a column) or set once (the base scenario)
        hs = [np.asarray(cols[k] if k in cols else base[k], float)
              for k in ("plant.h", "controller.h") if k in cols or k in base]
        top = float(max(np.max(h) for h in hs)) if hs else 0.0
        if "plant.delay.amp" in cols:
            top += float(np.max(np.abs(cols["plant.delay.amp"])))
        lv = cols.get("plant.delay.levels", None)
        if lv is not None and np.size(lv):
            top = max(top, float(np.max(lv)))
        try:
            check_horizon(T, top, dt=dt, key=n["T"], off=f"{n['stability']}=false (or auto)")
            stability = stability if stability in ("full", "trajectory") else True
        except FpjaxInputError as err:
            if stability != "auto":
                raise
            log(f"fpjax-sweep: growth rate not measured: {str(err).split(':')[0]} "
                f"({n['stability']}=auto)")
            stability = False
    chunk = st["chunk"]
    if chunk == "auto":
        chunk = auto_chunk(fam, structure, scheme, cols, dtype, st["chunk_mb"])
    parsed = [[a.name, a.kind, list(a.args)] for a in axes]
    # the one fingerprint of a study: its result settings, resolved (a CLI sweep and the same
    # spec from Python share a directory and resume each other)
    ident = {"family": fam.name, "scheme": scheme, "structure": structure,
             "values": {k: _plain(v, fam.table.get(k)) for k, v in base.items()},
             "T": T, "axes": parsed, "samples": dsg.samples, "seed": dsg.seed,
             "stability": st["stability"], "block": st["block"], "dtype": st["dtype"]}
    return {"family": fam, "scheme": scheme, "design": dsg, "columns": cols, "T": T, "dt": dt,
            "dtype": dtype, "dtype_name": st["dtype"], "chunk": int(chunk),
            "devices": _devices(spec.devices, n["devices"]), "block": block,
            "stability": stability, "structure": structure, "base": base, "report": rep,
            "fingerprint": sw.fingerprint(ident), "spec": spec}


def auto_chunk(family, structure, scheme, cols, dtype, budget_mb: float) -> int:
    """Scenarios per chunk such that the loop states of one chunk (ring buffers mostly) fill
    about ``budget_mb`` (cache-sized batches keep the working set of a step in cache). Sized
    from the abstract state of one scenario (no compile); between 32 and 2048, and 256 if the
    state cannot be sized."""
    try:
        system = family.system(scheme, structure)
        one = {k: v[0] for k, v in cols.items()}
        shapes = jax.eval_shape(lambda c: system.init(system.discretise(
            family.make_params(c, dtype))), one)
        per = sum(int(np.prod(x.shape)) * x.dtype.itemsize
                  for x in jax.tree_util.tree_leaves(shapes))
    except Exception:  # noqa: BLE001 - a loop without discretise/init: a safe default
        return 256
    # the scan holds the state about three times (carry in, carry out, temporaries)
    n = int(budget_mb * 2 ** 20 / max(3 * per, 1))
    return int(min(2048, max(32, 1 << max(n, 1).bit_length() - 1)))


def _plain(v, knob=None):
    """A knob value as its knob's type, in JSON's terms (vectors as lists of floats, numbers as
    Python floats or ints), so equal values hash equally whichever front-end gave them (``1``
    from a YAML file and ``1.0`` from Python are one value of a float knob)."""
    kind = getattr(knob, "kind", None)
    if isinstance(v, (tuple, list, np.ndarray)) and np.ndim(v) >= 1:
        return [float(x) for x in np.ravel(np.asarray(v, float))]
    if kind in ("int", "seed") or isinstance(v, (np.integer,)) and kind is None:
        return int(v)
    if kind == "float" or isinstance(v, (float, np.floating)):
        return float(v)
    return v


def _manifest(p: dict, first_chunk: int) -> dict:
    """``manifest.json``: the run's identity and layout, and what a report needs."""
    fam, dsg, spec = p["family"], p["design"], p["spec"]
    labels = {a.name: sw.DERIVED_LABELS.get(a.name) or fam.table.label(a.name)
              for a in dsg.axes}
    labels.update({k: fam.table.label(k) for k in ("plant.h", "controller.h")
                   if k in fam.table})
    plain = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731
    return {"fingerprint": p["fingerprint"], "n_scenarios": dsg.n, "chunk": first_chunk,
            "controller": p["scheme"], "plant_kind": fam.name,
            "axes": [{"name": a.name, "kind": a.kind, "args": list(a.args)} for a in dsg.axes],
            "grid_shape": list(dsg.grid_shape), "samples": dsg.samples, "seed": dsg.seed,
            "T": p["T"], "dt": p["dt"], "complete": False, "created": time.time(),
            "study": {"family": fam.name, "scheme": p["scheme"], "name": str(spec.name),
                      "notes": spec.notes, "dtype": p["dtype_name"],
                      "structure": {k: plain(v) for k, v in p["structure"].items()},
                      "base": {k: plain(v) for k, v in p["base"].items()},
                      "describe": dict(spec.describe or {}), "labels": labels,
                      "report": p["report"]}}
