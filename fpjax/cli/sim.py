"""``fpjax-sim``: one simulation, or several controllers side by side, from the Hydra CLI.

Writes into Hydra's run directory: ``metrics.json`` (one entry per controller run, with the
metric names of :data:`fpjax.simulate.METRIC_NAMES`), ``trajectory.npz`` (``t``, ``x``, ``u``,
``x_r``, ``prediction``, ... with a leading run axis, and ``labels``), PNG figures and
``summary.md``. Examples::

    fpjax-sim                                   # [4] on the sine, Table II
    fpjax-sim controller=proposed controller.r=1 controller.p0=2 reference=steps
    fpjax-sim plant.h=1.2 controller.h=1.0 T=60 dt=0.002
    fpjax-sim experiment=paper_dcmotor_sine     # the seed's Figs. 2-5 study
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from fpjax import schemes as scheme_registry
from fpjax.cli.cache import use_cache_setting
from fpjax.cli.common import (disturbance_of, fail, fmt, json_num, plant_kind, quiet_logs,
                              scheme_of, to_plain)
from fpjax.cli.uav import run_uav_experiment
from fpjax.cli.paths import config_dir
from fpjax.stability import note_names, verdict_names
from fpjax.validate import FpjaxInputError



def observer_schemes(kind) -> tuple:
    """The family's schemes that use a disturbance predictor (variants' default targets)."""
    return tuple(n for n in kind.schemes
                 if scheme_registry.get(n).uses_disturbance_predictor)


def plan_runs(cfg: DictConfig) -> list[dict]:
    """The runs an invocation asks for: ``compare`` (or the one ``controller``) × ``variants``.

    A variant ``{label, schemes: [...], controller: {...}, plant: {...}, estimator: {...}}``
    re-runs the listed schemes (default: the observer-based ones) with those overrides (an
    ``estimator`` entry replaces the estimator group: ``{name: timestamp, lag: 0.1}``);
    schemes no variant names run once with the base settings.
    """
    schemes = list(cfg.compare) if cfg.get("compare") else [scheme_of(cfg)]
    variants = list(cfg.variants) if cfg.get("variants") else []
    runs = []
    targets = observer_schemes(plant_kind(cfg)) if variants else ()
    for scheme in schemes:
        mine = [v for v in variants
                if scheme in list(v.get("schemes", None) or targets)]
        for v in mine or [None]:
            over = {"controller": {"name": scheme}}
            if cfg.controller.get("_target_", None):  # the scheme is registered by now
                over["controller"]["_target_"] = None
            label = scheme
            if v is not None:
                over["controller"].update(to_plain(v.get("controller", {})) or {})
                if v.get("plant"):
                    over["plant"] = to_plain(v.plant)
                label = f"{scheme} [{v.label}]"
            run_cfg = OmegaConf.merge(cfg, over)
            if v is not None and v.get("estimator") is not None:
                OmegaConf.update(run_cfg, "estimator", to_plain(v.estimator), merge=False)
            runs.append({"scheme": scheme, "label": label, "cfg": run_cfg})
    return runs


def prepare(cfg: DictConfig):
    """Validate every run (before compiling anything) and build its params."""
    from fpjax.cli.common import carried_presets, check_run, check_used

    kind = plant_kind(cfg)
    check_run(cfg)
    runs = plan_runs(cfg)
    kind.check(cfg, [r["scheme"] for r in runs])
    import jax.numpy as jnp

    from fpjax.cli.common import dtype_of

    dtype = dtype_of(cfg)
    for run in runs:
        rc = run["cfg"]
        kind.check(rc, [run["scheme"]])
        try:
            values = kind.complete(kind.values(rc), rc)
        except KeyError as err:
            raise FpjaxInputError(str(err)) from None
        try:
            kind.check_values(values, rc)
        except FpjaxInputError as err:
            if len(runs) > 1:
                raise FpjaxInputError(f"{err} [in run {run['label']}]") from None
            raise
        params = kind.make_params(values, dtype)
        kind.family.check_params(params, kind.structure(rc), run["scheme"])
        run.update(values=values, params=params, dtype=jnp.dtype(dtype).name,
                   stability=_stability_for(rc, values))
    check_used(kind, runs, carried_presets(kind.family))
    return kind, runs


def _stability_for(rc, values):
    """Whether this run measures σ: ``sim.stability`` true or full (refuse a horizon too short
    for it; full: the twin from the start), auto (measure when the horizon allows, else say so)
    or false."""
    mode = _stability(rc)
    if mode is False or mode == "spectrum":  # the spectrum needs no horizon
        return mode
    from fpjax.validate import check_horizon

    hs = [float(np.max(values[k])) for k in ("plant.h", "controller.h") if k in values]
    top = (max(hs) if hs else 0.0) + abs(float(np.max(values.get("plant.delay.amp", 0.0))))
    lv = values.get("plant.delay.levels", None)
    if lv is not None and np.size(lv):
        top = max(top, float(np.max(lv)))
    try:
        check_horizon(float(rc.T), top, dt=float(rc.dt), key="T",
                      off="sim.stability=false (or auto)")
    except FpjaxInputError as err:
        if mode != "auto":
            raise
        print(f"fpjax-sim: growth rate not measured: {str(err).split(':')[0]} "
              "(sim.stability=auto)", file=sys.stderr)
        return False
    return mode if mode in ("full", "trajectory") else True


def _stability(cfg):
    """``sim.stability``: true, false, auto, full, trajectory or spectrum."""
    st = (cfg.get("sim", None) or {}).get("stability", "auto")
    if st not in (True, False, "auto", "full", "trajectory", "spectrum"):
        raise FpjaxInputError(f"sim.stability={st} must be true, false, auto, full, trajectory "
                              "or spectrum")
    return st


def execute(cfg: DictConfig, outdir: Path, log=print) -> list[dict]:
    """Run the planned simulations; write metrics.json, trajectory.npz, figures, summary.md."""
    import jax

    from fpjax.cli.common import estimator_name
    from fpjax.simulate import ESTIMATOR_METRIC_NAMES, METRIC_NAMES

    kind, runs = prepare(cfg)
    rec = int(cfg.record_every)
    T = float(cfg.T)
    entries, traces = [], []
    compiled = {}  # one program per structure (scheme, r, gain rule), reused across variants
    for run in runs:
        ct = run["cfg"].controller
        key = (run["scheme"], int(ct.r), str(ct.gain_rule), disturbance_of(ct),
               estimator_name(run["cfg"]), varying(run["cfg"]), run["stability"])
        if key not in compiled:
            system = kind.system(run["cfg"], run["scheme"])
            st = run["stability"]
            compiled[key] = jax.jit(
                lambda p, system=system, st=st: kind.simulate(system, p, T, record_every=rec,
                                                              stability=st))
        fn = compiled[key]
        t0 = time.perf_counter()
        res = jax.block_until_ready(fn(run["params"]))
        wall = time.perf_counter() - t0
        met = {name: json_num(getattr(res.metrics, name)) for name in METRIC_NAMES}
        met["verdict"] = str(verdict_names(np.asarray(res.metrics.verdict)))
        met["growth_note"] = str(note_names(np.asarray(res.metrics.growth_note)))
        est = estimator_name(run["cfg"])
        if est != "none":
            met.update({name: json_num(getattr(res.metrics, name))
                        for name in ESTIMATOR_METRIC_NAMES})
        if rec and (est != "none" or varying(run["cfg"])):
            met.update(_delay_metrics(res.trace, run, T))
        sch = scheme_registry.get(run["scheme"])
        settings = {k: (v if isinstance(v, (int, float)) else list(np.ravel(v).tolist()))
                    for k, v in run["values"].items()}
        settings.update({"controller.r": int(run["cfg"].controller.r),
                         "controller.disturbance": disturbance_of(run["cfg"].controller),
                         "controller.gain_rule": str(run["cfg"].controller.gain_rule),
                         "dt": float(cfg.dt), "T": T, "dtype": run["dtype"]})
        settings["estimator"] = est
        entries.append({"label": run["label"], "controller": run["scheme"],
                        "description": sch.description, "settings": settings,
                        "metrics": met, "wall_s": round(wall, 3)})
        log(f"{run['label']:<34} " + "  ".join(
            f"{k}={fmt(met[k])}" for k in ("rms_e_tail", "rms_e1_tail", "diverged",
                                            "t_diverge", "growth_rate", "growth_freq",
                                            "verdict")))
        traces.append(res.trace)
    out = {"experiment": cfg.get("name", None), "plant": str(cfg.plant.name),
           "reference": str(cfg.reference.name), "metric_names": list(METRIC_NAMES),
           "runs": entries}
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / "metrics.json").write_text(json.dumps(out, indent=2))
    if rec:
        _write_trajectories(outdir, runs, entries, traces, cfg)
    _write_summary(outdir, cfg, entries)
    return entries


def varying(cfg) -> bool:
    from fpjax.cli.common import varying_delay

    return varying_delay(cfg)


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


def _write_trajectories(outdir, runs, entries, traces, cfg):
    tr0 = traces[0]
    t = np.asarray(tr0.t)
    arr = lambda name: np.stack([np.asarray(getattr(tr, name)) for tr in traces])  # noqa: E731
    np.savez_compressed(
        outdir / "trajectory.npz", t=t, x=arr("x"), u=arr("u"), x_r=arr("x_r"),
        x_r_ahead=arr("x_r_ahead"), x_r_delayed=arr("x_r_delayed"), prediction=arr("X"),
        prediction_base=arr("P"), d1=arr("d1"), d1hat=arr("dhat"), h=arr("h"),
        h_hat=np.stack([_h_hat(tr, run["values"]) for tr, run in zip(traces, runs)]),
        labels=np.array([e["label"] for e in entries]))
    if not cfg.get("plots", True):
        return
    from fpjax import plots

    prun = []
    for run, e, tr in zip(runs, entries, traces):
        sch = scheme_registry.get(run["scheme"])
        x, xr = np.asarray(tr.x)[:, 0], np.asarray(tr.x_r)[:, 0]
        td = e["metrics"]["t_diverge"]
        prun.append({
            "title": f"{e['label']}: {sch.description}" + (
                f"  — DIVERGED at t = {td:.2f} s" if e["metrics"]["diverged"] else ""),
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
    if any(varying(r["cfg"]) or e["settings"]["estimator"] != "none"
           for r, e in zip(runs, entries)):
        plots.delay_figure(t, [{"label": e["label"], "group": r["scheme"],
                                "h": np.asarray(tr.h), "h_hat": _h_hat(tr, r["values"]),
                                "e": p["e"], "t_diverge": p["t_diverge"]}
                               for r, e, tr, p in zip(runs, entries, traces, prun)],
                           outdir / "delay.png")


def _write_summary(outdir, cfg, entries):
    lines = [f"# fpjax-sim: {cfg.get('name') or 'simulation'}", "",
             f"plant `{cfg.plant.name}`, reference `{cfg.reference.name}`, dt = {cfg.dt} s, "
             f"T = {cfg.T} s, tail = last {float(cfg.sim.tail_fraction):.3g} of the horizon", "",
             "| run | rms_e_tail | rms_e1_tail | max_abs_e_tail | iae | diverged | t_diverge "
             "| σ [1/s] | ω [rad/s] | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        m = e["metrics"]
        lines.append(f"| {e['label']} | " + " | ".join(fmt(m[k]) for k in (
            "rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "diverged", "t_diverge",
            "growth_rate", "growth_freq")) + f" | {m['verdict']} |")
    lines += ["", "σ: growth rate of the loop's free response seen in x (its spectral abscissa "
              "for an LTI loop), ω its frequency; verdict from σ against its own uncertainty "
              "(fpjax.stability)."]
    if cfg.get("notes"):
        lines += ["", str(cfg.notes).strip()]
    (outdir / "summary.md").write_text("\n".join(lines) + "\n")


def _outdir() -> Path:
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path("outputs/sim")


@hydra.main(version_base=None, config_path=config_dir(), config_name="sim")
def main(cfg: DictConfig) -> float:
    """Hydra entry point. Returns the first run's rms_e_tail (for sweepers)."""
    use_cache_setting(cfg)
    quiet_logs()
    outdir = _outdir()
    try:
        if str(cfg.plant.get("kind", "scalar")) == "uav":

            entries = run_uav_experiment(cfg, outdir)
        else:
            entries = execute(cfg, outdir)
    except FpjaxInputError as err:
        fail(err)
    print(f"results in {outdir}", file=sys.stderr)
    first = entries[0]["metrics"]["rms_e_tail"] if entries else None
    first = first[0] if isinstance(first, list) else first
    return float("nan") if first is None else float(first)


if __name__ == "__main__":
    main()
