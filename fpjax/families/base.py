"""What a plant family is: the protocol every family implements, and the shared parts.

A family (:class:`Family`) is a knob table plus five functions of plain values — no config
object, no Hydra:

- ``structure(given) -> dict``: the structural settings (``dt``, ``h_max``, ``controller.r``,
  ...; the table's ``structural`` knobs) with defaults filled and types checked;
- ``complete(values, structure) -> dict``: the numeric knobs with defaults filled; unknown
  names are a ``KeyError`` listing the known ones;
- ``check_values(values, structure)``: concrete checks (NumPy only) with messages naming the
  setting and the fix; ``check_params(params, structure, scheme, batched=...)`` the same on a
  built (batched) params pytree;
- ``make_params(values, dtype) -> params``: pure jnp, so ``jax.vmap`` over columns builds a
  batch (every numeric knob a leaf: new values never recompile);
- ``system(scheme, structure, block=0) -> loop``: the closed-loop structure, a factory of
  structure only; ``simulate`` / ``simulate_batch`` run it (:mod:`fpjax.simulate`).

The schemes a family runs are those of the scheme registry (:mod:`fpjax.schemes`) that name it
in their ``families``; a family asks the scheme object for what it needs (its disturbance
predictor, its own knobs), never its name. ``for_scheme(scheme)`` is the family with the
scheme's own knobs (``controller.*``) added to its table and built into ``Params.scheme``.

It also says what a front-end may do with it (class attributes: ``output_names``,
``estimators``, ``varying_delay``, ``block_lines``, ``preset_knobs``, and for the experiment
runner :mod:`fpjax.studies.experiment` ``experiment_variants``, ``default_scheme``,
``experiment_writer``), so no front-end tests a family's name. The loop ``system`` builds lives
in :mod:`fpjax.loops`.

A family is registered by name in :mod:`fpjax.families`; the CLIs only look it up.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.knobs import Knob, KnobTable, unknown_message
from fpjax.validate import FpjaxInputError, UnknownSetting, capacity_for, check_positive


def common_structure() -> tuple:
    """The structural settings every family has: the controller step and the delay buffer."""
    return (
        Knob("dt", 1.0e-3, structural=True, unit="s", label="controller step", lo=0.0,
             open_lo=True, fix="set e.g. dt=0.001"),
        Knob("h_max", 2.0, structural=True, unit="s", label="delay-buffer capacity", lo=0.0,
             open_lo=True, fix="set h_max to the longest delay to hold, e.g. h_max=2"),
    )


def controller_structure() -> tuple:
    """The structural settings of the LTI schemes' controllers: the disturbance predictor's
    order, gain rule and kind."""
    from fpjax.observer import DISTURBANCE_METHODS, GAIN_RULES

    return (
        Knob("controller.r", 2, kind="int", structural=True, lo=0, hi=8,
             label="disturbance-predictor order r",
             fix="set controller.r to a whole number in 0..8 (the seed uses r=2)"),
        Knob("controller.gain_rule", "binomial", kind="choice", choices=GAIN_RULES,
             structural=True, label="observer gain rule"),
        Knob("controller.disturbance", "sanz", kind="choice", choices=DISTURBANCE_METHODS,
             structural=True, label="disturbance predictor of du / proposed"),
    )


# the finite-time disturbance predictor's gains (controller.disturbance=finite_time)
FINITE_TIME_KNOBS = ("controller.ft.L", "controller.ft.eps", "controller.ft.lam")
# the linear disturbance predictor's pole ([5]; controller.disturbance=sanz)
P0_KNOB = "controller.p0"
# the disturbance predictor's choice (structural): read only by schemes that have one
DISTURBANCE_KNOB = "controller.disturbance"
# the disturbance predictor's order and its linear observer's gain rule (structural): read
# only by schemes that have one (the rule only by the linear one)
ORDER_KNOB = "controller.r"
GAIN_RULE_KNOB = "controller.gain_rule"
# the sine's frequency and phase: read only where its amplitude is not 0
SINE_KNOBS = ("reference.omega", "reference.phase")

# the largest delay buffer (in steps) a loop may be built with: 2^24 float64 entries per
# buffer row already take 128 MiB per scenario
MAX_CAPACITY = 1 << 24


def check_lti_structure(family, s: Mapping) -> None:
    """The structure checks shared by the LTI families (scalar, state-space): the finite-time
    disturbance predictor's highest order, and an online delay estimator only with the sanz
    disturbance predictor. Errors through ``family.error``."""
    from fpjax.observer import FT_MAX_ORDER

    if s["controller.disturbance"] == "finite_time" and s["controller.r"] > FT_MAX_ORDER:
        raise family.error(
            f"controller.r={s['controller.r']}: controller.disturbance=finite_time "
            f"supports r <= {FT_MAX_ORDER} (Levant's parameters cover differentiation "
            "orders <= 5): lower controller.r")
    if s["estimator.name"] != "none" and s["controller.disturbance"] != "sanz":
        raise family.error(
            f"controller.disturbance={s['controller.disturbance']} with an online delay "
            f"estimator (estimator={s['estimator.name']}) is not supported: the time-varying "
            "predictor carries the sanz disturbance predictor only; set "
            "controller.disturbance=sanz or estimator=none")


def check_reference_steps(n_levels: int, times, where: str = "") -> None:
    """A steps reference: one switching time fewer than levels, in increasing order."""
    n_tm = np.shape(times)[-1] if np.ndim(times) else 0
    if n_tm != n_levels - 1:
        raise FpjaxInputError(f"reference.times has {n_tm} entries for {n_levels} level(s): a "
                              f"steps reference needs one switching time fewer than levels{where}")
    if np.size(times) and np.any(np.diff(np.asarray(times, float), axis=-1) < 0):
        raise FpjaxInputError(f"reference.times={_list(times)} must be increasing{where}")


def unused_message(name: str, value, why: str, where: str = "") -> str:
    from fpjax.knobs import show

    return f"{name}={show(value)}{where} has no effect: {why}, or leave {name} unset"


def refuse_unused(found, values: Mapping, carried=(), where: str = "") -> None:
    """Refuse the first knob that every entry of ``found`` (:meth:`Family.unused` of each run
    or scheme) lists, unless ``carried``; ``values``: the values (and structure) of the
    first."""
    for name in (found[0] if found else {}):
        if name not in carried and all(name in f for f in found):
            raise FpjaxInputError(unused_message(name, values.get(name), found[0][name], where))


def _list(v) -> str:
    return "[" + ",".join(f"{float(x):g}" for x in np.ravel(v)) + "]"


class Family:
    """Base class of the plant families (see the module docstring for the protocol)."""

    name: str = ""
    table: KnobTable
    output_names: tuple = ("x",)
    config_groups: tuple = ("plant",)  # config groups whose every key is one of its knobs
    estimators: bool = False      # online delay estimators available
    varying_delay: bool = False   # time-varying true delay available
    block_lines: bool = False     # its loops run delay lines in block mode (fpjax.delay)
    shape_keys: tuple = ()        # config keys whose shapes bind the table (specialise)
    # knobs that set others by a rule where those are absent: rate knob -> (the knobs it sets,
    # what it sets, in words); with all of them given, tuning the rate changes nothing
    rule_knobs: Mapping = {}
    # the plant config (configs/plant/<name>.yaml) that selects this family whatever the
    # user's plant group, for configs written for it (a tuned config); None: the family has
    # several plant configs (or is the default one), the user's choice stays
    plant_config: str | None = None
    # knobs a preset may carry for every scheme of a study (a study file or tune.yaml sets the
    # observer pole, or the disturbance predictor, for the observer-based schemes of a
    # multirun over controllers): a front-end
    # passes them as ``carried`` to :meth:`check_used` unless the user set them (on its command
    # line) or swept them; the library refuses them like any other unused setting
    preset_knobs: tuple = (P0_KNOB, DISTURBANCE_KNOB, ORDER_KNOB, *SINE_KNOBS)
    # what an experiment of this family runs and writes (fpjax.studies.experiment):
    # "replace": a variant without schemes targets the observer-based schemes and replaces
    # their base run; "extend": it targets every compared scheme, after its base run
    experiment_variants: str = "replace"
    # the scheme an experiment runs where the one it names does not run on this family (None:
    # refused)
    default_scheme: str | None = None
    # the writer of its experiments' outputs (fpjax.studies.experiment.WRITERS)
    experiment_writer: str = "tracking"

    @property
    def schemes(self) -> tuple:
        """Names of the registered schemes that run on this family (:mod:`fpjax.schemes`)."""
        from fpjax import schemes

        return tuple(schemes.names(self.name))

    def scheme(self, scheme, where: str = "controller"):
        """The scheme object ``scheme`` names, refused unless it runs on this family."""
        from fpjax import schemes

        sch = schemes.get(scheme, where)
        if self.name not in sch.families:
            raise self.error(f"controller {sch.name!r} is not available for plant family "
                             f"{self.name}: choose one of {sorted(self.schemes)}"
                             + ("" if isinstance(scheme, str) and scheme == sch.name else
                                f" (the scheme runs on {list(sch.families)})"))
        return sch

    def for_scheme(self, scheme) -> "Family":
        """This family with ``scheme``'s own knobs (itself for a scheme without any)."""
        sch = self.scheme(scheme)
        if not sch.knobs:
            return self
        key = (id(self), id(sch))
        fam = _WITH_SCHEME.get(key)
        if fam is None:
            fam = _WITH_SCHEME[key] = WithSchemeKnobs(self, sch)
        return fam

    def disturbance_predictor(self, scheme, structure: Mapping) -> str:
        """The disturbance predictor the loop of ``scheme`` runs: ``"sanz"`` or
        ``"finite_time"`` (``controller.disturbance``) where the scheme uses one, ``""`` where it
        has none."""
        from fpjax import schemes

        if not schemes.get(scheme).uses_disturbance_predictor:
            return ""
        return str(dict(structure or {}).get("controller.disturbance", "sanz"))

    def unused(self, values: Mapping, structure: Mapping, scheme, *,
               set_only: bool = True) -> dict:
        """The knobs of ``values`` set to another value than their default (with ``set_only``
        false: at any value) that the loop of ``scheme`` never reads, each with the reason and
        the fix: the observer pole ``controller.p0`` without the linear disturbance predictor
        (a scheme without one, or ``controller.disturbance=finite_time``), the finite-time
        predictor's gains without that predictor, the predictor's order (structure) without a
        predictor or where the scheme fixes it, the linear observer's gain rule without that
        observer, an estimator gain the chosen estimator (or none) does not read, and a rule's
        rate (:attr:`rule_knobs`) beside every knob it would set."""
        from fpjax import schemes
        from fpjax.knobs import is_default

        out = {}
        obs = self.disturbance_predictor(scheme, structure)
        name = schemes.get(scheme).name
        dp = [s for s in self.schemes if schemes.get(s).uses_disturbance_predictor]
        dist = dict(structure or {}).get(DISTURBANCE_KNOB)
        if (not obs and dist is not None and DISTURBANCE_KNOB in self.table
                and str(dist) != str(self.table[DISTURBANCE_KNOB].default)):
            out[DISTURBANCE_KNOB] = (f"controller {name} has no disturbance predictor, so the "
                                     f"choice of one is never read: choose one of {dp}")
        order = dict(structure or {}).get(ORDER_KNOB)
        fixed = getattr(schemes.get(scheme), "observer_order", None)
        if (order is not None and ORDER_KNOB in self.table and not isinstance(order, bool)
                and order != self.table[ORDER_KNOB].default):
            if not obs:
                out[ORDER_KNOB] = (f"controller {name} has no disturbance predictor, so its "
                                   f"order is never read: choose one of {dp}")
            elif fixed is not None and order != fixed:
                out[ORDER_KNOB] = (f"controller {name} fixes its disturbance predictor's order "
                                   f"at r = {fixed}: choose another scheme to set it")
        rule = dict(structure or {}).get(GAIN_RULE_KNOB)
        if (obs != "sanz" and rule is not None and GAIN_RULE_KNOB in self.table
                and str(rule) != str(self.table[GAIN_RULE_KNOB].default)):
            out[GAIN_RULE_KNOB] = (
                f"it sets the gains of the linear disturbance observer, unused with "
                f"controller.disturbance={obs}: set controller.disturbance=sanz" if obs else
                f"controller {name} has no disturbance observer, so its gain rule is never "
                f"read: choose one of {dp}")
        if self.estimators:  # an estimator's gain that the chosen one does not read
            from fpjax.estimator import USES

            est = str(dict(structure or {}).get("estimator.name", "none"))
            reads = USES.get(est, ())
            for k in values:
                leaf = k[len("estimator."):]
                if (not k.startswith("estimator.") or k not in self.table or leaf in reads
                        or self.table[k].structural
                        or set_only and is_default(self.table[k], values[k])):
                    continue
                owners = [e for e, r in USES.items() if leaf in r]
                out[k] = (f"estimator {est} does not read it (it reads "
                          f"{', '.join('estimator.' + r for r in reads)}): choose one that "
                          f"does ({', '.join('estimator=' + o for o in owners)})" if reads else
                          "no online delay estimator runs (estimator=none), so no estimator "
                          "gain is read: choose one, e.g. estimator=gradient")
        amp = values.get("reference.amp")
        if amp is not None and not np.any(np.asarray(amp, float) != 0):  # no sine at all
            for k in SINE_KNOBS:
                if (k in values and k in self.table
                        and not (set_only and is_default(self.table[k], values[k]))):
                    out[k] = ("the reference's sine has amplitude reference.amp = 0: set "
                              "reference.amp to the sine's amplitude")
        for rate, (sets, what) in dict(self.rule_knobs).items():
            if (rate in values and rate in self.table
                    and not (set_only and is_default(self.table[rate], values[rate]))
                    and all(values.get(k) is not None for k in sets)):
                out[rate] = (f"it only sets {what}, and {' and '.join(sets)} are given: leave "
                             "them unset (null) for the rule to set them")
        for knob in (P0_KNOB,) + FINITE_TIME_KNOBS:
            if (knob not in values or knob not in self.table
                    or set_only and is_default(self.table[knob], values[knob])):
                continue
            if knob == P0_KNOB:
                if not obs:
                    out[knob] = (f"controller {name} has no disturbance observer, so its pole "
                                 f"is never read: choose one of {dp}")
                elif obs == "finite_time":
                    out[knob] = ("it is the pole of the linear disturbance predictor, unused "
                                 "with controller.disturbance=finite_time: set "
                                 "controller.disturbance=sanz")
                continue
            if obs == "finite_time":
                continue
            if not obs:
                out[knob] = (f"controller {name} has no disturbance "
                             f"predictor: choose one of {dp} with "
                             "controller.disturbance=finite_time")
            else:
                out[knob] = (f"it is a gain of the finite-time disturbance predictor, unused with "
                             f"controller.disturbance={obs}: set "
                             "controller.disturbance=finite_time")
        return out

    def check_used(self, values: Mapping, structure: Mapping, schemes=(), where: str = "",
                   carried=()) -> None:
        """Refuse a knob set (to another value than its default) that none of the loops of
        ``schemes`` reads (:meth:`unused`): it would be ignored without a word. ``carried``:
        knobs whose value a preset carries for every scheme of a study (a front-end's config
        files: the observer pole of a study run with several controllers, see
        :attr:`preset_knobs`), not refused."""
        refuse_unused([self.unused(values, structure, sc) for sc in schemes],
                      {**dict(structure or {}), **dict(values)}, carried, where)

    # -- errors --------------------------------------------------------------------------
    @staticmethod
    def error(msg: str) -> FpjaxInputError:
        return FpjaxInputError(msg)

    # -- structure -----------------------------------------------------------------------
    def structure(self, given: Mapping | None = None, **kw) -> dict:
        """Structural settings: ``given`` (and keyword overrides, dots as ``__``) on top of the
        table's defaults, each coerced to its type (an error names the setting)."""
        given = {**(given or {}), **{k.replace("__", "."): v for k, v in kw.items()}}
        out = {}
        for name in self.table.structural:
            k = self.table[name]
            v = given.get(name, None)
            out[name] = k.default if v is None else k.coerce(v)
        extra = sorted(set(given) - set(out))
        if extra:
            raise self.error(f"unknown structural setting(s) {extra} for plant family "
                             f"{self.name}; known: {list(self.table.structural)}")
        return out

    def capacity(self, structure: Mapping) -> int:
        """Delay-buffer length in steps for ``h_max`` at ``dt``."""
        dt, h_max = float(structure["dt"]), float(structure["h_max"])
        check_positive("dt", dt, "Set dt to the controller step in seconds, e.g. dt=0.001.")
        check_positive("h_max", h_max, "Set h_max to the longest delay the loop must hold, in "
                       "seconds, e.g. h_max=2.")
        cap = capacity_for(h_max, dt)
        if cap > MAX_CAPACITY:
            raise self.error(
                f"h_max={h_max:g} at dt={dt:g} needs a delay buffer of {cap} steps per "
                f"scenario, more than {MAX_CAPACITY} ({MAX_CAPACITY * 8 >> 20} MiB per buffer "
                f"row): lower h_max to the longest delay the study needs (<= "
                f"{(MAX_CAPACITY - 2) * dt:g} s at this dt) or raise dt")
        return cap

    def check_structure(self, structure: Mapping, schemes=()) -> dict:
        """The completed structure, after the checks of the schemes it is used with."""
        s = self.structure(structure)
        objs = [self.scheme(sc) for sc in schemes]
        self.capacity(s)
        if not self.estimators and s.get("estimator.name", "none") != "none":
            raise self.error(f"an online delay estimator is not available for plant family "
                             f"{self.name}: set estimator=none")
        for sch in objs:
            if s.get("estimator.name", "none") != "none" and not sch.estimators:
                raise self.error(f"controller {sch.name} takes no online delay estimate: set "
                                 "estimator=none")
        return s

    def groups(self, structure: Mapping) -> tuple:
        return ()

    def bind(self, values: Mapping) -> "Family":
        """The family a scenario's ``values`` need (itself; a family whose table depends on
        its plant's shapes returns the one bound to them)."""
        return self

    def specialise(self, raw: Mapping, *, config: bool = False) -> "Family":
        """The family bound to the shapes of the raw settings ``raw`` (its ``shape_keys`` →
        values, as a config gives them): a family whose table depends on dimensions (the
        state-space one) returns the instance for them; every other family itself."""
        return self

    # -- values --------------------------------------------------------------------------
    def complete(self, values: Mapping, structure: Mapping | None = None) -> dict:
        return self.table.complete(values, self.groups(self.structure(structure)),
                                   what=f"{self.name} scenario")

    def check_values(self, values: Mapping, structure: Mapping, where: str = "") -> None:
        self.table.check(values, where)

    def check_params(self, params, structure: Mapping, scheme: str, *, batched: bool = False,
                     block: int = 0, names: Mapping | None = None) -> None:
        pass

    def make_params(self, values: Mapping, dtype=jnp.float64):
        raise NotImplementedError(f"plant family {self.name} defines no make_params")

    def make_batch(self, columns: Mapping, dtype=jnp.float64):
        """Batched params from knob columns, then ``vmap(make_params)``: a scalar knob as an
        ``(S,)`` array or a scalar (broadcast), a vector knob as ``(S, L)`` or ``(L,)``
        (broadcast); seeds as ``uint32``, every other column as ``dtype``."""
        kinds = {k.name: k.kind for k in self.table}
        S, first = 1, None
        for k, v in columns.items():
            shp = np.shape(v)
            batched = 2 if kinds.get(k) == "vector" else 1
            if len(shp) > batched:
                raise FpjaxInputError(
                    f"make_batch: column {k} has shape {shp}: a "
                    + ("vector knob's column is (S, L) or (L,)" if batched == 2 else
                       "scalar knob's column is (S,) or one number"))
            if len(shp) == batched and shp[0] != 1:
                if first is not None and shp[0] != S:
                    raise FpjaxInputError(
                        f"make_batch: column {k} has {shp[0]} rows, column {first} {S}: give "
                        "every column the batch's rows (or one value, broadcast)")
                S, first = shp[0], first or k
        cols = {}
        for k, v in columns.items():
            v = jnp.asarray(v, jnp.uint32 if kinds.get(k) == "seed" else dtype)
            if kinds.get(k) == "vector":
                cols[k] = jnp.broadcast_to(v, (S,) + v.shape[-1:]) if v.ndim == 1 else v
            else:
                cols[k] = jnp.broadcast_to(v, (S,))
        return self.batch_params(cols, dtype)

    def batch_params(self, columns: Mapping, dtype=jnp.float64):
        """``vmap(make_params)`` over complete knob columns (every one with the batch's leading
        axis), as one compiled program per family, dtype and column shapes (kept on the
        family): built op by op instead, every primitive of the discretisation's rules would be
        compiled on its own."""
        fns = self.__dict__.setdefault("_batch_params_fns", {})
        key = jnp.dtype(dtype).name
        if key not in fns:
            fns[key] = jax.jit(jax.vmap(lambda c: self.make_params(c, dtype)))
        return fns[key](dict(columns))

    def system(self, scheme: str, structure: Mapping, block: int = 0):
        raise NotImplementedError(f"plant family {self.name} defines no system")

    # -- running -------------------------------------------------------------------------
    def simulate(self, system, params, T, record_every=0, checkpoint_every=0,
                 stability="auto"):
        from fpjax.simulate import simulate
        from fpjax.validate import check_record_every

        rec = check_record_every(record_every, T, system.dt,
                                 block=getattr(system, "block", 0))
        return simulate(system, params, T, record_every=rec,
                        checkpoint_every=checkpoint_every, stability=stability)

    def simulate_batch(self, system, params, T, record_every=0, stability="auto"):
        from fpjax.simulate import simulate_batch
        from fpjax.validate import check_record_every

        rec = check_record_every(record_every, T, system.dt,
                                 block=getattr(system, "block", 0))
        return simulate_batch(system, params, T, record_every=rec, stability=stability)

    def make(self, scheme: str, values: Mapping | None = None, dtype=jnp.float64,
             block: int = 0, **structure):
        """``(loop, params)`` of one scenario: ``values`` completed and checked, the loop built
        from ``structure`` (keywords, dots as ``__``: ``controller__r=1``)."""
        fam = self.for_scheme(scheme)
        s = fam.check_structure(fam.structure(None, **structure), [scheme])
        scheme = fam.scheme(scheme).name
        vals = fam.complete(dict(values or {}), s)
        fam.check_values(vals, s)
        fam.table.check_one(vals)
        fam.check_used(vals, s, [scheme])
        params = fam.make_params(vals, dtype)
        fam.check_params(params, s, scheme, block=block)
        return fam.system(scheme, s, block=block), params


_WITH_SCHEME: dict = {}


class WithSchemeKnobs(Family):
    """A family with a scheme's own knobs (:meth:`Family.for_scheme`): its table is the
    family's plus the scheme's ``knobs``; ``make_params`` puts ``scheme.params(values of
    those knobs, dtype)`` into ``Params.scheme``. Everything else is the family's."""

    def __init__(self, base: Family, scheme):
        self.base, self.scheme_obj = base, scheme
        for attr in ("name", "output_names", "config_groups", "estimators", "varying_delay",
                     "block_lines", "shape_keys", "rule_knobs", "plant_config",
                     "preset_knobs", "experiment_variants", "default_scheme",
                     "experiment_writer"):
            setattr(self, attr, getattr(base, attr))
        self.own = KnobTable(family=f"{base.name}+{scheme.name}", knobs=tuple(scheme.knobs))
        clash = [k.name for k in scheme.knobs if k.name in base.table]
        if clash:
            raise self.error(f"scheme {scheme.name} declares knob(s) {clash} that plant family "
                             f"{base.name} has already: rename them (controller."
                             f"{scheme.name}.<knob>)")
        self.table = KnobTable(family=base.table.family,
                               knobs=tuple(base.table.knobs) + tuple(scheme.knobs))

    def __getattr__(self, attr):  # what this class does not define: the family's
        return getattr(self.base, attr)

    def __repr__(self):
        return f"{self.base!r}+{self.scheme_obj.name}"

    @property
    def schemes(self) -> tuple:
        return self.base.schemes

    def for_scheme(self, scheme) -> Family:
        sch = self.scheme(scheme)
        return self if sch is self.scheme_obj else self.base.for_scheme(sch)

    def _split(self, values: Mapping):
        own = {k: v for k, v in values.items() if k in self.own}
        return {k: v for k, v in values.items() if k not in self.own}, own

    def structure(self, given=None, **kw):
        return self.base.structure(given, **kw)

    def check_structure(self, structure, schemes=()):
        return self.base.check_structure(structure, schemes)

    def groups(self, structure):
        return self.base.groups(structure)

    def bind(self, values):
        rest, _ = self._split(values)
        b = self.base.bind(rest)
        return self if b is self.base else b.for_scheme(self.scheme_obj)

    def specialise(self, raw, *, config=False):
        b = self.base.specialise(raw, config=config)
        return self if b is self.base else b.for_scheme(self.scheme_obj)

    def complete(self, values, structure=None):
        rest, own = self._split(values)
        unknown = self.base.table.unknown(rest)
        if unknown:  # (the message lists the scheme's own knobs beside the family's)
            raise UnknownSetting(unknown_message(
                unknown, list(self.base.table.numeric) + list(self.own.numeric),
                f"{self.base.name} scenario (scheme {self.scheme_obj.name})"))
        out = self.base.complete(rest, structure)
        out.update(self.own.complete(own, what=f"scheme {self.scheme_obj.name}"))
        return out

    def check_values(self, values, structure, where: str = ""):
        rest, own = self._split(values)
        self.base.check_values(rest, structure, where)
        self.own.check(own, where)

    def make_params(self, values, dtype=jnp.float64):
        rest, own = self._split(values)
        return self.base.make_params(rest, dtype)._replace(
            scheme=self.scheme_obj.params(own, dtype))

    def check_params(self, params, structure, scheme, *, batched=False, block=0, names=None):
        self.base.check_params(params, structure, scheme, batched=batched, block=block,
                               names=names)

    def system(self, scheme, structure, block=0):
        return self.base.system(scheme, structure, block=block)
