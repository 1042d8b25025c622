"""Config → numerical core, shared by every CLI (sim, sweep, tune). The only Hydra-aware glue.

The plant families live in the library (:mod:`fpjax.families`); their knob names are the config
keys, so ``config_values(family, cfg)`` / ``config_structure(family, cfg)`` read any family's
settings out of a composed config from its knob table, and :class:`ConfigKind` drives a family
from a config. ``check_cfg`` rejects bad input with a message naming the setting, before
anything compiles.
"""
from __future__ import annotations

import math
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import jax.numpy as jnp
from omegaconf import DictConfig, ListConfig, OmegaConf

from fpjax.cli.cache import use_cache_setting
from fpjax.observer import DISTURBANCE_METHODS, GAIN_RULES
from fpjax.knobs import RULE
from fpjax.validate import FpjaxInputError, check_record_every

DTYPES = {"float64": jnp.float64, "float32": jnp.float32}


def _plain(val):
    return OmegaConf.to_container(val, resolve=True) if isinstance(val, (DictConfig, ListConfig)) \
        else val


def _node_path(name: str, cfg, ct):
    """Where knob ``name`` lives in a composed config: ``controller.*`` in the run's controller
    node (a variant may override it), everything else at its own dotted path."""
    if name.startswith("controller."):
        return ct, name.split(".", 1)[1]
    return cfg, name


def config_structure(family, cfg: DictConfig, controller: DictConfig | None = None) -> dict:
    """The structural settings of ``family`` in ``cfg`` (the family's table says which keys)."""
    ct = cfg.get("controller", None) if controller is None else controller
    given = {}
    for name in family.table.structural:
        node, path = _node_path(name, cfg, ct)
        val = None if node is None else OmegaConf.select(node, path, default=None)
        if val is not None and not (isinstance(val, str) and not val):
            given[name] = _plain(val)
    return family.structure(given)


def config_values(family, cfg: DictConfig, controller: DictConfig | None = None, *,
                  resolve_followers: bool = False) -> dict:
    """Knob values of ``family`` given in ``cfg`` (null / absent: the table's default or
    rule), each coerced to its declared type: the message names the config key. A knob with a
    rule (``controller.h``) whose config value interpolates another (``${plant.h}``) is left out,
    so the rule applies per scenario (ĥ follows a swept h), unless ``resolve_followers``."""
    ct = cfg.get("controller", None) if controller is None else controller
    groups = family.groups(config_structure(family, cfg, controller))
    out, off = {}, {}
    for k in family.table:
        if k.structural:
            continue
        if k.group and k.group not in groups:  # read only to refuse what would be ignored
            val = None if not k.activates else OmegaConf.select(cfg, k.name, default=None)
            if val is not None:
                off[k.name] = k.coerce(_plain(val))
            continue
        node, path = _node_path(k.name, cfg, ct)
        if k.default is RULE and not resolve_followers and _follows(node, path):
            continue  # `controller.h: ${plant.h}`: the family's rule (ĥ = h per scenario)
        val = None if node is None else OmegaConf.select(node, path, default=None)
        if val is not None:
            out[k.name] = k.coerce(_plain(val))
    family.table.check_groups(off, groups)
    return out


def _follows(node, path: str) -> bool:
    """Whether ``node.path`` is an interpolation of another setting (``${plant.h}``)."""
    parent, _, leaf = path.rpartition(".")
    sub = OmegaConf.select(node, parent) if parent else node
    return isinstance(sub, DictConfig) and leaf in sub and OmegaConf.is_interpolation(sub, leaf)


def scenario_values(cfg: DictConfig, controller: DictConfig | None = None) -> dict:
    """Knob values (see :data:`fpjax.scenarios.KNOBS`) of the scalar-plant scenario in ``cfg``."""
    from fpjax.families import get

    return config_values(get("scalar"), cfg, controller, resolve_followers=True)


def estimator_name(cfg: DictConfig) -> str:
    """The configured online delay estimator (``estimator.name``; ``none`` without one)."""
    est = cfg.get("estimator", None)
    return "none" if est is None else str(est.get("name", "none"))


def varying_delay(cfg: DictConfig) -> bool:
    dl = cfg.plant.get("delay", None)
    return bool(dl is not None and dl.get("varying", False))


def scheme_of(cfg: DictConfig, controller: DictConfig | None = None) -> str:
    """The name of the configured scheme: that of ``controller._target_`` (the import path of
    a scheme in the user's own module, imported, checked and registered here; one that does not
    resolve is refused naming the setting), else ``controller.name`` as given (the family's
    checks refuse an unknown one with its list)."""
    from fpjax import schemes

    ct = cfg.get("controller", None) if controller is None else controller
    if ct is None:
        raise FpjaxInputError("no controller configured: set controller=<name> or "
                              "controller._target_=module.object")
    target = ct.get("_target_", None) if isinstance(ct, DictConfig) else None
    if target:
        return schemes.resolve(str(target), "controller._target_").name
    return str(ct.get("name", ""))


def _configured_scheme(cfg: DictConfig):
    """The configured scheme object (``None``: a name the registry does not know; the checks
    refuse it with the family's list)."""
    from fpjax import schemes

    ct = cfg.get("controller", None)
    if not isinstance(ct, DictConfig):
        return None
    if ct.get("_target_", None):
        return schemes.get(scheme_of(cfg, ct))
    name = str(ct.get("name", "") or "")
    return schemes.get(name) if name in schemes.names() else None


def loop_from_cfg(cfg: DictConfig, scheme: str, controller: DictConfig | None = None,
                  block: int = 0):
    """The closed-loop structure for ``scheme`` (a name in :data:`fpjax.SCHEMES`);
    ``block > 1``: delay lines in block mode (see :func:`resolve_block`)."""
    return plant_kind(cfg).system(cfg, scheme, controller, block)


# config keys of the finite-time predictor's gains, for the library's messages
FT_NAMES = {"observer.L": "controller.ft.L", "observer.eps": "controller.ft.eps",
            "observer.lam": "controller.ft.lam", "r": "controller.r"}


def disturbance_of(ct: DictConfig) -> str:
    """``controller.disturbance``: the disturbance predictor of du / proposed (default sanz)."""
    return str(ct.get("disturbance", "sanz") or "sanz")


def observer_check_kw(cfg: DictConfig, controller: DictConfig | None = None) -> dict:
    """Keyword arguments of :func:`fpjax.validate.check_params` for the configured
    disturbance predictor (its gains are checked only where it is used)."""
    from fpjax import schemes

    ct = cfg.controller if controller is None else controller
    name = scheme_of(cfg, ct)
    uses = name in schemes.names() and schemes.get(name).uses_disturbance_predictor
    return {"disturbance": disturbance_of(ct) if uses else "sanz", "r": int(ct.r)}


def resolve_block(cfg: DictConfig, columns: dict) -> int:
    """``sim.block`` for a batch (:func:`fpjax.validate.resolve_block` on the config's
    ``sim.block``, default ``auto``, and the batch's ``plant.h`` / ``controller.h``)."""
    from fpjax.validate import resolve_block as resolve

    return resolve(cfg.get("sim", {}).get("block", "auto"),
                   {k: columns[k] for k in ("plant.h", "controller.h") if k in columns},
                   dt=float(cfg.dt), varying=varying_delay(cfg),
                   estimator=estimator_name(cfg) != "none", key="sim.block")


# config keys that are not knobs but are read by the CLIs
META_KEYS = ("plant.kind", "plant.name", "controller.name", "controller._target_",
             "reference.name", "disturbance.name", "sim.stability", "sim.block")


def _leaves(node, prefix: str):
    for key in node.keys():
        path = f"{prefix}.{key}"
        val = node._get_node(key)
        if isinstance(val, DictConfig) and not OmegaConf.is_interpolation(node, key):
            yield from _leaves(val, path)
        else:
            yield path


def override_key(override) -> str:
    """The setting a command-line override names (``+controller.p0=3`` -> ``controller.p0``)."""
    return str(override).partition("=")[0].lstrip("+~")


def command_line_overrides() -> list | None:
    """The command line's overrides of the running Hydra app (``None`` for a config composed
    without a Hydra run: tests, notebooks)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return [str(o) for o in HydraConfig.get().overrides.task]
    except ValueError:
        return None


def _multirun_job() -> bool:
    """Whether the running Hydra app is one job of a multirun (``-m``)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:
        return False


def carried_presets(family, overrides=None, swept=(), multirun=None) -> tuple:
    """The family's :attr:`~fpjax.families.base.Family.preset_knobs` whose value applies to a
    whole study rather than to this scheme (a study's or tune.yaml's observer pole, meant for
    the observer-based schemes of a multirun over controllers): those the command line does
    not set, and, in one job of a multirun that chooses the controller on the command line
    (``-m controller=pi,du,proposed controller.p0=1``), those it sets for every job; never one
    an axis sweeps. ``overrides``: the command line (default: the running Hydra app's; without
    a Hydra run the provenance is unknown and every preset value counts as carried)."""
    overrides = command_line_overrides() if overrides is None else overrides
    if overrides is None:
        overrides = []
    keys = {override_key(o) for o in overrides}
    multirun = _multirun_job() if multirun is None else multirun
    given = set() if (multirun and "controller" in keys) else keys
    return tuple(k for k in getattr(family, "preset_knobs", ())
                 if k not in given and k not in set(swept))


def check_unknown(kind: "ConfigKind", cfg: DictConfig, configured=()) -> None:
    """Refuse settings the plant family does not have (a ``+plant.hh=1`` would otherwise be
    ignored in silence): every leaf of the groups the family owns must be one of its knobs. A
    knob of another scheme than the ``configured`` ones is named as such."""
    import difflib

    from fpjax import schemes

    known = set(kind.table.names) | set(META_KEYS)
    for group in kind.family.config_groups:
        node = cfg.get(group, None)
        if not isinstance(node, DictConfig):
            continue
        for path in _leaves(node, group):
            if OmegaConf.select(cfg, path, default=None) is None:
                continue  # null: not set
            if path not in known and not any(k.startswith(path + ".") for k in known):
                owners = schemes.owners(path, kind.family.name)
                if owners:
                    raise FpjaxInputError(
                        f"{path} is a setting of scheme {' and '.join(owners)}, not of the "
                        f"configured controller {' / '.join(configured) or '(none)'}: choose "
                        f"controller={owners[0]}, or remove {path}")
                near = difflib.get_close_matches(path, sorted(known), n=2, cutoff=0.6)
                raise FpjaxInputError(
                    f"{path} is not a setting of plant family {kind.name}"
                    + (f" (did you mean {' or '.join(near)}?)" if near else "")
                    + f": remove it; the {group}.* settings are "
                    f"{sorted(k for k in known if k.startswith(group + '.'))}")


#: config groups a plant family may not read at all (the UAV: its reference and disturbances
#: are its own, under plant.*; its controller reads a few keys)
_OPTIONAL_GROUPS = ("controller", "reference", "disturbance", "estimator")


def check_unread_overrides(kind: "ConfigKind", overrides) -> None:
    """Refuse a command-line setting of a group the plant family does not own
    (``Family.config_groups``) where the family has no such setting: ``reference=steps`` or
    ``controller.kp=1`` on the UAV ran as if unset. ``overrides``: the command line (None
    outside a Hydra run: nothing to check)."""
    known = set(kind.table.names) | set(META_KEYS)
    for o in overrides or []:
        key = override_key(o)
        group = key.split(".", 1)[0]
        if group not in _OPTIONAL_GROUPS or group in kind.family.config_groups:
            continue
        mine = sorted(k for k in kind.table.names if k.startswith(group + "."))
        if key == group:  # a group's choice: reference=steps
            if not mine:
                raise FpjaxInputError(
                    f"{o} has no effect on plant family {kind.name}: it reads no {group}.* "
                    f"setting (its own are under plant.*): remove {key}=...")
            continue
        if key not in known and not any(k.startswith(key + ".") for k in known):
            raise FpjaxInputError(
                f"{key} has no effect on plant family {kind.name}, which has no such setting: "
                f"remove it; its {group}.* settings are {mine}")


def check_flag(cfg, key: str, default: bool = True) -> bool:
    """A true/false setting (``plots=maybe`` is refused, not read as true)."""
    val = OmegaConf.select(cfg, key, default=default)
    if isinstance(val, bool):
        return val
    raise FpjaxInputError(f"{key}={val} must be true or false")


def check_run(cfg: DictConfig) -> None:
    """The settings of one fpjax-sim invocation that are not a family's knobs: ``plots``,
    ``dtype``, ``compare``, ``variants`` (each refused with the fix, never coerced;
    ``record_every`` is :func:`check_cfg`'s, against the run's steps)."""
    check_flag(cfg, "plots")
    dtype_of(cfg)
    comp = cfg.get("compare", None)
    if comp is not None and (not isinstance(comp, ListConfig) or not len(comp)
                             or not all(isinstance(c, str) for c in comp)):
        raise FpjaxInputError(f"compare={to_plain(comp)} must be a non-empty list of controller "
                              "names, e.g. compare=[lechappe,du,proposed] (or null)")
    var = cfg.get("variants", None)
    if var is not None:
        if not isinstance(var, ListConfig):
            raise FpjaxInputError(f"variants={to_plain(var)} must be a list of "
                                  "{label: ..., controller: {...}} entries (or null)")
        for v in var:
            if not isinstance(v, DictConfig) or not isinstance(v.get("label", None), str):
                raise FpjaxInputError(f"variants entries need a label and overrides, e.g. "
                                      f"{{label: slow, controller: {{p0: 1}}}}; got {to_plain(v)}")
            extra = sorted(set(v.keys()) - {"label", "schemes", "controller", "plant",
                                            "estimator"})
            if extra:
                raise FpjaxInputError(f"variant {v.label!r}: unknown key(s) {extra}; a variant "
                                      "sets label, schemes, controller, plant, estimator")


def dtype_of(cfg: DictConfig):
    name = str(cfg.get("dtype", "float64"))
    if name not in DTYPES:
        raise FpjaxInputError(f"dtype={name} is not supported; use dtype=float64 or dtype=float32")
    return DTYPES[name]


def check_cfg(cfg: DictConfig, schemes: list[str], kind: "ConfigKind | None" = None) -> None:
    """Reject bad settings before compiling; messages name the key and the fix."""
    kind = plant_kind(cfg) if kind is None else kind
    from fpjax import schemes as registry

    for s in schemes:
        if s not in kind.schemes:
            runs = (list(registry.get(s).families) if s in registry.names() else None)
            why = (f"controller {s!r} does not run on plant family {kind.family.name} (its "
                   f"families: {runs})" if runs is not None else f"unknown controller {s!r}")
            raise FpjaxInputError(
                f"{why} for plant={cfg.plant.get('name', kind.name)}: choose "
                f"controller=<name> (or compare=[...]) from {sorted(kind.schemes)}")
    dt, T = cfg.get("dt"), cfg.get("T")
    for key, val in (("dt", dt), ("T", T), ("h_max", cfg.get("h_max"))):
        try:
            ok = math.isfinite(float(val)) and float(val) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise FpjaxInputError(f"{key} must be a finite number > 0, got {val!r}: set e.g. "
                                  f"{key}={ {'dt': 0.001, 'T': 100, 'h_max': 2.0}[key] }")
    if float(T) < float(dt):
        raise FpjaxInputError(f"T={T} is shorter than one step dt={dt}: raise T")
    if float(T) / float(dt) > 2 ** 31 - 1:
        raise FpjaxInputError(f"T={T} at dt={dt} is {float(T) / float(dt):.3g} steps, more than "
                              "a run can count (2^31 - 1): shorten T or raise dt")
    from fpjax.estimator import KINDS as EST_KINDS

    if estimator_name(cfg) not in EST_KINDS:
        raise FpjaxInputError(f"estimator={estimator_name(cfg)} is unknown: choose one of "
                              f"{list(EST_KINDS)}")
    if estimator_name(cfg) != "none" and not kind.family.estimators:
        from fpjax import families

        have = [n for n in families.names() if families.get(n).estimators]
        raise FpjaxInputError(f"an online delay estimator is not available for plant family "
                              f"{kind.name} (plant={kind.name}); the families with estimators: "
                              f"{have}: set estimator=none")
    ct = cfg.get("controller", None)
    if ct is not None:
        if str(ct.get("gain_rule", "binomial")) not in GAIN_RULES:
            raise FpjaxInputError(f"controller.gain_rule={ct.gain_rule} is unknown; use one of "
                                  f"{GAIN_RULES}")
        method = disturbance_of(ct)
        if method not in DISTURBANCE_METHODS:
            raise FpjaxInputError(f"controller.disturbance={method} is unknown; use one of "
                                  f"{list(DISTURBANCE_METHODS)}")
    rec = cfg.get("record_every", 0)
    if rec is not None and (isinstance(rec, bool) or not isinstance(rec, int) or rec < 0):
        raise FpjaxInputError(f"record_every={rec} must be a whole number >= 0 (0 records "
                              "nothing, n keeps every n-th step)")
    if rec:  # the CLIs run per-step delay lines: no block to fit
        check_record_every(rec, T, dt)
    check_unknown(kind, cfg, schemes)
    check_unread_overrides(kind, command_line_overrides())
    structure = kind.structure(cfg)  # types and ranges of the structural settings
    kind.family.check_structure(structure, [s for s in schemes if s in kind.schemes])


def quiet_logs() -> None:
    """Hydra sets the root logger to INFO; JAX's backend probing and matplotlib's font cache
    are noise for a user."""
    import logging

    for name in ("jax", "jax._src.xla_bridge", "matplotlib", "absl"):
        logging.getLogger(name).setLevel(logging.WARNING)


def start_job(cfg: DictConfig) -> None:
    """What every Hydra entry point does first: refuse a ``+name=value`` that found no config
    group (:func:`check_added_groups`), the compilation cache from ``cfg.cache_dir`` (the key
    taken out of ``cfg``) and the libraries' INFO logs lowered."""
    try:
        from hydra.core.hydra_config import HydraConfig

        overrides = [str(o) for o in HydraConfig.get().overrides.task]
    except ValueError:  # composed without a Hydra run
        overrides = []
    try:
        check_added_groups(cfg, overrides)
        check_interpolations(cfg)
    except FpjaxInputError as err:
        fail(err)
    use_cache_setting(cfg)
    quiet_logs()


def check_interpolations(cfg: DictConfig) -> None:
    """Every ``${...}`` in the config resolves (an environment variable that is not set, a key
    that does not exist), refused with the setting named instead of OmegaConf's traceback."""
    from omegaconf.errors import InterpolationResolutionError

    try:
        OmegaConf.to_container(cfg, resolve=True)
    except InterpolationResolutionError as err:
        key = getattr(err, "full_key", "") or "a setting"
        why = re.sub(r"^\w+ raised while resolving interpolation: ", "",
                     str(getattr(err, "msg", "") or err).split("\n")[0]).strip('"')
        hint = (": set that variable, or give the value itself (e.g. sweep.part=0/4 outside a "
                "SLURM array job)" if "Environment variable" in why else
                ": give the value itself, or an interpolation that resolves")
        raise FpjaxInputError(f"{key}: its ${{...}} does not resolve ({why}){hint}") from None


def check_added_groups(cfg: DictConfig, overrides) -> None:
    """``+name=value`` (no dot) adds config group ``name``'s option ``value``; where the search
    path holds no such group, Hydra adds a plain key ``name: value`` instead and nothing reads
    it (``+tuned=tuned`` with a ``--config-dir`` that is not a tuning run's directory would run
    the untuned controller). Refused, naming the fix."""
    for o in overrides:
        key, eq, val = str(o).partition("=")
        if not eq or not key.startswith("+") or "." in key or "/" in key:
            continue
        name = key.lstrip("+")
        node = cfg.get(name, None)
        if isinstance(node, (DictConfig, ListConfig)) or node is None:
            continue
        hint = (" A tuned config lives in its tuning run's directory: give that directory "
                "(outputs/tune/<date>/<time>, the one holding tuned/tuned.yaml) as "
                "--config-dir." if name == "tuned" else "")
        raise FpjaxInputError(
            f"{key}={val}: no config group {name!r} with an option {val!r} is on the config "
            f"search path, so it would be ignored.{hint}")


def remove_if_empty(out: Path, logs=()) -> None:
    """Bad input writes nothing: remove the directory Hydra created for this job when it holds
    nothing but ``logs`` (the job's own log file and Hydra's record of its config, which only
    say what the command line said), and its parents left empty, up to the working
    directory."""
    try:
        stop = Path.cwd().resolve()
        d = Path(out).resolve()
        if d.is_dir() and d != stop and all(q.name in logs for q in d.iterdir()):
            for q in d.iterdir():
                shutil.rmtree(q) if q.is_dir() else q.unlink()
        while d != stop and d.is_dir() and not any(d.iterdir()):
            d.rmdir()
            d = d.parent
        # a multirun's top directory that holds only Hydra's multirun.yaml
        if d.is_dir() and d != stop and [q.name for q in d.iterdir()] == ["multirun.yaml"]:
            (d / "multirun.yaml").unlink()
            d.rmdir()
    except OSError:
        pass


def fail(err: Exception) -> None:
    """Print a user error and exit with status 2 (no traceback)."""
    print(f"fpjax: error: {err}", file=sys.stderr)
    raise SystemExit(2)


def to_plain(cfg: Any):
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, (DictConfig, ListConfig)) \
        else cfg


# --------------------------------------------------------------------------------------------
# Plant families seen from a config. The families live in the library (fpjax.families: knob
# table, make_params, system, checks on plain values); a ConfigKind reads one family's settings
# out of a composed config (the knob names are the config keys) and calls it.
# --------------------------------------------------------------------------------------------


class ConfigKind:
    """A plant family (:mod:`fpjax.families`) driven by a composed config."""

    def __init__(self, family):
        self.family = family
        self.name = family.name
        self.output_names = tuple(family.output_names)
        self.knobs = family.table.numeric
        self.table = family.table

    @property
    def schemes(self) -> tuple:
        return tuple(self.family.schemes)

    def structure(self, cfg, controller=None) -> dict:
        return config_structure(self.family, cfg, controller)

    def values(self, cfg, controller=None) -> dict:
        return config_values(self.family, cfg, controller)

    def complete(self, values, cfg=None):
        return self.family.complete(values, None if cfg is None else self.structure(cfg))

    def make_params(self, values, dtype=jnp.float64):
        return self.family.make_params(values, dtype)

    def system(self, cfg, scheme, controller=None, block=0):
        return self.family.system(scheme, self.structure(cfg, controller), block=int(block))

    def simulate(self, system, params, T, record_every=0, checkpoint_every=0,
                 stability="auto"):
        return self.family.simulate(system, params, T, record_every=record_every,
                                    checkpoint_every=checkpoint_every, stability=stability)

    def simulate_batch(self, system, params, T, record_every=0, stability="auto"):
        return self.family.simulate_batch(system, params, T, record_every=record_every,
                                          stability=stability)

    def check(self, cfg, schemes):
        check_cfg(cfg, schemes, self)

    def check_values(self, values, cfg, where=""):
        self.family.check_values(values, self.structure(cfg), where)

    def check_batch(self, params, cfg, scheme=None, block=0):
        scheme = scheme or scheme_of(cfg)
        self.family.check_params(params, self.structure(cfg), scheme, batched=True,
                                 block=block)


_KINDS: dict = {}


def plant_kind(cfg_or_name) -> ConfigKind:
    """The family of ``cfg.plant.kind`` (or a family name), seen from configs."""
    from fpjax import families

    name = cfg_or_name if isinstance(cfg_or_name, str) else str(cfg_or_name.plant.get("kind",
                                                                                        "scalar"))
    if name not in families.names():
        raise FpjaxInputError(f"plant.kind={name} is unknown; known kinds: {families.names()}")
    fam = families.get(name)
    if fam.shape_keys and not isinstance(cfg_or_name, str):
        # a family whose table depends on shapes (statespace): bind it to the config's arrays
        cfg, ct = cfg_or_name, cfg_or_name.get("controller", None)
        raw = {}
        for key in fam.shape_keys:
            node, path = _node_path(key, cfg, ct)
            raw[key] = None if node is None else _plain(OmegaConf.select(node, path,
                                                                         default=None))
        fam = fam.specialise(raw, config=True)
    if not isinstance(cfg_or_name, str):
        sch = _configured_scheme(cfg_or_name)
        if sch is not None and sch.knobs and fam.name in sch.families:
            fam = fam.for_scheme(sch)  # the scheme's own knobs join the family's
    if fam not in _KINDS:
        _KINDS[fam] = ConfigKind(fam)
    return _KINDS[fam]
