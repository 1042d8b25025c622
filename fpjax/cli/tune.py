"""``fpjax-tune``: gradient-based tuning through the delayed closed loop (Hydra app).

    fpjax-tune                                       # proposed controller, kp & ki, Table II MC
    fpjax-tune tune/params=gains_observer controller.r=1 controller.p0=2
    fpjax-tune controller=lechappe tune.risk=mean tune.steps=40
    fpjax-tune plant=uav                             # the UAV's gains k1p, k1d, k2p, k2d
    fpjax-tune plant=servo                           # a state-space plant's pole rate λ
    fpjax-tune --config-name tune_optuna -m          # the Optuna baseline (mode=evaluate)

Outputs in the run dir: ``loss_curve.png``, ``history.json``, ``metrics_before_after.{json,csv}``,
``before_after.png``, and ``tuned/<name>.yaml`` which ``fpjax-sim`` / ``fpjax-sweep`` accept:
``fpjax-sim --config-dir <run dir> +tuned=<name>``.

``mode=evaluate`` returns the training objective (same scenarios as ``tune.fresh=false``, same
barrier) at the config's values of the tuned knobs, without gradients: the task function Hydra's
Optuna sweeper minimises. The compiled objective is cached across trials of one process.

The work is :mod:`fpjax.studies.tune`'s: this app composes the config, reads it into a
:class:`~fpjax.studies.tune.TuneSpec` (the plant family's settings from its knob table) and calls
:func:`~fpjax.studies.tune.run_tune` (or :func:`~fpjax.studies.tune.objective`); the library's
messages name the config keys through :data:`NAMES`.
"""
from __future__ import annotations

import os
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, ListConfig, OmegaConf

from fpjax.cli.common import (carried_presets, config_structure, config_values, fail, plant_kind,
                              start_job)
from fpjax.cli.paths import config_dir
from fpjax.validate import FpjaxInputError

# TuneSpec field -> config key (the library's messages name the fields; the app names keys)
NAMES = {"T": "T", "dtype": "dtype", "plots": "plots", "block": "sim.block",
         "params": "tune.params", "ranges": "tune.uncertainty.ranges",
         "hhat_follows_h": "tune.uncertainty.hhat_follows_h",
         **{f: f"tune.{f}" for f in (
             "steps", "batch", "seed", "fresh", "cost", "risk", "alpha", "tau", "effort_weight",
             "sigma_weight", "sigma_margin", "cap", "cap_factor", "div_weight", "train_bound",
             "grad_mode", "checkpoint_every", "scenario_chunk", "log_every", "name")},
         **{f"optimizer.{k}": f"tune.optimizer.{k}" for k in (
             "name", "learning_rate", "schedule", "schedule_kwargs", "kwargs", "clip_norm")},
         **{f"eval.{k}": f"eval.{k}" for k in ("n", "seed", "dt", "T", "chunk")}}


def _plain(node):
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _flatten(node, prefix="", leaf=lambda v: False):
    """Nested config -> {"a.b.c": leaf}; a leaf is where ``leaf(value)`` holds."""
    out = {}
    for k, v in node.items():
        name = f"{prefix}{k}"
        if leaf(v):
            out[name] = v
        elif isinstance(v, (DictConfig, dict)):
            out.update(_flatten(v, name + ".", leaf))
        else:
            out[name] = v
    return out


def _is_spec(v):
    return (isinstance(v, (DictConfig, dict)) and
            (len(v) == 0 or set(v.keys()) <= {"transform", "init", "low", "high"}))


def params_from_cfg(cfg) -> dict:
    """``tune.params`` (nested by config path) -> ``{knob: {transform, init, low, high}}``; a
    null entry is left out (a plant's preset removes the scalar plants' gains that way)."""
    raw = _flatten(cfg.tune.get("params") or {}, leaf=_is_spec)
    out = {}
    for knob, v in raw.items():
        if v is None:  # a null entry removes a knob a preset put there
            continue
        if not _is_spec(v):
            raise FpjaxInputError(f"tune.params.{knob}: expected {{transform, init, low, high}}, "
                                  f"got {v!r}")
        out[knob] = {k: _plain(x) for k, x in v.items()}
    return out


def ranges_from_cfg(cfg):
    unc = cfg.tune.get("uncertainty") or {}
    rng = unc.get("ranges") or {}
    flat = _flatten(rng, leaf=lambda v: not isinstance(v, (DictConfig, dict)))
    return ({k: _plain(v) for k, v in flat.items() if v is not None},  # null: removed
            _plain(unc.get("hhat_follows_h", True)))


def spec_from_cfg(cfg: DictConfig):
    """The :class:`~fpjax.studies.tune.TuneSpec` of a composed ``fpjax-tune`` config (values as
    written: the library checks and coerces them, naming the config keys)."""
    from fpjax.studies.tune import EvalSpec, OptimizerSpec, TuneSpec

    from fpjax.cli.common import scheme_of

    kind = plant_kind(cfg)
    scheme = scheme_of(cfg)
    kind.check(cfg, [scheme])
    t = cfg.tune
    oc = t.optimizer
    ev = cfg.get("eval") or {}
    ranges, follows = ranges_from_cfg(cfg)
    g = lambda node, k, d=None: _plain(node.get(k, d))  # noqa: E731
    return TuneSpec(
        family=kind.family, scheme=scheme,
        values=config_values(kind.family, cfg, resolve_followers=True),
        structure=config_structure(kind.family, cfg),
        params=params_from_cfg(cfg), ranges=ranges, hhat_follows_h=follows,
        T=_plain(cfg.T), steps=g(t, "steps"), batch=g(t, "batch"), seed=g(t, "seed", 0),
        fresh=g(t, "fresh", True), cost=g(t, "cost"), risk=g(t, "risk"), alpha=g(t, "alpha"),
        tau=g(t, "tau"), effort_weight=g(t, "effort_weight", 0.0),
        sigma_weight=g(t, "sigma_weight", 0.0), sigma_margin=g(t, "sigma_margin", 0.0),
        cap=g(t, "cap"), cap_factor=g(t, "cap_factor", 100.0), div_weight=g(t, "div_weight", 1.0),
        train_bound=g(t, "train_bound"), grad_mode=g(t, "grad_mode", "auto"),
        checkpoint_every=g(t, "checkpoint_every", 0), scenario_chunk=g(t, "scenario_chunk", 0),
        block=_plain((cfg.get("sim") or {}).get("block", "auto")),
        log_every=g(t, "log_every", 10),
        optimizer=OptimizerSpec(name=g(oc, "name", "adam"),
                                learning_rate=g(oc, "learning_rate", 0.05),
                                schedule=g(oc, "schedule", "constant"),
                                schedule_kwargs=g(oc, "schedule_kwargs") or {},
                                kwargs=g(oc, "kwargs") or {}, clip_norm=g(oc, "clip_norm")),
        eval=EvalSpec(n=g(ev, "n", 256), seed=g(ev, "seed", 1000003), dt=g(ev, "dt"),
                      T=g(ev, "T"), chunk=g(ev, "chunk", 256)),
        dtype=str(cfg.get("dtype", "float64")), name=g(t, "name", "tuned"),
        plots=_plain(cfg.get("plots", True)), carried=carried_presets(kind.family),
        plant_config=_plant_choice(), controller_config=_plant_choice("controller"))


def _plant_choice(group: str = "plant"):
    """The config of ``group`` this run composed (``plant=servo``), for the tuned file; None
    outside a Hydra run."""
    try:
        choice = HydraConfig.get().runtime.choices.get(group)
    except ValueError:
        return None
    return str(choice) if choice else None


def _outdir() -> Path:
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path("outputs/tune")


def run_cfg(cfg: DictConfig, out: Path | None = None):
    """Run one ``fpjax-tune`` job on a composed config; returns the objective (a float)."""
    from fpjax.studies import tune as st

    mode = str(cfg.get("mode", "tune"))
    if mode not in ("tune", "evaluate"):
        raise FpjaxInputError(f"mode={mode} is unknown; use mode=tune or mode=evaluate")
    try:
        spec = spec_from_cfg(cfg)
    except KeyError as err:
        raise FpjaxInputError(str(err.args[0]) if err.args else str(err)) from None
    out = _outdir() if out is None else Path(out)
    if mode == "evaluate":
        return st.objective(spec, out_dir=out, names=NAMES)
    return st.run_tune(spec, out, names=NAMES)["objective"]


@hydra.main(version_base=None, config_path=config_dir(), config_name="tune")
def main(cfg: DictConfig) -> float:
    """Hydra entry point; returns the objective (so sweepers can minimise it)."""
    start_job(cfg)
    try:
        return run_cfg(cfg)
    except FpjaxInputError as e:
        fail(e)


if __name__ == "__main__":
    os.environ.setdefault("FPJAX_X64", "1")
    main()
