"""Gradient-based tuning of controller / predictor parameters through the whole closed loop.

Pure JAX + optax (no Hydra). The pieces:

- :class:`ParamSpec` — one tuned knob (any scalar knob of :mod:`fpjax.scenarios`:
  ``controller.kp``, ``controller.ki``, ``controller.p0``, ``controller.lam``, ...) with a
  reparameterisation: ``log`` (``v = v0 e^z``, positive, scale-free), ``softplus``
  (``v = v0 softplus(z)/ln 2``, positive), ``sigmoid`` (``v = lo + (hi-lo) σ(z)``, bounded) or
  ``identity`` (``v = v0 + s z``). Every transform is anchored at the initial value (z = 0), so one
  learning rate means "relative change per step" for every knob.
- :class:`Sampler` — uniform Monte-Carlo ranges over scalar knobs (the uncertainty:
  ``plant.h``, ``controller.h``, ``plant.da_rel``, ``plant.db_rel``, ``disturbance.d``,
  ``reference.amp``, ...), drawn with ``jax.random`` from a key inside the jitted step, so fresh
  scenarios per step (or common random numbers) cost no recompilation.
- :func:`scenario_costs` — a per-scenario tracking cost (ISE / IAE per second, or tail RMS of e)
  from :class:`fpjax.simulate.Acc`, plus an effort penalty, a C¹ soft cap above ``cap``, and a
  divergence barrier. Diverged scenarios stay finite because the simulator freezes them.
- :func:`aggregate` — ``mean``, ``cvar`` (mean of the worst ``1-α`` fraction, exact for a finite
  sample, α traced) or ``lse`` (smooth worst case ``τ log mean e^{L/τ}``).
- :func:`tuner` — builds ``init`` and a once-jitted ``step`` (value, grad, optax update).
  Gradients by reverse mode with ``jax.checkpoint`` per time block and, optionally, per
  scenario chunk (``lax.map`` over rematerialised chunks) for long horizons (the default), or by
  forward mode (one JVP lane per knob, vmapped: no stored trajectory, memory flat in T).
- :func:`evaluate` — held-out Monte-Carlo metrics of given knob values.

Any plant family tunes the same way: :class:`Problem` takes the family's batch constructor
(``make_batch``, knob columns → batched params; default
:func:`fpjax.families.scalar.make_batch`) and :func:`check_specs` / :func:`sampler_of` its knob
names (``knobs``; default the scalar family's). The UAV: ``system=fpjax.loops.uav.uav_loop(...)``,
``make_batch=fpjax.families.uav.make_batch``, ``knobs=fpjax.families.uav.KNOBS`` (its gains
``plant.control.k1p`` ... ``k2d``, ``rate_ff``, ``rate_tau``; its observer ``controller.p0``),
base values from :func:`fpjax.families.uav.complete`.

Barrier design. During tuning the divergence bound is raised (``train_bound``, default 1e100
in float64): an unstable loop then simply accumulates an exponentially growing ISE, and the soft
cap ``cap (1 + log(J/cap))`` turns it into a loss ≈ ``2λT``, smooth in the parameters, whose
gradient points down the growth rate λ, i.e. back to the stable region. Only a loop that still
reaches that bound is frozen by the simulator; it pays ``div_weight · cap · (1 + (T - t_div)/T
+ log|x_final| / log(bound))``: finite, larger for earlier divergence, with a gradient through
the frozen state's magnitude (``|x|`` at a fixed step grows with λ).
"""
from __future__ import annotations

import math
import time
from concurrent.futures import Future
from typing import Callable, Mapping, NamedTuple, Sequence

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from fpjax.batch import batch_size, compile_ahead, run_in_chunks, take_rows
from fpjax.families.scalar import SCALAR_KNOBS, VECTOR_KNOBS, complete
from fpjax.families.scalar import make_batch as scalar_make_batch
from fpjax.simulate import n_steps, simulate, simulate_batch

TRANSFORMS = ("log", "softplus", "sigmoid", "identity")
COSTS = ("ise", "iae", "tail_rms")
RISKS = ("mean", "cvar", "lse")
_LN2 = math.log(2.0)


# ------------------------------------------------------------------------------------------
# Parameters and their reparameterisation
# ------------------------------------------------------------------------------------------
class ParamSpec(NamedTuple):
    """One tuned knob. ``init`` is the starting value (and the transform's anchor)."""

    knob: str
    init: float
    transform: str = "log"
    low: float | None = None
    high: float | None = None


def check_specs(specs: Sequence[ParamSpec], sampled: Sequence[str] = (),
                knobs: Sequence[str] | None = None) -> None:
    """Reject unknown knobs, bad transforms and inconsistent bounds (before compiling).
    ``knobs``: the family's scalar knob names (default the scalar family's)."""
    from fpjax.validate import FpjaxInputError

    knobs = SCALAR_KNOBS if knobs is None else tuple(knobs)
    if not specs:
        raise FpjaxInputError("nothing to tune: give at least one entry under tune.params, "
                              "e.g. tune.params={controller.kp: {}, controller.ki: {}}")
    seen = set()
    for s in specs:
        if s.knob not in knobs or s.knob == "plant.delay.seed":
            raise FpjaxInputError(f"tune.params.{s.knob}: not a tunable scalar setting; choose "
                                  f"from {[k for k in knobs if k != 'plant.delay.seed']}")
        if s.knob in seen:
            raise FpjaxInputError(f"tune.params.{s.knob} given twice")
        seen.add(s.knob)
        if s.knob in sampled:
            raise FpjaxInputError(f"{s.knob} is both tuned and sampled as uncertainty: remove it "
                                  "from tune.params or from tune.uncertainty")
        if s.transform not in TRANSFORMS:
            raise FpjaxInputError(f"tune.params.{s.knob}.transform={s.transform!r} is unknown; "
                                  f"use one of {TRANSFORMS}")
        v = float(s.init)
        if not math.isfinite(v):
            raise FpjaxInputError(f"tune.params.{s.knob}.init must be finite, got {s.init!r}")
        if s.transform in ("log", "softplus") and v <= 0:
            raise FpjaxInputError(f"tune.params.{s.knob}: transform {s.transform} keeps the value "
                                  f"positive, so init must be > 0 (got {v}); use transform="
                                  "identity or sigmoid with low/high for signed values")
        if s.transform == "sigmoid":
            if s.low is None or s.high is None or not float(s.low) < v < float(s.high):
                raise FpjaxInputError(f"tune.params.{s.knob}: transform sigmoid needs low < init "
                                      f"< high, got low={s.low}, init={v}, high={s.high}")
        elif s.low is not None or s.high is not None:  # they would bound nothing
            raise FpjaxInputError(
                f"tune.params.{s.knob}: low/high bound the value only with transform sigmoid "
                f"(transform {s.transform} leaves them unused): use transform sigmoid with low "
                "< init < high, or drop low and high")


def to_value(spec: ParamSpec, z):
    """Constrained value of one knob from its unconstrained coordinate ``z``."""
    v0 = float(spec.init)
    if spec.transform == "log":
        return v0 * jnp.exp(z)
    if spec.transform == "softplus":
        return v0 * jax.nn.softplus(z) / _LN2
    if spec.transform == "sigmoid":
        lo, hi = float(spec.low), float(spec.high)
        z0 = math.log((v0 - lo) / (hi - v0))
        return lo + (hi - lo) * jax.nn.sigmoid(z + z0)
    return v0 + (abs(v0) if v0 != 0 else 1.0) * z


def values_of(specs: Sequence[ParamSpec], z: Mapping) -> dict:
    """``{knob: value}`` (jnp scalars) of all tuned knobs."""
    return {s.knob: to_value(s, z[s.knob]) for s in specs}


def init_raw(specs: Sequence[ParamSpec], dtype=jnp.float64) -> dict:
    return {s.knob: jnp.zeros((), dtype) for s in specs}


def default_value(values: Mapping, knob: str) -> float:
    """The value a knob has in a scenario when not tuned (PI gains from the double-pole rule)."""
    if knob in values:
        return float(values[knob])
    if knob == "controller.h":
        return float(values["plant.h"])
    a, b = float(values["plant.a"]), float(values["plant.b"])
    lam = float(values.get("controller.lam", 1.0))
    if knob == "controller.kp":
        return (2.0 * lam + a) / b
    if knob == "controller.ki":
        return lam * lam / b
    from fpjax.families.scalar import DEFAULTS
    return float(DEFAULTS[knob])


# ------------------------------------------------------------------------------------------
# Scenario sampling
# ------------------------------------------------------------------------------------------
class Sampler(NamedTuple):
    """Uniform Monte-Carlo ranges over scalar knobs (structure: the names; the numbers travel
    in :class:`Data`). ``hhat_follows_h``: when ``plant.h`` is sampled and ``controller.h`` is
    not, the model delay equals the sampled true delay (known delay, the paper's assumption);
    otherwise ĥ keeps its base value (delay mismatch)."""

    knobs: tuple  # sorted knob names
    hhat_follows_h: bool = True


def sampler_of(ranges: Mapping, hhat_follows_h: bool = True, dtype=jnp.float64,
               knobs: Sequence[str] | None = None):
    """``(Sampler, lo, hi)`` from ``{knob: (low, high)}``; raises on bad names or ranges.
    ``knobs``: the family's scalar knob names (default the scalar family's)."""
    from fpjax.validate import FpjaxInputError

    knobs = SCALAR_KNOBS if knobs is None else tuple(knobs)
    for k, r in ranges.items():
        if k not in knobs or k == "plant.delay.seed":
            raise FpjaxInputError(f"tune.uncertainty.{k}: not a scalar setting that can be "
                                  f"sampled; choose from {list(knobs)}")
        ok = len(r) == 2 and all(math.isfinite(float(v)) for v in r) and float(r[0]) <= float(r[1])
        if not ok:
            raise FpjaxInputError(f"tune.uncertainty.{k} must be [low, high] with low <= high, "
                                  f"got {list(r)}")
    names = tuple(sorted(ranges))
    lo = {k: jnp.asarray(float(ranges[k][0]), dtype) for k in names}
    hi = {k: jnp.asarray(float(ranges[k][1]), dtype) for k in names}
    return Sampler(names, bool(hhat_follows_h)), lo, hi


def sample_columns(sampler: Sampler, key, S: int, lo: Mapping, hi: Mapping,
                   dtype=jnp.float64) -> dict:
    """``{knob: (S,) array}`` drawn uniformly in ``[lo, hi]``; knob i of the sorted names uses
    ``fold_in(key, i)``. Pure jnp: runs inside the jitted step (fresh draws per key)."""
    cols = {}
    for i, k in enumerate(sampler.knobs):
        u = jax.random.uniform(jax.random.fold_in(key, i), (S,), dtype)
        cols[k] = lo[k] + (hi[k] - lo[k]) * u
    if sampler.hhat_follows_h and "plant.h" in cols and "controller.h" not in cols:
        cols["controller.h"] = cols["plant.h"]
    return cols


def base_arrays(values: Mapping, dtype=jnp.float64) -> dict:
    """Completed scenario values as arrays (a pytree argument: never baked into the program)."""
    out = {}
    for k, v in values.items():
        if k == "plant.delay.seed":
            out[k] = jnp.asarray(v, jnp.uint32)
        elif k in VECTOR_KNOBS:
            out[k] = jnp.asarray(v, dtype).reshape(-1)
        else:
            out[k] = jnp.asarray(v, dtype)
    return out


def build_batch(base: Mapping, sampled: Mapping, tuned: Mapping, dtype=jnp.float64,
                make_batch: Callable | None = None):
    """Batched Params: base values, overridden by sampled columns, overridden by tuned values,
    through the family's ``make_batch`` (default :func:`fpjax.families.scalar.make_batch`)."""
    cols = dict(base)
    cols.update(sampled)
    cols.update(tuned)
    return (make_batch or scalar_make_batch)(cols, dtype)


# ------------------------------------------------------------------------------------------
# Objectives
# ------------------------------------------------------------------------------------------
class ObjectiveNums(NamedTuple):
    """Numbers of the objective (traced: changing them never recompiles)."""

    alpha: jnp.ndarray  # CVaR level: mean of the worst (1 - alpha) fraction
    tau: jnp.ndarray  # log-sum-exp temperature (cost units)
    effort_weight: jnp.ndarray  # weight of Σu² dt / T
    cap: jnp.ndarray  # soft cap: above it the cost grows like cap·log
    div_weight: jnp.ndarray  # barrier weight (multiples of cap)
    sigma_weight: jnp.ndarray = 0.0  # weight of the growth rate σ [1/s] (Problem.stability)
    sigma_margin: jnp.ndarray = 0.0  # σ below -margin is not rewarded further


def objective_nums(alpha=0.9, tau=1.0, effort_weight=0.0, cap=1.0e4, div_weight=1.0,
                   sigma_weight=0.0, sigma_margin=0.0, dtype=jnp.float64) -> ObjectiveNums:
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return ObjectiveNums(f(alpha), f(tau), f(effort_weight), f(cap), f(div_weight),
                         f(sigma_weight), f(sigma_margin))


def sigma_term(sigma, nums: ObjectiveNums):
    """The stability term of a scenario: ``w · max(σ, -margin)`` made smooth (softplus of width
    ``0.01 + 0.05 margin``), so minimising it maximises the stability margin ``-σ`` up to
    ``margin``; a σ that could not be measured (NaN) counts as ``+1/s``."""
    s = jnp.where(jnp.isfinite(sigma), sigma, 1.0)
    width = 0.01 + 0.05 * nums.sigma_margin
    return nums.sigma_weight * (-nums.sigma_margin
                                + width * jax.nn.softplus((s + nums.sigma_margin) / width))


def tracking_cost(acc, T: float, cost: str = "ise"):
    """Raw tracking cost per scenario from accumulators (batched or not): ``ise`` = ∫e²/T,
    ``iae`` = ∫|e|/T, ``tail_rms`` = RMS of e over the tail. Summed over state components."""
    if cost == "ise":
        return jnp.sum(acc.ise, axis=-1) / T
    if cost == "iae":
        return jnp.sum(acc.iae, axis=-1) / T
    if cost == "tail_rms":
        ms = jnp.sum(acc.se_tail, axis=-1) / jnp.maximum(acc.n_tail, 1.0)
        return jnp.sqrt(ms + 1e-30)
    raise ValueError(f"unknown cost {cost!r}; use one of {COSTS}")


def soft_cap(J, cap):
    """``J`` below ``cap``, ``cap (1 + log(J/cap))`` above: C¹, monotone, log-growth."""
    big = J > cap
    Js = jnp.where(big, J, cap)  # keeps log's argument >= cap on both branches (no NaN grads)
    return jnp.where(big, cap * (1.0 + jnp.log(Js / cap)), J)


def scenario_cost(res, bound, T: float, nums: ObjectiveNums, cost: str = "ise",
                  stability: bool = False):
    """Training loss of one scenario from its :class:`fpjax.simulate.Result` (vmap it):
    ``(L, J)`` with ``J`` the raw cost (tracking + effort) and ``L`` soft-capped plus barrier,
    plus :func:`sigma_term` of the growth rate with ``stability``."""
    acc = res.acc
    J = tracking_cost(acc, T, cost) + nums.effort_weight * jnp.sum(acc.effort) / T
    L = soft_cap(J, nums.cap)
    if stability:  # the robust stability margin: the risk measure acts on L + w σ
        L = L + sigma_term(res.metrics.growth_rate, nums)
    xmag = jnp.max(jnp.abs(res.final.plant.x))
    t_div = jnp.where(acc.diverged, acc.t_diverge, T)
    barrier = nums.div_weight * nums.cap * (1.0 + (T - t_div) / T
                                           + jnp.log1p(xmag) / jnp.log(bound))
    return jnp.where(acc.diverged, L + barrier, L), J


def aggregate(L, risk: str, nums: ObjectiveNums):
    """Risk measure over per-scenario losses ``L`` (shape (S,))."""
    S = L.shape[0]
    if risk == "mean":
        return jnp.mean(L)
    if risk == "cvar":
        # Exact CVaR of the empirical distribution: the worst q = (1-α) S samples, the last
        # one with a fractional weight, so α is a traced number.
        Ls = jnp.sort(L)[::-1]
        q = jnp.maximum((1.0 - nums.alpha) * S, 1.0)
        w = jnp.clip(q - jnp.arange(S, dtype=L.dtype), 0.0, 1.0)
        return jnp.sum(w * Ls) / jnp.sum(w)
    if risk == "lse":
        tau = nums.tau
        return tau * (jax.nn.logsumexp(L / tau) - jnp.log(S))
    raise ValueError(f"unknown risk {risk!r}; use one of {RISKS}")


def cvar_np(x, alpha: float) -> float:
    """Host CVaR (mean of the worst ceil((1-α) S) values); inf if any of those is inf."""
    x = np.sort(np.asarray(x, float))[::-1]
    k = max(1, int(math.ceil((1.0 - alpha) * len(x) - 1e-9)))
    return float(np.mean(x[:k]))


# ------------------------------------------------------------------------------------------
# Optimiser
# ------------------------------------------------------------------------------------------
def make_optimizer(name: str = "adam", learning_rate: float = 0.05, schedule: str = "constant",
                   schedule_kwargs: Mapping | None = None, kwargs: Mapping | None = None,
                   clip_norm: float | None = None, steps: int = 100):
    """Any optax optimiser by name (``optax.<name>(learning_rate=..., **kwargs)``) with any
    optax schedule by name (``optax.<schedule>(...)``; ``constant`` = a fixed rate). Schedules
    get ``init_value``/``peak_value``/``decay_steps`` filled from ``learning_rate`` and ``steps``
    where they take them and the config does not set them."""
    from fpjax.validate import FpjaxInputError

    import inspect

    if not hasattr(optax, name):
        raise FpjaxInputError(f"tune.optimizer.name={name}: optax has no such optimiser (e.g. "
                              "adam, adamw, sgd, lbfgs is not supported, rmsprop, lion)")
    sk = dict(schedule_kwargs or {})
    if schedule in ("constant", None, "none"):
        lr = learning_rate
    else:
        if not hasattr(optax, schedule):
            raise FpjaxInputError(f"tune.optimizer.schedule={schedule}: optax has no such "
                                  "schedule (e.g. cosine_decay_schedule, exponential_decay, "
                                  "warmup_cosine_decay_schedule)")
        fn = getattr(optax, schedule)
        sig = inspect.signature(fn).parameters
        fill = {"init_value": learning_rate, "peak_value": learning_rate,
                "decay_steps": steps, "transition_steps": steps}
        for k, v in fill.items():
            if k in sig and k not in sk:
                sk[k] = v
        lr = fn(**sk)
    opt = getattr(optax, name)(learning_rate=lr, **dict(kwargs or {}))
    if clip_norm:
        opt = optax.chain(optax.clip_by_global_norm(float(clip_norm)), opt)
    return opt


# ------------------------------------------------------------------------------------------
# The tuner
# ------------------------------------------------------------------------------------------
class Problem(NamedTuple):
    """Structure of a tuning problem (static: changing any of these compiles anew)."""

    system: object  # ClosedLoop (the training loop, at the training dt)
    specs: tuple  # ParamSpec, ...
    sampler: Sampler
    T: float
    batch: int
    cost: str = "ise"
    risk: str = "mean"
    checkpoint_every: int = 0  # 0: auto (see auto_checkpoint)
    scenario_chunk: int = 0  # 0: whole batch at once; else lax.map over checkpointed chunks
    dtype: object = jnp.float64
    grad_mode: str = "auto"  # reverse | forward | auto (= reverse)
    stability: bool = False  # measure σ in training (objective term sigma_weight · σ)
    make_batch: Callable | None = None  # the family's columns → params (None: the scalar one)


class Data(NamedTuple):
    """Numbers of a tuning problem (traced: new values never recompile)."""

    base: dict  # completed scenario values as arrays (with the training bound)
    nums: ObjectiveNums
    lo: dict  # uncertainty ranges
    hi: dict


RESIDUAL_FLOATS = 20  # reverse-mode residuals per step and scenario (an upper estimate)


def auto_checkpoint(steps: int, carry_floats: int = 0) -> int:
    """Remat block length. Reverse mode stores one carry per block plus, inside the block being
    differentiated, the per-step residuals; the carry holds the delay buffers (thousands of
    floats at dt = 1e-3) while a step's residuals are ~20 floats. Memory ``(steps/B) carry +
    B resid`` is smallest at ``B = sqrt(steps carry / resid)`` (far longer blocks than the
    textbook sqrt(steps) when buffers are long)."""
    carry = max(int(carry_floats), RESIDUAL_FLOATS)
    return max(1, min(steps, int(round(math.sqrt(steps * carry / RESIDUAL_FLOATS)))))


def _carry_floats(system) -> int:
    # plant input buffer (capacity x m) + predictor buffer (capacity x (m + 2n)) + small state
    return system.capacity * (2 * system.m + 2 * system.n) + 16 * (system.n + system.m)


def _checkpoint_every(prob: Problem) -> int:
    steps = n_steps(prob.T, prob.system.dt)
    ce = prob.checkpoint_every or auto_checkpoint(steps, _carry_floats(prob.system))
    D = int(getattr(prob.system, "block", 0) or 0)
    if D:  # a multiple of the delay block (a longer one than the horizon is one block)
        return max(D, int(round(int(ce) / D)) * D)
    return min(int(ce), steps)


def objective_fn(prob: Problem):
    """``f(values, key, data) -> (objective, (L, J, diverged))`` with the tuned knobs' values
    given directly (traced), e.g. for a black-box baseline evaluating the same objective."""
    ce = _checkpoint_every(prob)
    sys, T = prob.system, prob.T

    def one(p, nums):
        # σ's gradient needs the trajectory estimate (the spectrum's Ritz values come from
        # the host)
        r = simulate(sys, p, T, checkpoint_every=ce,
                     stability="trajectory" if prob.stability else False)
        L, J = scenario_cost(r, p.bound, T, nums, prob.cost, prob.stability)
        return L, J, r.acc.diverged

    def losses_of(params, nums):
        c = prob.scenario_chunk
        if c and c < prob.batch:
            chunked = jax.tree_util.tree_map(
                lambda x: x.reshape((prob.batch // c, c) + x.shape[1:]), params)
            # Each chunk is rematerialised in the backward pass: peak memory is one chunk's.
            f = jax.checkpoint(jax.vmap(lambda p: one(p, nums)))
            out = jax.lax.map(f, chunked)
            return jax.tree_util.tree_map(lambda x: x.reshape((prob.batch,) + x.shape[2:]), out)
        return jax.vmap(lambda p: one(p, nums))(params)

    def f(values, key, data: Data):
        tuned = {k: jnp.asarray(v).astype(prob.dtype) for k, v in values.items()}
        cols = sample_columns(prob.sampler, key, prob.batch, data.lo, data.hi, prob.dtype)
        params = build_batch(data.base, cols, tuned, prob.dtype, prob.make_batch)
        L, J, div = losses_of(params, data.nums)
        return aggregate(L, prob.risk, data.nums), (L, J, div)

    return f


def loss_fn(prob: Problem):
    """``loss(z, key, data) -> (objective, aux)`` over the unconstrained coordinates ``z``."""
    f = objective_fn(prob)
    return lambda z, key, data: f(values_of(prob.specs, z), key, data)


class TuneState(NamedTuple):
    z: dict
    opt_state: object
    step: jnp.ndarray  # int32


class Tuner(NamedTuple):
    init: Callable  # () -> TuneState
    step: Callable  # jitted (state, key, data) -> (state, StepInfo)
    loss: Callable  # jitted (z, key, data) -> (objective, aux)
    values: Callable  # z -> {knob: float}


class StepInfo(NamedTuple):
    loss: jnp.ndarray
    grad: dict
    values: dict
    n_diverged: jnp.ndarray
    J_mean: jnp.ndarray


GRAD_MODES = ("auto", "forward", "reverse")


def value_and_grad_forward(f):
    """``value_and_grad(f, has_aux=True)`` by forward mode: one JVP per tuned knob, vmapped
    over the basis tangents (the primal is shared by the lanes, not recomputed). For a handful
    of knobs through 10^4-10^5 scan steps this needs no stored trajectory at all (memory flat
    in T); its cost grows with the number of knobs."""

    def g(z, *args):
        flat, unravel = jax.flatten_util.ravel_pytree(z)
        basis = jnp.eye(flat.size, dtype=flat.dtype)

        def lane(v):
            (out, aux), (dout, _) = jax.jvp(lambda zz: f(unravel(zz), *args), (flat,), (v,))
            return out, aux, dout

        outs, auxs, douts = jax.vmap(lane)(basis)
        first = lambda a: a[0]  # noqa: E731  (identical across lanes)
        return (first(outs), jax.tree_util.tree_map(first, auxs)), unravel(douts)

    return g


def grad_mode_of(prob: Problem) -> str:
    """``auto`` is reverse mode (with the automatic remat block; the cost of each mode is in the
    project's benchmarks). Forward mode stays available for memory that does not grow with T."""
    if prob.grad_mode not in GRAD_MODES:
        raise ValueError(f"unknown grad_mode {prob.grad_mode!r}; use one of {GRAD_MODES}")
    return "reverse" if prob.grad_mode == "auto" else prob.grad_mode


def tuner(prob: Problem, optimizer) -> Tuner:
    """Factory: a jitted tuning step ``step(state, key, data)``. The scenarios of a step are
    drawn from ``key`` (pass ``fold_in(key, i)`` for fresh draws, the same key for common random
    numbers); nothing numeric is static, so the step compiles once."""
    loss = loss_fn(prob)
    if grad_mode_of(prob) == "forward":
        vg = value_and_grad_forward(loss)
    else:
        vg = jax.value_and_grad(loss, has_aux=True)

    def init():
        z = init_raw(prob.specs, prob.dtype)
        return TuneState(z, optimizer.init(z), jnp.zeros((), jnp.int32))

    def step(state: TuneState, key, data: Data):
        (obj, (L, J, div)), g = vg(state.z, key, data)
        # A non-finite gradient (should not happen: diverged scenarios are frozen) would
        # poison adam's moments for ever; skip such an update instead.
        ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in g.values()]))
        g = jax.tree_util.tree_map(lambda v: jnp.where(ok, v, 0.0), g)
        upd, opt_state = optimizer.update(g, state.opt_state, state.z)
        z = optax.apply_updates(state.z, upd)
        info = StepInfo(obj, g, values_of(prob.specs, state.z), jnp.sum(div),
                        jnp.mean(jnp.where(div, jnp.nan, J)))
        return TuneState(z, opt_state, state.step + 1), info

    def values(z):
        return {k: float(v) for k, v in values_of(prob.specs, z).items()}

    return Tuner(init, jax.jit(step), jax.jit(loss), values)


def run(tn: Tuner, data: Data, key, steps: int, *, fresh: bool = True, log_every: int = 0,
        callback=None, t0: float | None = None):
    """Host loop: ``steps`` updates; returns (final z, history dict of lists). ``hist["wall"]``
    counts from ``t0`` (a ``time.perf_counter()`` value; default: this call), so it includes
    the first step's compile, or the wait for a step compiled ahead."""
    st = tn.init()
    hist = {"step": [], "loss": [], "wall": [], "n_diverged": [], "values": []}
    t0 = time.perf_counter() if t0 is None else t0
    for i in range(steps):
        k = jax.random.fold_in(key, i) if fresh else key
        st, info = tn.step(st, k, data)
        loss = float(info.loss)
        hist["step"].append(i)
        hist["loss"].append(loss)
        hist["wall"].append(time.perf_counter() - t0)
        hist["n_diverged"].append(int(info.n_diverged))
        hist["values"].append({kk: float(v) for kk, v in info.values.items()})
        if callback is not None:
            callback(i, info, hist)
        if log_every and (i % log_every == 0 or i == steps - 1):
            vals = ", ".join(f"{kk}={float(v):.4g}" for kk, v in info.values.items())
            print(f"[tune] step {i:4d}  loss {loss:.6g}  diverged {int(info.n_diverged)}  {vals}",
                  flush=True)
    return st.z, hist


# ------------------------------------------------------------------------------------------
# Held-out evaluation
# ------------------------------------------------------------------------------------------
def evaluate(system, T: float, base: Mapping, sampled: Mapping, tuned: Mapping, *,
             chunk: int = 256, dtype=jnp.float64, cost: str = "ise", fn_cache: dict | None = None,
             make_batch: Callable | None = None):
    """Metrics of one set of knob values over a Monte-Carlo set (host arrays); ``make_batch``
    as in :func:`build_batch`.

    Returns a dict of per-scenario NumPy arrays: ``cost`` (the tracking cost, +inf where the
    scenario diverged at the real bound) and every metric of :data:`fpjax.simulate.METRIC_NAMES`
    (component 0), plus ``effort``.
    """
    tuned = {k: jnp.asarray(v, dtype) for k, v in tuned.items()}
    params = build_batch(base, sampled, tuned, dtype, make_batch)
    key = ("eval", id(system), float(T), cost)
    cache = fn_cache if fn_cache is not None else {}
    ahead = _ahead_key(key, params, chunk)
    if ahead in cache:  # compiled ahead for exactly these shapes (evaluate_ahead)
        if isinstance(cache[ahead], Future):
            cache[ahead] = cache[ahead].result()
        fn = cache[ahead]
    else:
        fn = cache.setdefault(key, _eval_program(system, T))
    outs = run_in_chunks(fn, params, chunk)
    metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[o[0] for o in outs])
    acc = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *[o[1] for o in outs])
    J = np.asarray(tracking_cost(acc, T, cost))
    div = np.asarray(acc.diverged)
    out = {"cost": np.where(div, np.inf, J), "effort": np.asarray(acc.effort)[:, 0] / T}
    for name in metrics._fields:
        if isinstance(getattr(metrics, name), tuple):  # absent (estimator metrics, no estimator)
            continue
        v = np.asarray(getattr(metrics, name))
        out[name] = v[:, 0] if v.ndim == 2 else v
    return out


def _eval_program(system, T: float):
    def many(P):
        r = simulate_batch(system, P, T)
        return r.metrics, r.acc

    return jax.jit(many)


def evaluate_ahead(system, T: float, base: Mapping, sampled: Mapping, tuned: Mapping, *,
                   chunk: int = 256, dtype=jnp.float64, cost: str = "ise",
                   fn_cache: dict, make_batch: Callable | None = None) -> None:
    """Trace :func:`evaluate`'s program for these arguments' shapes now and compile it on a
    background thread (:func:`fpjax.batch.compile_ahead`), into ``fn_cache``: a later
    :func:`evaluate` with the same system, horizon, cost and cache (any values of the same
    shapes) waits only for what is still compiling."""
    tuned = {k: jnp.asarray(v, dtype) for k, v in tuned.items()}
    params = build_batch(base, sampled, tuned, dtype, make_batch)
    ahead = _ahead_key(("eval", id(system), float(T), cost), params, chunk)
    if ahead not in fn_cache:
        c = _chunk_rows(params, chunk)
        fn_cache[ahead] = compile_ahead(_eval_program(system, T).lower(
            take_rows(params, 0, c, c)))


def _chunk_rows(params, chunk: int) -> int:
    """The rows of each call :func:`run_in_chunks` makes."""
    return max(1, min(int(chunk), batch_size(params)))


def _ahead_key(key, params, chunk: int):
    """``key`` with the shapes of the chunks :func:`run_in_chunks` will call with: a program
    compiled ahead runs only calls of exactly those shapes (any other falls back to the jitted
    program, which compiles for them)."""
    c = _chunk_rows(params, chunk)
    leaves, tree = jax.tree_util.tree_flatten(params)
    return key + ("ahead", c, str(tree),
                  tuple((np.shape(x)[1:], str(jnp.result_type(x))) for x in leaves))


def summarise(ev: Mapping, alpha: float) -> dict:
    """Scalar summary of :func:`evaluate`'s arrays."""
    c = ev["cost"]
    fin = np.isfinite(c)
    s = {"n": int(c.size), "n_diverged": int((~fin).sum()),
         "cost_mean": float(np.mean(c)), f"cost_cvar{alpha:g}": cvar_np(c, alpha),
         "cost_max": float(np.max(c)), "cost_median": float(np.median(c))}
    for name in ("rms_e_tail", "rms_e1_tail", "iae", "ise", "effort"):
        v = ev[name]
        s[f"{name}_mean"] = float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")
    if "growth_rate" in ev and np.any(np.isfinite(ev["growth_rate"])):
        from fpjax.stability import UNDETERMINED, UNSTABLE

        g = np.asarray(ev["growth_rate"], float)
        verdict = np.asarray(ev["verdict"])
        # a loop that diverged has no σ (NaN) and is unstable: +inf; a σ the estimate could not
        # resolve (NaN, undetermined) is no number: left out, and counted
        g = np.where(np.isnan(g) & (verdict == UNSTABLE), np.inf, g)
        known = g[~np.isnan(g)]
        s["growth_rate_max"] = float(np.max(known))  # the worst σ over the set
        s[f"growth_rate_cvar{alpha:g}"] = cvar_np(known, alpha)
        s["growth_rate_median"] = float(np.median(known))
        s["n_unstable"] = int(np.sum(verdict == UNSTABLE))
        s["n_undetermined"] = int(np.sum(verdict == UNDETERMINED))
    return s


def complete_values(values: Mapping, varying_delay: bool = False) -> dict:
    return complete(values, varying_delay=varying_delay)
