"""Sweep axes and the scenario design: axis specs → :class:`Design` → per-scenario knob columns.

1. :func:`parse_axes` turns a nested ``{knob path: spec}`` mapping into :class:`Axis` objects
   (grids: ``values``, ``linspace``, ``logspace``; Monte-Carlo: ``uniform``, ``normal``,
   ``truncnormal``, ``loguniform``), rejecting unknown names (with close matches) and invalid
   parameters;
2. :func:`design` lays out the scenarios: the grid axes combine as a product (first axis
   slowest) and every grid point gets ``samples`` Monte-Carlo draws. Draw ``j`` of axis ``a``
   comes from ``fold_in(fold_in(PRNGKey(seed), j), crc32(a))``: it depends on (seed, draw index,
   axis name) only, never on chunking or devices, and grid points and controllers (jobs of a
   multirun with the same seed) are compared on the same draws (common random numbers);
3. :func:`knob_columns` maps axis values to the family's knobs (``controller.h_ratio`` → ĥ,
   ``reference.levels.1`` → one element of a vector knob, ĥ following a swept h where the base
   scenario leaves ĥ to the rule), and :func:`check_delays` rejects delays beyond the buffer.

NumPy and JAX's PRNG only; no family is named here (the study asks its family).
"""
from __future__ import annotations

import difflib
import functools
import hashlib
import json
import math
import zlib
from typing import Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.validate import FpjaxInputError, check_delay

GRID_KINDS = ("values", "linspace", "logspace")
MC_KINDS = ("uniform", "normal", "truncnormal", "loguniform")
SPEC_KINDS = GRID_KINDS + MC_KINDS
# Axes that are not knobs themselves but set one: name -> (target knob, base knob).
DERIVED = {"controller.h_ratio": ("controller.h", "plant.h")}
DERIVED_LABELS = {"controller.h_ratio": "ĥ / h (model / true delay)"}


class Axis(NamedTuple):
    """One sweep axis: ``name`` (a knob, a derived axis or ``<vector knob>.<index>``),
    ``kind`` (a key of :data:`SPEC_KINDS`), ``args`` (its parameters, floats) and, for grids,
    the ``values``."""

    name: str
    kind: str
    args: tuple
    values: np.ndarray | None

    @property
    def is_grid(self) -> bool:
        return self.kind in GRID_KINDS


# ------------------------------------------------------------------------------------------
# Axis specs
# ------------------------------------------------------------------------------------------


def flatten_specs(tree: Mapping, prefix: str = ""):
    """Yield ``(dotted name, spec dict)`` for every spec node of a nested mapping. A spec is a
    mapping ``{kind: args}`` or a list ``[kind, *args]`` (the list form can be replaced from
    the command line: ``sweep.axes.plant.h=[values,0.5,1.0]``)."""
    for key, node in tree.items():
        name = f"{prefix}{key}"
        if isinstance(node, (list, tuple)) and node and isinstance(node[0], str):
            if node[0] not in SPEC_KINDS:
                raise FpjaxInputError(f"sweep axis {name}: unknown spec kind {node[0]!r}; use one "
                                      f"of {list(SPEC_KINDS)}")
            yield name, {node[0]: list(node[1:])}
            continue
        if not isinstance(node, Mapping):
            raise FpjaxInputError(
                f"sweep axis {name}: expected a spec such as [linspace, lo, hi, n], "
                f"{{linspace: [lo, hi, n]}} or [uniform, lo, hi], got {node!r}")
        kinds = [k for k in node if k in SPEC_KINDS]
        if kinds:
            yield name, node
        elif not node:
            raise FpjaxInputError(f"sweep axis {name} is empty: give one of {list(SPEC_KINDS)}")
        else:
            yield from flatten_specs(node, name + ".")


def _floats(name: str, kind: str, args, n: int | None, what: str) -> tuple:
    if isinstance(args, (str, bytes)) or not hasattr(args, "__len__"):
        raise FpjaxInputError(f"sweep axis {name}: {kind} needs a list {what}, got {args!r}")
    if n is not None and len(args) != n:
        raise FpjaxInputError(f"sweep axis {name}: {kind} needs {n} numbers {what}, got "
                              f"{list(args)!r}")
    try:
        out = tuple(float(a) for a in args)
    except (TypeError, ValueError):
        raise FpjaxInputError(f"sweep axis {name}: {kind} needs numbers {what}, got "
                              f"{list(args)!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise FpjaxInputError(f"sweep axis {name}: {kind} values must be finite, got {list(out)}")
    return out


def _count(name: str, kind: str, n: float, lo: float, hi: float) -> int:
    if n != int(n) or n < 1:
        raise FpjaxInputError(
            f"sweep axis {name}: {kind} needs a whole number of points >= 1 as its third entry, "
            f"got {n:g}" + (" (an empty grid has no scenarios)" if n < 1 else ""))
    if n > 1 and lo == hi:
        raise FpjaxInputError(f"sweep axis {name}: {kind} [{lo:g}, {hi:g}, {int(n)}] gives "
                              f"{int(n)} copies of {lo:g}: give lo != hi, or one point")
    return int(n)


#: a truncated normal's window may lie at most this many standard deviations beyond its
#: mean: further out the draws lose their precision (all of them on one bound at 10)
TRUNCNORMAL_MAX_SD = 6.0


def parse_axis(name: str, spec: Mapping) -> Axis:
    """Validate one axis spec and, for a grid, compute its values."""
    kinds = [k for k in spec if k in SPEC_KINDS]
    extra = [k for k in spec if k not in SPEC_KINDS]
    if len(kinds) != 1 or extra:
        raise FpjaxInputError(
            f"sweep axis {name}: give exactly one of {list(SPEC_KINDS)}, got keys {list(spec)}")
    kind = kinds[0]
    raw = spec[kind]
    if kind == "values":
        vals = _floats(name, kind, raw, None, "[v1, v2, ...]")
        if not vals:
            raise FpjaxInputError(f"sweep axis {name}: values is an empty list (an empty grid "
                                  "has no scenarios): give at least one value")
        twice = sorted({v for v in vals if vals.count(v) > 1})
        if twice:
            raise FpjaxInputError(f"sweep axis {name}: values repeats {twice} (the same "
                                  "scenarios twice, counted as two grid points): give each "
                                  "value once")
        return Axis(name, kind, vals, np.asarray(vals, float))
    if kind in ("linspace", "logspace"):
        lo, hi, n = _floats(name, kind, raw, 3, "[lo, hi, n]")
        n = _count(name, kind, n, lo, hi)
        if kind == "logspace":
            if lo <= 0 or hi <= 0:
                raise FpjaxInputError(f"sweep axis {name}: logspace [lo, hi, n] spaces values "
                                      f"geometrically and needs lo, hi > 0, got {lo:g}, {hi:g}")
            vals = np.geomspace(lo, hi, n)
        else:
            vals = np.linspace(lo, hi, n)
        return Axis(name, kind, (lo, hi, float(n)), vals)
    if kind == "uniform":
        lo, hi = _floats(name, kind, raw, 2, "[lo, hi]")
        if not lo < hi:
            raise FpjaxInputError(f"sweep axis {name}: uniform [lo, hi] needs lo < hi, got "
                                  f"[{lo:g}, {hi:g}]")
        return Axis(name, kind, (lo, hi), None)
    if kind == "loguniform":
        lo, hi = _floats(name, kind, raw, 2, "[lo, hi]")
        if not 0 < lo < hi:
            raise FpjaxInputError(f"sweep axis {name}: loguniform [lo, hi] needs 0 < lo < hi, "
                                  f"got [{lo:g}, {hi:g}]")
        return Axis(name, kind, (lo, hi), None)
    if kind == "normal":
        mu, sd = _floats(name, kind, raw, 2, "[mean, std]")
        if not sd > 0:
            raise FpjaxInputError(f"sweep axis {name}: normal [mean, std] needs std > 0, got "
                                  f"{sd:g}")
        return Axis(name, kind, (mu, sd), None)
    mu, sd, lo, hi = _floats(name, kind, raw, 4, "[mean, std, lo, hi]")
    if not sd > 0 or not lo < hi:
        raise FpjaxInputError(f"sweep axis {name}: truncnormal [mean, std, lo, hi] needs std > 0 "
                              f"and lo < hi, got {[mu, sd, lo, hi]}")
    far = max((lo - mu) / sd, (mu - hi) / sd)  # > 0: the whole window in one tail
    if far > TRUNCNORMAL_MAX_SD:
        raise FpjaxInputError(
            f"sweep axis {name}: truncnormal {[mu, sd, lo, hi]}'s window lies {far:.3g} standard "
            f"deviations from the mean, where draws lose their precision (beyond "
            f"{TRUNCNORMAL_MAX_SD:g}): give a window within {TRUNCNORMAL_MAX_SD:g} std of the "
            "mean, or a uniform axis over it")
    return Axis(name, kind, (mu, sd, lo, hi), None)


def axis_names_known(knobs: Sequence[str], vector_lengths: Mapping[str, int]) -> list[str]:
    names = list(knobs) + list(DERIVED)
    for k, n in vector_lengths.items():
        names += [f"{k}.{i}" for i in range(n)]
    return names


def parse_axes(tree: Mapping | None, knobs: Sequence[str],
               vector_lengths: Mapping[str, int] | None = None,
               structural: Sequence[str] = ()) -> list[Axis]:
    """Axes of a nested ``{knob path: spec}`` mapping, e.g.
    ``{"plant": {"h": {"linspace": [0.2, 2, 10]}}, "controller": {"h_ratio": {...}}}``
    (a flat ``{"plant.h": spec}`` works too). Unknown names are an error listing close
    matches; ``vector_lengths`` gives the length of each vector knob of the base scenario, for
    element axes like ``reference.levels.1``; ``structural``: the settings that shape the
    compiled loop (named as such, not as unknown)."""
    vector_lengths = dict(vector_lengths or {})
    known = axis_names_known(knobs, vector_lengths)
    axes = []
    for name, spec in flatten_specs(tree or {}):
        if name in structural:
            raise FpjaxInputError(
                f"sweep axis {name!r} is a structural setting (it shapes the compiled loop, so "
                f"each value is a study of its own), not an axis: give it in the structure "
                f"(SweepSpec(structure={{{name!r}: ...}})) and run one study per value")
        if name not in known:
            near = difflib.get_close_matches(name, known, n=3, cutoff=0.5)
            hint = f" Did you mean {' or '.join(near)}?" if near else ""
            vec = [k for k in vector_lengths if name.startswith(k + ".")]
            if vec:
                hint = (f" {vec[0]} has {vector_lengths[vec[0]]} element(s) in this config: "
                        f"index 0..{vector_lengths[vec[0]] - 1}.")
            raise FpjaxInputError(
                f"sweep axis {name!r} names no setting of this plant.{hint} Sweepable leaves: "
                f"{', '.join(known)}")
        axes.append(parse_axis(name, spec))
    targets = {}
    for ax in axes:
        tgt = DERIVED.get(ax.name, (ax.name,))[0]
        if tgt in targets:
            raise FpjaxInputError(f"sweep axes {targets[tgt]} and {ax.name} both set {tgt}: "
                                  "keep one")
        targets[tgt] = ax.name
    return axes


# ------------------------------------------------------------------------------------------
# Scenario design
# ------------------------------------------------------------------------------------------


class Design(NamedTuple):
    """The scenario table before simulation: ``columns`` holds, per axis, the value of each of
    the ``n`` scenarios, plus ``grid`` (grid-point index) and ``draw`` (Monte-Carlo index)."""

    axes: list
    columns: dict
    n: int
    grid_shape: tuple
    samples: int
    seed: int


def _tag(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def axis_key(seed: int, draw, name: str):
    """The PRNG key of draw ``draw`` of axis ``name``."""
    k = jax.random.fold_in(jax.random.PRNGKey(int(seed)), draw)
    return jax.random.fold_in(k, _tag(name))


@functools.partial(jax.jit, static_argnames=("kind",))
def _draws(kind: str, seed, draws, tag, args):
    def one(j):
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), j), tag)
        d = jnp.float64
        if kind == "uniform":
            return jax.random.uniform(key, (), d, args[0], args[1])
        if kind == "loguniform":
            return jnp.exp(jax.random.uniform(key, (), d, jnp.log(args[0]), jnp.log(args[1])))
        if kind == "normal":
            return args[0] + args[1] * jax.random.normal(key, (), d)
        mu, sd, lo, hi = args[0], args[1], args[2], args[3]
        return mu + sd * jax.random.truncated_normal(key, (lo - mu) / sd, (hi - mu) / sd, (), d)

    return jax.vmap(one)(draws)


def sample_axis(ax: Axis, seed: int, draws: np.ndarray) -> np.ndarray:
    """Monte-Carlo values of ``ax`` for the given draw indices (float64): value ``j`` is a
    function of (seed, j, axis name) only."""
    draws = np.asarray(draws)
    pad = _bucket(draws.size)  # few distinct shapes: few compilations of the sampler
    padded = np.concatenate([draws, np.zeros(pad - draws.size, draws.dtype)])
    out = _draws(ax.kind, jnp.asarray(int(seed), jnp.uint32), jnp.asarray(padded, jnp.uint32),
                 jnp.asarray(_tag(ax.name), jnp.uint32), jnp.asarray(ax.args, jnp.float64))
    return np.asarray(out, dtype=np.float64)[: draws.size]


def _bucket(n: int) -> int:
    return max(1024, 1 << int(math.ceil(math.log2(max(n, 1)))))


def design(axes: Sequence[Axis], samples: int = 0, seed: int = 0, *,
           key: str = "sweep.samples") -> Design:
    """Lay out scenarios: grid product × ``samples`` draws (``samples`` >= 1 when any axis is
    Monte-Carlo). Scenario ``i = grid_index · max(samples, 1) + draw``. ``key`` names the
    samples setting in messages."""
    grid = [a for a in axes if a.is_grid]
    mc = [a for a in axes if not a.is_grid]
    samples = int(samples)
    if samples < 0:
        raise FpjaxInputError(f"{key}={samples} must be >= 0")
    if mc and samples < 1:
        raise FpjaxInputError(
            f"sweep axes {[a.name for a in mc]} are Monte-Carlo distributions: set "
            f"{key}=<number of draws> (>= 1)")
    reps = max(samples, 1)
    shape = tuple(len(a.values) for a in grid)
    n_grid = int(np.prod(shape)) if shape else 1
    n = n_grid * reps
    if n == 0:
        raise FpjaxInputError("the sweep has no scenarios (an empty grid)")
    gidx = np.repeat(np.arange(n_grid), reps)
    draw = np.tile(np.arange(reps), n_grid)
    cols = {"scenario": np.arange(n), "grid": gidx, "draw": draw}
    if grid:
        sub = np.unravel_index(gidx, shape)
        for a, s in zip(grid, sub):
            cols[a.name] = a.values[s]
    if mc:
        uniq = np.arange(reps)
        for a in mc:
            cols[a.name] = sample_axis(a, seed, uniq)[draw]
    return Design(list(axes), cols, n, shape, samples, int(seed))


def jitter_seeds(seed: int, draws: np.ndarray, base: int = 0) -> np.ndarray:
    """Per-scenario uint32 seeds of the delay jitter: a function of (seed, draw, base) only."""
    draws = np.asarray(draws)
    padded = np.concatenate([draws, np.zeros(_bucket(draws.size) - draws.size, draws.dtype)])
    return np.asarray(_seed_bits(jnp.asarray(int(seed), jnp.uint32),
                                 jnp.asarray(padded, jnp.uint32),
                                 jnp.asarray(_tag("plant.delay.seed"), jnp.uint32),
                                 jnp.asarray(int(base), jnp.uint32)))[: draws.size]


@jax.jit
def _seed_bits(seed, draws, tag, base):
    def one(j):
        k = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), j), tag)
        return jax.random.bits(jax.random.fold_in(k, base), (), jnp.uint32)

    return jax.vmap(one)(draws)


def knob_columns(dsg: Design, base: Mapping, *, follow: Mapping[str, str] | None = None,
                 vector_knobs: Sequence[str] = (), jitter_seed: bool = False) -> dict:
    """Per-scenario knob values: the completed ``base`` scenario broadcast to ``dsg.n`` rows with
    the axes applied. ``follow = {"controller.h": "plant.h"}`` makes ĥ track an axis on h
    unless ĥ itself (or ``controller.h_ratio``) is swept. ``jitter_seed`` gives every draw its
    own ``plant.delay.seed`` (unless it is an axis)."""
    n = dsg.n
    cols = {}
    for k, v in base.items():
        a = np.asarray(v)
        if k in vector_knobs or a.ndim >= 1:
            cols[k] = np.broadcast_to(a.astype(float).reshape(-1), (n, a.size)).copy()
        elif k == "plant.delay.seed":
            cols[k] = np.full((n,), int(v), np.uint32)
        else:
            cols[k] = np.full((n,), float(v))
    swept = set()
    for ax in dsg.axes:
        val = dsg.columns[ax.name]
        if ax.name in DERIVED:
            continue
        vec = [k for k in vector_knobs if ax.name.startswith(k + ".")]
        if vec:
            cols[vec[0]][:, int(ax.name[len(vec[0]) + 1:])] = val
            swept.add(vec[0])
        elif ax.name == "plant.delay.seed":
            cols[ax.name] = val.astype(np.int64).astype(np.uint32)
            swept.add(ax.name)
        else:
            cols[ax.name] = val.astype(float)
            swept.add(ax.name)
    for ax in dsg.axes:
        if ax.name in DERIVED:
            tgt, src = DERIVED[ax.name]
            cols[tgt] = dsg.columns[ax.name] * cols[src]
            swept.add(tgt)
    for tgt, src in (follow or {}).items():
        if tgt not in swept and src in swept:
            cols[tgt] = cols[src].copy()
    if jitter_seed and "plant.delay.seed" in cols and "plant.delay.seed" not in swept:
        cols["plant.delay.seed"] = jitter_seeds(dsg.seed, dsg.columns["draw"],
                                                int(np.asarray(base["plant.delay.seed"])))
    return cols


def _axes_setting(dsg: Design, knob: str) -> str:
    """The axis (or config key) responsible for a knob, for messages."""
    for ax in dsg.axes:
        if ax.name == knob or DERIVED.get(ax.name, ("",))[0] == knob:
            return f"sweep axis {ax.name}"
    for ax in dsg.axes:
        if knob == "controller.h" and ax.name == "plant.h":
            return "sweep axis plant.h (ĥ follows h)"
    return knob


def check_delays(dsg: Design, cols: Mapping, *, dt: float, capacity: int,
                 h_max_key: str = "h_max") -> None:
    """Every true and model delay (and the varying delay's peak) within the buffer."""
    h_cap = (capacity - 2) * dt
    for knob in ("plant.h", "controller.h"):
        if knob not in cols:
            continue
        check_delay(knob, cols[knob], dt=dt, capacity=capacity, h_max_key=h_max_key,
                    where=f" (from {_axes_setting(dsg, knob)})")
    if "plant.delay.amp" in cols:
        top = (np.asarray(cols["plant.h"]) + np.abs(cols["plant.delay.amp"])
               + np.abs(cols["plant.delay.jitter"]))
        if np.any(top > h_cap + 1e-12):
            who = [a.name for a in dsg.axes if a.name in ("plant.h", "plant.delay.amp",
                                                          "plant.delay.jitter")]
            raise FpjaxInputError(
                f"the time-varying delay h + |amp| + |jitter| reaches {top.max():g} s (axes "
                f"{who or 'none'}), beyond the delay buffer's {h_cap:g} s: raise {h_max_key} to "
                f"at least {top.max():g} or shrink the variation.")
        if np.any(np.asarray(cols["plant.delay.period"]) <= 0):
            raise FpjaxInputError(f"{_axes_setting(dsg, 'plant.delay.period')}: the delay "
                                  "period must be > 0")


def fingerprint(obj) -> str:
    """A stable hash of a JSON-able description of a study."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
