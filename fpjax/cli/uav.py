"""The UAV plant kind (``plant=uav``) for the CLIs, and ``fpjax-sim``'s UAV experiment (Fig. 6).

Config (``configs/plant/uav.yaml``): every number of the vehicle, its disturbances, its reference
and its position/attitude gains lives under ``plant.*`` (knob names = config keys, e.g.
``plant.h``, ``plant.mass_rel``, ``plant.disturbance.scale``, ``plant.reference.x_amp``,
``plant.control.k2p``); the model delay and observer pole share the scalar plants' keys
``controller.h`` (``${plant.h}`` by default, so ĥ follows a swept h) and ``controller.p0``, and
the structural ``controller.r`` / ``controller.gain_rule`` apply to ``proposed``. Controllers:
``proposed`` (19) and ``sanz2017`` (the [7] baseline, r = 0, current references).

``run_uav_experiment(cfg, outdir)`` validates every run before compiling, simulates them, and
writes ``metrics.json`` (per-axis lists in x, y, z order), ``trajectory.npz`` (``t``, ``x``,
``u``, ``x_r``, ``prediction``, ... with a leading run axis, and ``labels``), ``summary.md``
and the Fig. 6 equivalents ``uav_path.png`` (3-D path) and ``uav_tracking.png`` (x, y, z vs
reference), plus ``uav_errors.png``.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from omegaconf import DictConfig, OmegaConf

from fpjax import uav
from fpjax.cli.common import (carried_presets, check_used, disturbance_of, dtype_of, fmt, json_num, plant_kind,
                              to_plain)
from fpjax.validate import FpjaxInputError


UAV = plant_kind("uav")


# ---------------------------------------------------------------------------------------------
# fpjax-sim plant=uav
# ---------------------------------------------------------------------------------------------
def plan_runs(cfg: DictConfig, log=print) -> list[dict]:
    """``compare`` (or ``controller.name``) × ``variants`` (``{label, schemes, plant,
    controller}`` overrides, applied to the listed schemes, default all)."""
    from fpjax.cli.common import check_run

    check_run(cfg)
    if cfg.get("compare"):
        schemes = [str(s) for s in cfg.compare]
    else:
        name = str(cfg.controller.name) if cfg.get("controller") is not None else "proposed"
        if name not in UAV.family.schemes:
            log(f"fpjax-sim: controller {name} is a scalar-plant controller; plant=uav runs "
                f"'proposed' (choose controller.name= or compare= from "
                f"{sorted(UAV.family.schemes)})")
            name = "proposed"
        schemes = [name]
    UAV.check(cfg, schemes)
    variants = list(cfg.variants) if cfg.get("variants") else []
    runs = []
    for scheme in schemes:
        runs.append({"scheme": scheme, "label": scheme, "cfg": cfg})
        for v in variants:
            if not isinstance(v, (dict, DictConfig)) or "label" not in v:
                raise FpjaxInputError(f"variants entries need a label and overrides, got {v!r}")
            if scheme not in [str(s) for s in (v.get("schemes", None) or schemes)]:
                continue
            over = {}
            for key in ("plant", "controller"):
                if v.get(key):
                    over[key] = to_plain(v[key])
            run_cfg = OmegaConf.merge(cfg, over)
            runs.append({"scheme": scheme, "label": f"{scheme} [{v.label}]", "cfg": run_cfg})
    return runs


def prepare(cfg: DictConfig, log=print) -> list[dict]:
    """The planned runs, every one checked (and its params built) before anything compiles."""
    runs = plan_runs(cfg, log)
    dtype = dtype_of(cfg)
    for run in runs:
        rc = run["cfg"]
        UAV.check(rc, [run["scheme"]])
        try:
            values = UAV.complete(UAV.values(rc), rc)
        except KeyError as err:
            raise FpjaxInputError(str(err).strip('"')) from None
        UAV.check_values(values, rc)
        params = UAV.make_params(values, dtype)
        UAV.family.check_params(params, UAV.structure(rc), run["scheme"])
        run.update(values=values, params=params)
    check_used(UAV, runs, carried_presets(UAV.family))
    return runs


def run_uav_experiment(cfg: DictConfig, outdir, log=None) -> list[dict]:
    """Validate, simulate and write the UAV study's outputs into ``outdir``; returns the
    ``metrics.json`` run entries (metrics as per-axis lists, x, y, z)."""
    import jax

    from fpjax.simulate import METRIC_NAMES, simulate

    log = log or (lambda *a, **k: print(*a, **{"file": sys.stderr, **k}))
    outdir = Path(outdir)
    runs = prepare(cfg, log)
    dtype = dtype_of(cfg)
    rec = int(cfg.get("record_every", 0) or 0)
    T = float(cfg.T)
    entries, traces = [], []
    compiled = {}  # runs that share a structure (variants of one scheme) share one program
    for run in runs:
        rc = run["cfg"]
        key = (run["scheme"], int(rc.controller.get("r", 2)), str(rc.controller.get(
            "gain_rule", "binomial")), int(rc.plant.get("substeps", 1)),
            disturbance_of(rc.controller))
        if key not in compiled:
            system = UAV.system(rc, run["scheme"])
            compiled[key] = (system, jax.jit(
                lambda p, system=system: simulate(system, p, T, record_every=rec)))
        system, fn = compiled[key]
        t0 = time.perf_counter()
        res = jax.block_until_ready(fn(run["params"]))
        wall = time.perf_counter() - t0
        met = {name: json_num(getattr(res.metrics, name)) for name in METRIC_NAMES}
        met["effort"] = json_num(res.acc.effort)
        from fpjax.stability import note_names, verdict_names

        met["verdict"] = str(verdict_names(np.asarray(res.metrics.verdict)))
        met["growth_note"] = str(note_names(np.asarray(res.metrics.growth_note)))
        settings = dict(run["values"])
        settings.update({"controller.r": system.r,
                         "plant.substeps": int(rc.plant.get("substeps", 1)),
                         "dt": float(cfg.dt), "T": T, "dtype": jnp.dtype(dtype).name})
        entries.append({"label": run["label"], "controller": run["scheme"],
                        "description": UAV.family.scheme(run["scheme"]).describe("uav"),
                        "settings": settings, "metrics": met, "wall_s": round(wall, 3)})
        log(f"{run['label']:<40} rms_e_tail[x,y,z]={fmt(met['rms_e_tail'])}  "
            f"rms_e1_tail={fmt(met['rms_e1_tail'])}  diverged={met['diverged']}")
        traces.append(res.trace)
    out = {"experiment": cfg.get("name", None), "plant": str(cfg.plant.get("name", "uav")),
           "reference": "figure-eight", "metric_names": list(METRIC_NAMES),
           "output_names": list(uav.OUTPUT_NAMES), "runs": entries}
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "metrics.json").write_text(json.dumps(out, indent=2))
    if rec:
        _write_trajectories(outdir, entries, traces)
        if cfg.get("plots", True):
            _figures(outdir, entries, traces)
    _write_summary(outdir, cfg, entries)
    return entries


def _write_trajectories(outdir, entries, traces):
    arr = lambda name: np.stack([np.asarray(getattr(tr, name)) for tr in traces])  # noqa: E731
    np.savez_compressed(
        outdir / "trajectory.npz", t=np.asarray(traces[0].t), x=arr("x"), u=arr("u"),
        x_r=arr("x_r"), x_r_ahead=arr("x_r_ahead"), x_r_delayed=arr("x_r_delayed"),
        prediction=arr("X"), d1hat=arr("dhat"), eta_d=arr("eta_d"),
        labels=np.array([e["label"] for e in entries]),
        state_names=np.array(["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q",
                              "r"]))


def _figures(outdir, entries, traces):
    """The Fig. 6 equivalents, drawn by :mod:`fpjax.plots` from the recorded arrays."""
    from fpjax import plots

    t = np.asarray(traces[0].t)
    runs = []
    for e, tr in zip(entries, traces):
        m = e["metrics"]
        runs.append({"label": e["label"], "t": t, "x": np.asarray(tr.x),
                     "x_r": np.asarray(tr.x_r), "x_r_delayed": np.asarray(tr.x_r_delayed),
                     "t_diverge": m["t_diverge"] if m["diverged"] else None,
                     "rms_e_tail": m["rms_e_tail"]})
    plots.uav_path_figure(runs, outdir / "uav_path.png")
    plots.uav_tracking_figure(t, runs, outdir / "uav_tracking.png")
    plots.uav_error_figure(t, runs, outdir / "uav_errors.png")


def _write_summary(outdir, cfg, entries):
    lines = [f"# fpjax-sim: {cfg.get('name') or 'UAV simulation'}", "",
             f"plant `uav` (seed §IV-B), dt = {cfg.dt} s, T = {cfg.T} s, RMS over the last "
             f"{float(cfg.sim.tail_fraction):.3g} of the horizon; per axis x / y / z in m", "",
             "| run | rms_e_tail | rms_e1_tail | max_abs_e_tail | diverged | t_diverge |",
             "|---|---|---|---|---|---|"]
    for e in entries:
        m = e["metrics"]
        lines.append(f"| {e['label']} | " + " | ".join(
            fmt(m[k]) for k in ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "diverged",
                                 "t_diverge")) + " |")
    if cfg.get("notes"):
        lines += ["", str(cfg.notes).strip()]
    (outdir / "summary.md").write_text("\n".join(lines) + "\n")
