"""``fpjax-sim``: one simulation, or several controllers side by side, from the Hydra CLI.

The work is :func:`fpjax.studies.experiment.run_experiment`'s: this app composes the config,
reads it into an :class:`~fpjax.studies.experiment.ExperimentSpec` (the plant family's
settings from its knob table; each of ``variants`` as the knobs it changes) and calls it; the
library's messages name the config keys. Writes into Hydra's run directory: ``metrics.json``
(one entry per controller run, with the metric names of :data:`fpjax.simulate.METRIC_NAMES`),
``trajectory.npz`` (``t``, ``x``, ``u``, ``x_r``, ``prediction``, ... with a leading run axis,
and ``labels``), PNG figures and ``summary.md``. Examples::

    fpjax-sim                                   # [4] on the sine, Table II
    fpjax-sim controller=proposed controller.r=1 controller.p0=2 reference=steps
    fpjax-sim plant.h=1.2 controller.h=1.0 T=60 dt=0.002
    fpjax-sim experiment=paper_dcmotor_sine     # the seed's Figs. 2-5 study
    fpjax-sim experiment=paper_uav              # the UAV of seed §IV-B (Fig. 6)
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from fpjax.cli.common import (carried_presets, check_run, command_line_overrides, fail,
                              override_key, plant_kind, remove_if_empty, scheme_of, start_job,
                              to_plain)
from fpjax.cli.paths import config_dir
from fpjax.validate import FpjaxInputError

# The experiment API's setting names as config keys (its messages name them this way).
CONFIG_NAMES = {"schemes": "controller=<name> (or compare=[...])", "variants": "variants",
                "T": "T", "record_every": "record_every", "stability": "sim.stability",
                "dtype": "dtype", "plots": "plots", "family": "plant.kind"}


def _note(*a, **k) -> None:
    print(*a, **{"file": sys.stderr, **k})


def _variant_cfg(cfg: DictConfig, v, scheme: str | None = None) -> DictConfig:
    """The config of one variant (its ``controller``, ``plant`` overrides merged, its
    ``estimator`` entry replacing the estimator group), for ``scheme`` where given."""
    over = {}
    if scheme is not None:
        over["controller"] = {"name": scheme}
        if cfg.controller.get("_target_", None):  # the scheme is registered by now
            over["controller"]["_target_"] = None
    if v is not None:
        over.setdefault("controller", {}).update(to_plain(v.get("controller", {})) or {})
        if v.get("plant"):
            over["plant"] = to_plain(v.plant)
    rc = OmegaConf.merge(cfg, over)
    if v is not None and v.get("estimator") is not None:
        OmegaConf.update(rc, "estimator", to_plain(v.estimator), merge=False)
    return rc


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return list(a) == list(b)
    return type(a) is type(b) and a == b


def _changes(base: dict, full: dict) -> dict:
    """The knobs ``full`` changes from ``base`` (a removed one as None)."""
    out = {k: v for k, v in full.items() if k not in base or not _same(base[k], v)}
    out.update({k: None for k in base if k not in full})
    return out


def spec_from_cfg(cfg: DictConfig, overrides=None, log=_note):
    """The :class:`~fpjax.studies.experiment.ExperimentSpec` of a composed ``fpjax-sim``
    config, after the config's own checks (every key of the family's groups known, types and
    ranges of the structural settings, ``compare`` / ``variants`` well formed). ``overrides``:
    the command line (default: the running Hydra app's), for the settings a preset carries
    (:func:`fpjax.cli.common.carried_presets`)."""
    from fpjax.studies.experiment import ExperimentSpec, scheme_list

    check_run(cfg)
    kind = plant_kind(cfg)
    # a compared scheme by name or, like controller._target_, by its import path
    schemes = ([_compared(str(s)) for s in cfg.compare] if cfg.get("compare")
               else scheme_of(cfg))
    compared = scheme_list(ExperimentSpec(family=kind.family, schemes=schemes),
                           CONFIG_NAMES, log)
    kind.check(cfg, compared)
    values, structure = kind.values(cfg), kind.structure(cfg)
    check_variant_overrides(cfg, command_line_overrides() if overrides is None else overrides)
    variants = []
    for v in (cfg.get("variants", None) or []):
        rc = _variant_cfg(cfg, v)
        kind.check(rc, compared)
        entry = {"label": str(v.label),
                 "values": _changes(values, kind.values(rc)),
                 "structure": _changes(structure, kind.structure(rc))}
        if v.get("schemes", None):
            entry["schemes"] = [str(s) for s in v.schemes]
        variants.append(entry)
    sim = cfg.get("sim", None) or {}
    describe = {k: OmegaConf.select(cfg, k, default=None)
                for k in ("plant.name", "reference.name")}
    return ExperimentSpec(  # (one scheme as substituted above: the notice is said once)
        family=kind.family, schemes=compared[0] if isinstance(schemes, str) else schemes,
        values=values, structure=structure,
        variants=variants, T=cfg.T, record_every=int(cfg.get("record_every", 0) or 0),
        stability=sim.get("stability", "auto"), dtype=str(cfg.get("dtype", "float64")),
        plots=cfg.get("plots", True), name=cfg.get("name", None), notes=cfg.get("notes", None),
        describe={k: str(v) for k, v in describe.items() if v is not None},
        carried=carried_presets(kind.family, overrides))


def _variant_keys(v) -> list[str]:
    """The settings a variant sets: its ``controller`` and ``plant`` entries key by key, its
    ``estimator`` entry as the whole group (it replaces the group)."""
    def leaves(prefix, node):
        if isinstance(node, dict) and node:
            return [k for key, val in node.items() for k in leaves(f"{prefix}.{key}", val)]
        return [prefix]

    keys = [k for g in ("controller", "plant") if v.get(g) for k in leaves(g, to_plain(v[g]))]
    return keys + (["estimator"] if v.get("estimator") is not None else [])


def check_variant_overrides(cfg: DictConfig, overrides) -> None:
    """Refuse a command-line setting that one of the experiment's variants sets itself: the
    value would reach only the runs of the other variants, while the variant's own runs keep
    theirs, and no label says so (``experiment=delay_estimation estimator=timestamp`` turned
    the ``fixed ĥ`` runs into time-stamp ones). Choosing the scheme or the plant
    (``controller=``, ``plant=``) is not such a setting."""
    variants = list(cfg.get("variants", None) or [])
    for o in overrides or []:
        key = override_key(o)
        if key.startswith("hydra.") or key in ("controller", "plant") or "." not in key \
                and key != "estimator":
            continue
        hit = [str(v.get("label", i)) for i, v in enumerate(variants)
               if any(k == key or k.startswith(key + ".") or key.startswith(k + ".")
                      for k in _variant_keys(v))]
        if hit:
            raise FpjaxInputError(
                f"{o}: the experiment's variant(s) {hit} set {key} themselves, so the value "
                "would reach only the other runs, under their own labels: remove it, or run "
                "without the experiment's variants (variants=null)")


def _compared(entry: str) -> str:
    """A ``compare=[...]`` entry's scheme name: a name as given, an import path
    (``my_lab.schemes.my_predictor``) imported and registered (:func:`fpjax.schemes.resolve`)."""
    from fpjax import schemes

    if "." in entry or ":" in entry:
        return schemes.resolve(entry, "compare").name
    return entry


def _with_cfgs(cfg: DictConfig, runs: list) -> list:
    """The runs with the config each was read from (``cfg``), as ``fpjax-sim`` plans them."""
    variants = list(cfg.get("variants", None) or [])
    for run in runs:
        v = None if run["variant"] is None else variants[run["variant"]]
        run["cfg"] = _variant_cfg(cfg, v, run["scheme"])
    return runs


def plan_runs(cfg: DictConfig) -> list[dict]:
    """The runs an invocation asks for: ``compare`` (or the one ``controller``) × ``variants``
    (:func:`fpjax.studies.experiment.plan_runs`), each with the config it is read from.

    A variant ``{label, schemes: [...], controller: {...}, plant: {...}, estimator: {...}}``
    re-runs the listed schemes (default: as the family plans them) with those overrides (an
    ``estimator`` entry replaces the estimator group: ``{name: timestamp, lag: 0.1}``)."""
    from fpjax.studies import experiment

    return _with_cfgs(cfg, experiment.plan_runs(spec_from_cfg(cfg), CONFIG_NAMES, _note))


def prepare(cfg: DictConfig, log=_note):
    """Validate every run (before compiling anything) and build its params: ``(kind, runs)``
    (:func:`fpjax.studies.experiment.prepare`)."""
    from fpjax.studies import experiment

    _, runs, _ = experiment.prepare(spec_from_cfg(cfg, log=log), CONFIG_NAMES, log)
    return plant_kind(cfg), _with_cfgs(cfg, runs)


def execute(cfg: DictConfig, outdir: Path, log=print) -> list[dict]:
    """Run the planned simulations; write metrics.json, trajectory.npz, figures, summary.md
    (:func:`fpjax.studies.experiment.run_experiment`)."""
    from fpjax.studies.experiment import run_experiment

    return run_experiment(spec_from_cfg(cfg), outdir, names=CONFIG_NAMES, log=log, note=_note)


def _outdir() -> Path:
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path("outputs/sim")


@hydra.main(version_base=None, config_path=config_dir(), config_name="sim")
def main(cfg: DictConfig) -> float:
    """Hydra entry point. Returns the first run's rms_e_tail (for sweepers)."""
    start_job(cfg)
    outdir = _outdir()
    try:
        entries = execute(cfg, outdir)
    except FpjaxInputError as err:
        remove_if_empty(outdir, logs=("sim.log", ".hydra"))
        fail(err)
    print(f"results in {outdir}", file=sys.stderr)
    first = entries[0]["metrics"]["rms_e_tail"] if entries else None
    first = first[0] if isinstance(first, list) else first
    return float("nan") if first is None else float(first)


if __name__ == "__main__":
    main()
