"""``fpjax-sweep``: delay-robustness sweeps and Monte-Carlo studies from the Hydra CLI.

A sweep config (``configs/sweep.yaml``, or a ready study in ``sweeps/`` picked with
``study=<name>``) declares axes over numeric settings; every scenario is one row of
``results.csv`` / ``results.npz``. Numeric axes are vectorised in one process (``vmap`` over
chunks of ``sweep.chunk`` scenarios, one compile); structural choices go through multirun::

    fpjax-sweep study=mismatch -m controller=pi,fsa,lechappe,du,proposed
    fpjax-sweep study=mc_table2 -m reference=sine,steps
    fpjax-sweep study=dp_map -m controller.r=0,1,2
    fpjax-sweep 'sweep.axes={plant: {h: {linspace: [0.5, 1.5, 11]}}}' T=20
    fpjax-report multirun/sweep/mismatch          # one side-by-side report of all jobs

The output directory is deterministic (study name + overrides), and every chunk is written
atomically and verified when read (:mod:`fpjax.store`): rerun an interrupted command and it
resumes; rerun a finished one and nothing happens (a damaged results file is rebuilt from the
chunks). ``sweep.part=i/n`` splits one sweep over processes or nodes sharing the directory
(the part is left out of its name and fingerprint)::

    fpjax-sweep study=mc_table2 hydra/launcher=fpjax_joblib -m sweep.part=0/4,1/4,2/4,3/4

Part i computes the chunks ``c mod n == i``, then (``sweep.steal``) any chunk still missing;
the part that finds every chunk present and verified assembles the study. Files:
``config.yaml`` (resolved), ``manifest.json``, ``chunks/``, ``results.csv``, ``results.npz``,
``summary.json``, ``traj.npz`` (recorded subsample), ``report.md`` + PNGs.
"""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from fpjax.cli.common import (carried_presets, fail, plant_kind, remove_if_empty, start_job,
                              to_plain,
                              varying_delay)
from fpjax.cli.paths import config_dir, sweeps_dir
from fpjax.validate import FpjaxInputError

# Overrides left out of the output directory's name (they do not change the rows; the parts
# of a split sweep share one directory).
DIRNAME_EXCLUDE = ("sweep.chunk", "sweep.chunk_mb", "sweep.progress", "sweep.devices",
                   "sweep.part", "sweep.steal")


def dirname(overrides) -> str:
    """Output sub-directory named by the command-line overrides (sorted, ``k=v,k=v``); a long
    value, or one with characters a path should not hold (an inline axes mapping, say), becomes
    a short hash, so the name stays readable and a
    rerun of the same command finds the same directory. Report options are left out. A config
    group taken from the user's ``--config-dir`` (``+tuned=tuned`` from a tuning run) carries a
    short hash of its file's text (``tuned=tuned@1a2b3c4d``): each tuning run's sweep gets a
    directory of its own."""
    import hashlib

    parts = []
    user = os.environ.get(USER_CONFIG_DIR_ENV)
    for o in sorted(str(x) for x in (overrides or [])):
        key, _, val = o.partition("=")
        k = key.lstrip("+~")
        if k in DIRNAME_EXCLUDE or k.startswith("report.") or k.startswith("hydra."):
            continue
        src = Path(user) / k / f"{val}.yaml" if user and "." not in k else None
        val = val.replace("/", "_").replace(" ", "")
        if len(val) > 32 or any(c in val for c in '{}:*?"<>|\\'):  # not portable in a path
            val = "h" + hashlib.sha1(val.encode()).hexdigest()[:8]
        if src is not None and src.is_file():
            val += "@" + hashlib.sha1(src.read_bytes()).hexdigest()[:8]
        parts.append(f"{k}={val}")
    return ",".join(parts) or "default"


# the user's --config-dir beside a ready study (set by _argv for dirname; inherited by the
# processes of a launcher)
USER_CONFIG_DIR_ENV = "FPJAX_SWEEP_USER_CONFIG_DIR"


def cores_per_job(n_jobs) -> int:
    """XLA host devices for each of ``n_jobs`` local jobs run at once (joblib's count: -1 one
    per core, -2 all cores but one, ...): this machine's devices (``FPJAX_CPU_DEVICES`` or its
    cores) shared out, at least one, so concurrent jobs do not each claim every core."""
    cores = os.cpu_count() or 1
    total = int(os.environ.get("FPJAX_CPU_DEVICES", cores))
    n = int(n_jobs)
    jobs = n if n > 0 else max(1, cores + 1 + n)
    return max(1, total // jobs)


if not OmegaConf.has_resolver("fpjax_dirname"):
    OmegaConf.register_new_resolver("fpjax_dirname", lambda ov: dirname(ov))
if not OmegaConf.has_resolver("fpjax_cores_per_job"):
    OmegaConf.register_new_resolver("fpjax_cores_per_job", cores_per_job)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# The study API's setting names as config keys (its messages name them this way).
CONFIG_NAMES = {"out_dir": "hydra.run.dir", "axes": "sweep.axes", "samples": "sweep.samples", "seed": "sweep.seed",
                "chunk": "sweep.chunk", "chunk_mb": "sweep.chunk_mb", "devices": "sweep.devices",
                "stability": "sweep.stability", "block": "sim.block", "dtype": "dtype", "T": "T",
                "part": "sweep.part", "steal": "sweep.steal", "progress": "sweep.progress",
                "family": "plant.kind", "scheme": "controller"}


def _overrides() -> list[str]:
    try:
        return [str(o) for o in HydraConfig.get().overrides.task]
    except ValueError:  # composed without a Hydra run (tests, notebooks)
        return []


def check_override_conflicts(axis_names, overrides) -> None:
    """A command-line value of a knob that the study also sweeps would be replaced by the axis:
    refuse it, saying how to get what was meant."""
    from fpjax.studies.sweep.axes import DERIVED

    sets = {}
    for a in axis_names:
        sets.setdefault(DERIVED.get(a, (a,))[0], a)
        if re.fullmatch(r".+\.\d+", a):  # an element axis (reference.levels.1)
            sets.setdefault(a.rsplit(".", 1)[0], a)
    for o in overrides:
        key, _, val = str(o).partition("=")
        k = key.lstrip("+~")
        if k.startswith(("sweep.", "hydra.", "report.")) or k not in sets:
            continue
        ax = sets[k]
        if ax in DERIVED:  # the axis is a ratio to another knob: the value is not one of it
            fix = (f"Drop the override, or remove the axis (~sweep.axes.{ax}) and sweep {k} "
                   f"itself: sweep.axes.{k}=[values,{val}]")
        else:
            fix = (f"Drop the override, or sweep that value: sweep.axes.{ax}=[values,{val}]"
                   + ("" if ax == k else f" (or remove the axis with ~sweep.axes.{ax})"))
        raise FpjaxInputError(f"{k}={val} sets a knob that this study sweeps (sweep.axes.{ax}): "
                              f"the axis would replace it. {fix}")


def build_spec(cfg: DictConfig):
    """The study API's :class:`~fpjax.studies.SweepSpec` of a composed sweep config (the
    family's settings read from its knob table) and the resolved config. Checks the config's
    own keys; everything else (the axes, the delay-profile rule, the values) is checked by
    :func:`fpjax.studies.plan_sweep`, which also computes the fingerprint: a CLI sweep and the
    same spec from Python share their directory."""
    from fpjax.studies.sweep.axes import flatten_specs
    from fpjax.cli.common import scheme_of
    from fpjax.studies.sweep.plan import SweepSpec, varying_delay_knobs

    kind = plant_kind(cfg)
    scheme = scheme_of(cfg)
    tree = to_plain(cfg.sweep.get("axes", None)) or {}
    if not isinstance(tree, dict):
        raise FpjaxInputError(f"sweep.axes must be a mapping of setting paths to specs, got "
                              f"{tree!r}")
    names = [n for n, _ in flatten_specs(tree)]
    check_override_conflicts(names, _overrides())
    structural = [n for n in names if n in kind.family.table and
                  kind.family.table[n].structural]
    if structural:
        raise FpjaxInputError(
            f"sweep.axes.{structural[0]}: {structural[0]} is a structural setting (it changes "
            f"the compiled loop), not an axis: give its values as a multirun, e.g. "
            f"-m {structural[0]}=<a>,<b>, and remove the axis")
    if any(n in varying_delay_knobs(kind.family) for n in names) and not varying_delay(cfg):
        if cfg.plant.get("delay", None) is None:
            raise FpjaxInputError(f"axes {names} vary the delay in time, but plant "
                                  f"{cfg.plant.get('name')} has no plant.delay section")
        # the config's delay-profile values are read (and checked) with the profile on, as the
        # study switches it on for such an axis (fpjax.studies.plan_sweep)
        OmegaConf.update(cfg, "plant.delay.varying", True)
    kind.check(cfg, [scheme])
    if scheme not in kind.schemes:
        raise FpjaxInputError(f"controller={scheme} is not available for plant kind {kind.name}")
    resolved = to_plain(cfg)
    sweep = dict(resolved.get("sweep", {}) or {})
    rep = dict(resolved.get("report", None) or {})
    describe = {k: str(OmegaConf.select(cfg, k, default="") or "")
                for k in ("plant.name", "reference.name", "disturbance.name")}
    describe["plant.name"] = describe["plant.name"] or kind.name
    spec = SweepSpec(
        family=kind.family, scheme=scheme, values=kind.values(cfg),
        structure=kind.structure(cfg),
        T=resolved.get("T"), axes=tree, samples=sweep.get("samples", 0),
        seed=sweep.get("seed", 0), chunk=sweep.get("chunk", "auto"),
        chunk_mb=sweep.get("chunk_mb", SweepSpec.chunk_mb), devices=sweep.get("devices", "all"),
        stability=sweep.get("stability", "auto"),
        block=(resolved.get("sim", None) or {}).get("block", "auto"),
        dtype=str(resolved.get("dtype", "float64")), report=rep,
        name=str(sweep.get("name", "sweep")), notes=sweep.get("notes", None),
        describe=describe, carried=carried_presets(kind.family, _overrides(), swept=names))
    return spec, resolved


def plan(cfg: DictConfig) -> dict:
    """Everything a sweep needs, validated on concrete values before anything compiles
    (:func:`fpjax.studies.plan_sweep` of the config's spec)."""
    from fpjax.studies.sweep.plan import plan_sweep

    spec, resolved = build_spec(cfg)
    p = plan_sweep(spec, names=CONFIG_NAMES, log=_log)
    return {**p, "kind": plant_kind(cfg), "resolved": resolved}


def _config_text(resolved: dict) -> str:
    # every part of a split sweep writes the same file
    resolved = {**resolved, "sweep": {**resolved.get("sweep", {}), "part": None}}
    return OmegaConf.to_yaml(OmegaConf.create(resolved))


def parse_part(value) -> tuple[int, int]:
    """``sweep.part``: null (the whole sweep, part 0 of 1) or ``i/n`` with 0 <= i < n."""
    from fpjax.studies.sweep.plan import parse_part as parse

    return parse(value, "sweep.part")


def execute(cfg: DictConfig, out: Path, log=_log, named: bool = False) -> dict:
    """Run (or resume) the sweep of ``cfg`` into ``out`` (:func:`fpjax.studies.run_sweep`);
    returns its summary. With ``sweep.part=i/n`` this process computes part i's chunks (then,
    with ``sweep.steal``, any left); the process that finds every chunk present and verified
    assembles the study (a part that leaves chunks to others returns
    ``{"failure_rate": nan, "part": ...}``). Writes the resolved ``config.yaml`` for humans
    (nothing reads it). ``named``: ``out`` was named by the overrides (:func:`dirname`), so a
    finished sibling holding the same study (another name, one fingerprint) is used instead of
    computing it again."""
    from fpjax.studies.sweep.run import run_sweep

    part = parse_part(cfg.sweep.get("part", None))
    p = plan(cfg)
    twin = _finished_sibling(Path(out), p["fingerprint"]) if named else None
    if twin is not None:  # e.g. a default value written out: the same study, already done
        log(f"fpjax-sweep: {out}: the same study (fingerprint {p['fingerprint']}) is already "
            f"finished in {twin}: nothing to compute; its results are there")
        remove_if_empty(out)  # (the directory Hydra made for this job holds nothing)
        return json.loads((twin / "summary.json").read_text())
    return run_sweep(p["spec"], Path(out), part=part, steal=cfg.sweep.get("steal", True),
                     progress=cfg.sweep.get("progress", True), log=log, names=CONFIG_NAMES,
                     plan=p, files={"config.yaml": _config_text(p["resolved"])})


def _finished_sibling(out: Path, fingerprint: str) -> Path | None:
    """A finished sweep directory beside ``out`` (not ``out`` itself) holding the study of
    ``fingerprint``: the overrides that name the directories differed (a default written out,
    ``controller=lechappe`` beside no override) but not the study. None if ``out`` has results
    of its own or started, or no sibling matches."""
    from fpjax.store import status

    if (out / "manifest.json").exists() or not out.parent.is_dir():
        return None
    for d in sorted(out.parent.iterdir()):
        m = d / "manifest.json"
        if d == out or not m.is_file():
            continue
        try:
            same = json.loads(m.read_text()).get("fingerprint") == fingerprint
        except (OSError, ValueError):
            continue
        if same and status(d)[0] == "complete":
            return d
    return None


def _outdir(cfg) -> Path:
    try:
        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path("outputs/sweep") / str(cfg.sweep.name)


@hydra.main(version_base=None, config_path=config_dir(), config_name="sweep")
def _hydra_main(cfg: DictConfig) -> float:
    start_job(cfg)
    out = _outdir(cfg)
    try:
        summary = execute(cfg, out, named=out.name == dirname(_overrides()))
    except FpjaxInputError as err:
        remove_if_empty(out)
        fail(err)
    except KeyboardInterrupt:
        print(f"fpjax-sweep: interrupted; the chunks verified so far are kept in {out}: run "
              "the same command again to resume", file=sys.stderr)
        raise SystemExit(130) from None
    return float(summary["failure_rate"])


class MultirunReport(Callback):
    """Hydra callback: after a multirun, one side-by-side report of all its jobs in the
    multirun's directory (what ``fpjax-report <dir>`` writes). Before it, a SLURM launcher on a
    machine without SLURM is refused with the fix (submitit's own error is a traceback)."""

    def on_multirun_start(self, config: DictConfig, **kwargs) -> None:
        import shutil

        launcher = config.hydra.get("launcher", None) or {}
        if "slurm" in str(launcher.get("_target_", "")).lower() and not shutil.which("srun"):
            choice = config.hydra.runtime.choices.get("hydra/launcher", "a SLURM launcher")
            fail(FpjaxInputError(
                f"hydra/launcher={choice} submits the jobs to SLURM, but this machine has no "
                "srun (it is not a SLURM cluster's node): run the command on the cluster, or "
                "run the jobs here with hydra/launcher=fpjax_submitit_local (or "
                "fpjax_joblib)"))

    def on_multirun_end(self, config: DictConfig, **kwargs) -> None:
        from fpjax.studies.sweep.plan import REPORT_DEFAULTS

        rep = {**REPORT_DEFAULTS, **(config.get("report", None) or {})}
        if not rep["enabled"]:
            return
        from fpjax import report

        root = Path(str(config.hydra.sweep.dir))
        # every finished job in the directory, this multirun's and earlier ones' (what
        # fpjax-report <dir> writes; the parts of a split sweep are one job)
        mine = set(root / dirname(ov)
                   for ov in _job_overrides(list(config.hydra.overrides.task)))
        jobs = report.find_jobs(root)
        if len(jobs) > 0:
            path = report.build_report(jobs, root, fmt=str(rep["format"]))
            earlier = len([d for d in jobs if d not in mine])
            _log(f"fpjax-sweep: {len(jobs)} job(s) side by side"
                 + (f" ({earlier} of them from earlier runs into {root})" if earlier else "")
                 + f": {path}")


def _job_overrides(task: list[str]) -> list[list[str]]:
    """The per-job override lists of a basic multirun (the product of its sweep overrides)."""
    import itertools

    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(task)
    except Exception:  # noqa: BLE001 - fall back to every job found
        return []
    fixed, swept = [], []
    for o in parsed:
        if o.is_sweep_override():
            key = o.get_key_element()
            swept.append([f"{key}={v}" for v in o.sweep_string_iterator()])
        else:
            fixed.append(o.input_line)
    return [fixed + list(combo) for combo in itertools.product(*swept)] if swept else [fixed]


def studies() -> list[str]:
    return sorted(p.stem for p in Path(sweeps_dir()).glob("*.yaml"))


def _argv(argv: list[str]) -> list[str]:
    """``study=<name>`` selects a ready study of ``sweeps/`` as the primary config (it composes
    configs/sweep.yaml through its defaults list); ``sweeps/`` joins the config search path.
    ``-m``/``--multirun`` goes first, so overrides may stand on both sides of it
    (``fpjax-sweep study=mc_table2 hydra/launcher=fpjax_joblib -m sweep.part=0/2,1/2``: Hydra's
    argument parser takes one run of overrides only)."""
    multi = [a for a in argv if a in ("-m", "--multirun")]
    argv = multi[:1] + [a for a in argv if a not in ("-m", "--multirun")]
    out, chosen, user_dir = [], None, None
    os.environ.pop(USER_CONFIG_DIR_ENV, None)  # (this command's own, set below)
    it = iter(argv)
    for a in it:
        m = re.fullmatch(r"\+?study=(.*)", a)
        if m:
            chosen = m.group(1)
            if chosen not in studies():
                fail(FpjaxInputError(f"study={chosen} is not a ready study; choose one of "
                                     f"{studies()} (files in {sweeps_dir()})"))
            out += ["--config-name", chosen]
        elif a in ("--config-dir", "-cd") or a.startswith("--config-dir="):
            user_dir = a.split("=", 1)[1] if "=" in a else next(it, None)
            if user_dir is None:
                fail(FpjaxInputError(f"{a} needs a directory: --config-dir DIR"))
        else:
            out.append(a)
    if user_dir is None:
        return ["--config-dir", sweeps_dir()] + out
    if chosen is None:
        if Path(user_dir).expanduser().is_dir():
            os.environ[USER_CONFIG_DIR_ENV] = str(Path(user_dir).expanduser().resolve())
        return ["--config-dir", user_dir] + out
    # a ready study is a primary config of sweeps/; a directory of the user's (a tuned config:
    # +tuned=<name>) joins the search path beside it (Hydra takes one --config-dir only)
    if any(a.startswith(("hydra.searchpath=", "+hydra.searchpath=")) for a in out):
        fail(FpjaxInputError("with study=<name>, give your config directory as --config-dir DIR "
                             "or as hydra.searchpath=[file://DIR], not both"))
    found = Path(user_dir).expanduser().resolve()
    if not found.is_dir():
        fail(FpjaxInputError(f"--config-dir {user_dir}: no such directory (give the directory "
                             "that holds your config group, e.g. a tuning run's directory)"))
    os.environ[USER_CONFIG_DIR_ENV] = str(found)
    # (next to the user's overrides: argparse takes one run of them, so an option given after
    # them, ``--cfg job``, must stay after this one too)
    at = max((i + 1 for i, a in enumerate(out) if "=" in a and not a.startswith("-")
              and (i == 0 or out[i - 1] not in _VALUED)), default=len(out))
    return (["--config-dir", sweeps_dir()] + out[:at] + [f"hydra.searchpath=[file://{found}]"]
            + out[at:])


# Hydra's command-line options that take a value (the next argument)
_VALUED = ("--config-name", "-cn", "--config-path", "-cp", "--config-dir", "-cd", "--cfg", "-c",
           "--package", "-p", "--experimental-rerun")


def check_new_axes(argv: list[str]) -> None:
    """An override ``sweep.axes.<knob>=<spec>`` of an axis the study does not have needs a
    leading ``+`` (Hydra refuses it with "key not in struct"): say so, before Hydra starts."""
    import yaml

    if any(re.fullmatch(r"[+~]*sweep\.axes=.*", a) for a in argv):
        return  # the whole mapping is replaced on the command line
    chosen = next((m.group(1) for a in argv for m in [re.fullmatch(r"\+?study=(.*)", a)] if m),
                  None)
    path = Path(sweeps_dir()) / f"{chosen}.yaml" if chosen else Path(config_dir()) / "sweep.yaml"
    try:
        axes = ((yaml.safe_load(path.read_text()) or {}).get("sweep") or {}).get("axes") or {}
    except (OSError, yaml.YAMLError, AttributeError):
        return
    from fpjax.studies.sweep.axes import flatten_specs

    try:
        have = [n for n, _ in flatten_specs(axes)] if isinstance(axes, dict) else []
    except FpjaxInputError:
        return
    for a in argv:
        m = re.fullmatch(r"sweep\.axes\.([^=]+)=(.*)", a)
        if not m:
            continue
        node, ok = axes, True
        for part in m.group(1).split("."):
            if not isinstance(node, dict) or part not in node:
                ok = False
                break
            node = node[part]
        if not ok:
            study = f"study={chosen}" if chosen else "the default sweep config"
            fail(FpjaxInputError(
                f"sweep.axes.{m.group(1)} is not an axis of {study} (its axes: "
                f"{', '.join(have) or 'none'}): add a new axis with a leading +: "
                f"'+sweep.axes.{m.group(1)}={m.group(2)}'"))


def _cpu_devices() -> None:
    """One XLA host device per core (``FPJAX_CPU_DEVICES`` overrides the count): XLA CPU runs a
    scan's small per-step kernels on one thread, so a chunk split over host devices uses every
    core. Must run before JAX's backend starts (nothing at import time starts it)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    n = int(os.environ.get("FPJAX_CPU_DEVICES", os.cpu_count() or 1))
    if n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def check_env_overrides(argv: list[str]) -> None:
    """An override reading an environment variable that is not set (``sweep.part=
    ${oc.env:SLURM_ARRAY_TASK_ID}/...`` outside a SLURM array job) would fail inside Hydra,
    while it names the job's directory, in a traceback: say so first."""
    for a in argv:
        for var, default in re.findall(r"\$\{oc\.env:([A-Za-z_][A-Za-z0-9_]*)(,[^}]*)?\}", a):
            if var not in os.environ and not default:
                fail(FpjaxInputError(
                    f"{a}: its ${{...}} does not resolve (Environment variable {var!r} not "
                    "found): set that variable, or give the value itself (e.g. sweep.part=0/4 "
                    "outside a SLURM array job)"))


def main() -> None:
    """Console entry point (``fpjax-sweep``)."""
    _cpu_devices()
    check_env_overrides(sys.argv[1:])
    check_new_axes(sys.argv[1:])
    sys.argv = [sys.argv[0]] + _argv(sys.argv[1:])
    _hydra_main()


if __name__ == "__main__":
    main()
