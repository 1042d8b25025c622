"""Run a planned study into its directory (chunks via :mod:`fpjax.store`), assemble its
tables, record a subsample of trajectories and write its report."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Mapping

import jax
import numpy as np

from fpjax import store as st
from fpjax.batch import Batched, cancel_on_error
from fpjax.simulate import ESTIMATOR_METRIC_NAMES, METRIC_NAMES
from fpjax.studies.sweep import axes as sw
from fpjax.studies.sweep import tables
from fpjax.studies.sweep.plan import NAMES, SweepSpec, _flag, _log, _manifest, parse_part, plan_sweep


def run_sweep(spec: SweepSpec, out_dir, *, part=None, steal: bool = True, progress: bool = True,
              log: Callable[[str], None] | None = _log, names: Mapping | None = None,
              plan: dict | None = None, files: Mapping[str, str] | None = None) -> dict:
    """Run (or resume) the study ``spec`` into ``out_dir``; returns its summary (the contents of
    ``summary.json``). ``part = (i, n)`` (or ``"i/n"``): compute part i's chunks (chunks
    ``c mod n == i``), then, with ``steal``, any chunk still missing; the call that finds every
    chunk present and verified assembles the study (a part that leaves chunks to others returns
    ``{"failure_rate": nan, "part": "i/n", ...}``). A second call on a finished directory does
    nothing; a damaged results file is rebuilt from the chunks; a directory holding another
    study (another fingerprint) is refused. ``plan``: a :func:`plan_sweep` result to reuse;
    ``files``: ``{name: text}`` written into the directory once it is this study's (a front-end's
    description of the run, e.g. the CLI's ``config.yaml``; nothing here reads them)."""
    log = log or (lambda m: None)
    n = {**NAMES, **(names or {})}
    part = parse_part(part, n["part"])
    _flag(steal, n["steal"], "false: a part computes only its own chunks")
    _flag(progress, n["progress"], "false prints no progress bar")
    p = plan if plan is not None else plan_sweep(spec, names=n, log=log)
    dsg = p["design"]
    out = Path(out_dir)
    first_chunk = min(p["chunk"], dsg.n)
    first_chunk += -first_chunk % p["devices"]  # same share per device (a resume keeps its own)
    with st.Store(out, log=log, where=f" ({n['out_dir']}=...)") as store:
        manifest = store.open(_manifest(p, first_chunk))  # refuses another sweep
        done, why = st.verify_results(out, manifest)
        if done:
            log(f"fpjax-sweep: {out} is complete (fingerprint {p['fingerprint']}): nothing to do")
            _report_if_missing(p, out, store, log)
            return json.loads((out / "summary.json").read_text())
        if manifest.get("complete"):
            log(f"fpjax-sweep: {why}: rebuilding the study from its chunks")
        for fname, text in (files or {}).items():
            if store.created or not (out / fname).exists():
                st.atomic_write_text(out / fname, text)
        return _run_and_assemble(p, out, store, part, steal, progress, log)


def _report_if_missing(p, out: Path, store, log) -> None:
    rep = p["report"]
    fmt = str(rep["format"])
    if rep["enabled"] and not (out / f"report.{fmt}").exists():
        from fpjax import report

        with store.manifest_lock():
            path = report.build_report([out], out, fmt=fmt)
        log(f"fpjax-sweep: report {path}")


def batch_fn(family, system, T, dtype, record_every=0, n_dev=1, stability=False):
    """The batched simulation over a dict of knob columns (each (S,) or (S, L)) as a
    :class:`fpjax.batch.Batched`: split over ``n_dev`` devices, at least 2 scenarios per device
    per call (so rows never depend on the chunk size or the device count). ``stability``: σ, ω
    and the verdict per row."""
    def many(c):
        P = jax.vmap(lambda ci: family.make_params(ci, dtype))(c)
        res = family.simulate_batch(system, P, T, record_every=record_every,
                                    stability=stability and not record_every)
        if record_every:
            return res.trace
        out = {m: getattr(res.metrics, m) for m in METRIC_NAMES}
        out["effort"] = res.acc.effort
        for m in ESTIMATOR_METRIC_NAMES:  # loops with an online delay estimator
            if not isinstance(getattr(res.metrics, m, ()), tuple):
                out[m] = getattr(res.metrics, m)
        return out

    return Batched(many, n_dev, min_rows=2)


def _run_and_assemble(p, out: Path, store, part, steal, progress, log) -> dict:
    dsg, cols, fam = p["design"], p["columns"], p["family"]
    manifest = st.read_manifest(out)
    chunk = int(manifest["chunk"])
    n_dev = p["devices"]
    steps = int(round(p["T"] / p["dt"]))
    log(f"fpjax-sweep: {p['scheme']}: {dsg.n} scenarios × {steps} steps in chunks of {chunk} "
        f"on {n_dev} device(s) -> {out}"
        + (f" (part {part[0]}/{part[1]})" if part[1] > 1 else ""))
    system = fam.system(p["scheme"], p["structure"], block=p["block"])
    if p["block"]:
        log(f"fpjax-sweep: delay lines in blocks of {p['block']} steps (sim.block)")
    fn = batch_fn(fam, system, p["T"], p["dtype"], n_dev=n_dev, stability=p["stability"])
    timing, ahead = {}, {}

    def compile_once(example):
        t = time.perf_counter()
        program = fn.lower(example).compile_ahead()  # XLA compiles it on a background thread
        if part[1] == 1 and _trajectory_plan(p)[0] > 0 and not (out / "traj.npz").exists():
            # meanwhile the report's recording program is traced here, then compiled in the
            # background too, while the chunks run
            ahead["trajectories"] = _trajectory_program(p, fam.system(p["scheme"],
                                                                      p["structure"]))
        compiled = program.result()
        timing["compile_s"] = time.perf_counter() - t
        log(f"fpjax-sweep: compiled in {timing['compile_s']:.1f} s"
            + (" (loaded from the compilation cache)" if program.info.get("from_cache")
               else ""))
        return compiled

    t0 = time.perf_counter()
    with cancel_on_error(ahead.values()):  # a failure or Ctrl-C: the recording's compile dropped
        n_done = store.run(fn, cols, chunk, p["fingerprint"], part=part, steal=steal,
                           progress=progress, prepare=compile_once, stats=timing)
    wall = time.perf_counter() - t0
    run_s = wall - timing.get("compile_s", 0.0)
    total = -(-dsg.n // chunk)
    here = f"{timing.get('ran_chunks', 0)} chunk(s) computed here"
    with store.manifest_lock():  # one assembler: the part that finds every chunk verified
        manifest = st.read_manifest(out)
        if st.verify_results(out, manifest)[0]:
            log(f"fpjax-sweep: part {part[0]}/{part[1]} done ({here}); the study in {out} was "
                "assembled by another part")
            return json.loads((out / "summary.json").read_text())
        raw = store.load(dsg.n, chunk, p["fingerprint"])
        if raw is None:
            left = sorted({c % part[1] for c in timing.get("missing_chunks", ())})
            log(f"fpjax-sweep: part {part[0]}/{part[1]} done ({here}; {n_done}/{total} chunks "
                f"of the sweep in {out}): the part that finishes last assembles the study"
                + (f"; chunks still missing belong to part(s) "
                   f"{', '.join(f'{i}/{part[1]}' for i in left)}" if left else ""))
            return {"failure_rate": float("nan"), "part": f"{part[0]}/{part[1]}",
                    "chunks_done": n_done, "n_chunks": total}
        summary = _assemble(p, out, raw, timing, wall, run_s, log,
                            ahead.get("trajectories"))
        manifest = store.seal(manifest)
        if p["report"]["enabled"]:
            from fpjax import report

            path = report.build_report([out], out, fmt=str(p["report"]["format"]))
            log(f"fpjax-sweep: report {path}")
    fr = summary["failure_rate"]
    split = f"; assembled from the chunks of all {part[1]} parts" if part[1] > 1 else ""
    log(f"fpjax-sweep: {p['scheme']}: {dsg.n} scenarios, failure rate {fr:.3g}, "
        f"{wall:.1f} s this run ({here}{split}); results in {out}")
    return summary



def _assemble(p, out: Path, raw: dict, timing: dict, wall: float, run_s: float, log,
              program=None) -> dict:
    """results.csv/npz, summary.json and the recorded trajectories from the chunks' rows
    (``program``: the recording program from :func:`_trajectory_program`, if compiled ahead)."""
    dsg, cols, fam, spec = p["design"], p["columns"], p["family"], p["spec"]
    steps = int(round(p["T"] / p["dt"]))
    table = {k: dsg.columns[k] for k in ("scenario", "grid", "draw")}
    for ax in dsg.axes:
        table[ax.name] = dsg.columns[ax.name]
    for k in ("plant.h", "controller.h", "plant.delay.seed"):
        if k in cols and k not in table and np.ndim(cols[k]) == 1 and np.unique(cols[k]).size > 1:
            table[k] = cols[k]  # resolved knobs that vary (ĥ from h_ratio, jitter seeds)
    metrics = tables.metric_table(fam, raw)
    table.update(metrics)
    tables.write_table(out, table)
    desc = dict(spec.describe or {})
    summary = {"controller": p["scheme"], "plant": str(desc.get("plant.name", fam.name)),
               "reference": str(desc.get("reference.name", "")),
               "fingerprint": p["fingerprint"], **tables.summarize(table, list(metrics)),
               "wall_s_this_run": round(wall, 3),
               "compile_s": round(timing.get("compile_s", 0.0), 3), "steps": steps,
               "scenario_steps": int(dsg.n) * steps}
    # (the chunks' rate; with trajectories recorded, their program compiled beside the chunks)
    if timing.get("ran_scenarios") and run_s > 0:
        summary["scenarios_this_run"] = int(timing["ran_scenarios"])
        summary["scenario_steps_per_s_this_run"] = float(
            f"{timing['ran_scenarios'] * steps / run_s:.4g}")
    st.atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    if p["report"]["trajectories"] > 0:
        # per-step delay lines: any record_every (block mode records at block multiples only)
        _trajectories(p, table, out, fam.system(p["scheme"], p["structure"]), log, program)
    return summary


def _trajectory_plan(p) -> tuple[int, int]:
    """(scenarios recorded, record_every) of the report's trajectories."""
    rep = p["report"]
    steps = int(round(p["T"] / p["dt"]))
    rec = rep["record_every"]
    return int(rep["trajectories"]), max(1, steps // 1000) if rec in (None, 0) else int(rec)


def _trajectory_program(p, system):
    """The recording program of :func:`_trajectories` (per-step delay lines, so any
    ``record_every``), lowered for its batch of recorded rows and compiled on a background
    thread (:func:`fpjax.batch.compile_ahead`): a Future of the compiled :class:`Batched`."""
    n_traj, rec = _trajectory_plan(p)
    fn = batch_fn(p["family"], system, p["T"], p["dtype"], record_every=rec)
    rows = np.zeros(n_traj, int)
    return fn.lower({k: v[rows] for k, v in p["columns"].items()}).compile_ahead()


def _trajectories(p, table, out, system, log, program=None):
    """Re-run a small subsample (the worst scenarios + a seeded random set) with recording
    (``program``: a Future of the compiled recording program, from
    :func:`_trajectory_program`)."""
    rep = p["report"]
    n_traj, rec = _trajectory_plan(p)
    metric = tables.resolve_metric(str(rep["metric"]), list(table))
    idx = tables.subsample_indices(table, metric, n_traj, int(rep["worst"]), int(p["design"].seed))
    tpath = out / "traj.npz"
    tag = sw.fingerprint([p["fingerprint"], idx.tolist(), rec])
    if tpath.exists():
        try:
            with np.load(tpath) as z:
                if "tag" in z.files and str(z["tag"]) == tag:
                    return
        except Exception:  # noqa: BLE001 - an unreadable recording is made again
            pass
    pad = np.concatenate([idx, np.full(n_traj - idx.size, idx[-1], int)]) if idx.size else idx
    if program is not None and pad.size == n_traj:
        fn = program.result()
    else:
        fn = batch_fn(p["family"], system, p["T"], p["dtype"], record_every=rec)
    tr = fn({k: v[pad] for k, v in p["columns"].items()})
    tr = jax.tree_util.tree_map(lambda a: np.asarray(a)[: idx.size], tr)
    worst = tables.worst_indices(table, metric, int(rep["worst"]))
    arrays = {"idx": idx, "worst": np.isin(idx, worst), "tag": np.asarray(tag),
              "record_every": np.asarray(rec), "metric": np.asarray(metric)}
    for f in ("t", "x", "x_r", "u", "h"):
        if hasattr(tr, f):
            arrays[f] = np.asarray(getattr(tr, f))
    if "t" in arrays:
        arrays["t"] = arrays["t"][0]
    st.atomic_savez(tpath, **arrays)
