"""Run a closed loop over a horizon under ``lax.scan``, with online metrics.

Nothing of length ``T/dt`` is stored unless asked: the metrics are accumulated in the scan
carry, so 10^4 scenarios × 10^5 steps need only the states. ``record_every > 0`` additionally
returns the loop's outputs every ``record_every`` steps (decimated trajectories).

Divergence: a step whose new state is non-finite or beyond ``params.bound`` marks the scenario
``diverged`` at ``t_diverge`` and freezes it at its last finite state, so it never produces NaN
for the rest of its run (nor for anything batched beside it, nor for gradients). Metrics of a
diverged scenario are NaN (undefined) in :class:`Metrics`; the raw accumulators stay finite for
differentiable objectives (:func:`fpjax.simulate.simulate` returns both).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from fpjax import stability as stab
from fpjax.loops.lti import ClosedLoop, Params
from fpjax.types import pooled_expm
from fpjax.validate import check_horizon_steps, check_run

METRIC_NAMES = ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "ise", "diverged",
                "t_diverge", "growth_rate", "growth_freq", "growth_tol", "verdict", "growth_note")
STABILITY_OPTIONS = (True, False, "auto", "full", "trajectory", "spectrum")
# loops with an online delay estimator (closed_loop(..., estimator=...)) add these
ESTIMATOR_METRIC_NAMES = ("rms_hhat_tail", "t_settle_h", "unexcited_tail")
HHAT_TOL = 0.02  # |ĥ - h| <= 2 % of h counts as settled
# what each metric is, as tables label it (name, unit; "" where the unit is the tracked
# output's, which the family's config knows, or there is none)
METRIC_LABELS = {
    "rms_e_tail": ("RMS of e = x - x_r(t) over the tail", ""),
    "rms_e1_tail": ("RMS of e1 = x - x_r(t - h) over the tail", ""),
    "max_abs_e_tail": ("max |e| over the tail", ""),
    "iae": ("integral of |e| dt", ""), "ise": ("integral of e² dt", ""),
    "diverged": ("crossed the divergence bound before T", ""),
    "t_diverge": ("time of divergence", "s"),
    "growth_rate": ("growth rate σ of the free response", "1/s"),
    "growth_freq": ("frequency ω of the free response", "rad/s"),
    "growth_tol": ("tolerance of σ", "1/s"),
    "verdict": ("stability verdict (0 stable, 1 marginal, 2 unstable, 3 undetermined)", ""),
    "growth_note": ("note on the growth-rate fit", ""),
    "effort": ("integral of u² dt (per input)", ""),
    "rms_hhat_tail": ("RMS of ĥ - h over the tail", "s"),
    "t_settle_h": ("time until |ĥ - h| stays within 2 % of h", "s"),
    "unexcited_tail": ("share of the tail without excitation", ""),
}


class Acc(NamedTuple):
    """Online accumulators (per state component unless noted)."""

    se_tail: jnp.ndarray  # Σ e² over the tail
    se1_tail: jnp.ndarray  # Σ e1² over the tail
    max_e_tail: jnp.ndarray
    n_tail: jnp.ndarray  # () samples in the tail
    iae: jnp.ndarray  # Σ |e| dt
    ise: jnp.ndarray  # Σ e² dt
    effort: jnp.ndarray  # Σ u² dt (per input)
    diverged: jnp.ndarray  # () bool
    t_diverge: jnp.ndarray  # () first time the bound was crossed (inf if never)
    hh_se_tail: jnp.ndarray | tuple = ()  # () Σ (ĥ - h)² over the tail (estimator loops)
    hh_last_bad: jnp.ndarray | tuple = ()  # () last t with |ĥ - h| > HHAT_TOL · h
    hh_unexc_tail: jnp.ndarray | tuple = ()  # () tail samples without excitation (NaN: the
    #                                          estimator has no excitation measure)


class Metrics(NamedTuple):
    """Per-scenario metrics; e = x - x_r(t), e1 = x - x_r(t - h) (the delayed reference)."""

    rms_e_tail: jnp.ndarray
    rms_e1_tail: jnp.ndarray
    max_abs_e_tail: jnp.ndarray
    iae: jnp.ndarray
    ise: jnp.ndarray
    diverged: jnp.ndarray
    t_diverge: jnp.ndarray
    growth_rate: jnp.ndarray  # σ [1/s] of the free response seen in x (fpjax.stability)
    growth_freq: jnp.ndarray  # ω [rad/s]
    growth_tol: jnp.ndarray  # the verdict's tolerance on σ
    verdict: jnp.ndarray  # int32 index into fpjax.stability.VERDICTS
    growth_note: jnp.ndarray  # int32 index into fpjax.stability.NOTES: why (e.g. undetermined)
    rms_hhat_tail: jnp.ndarray | tuple = ()  # RMS of ĥ - h over the tail (estimator loops)
    t_settle_h: jnp.ndarray | tuple = ()  # time after which |ĥ - h| <= 2 % h to the end (0:
    #                                       always; measured from t = 0, NaN if diverged)
    unexcited_tail: jnp.ndarray | tuple = ()  # share of the tail where the estimator had no
    #                                           excitation (NaN: the kind has no such measure)


class Result(NamedTuple):
    metrics: Metrics
    acc: Acc
    trace: object  # StepOut of decimated samples, or None
    final: object  # final LoopState


def n_steps(T: float, dt: float) -> int:
    """Number of control steps in a horizon (``round(T/dt)``)."""
    return int(round(float(T) / float(dt)))


def _acc_init(n: int, m: int, dtype, estimator: bool = False) -> Acc:
    z = jnp.zeros((n,), dtype)
    extra = ((jnp.zeros((), dtype),) * 3) if estimator else ((), (), ())
    return Acc(z, z, z, jnp.zeros((), dtype), z, z, jnp.zeros((m,), dtype),
               jnp.zeros((), bool), jnp.full((), jnp.inf, dtype), *extra)


def finalize(acc: Acc, growth: stab.Growth | None = None, note=None) -> Metrics:
    """Metrics from accumulators; NaN where the scenario diverged. Without a growth estimate
    (``stability=False``) σ, ω and the tolerance are NaN, the verdict ``undetermined`` and the
    note ``not measured``."""
    nan = jnp.nan
    bad = acc.diverged
    cnt = jnp.maximum(acc.n_tail, 1.0)
    pick = lambda v: jnp.where(bad, nan, v)  # noqa: E731
    if growth is None:
        none = jnp.full((), nan, acc.t_diverge.dtype)
        growth = stab.Growth(none, none, none, jnp.int32(stab.UNDETERMINED))
        note = jnp.int32(stab.NOTE_OFF)
    note = jnp.int32(stab.NOTE_OK) if note is None else note
    extra = ((), (), ())
    if not isinstance(acc.hh_se_tail, tuple):
        extra = (pick(jnp.sqrt(acc.hh_se_tail / cnt)), pick(acc.hh_last_bad),
                 pick(acc.hh_unexc_tail / cnt))
    return Metrics(pick(jnp.sqrt(acc.se_tail / cnt)), pick(jnp.sqrt(acc.se1_tail / cnt)),
                   pick(acc.max_e_tail), pick(acc.iae), pick(acc.ise), acc.diverged,
                   acc.t_diverge, *growth, note, *extra)


class _Packer:
    """Carries the small leaves of a pytree (floating, at most 1-D) as one vector per dtype.

    XLA CPU computes every carried leaf of the scan in a kernel of its own, one pass over the
    batch per leaf and step; packed, the seven metric accumulators are updated by one kernel
    (the freeze's selects stay one per state leaf: XLA writes the parts of a concatenation in
    place). Pure reshaping: same numbers.
    """

    def __init__(self, tree, loose=()):
        leaves, self.treedef = jax.tree_util.tree_flatten(tree)
        self.shapes = [jnp.shape(a) for a in leaves]
        # (a long vector, or a leaf named in ``loose`` like the growth estimate's per-block
        # buffer, stays a leaf of its own: packed, every step would rewrite it whole)
        self.small = [i for i, a in enumerate(leaves)
                      if i not in loose and jnp.ndim(a) <= 1 and jnp.size(a) <= 64
                      and jnp.issubdtype(jnp.result_type(a), jnp.floating)]
        self.groups = {}
        for i in self.small:
            self.groups.setdefault(jnp.result_type(leaves[i]), []).append(i)

    def pack(self, tree):
        leaves = jax.tree_util.tree_leaves(tree)
        vecs = tuple(jnp.concatenate([jnp.ravel(leaves[i]) for i in idx])
                     for idx in self.groups.values())
        rest = tuple(a for i, a in enumerate(leaves) if i not in self.small)
        return vecs, rest

    def unpack(self, packed):
        vecs, rest = packed
        leaves = [None] * len(self.shapes)
        for vec, idx in zip(vecs, self.groups.values()):
            off = 0
            for i in idx:
                size = int(np.prod(self.shapes[i], dtype=int))
                leaves[i] = vec[off:off + size].reshape(self.shapes[i])
                off += size
        it = iter(rest)
        leaves = [next(it) if a is None else a for a in leaves]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def resolve_stability(system, T: float, stability) -> bool:
    """Whether σ is measured. ``stability="auto"``: when the horizon is long enough for the
    longest delay the loop's buffers hold (``T >= fpjax.stability.min_horizon((capacity - 2) dt,
    dt)``), else not; False: not; any other value of :data:`STABILITY_OPTIONS`: yes."""
    check_stability(system, stability)
    if stability == "auto":
        cap = int(getattr(system, "capacity", 2))
        return float(T) + 1e-9 >= stab.min_horizon((cap - 2) * system.dt, system.dt)
    return stability is not False


def spectral_loop(system) -> bool:
    """Whether σ can come from the loop's spectrum: its step is affine in its state
    (``system.linear`` with ``system.homogeneous``) and time-invariant up to its ring buffers'
    rotation (no time-varying true delay, ``system.varying_delay``)."""
    return _twin_mode(system) and not bool(getattr(system, "varying_delay", False))


def check_stability(system, stability) -> None:
    """Refuse a ``stability`` value that does not exist, and ``"spectrum"`` on a loop without a
    spectrum (nonlinear, or time-varying), before anything compiles."""
    from fpjax.validate import FpjaxInputError

    if not any(stability is o or (isinstance(o, str) and stability == o)
               for o in STABILITY_OPTIONS):
        raise FpjaxInputError(
            f"stability={stability!r} is not an option: use one of True, False, 'auto', "
            "'full', 'trajectory', 'spectrum'")
    if stability == "spectrum" and not spectral_loop(system):
        why = ("its true delay varies in time" if _twin_mode(system)
               else "its step is not affine in its state (system.linear is False)")
        raise FpjaxInputError(
            f"stability='spectrum' needs a linear time-invariant loop, but {why}: use "
            "stability='trajectory' (or True: the trajectory estimate for such loops)")


def growth_method(system, stability) -> str | None:
    """How σ is measured for ``stability`` (after :func:`resolve_stability` said yes):
    ``"spectrum"`` (True, ``"auto"`` and ``"spectrum"`` on a linear time-invariant loop),
    ``"twin"`` (the trajectory of a free twin: ``"trajectory"``/``"full"`` on a linear loop, or
    any on a time-varying linear one) or ``"tangent"`` (a nonlinear loop)."""
    if stability == "spectrum" or (stability in (True, "auto") and stability is not False
                                   and spectral_loop(system)):
        return "spectrum"
    return "twin" if _twin_mode(system) else "tangent"


def simulate(system: ClosedLoop, params: Params, T: float, *, record_every: int = 0,
             checkpoint_every: int = 0, stability: bool | str = "auto") -> Result:
    """Simulate one scenario for ``T`` seconds (``T`` and the options are static).

    ``system`` is any loop with ``dt``, ``n``, ``m``, ``discretise``, ``init``, ``step``
    (outputs with ``x``, ``x_next``, ``u``, ``x_r``, ``x_r_delayed``) and ``freeze``; an
    optional ``track(x)`` and ``n_out`` choose the output the metrics are computed on;
    ``linear`` (default False) with ``homogeneous(params)`` says that the step is affine in its
    state and how to remove its exogenous signals.

    Called with concrete params (not under a trace), a loop with its own ``check`` (the LTI
    loops) checks them first (:func:`fpjax.validate.check_run`: delays inside its buffer, finite
    values, ...), and ``T`` must hold at least one step.

    ``stability`` (:data:`STABILITY_OPTIONS`) also measures the growth rate σ, its frequency ω,
    a stability verdict and its note (:mod:`fpjax.stability`); ``"auto"`` (the default) when
    ``T`` is long enough for every delay the loop can hold (:func:`resolve_stability`). How
    (:func:`growth_method`):

    - ``True``, ``"auto"``, ``"spectrum"`` on a linear time-invariant loop: from the loop's
      spectrum, the rightmost eigenvalue of the free loop's map over one rotation of its ring
      buffers that reaches x (Arnoldi, :func:`fpjax.stability.spectral_growth`); independent of
      ``T`` and of the scenario's trajectory. Not differentiable (the Ritz values come from the
      host): a gradient of σ needs ``"trajectory"``.
    - ``"trajectory"`` (and ``True``/``"auto"`` on other loops): from the free response over the
      analysis window, the last :func:`fpjax.stability.window_start` steps of the run: for a
      linear loop a *twin* on homogeneous params started at the window's start from a generic
      perturbation of the scenario's state there and run beside it; otherwise a tangent of the
      loop state (``jax.jvp`` of the step) over the same window. The horizon should be at least
      :func:`fpjax.stability.min_horizon` (:func:`fpjax.validate.check_horizon`).
      ``"full"`` runs the twin (tangent) from the start instead: a transient of half the run
      before the fit window rather than a quarter, at the cost of a longer twin.

    Pure and unjitted: wrap it in ``jit``/``vmap`` at the top (see :func:`fpjax.batch.simulator`).
    ``checkpoint_every`` groups the scan into blocks wrapped in ``jax.checkpoint``, so reverse
    mode stores one carry per block instead of one per step.
    """
    check_horizon_steps(T, system.dt)
    check_run(system, params)
    kw = dict(record_every=record_every, checkpoint_every=checkpoint_every)
    full = isinstance(stability, str) and stability == "full"
    if not resolve_stability(system, T, stability):
        return _run(system, params, T, **kw)
    growth = growth_method(system, stability)
    if stability != "auto" and growth != "spectrum":  # a fit over the run: T must allow it
        hs = _delays(params)
        if hs is not None:
            from fpjax.validate import check_horizon

            check_horizon(T, hs, dt=system.dt, key="T",
                          off="stability=False (or 'auto', which skips it)")
    return _run(system, params, T, growth=growth, full=full, **kw)


def _delays(params):
    """The true and model delays of concrete params (the plant's ``h``, the model's ``h`` or
    ``h_model``), or None under a trace or where the params hold none."""
    leaves = [v for v in (getattr(getattr(params, "plant", None), "h", None),
                          getattr(getattr(params, "model", None), "h", None),
                          getattr(params, "h_model", None)) if v is not None]
    if not leaves or any(isinstance(v, jax.core.Tracer) for v in leaves):
        return None
    return np.concatenate([np.ravel(np.asarray(v, float)) for v in leaves])


def _twin_mode(system) -> bool:
    return bool(getattr(system, "linear", False)) and getattr(system, "homogeneous",
                                                              None) is not None


def simulate_batch(system: ClosedLoop, params: Params, T: float, *, record_every: int = 0,
                   checkpoint_every: int = 0, stability: bool | str = "auto") -> Result:
    """:func:`simulate` over a batch (every leaf with a leading axis), as one ``vmap``: the
    scenarios' scan, and (with ``stability``) the free twins' or tangents' scan over the
    analysis window, each over the whole batch."""
    kw = dict(record_every=record_every, checkpoint_every=checkpoint_every)
    return jax.vmap(lambda p: simulate(system, p, T, stability=stability, **kw))(params)


def _run(system, params, T: float, *, record_every: int = 0, checkpoint_every: int = 0,
         growth: str | None = None, full: bool = False) -> Result:
    """One scenario. ``growth``: None, ``"tangent"`` (σ from a jvp tangent beside the state
    over the analysis window) or ``"twin"`` (σ from a free twin on ``system.homogeneous(params)``
    over the analysis window, a scan of its own: started from a perturbation of the scenario's
    state at the window's start, never frozen, renormalised, no metrics)."""
    dt = system.dt
    steps = n_steps(T, dt)
    disc = pooled_expm(system.discretise)(params)
    state0 = system.init(disc)
    dtype = params.plant.x0.dtype
    # the tail: the steps from (1 - tail_fraction) of the horizon on, with half a step of
    # margin, so that which step starts it does not hang on how the product is rounded (XLA
    # folds steps * dt into one constant under jit, an eager call multiplies in order: one
    # step more or less in the tail between the two)
    t_tail = ((1.0 - params.tail_fraction) * steps - 0.5) * dt
    bound = params.bound
    # the metrics' output: the state itself, or what the system tracks (the UAV's position)
    track = getattr(system, "track", None) or (lambda x: x)
    n_out = getattr(system, "n_out", system.n)
    D = int(getattr(system, "block", 0) or 0)
    linear = bool(getattr(system, "linear", False))
    with_est = getattr(system, "estimator", "none") != "none"
    acc0 = _acc_init(n_out, system.m, dtype, with_est)
    ps, pa = _Packer(state0), _Packer(acc0)

    if record_every:
        from fpjax.validate import check_record_every

        record_every = check_record_every(record_every, T, dt, block=D)
    block = record_every or checkpoint_every
    if D and block % D:
        raise ValueError(f"record_every / checkpoint_every = {block} must be a multiple of the "
                         f"loop's delay block ({D} steps): change one of them")
    first = lambda outs: jax.tree_util.tree_map(lambda a: a[0], outs)  # noqa: E731

    # the analysis window: from step K0 (rounded down to the scan's blocks) to the end
    R = stab.renorm_steps(D)
    M = stab.sample_every(dt)
    unit = block or D or 1
    if growth and growth != "spectrum":
        cap = int(getattr(system, "capacity", 2))
        K0 = stab.window_start(steps, dt, (cap - 2) * dt, full) // unit * unit
    else:
        K0 = steps
    seg_b = R * max(1, steps // (stab.N_BLOCKS * R))  # fixed blocks: a multiple of R steps
    grow_kw = dict(dt=dt, T=steps * dt, t_center=0.75 * steps * dt)
    w_proj = stab.projection(system.n, dtype)

    def runner(dsc, *, acc: bool, pt=None, pg=None):
        """Steps of one scan: ``carry = (state, acc | None, tangent | None, growth | None)``
        (packed by ``ps``, ``pa``, ``pt``, ``pg``); without ``acc`` a free twin, never frozen
        nor checked against the bound."""
        tan, grow = pt is not None, pg is not None

        def body(carry, k, kg=None):
            state = ps.unpack(carry[0])
            t = k.astype(dtype) * dt
            if tan:
                (new_state, out), tng, dout = stab.linearised(
                    lambda s_: system.step(dsc, s_, (k, t)), state, pt.unpack(carry[2]))
                dx = dout.x
            else:
                new_state, out = system.step(dsc, state, (k, t))
                dx = out.x
            new = [None, None, None, None]
            if acc:
                a = pa.unpack(carry[1])
                bad = (~jnp.all(jnp.isfinite(out.x_next)) | ~jnp.all(jnp.isfinite(out.u))
                       | jnp.any(jnp.abs(out.x_next) > bound))
                live = ~a.diverged
                now_bad = live & bad
                state = system.freeze(state, new_state, a.diverged | bad)
                y = track(out.x)
                e = y - out.x_r
                e1 = y - out.x_r_delayed
                w_ = live.astype(dtype)
                tail = (t >= t_tail) & live
                wt = tail.astype(dtype)
                a = Acc(a.se_tail + wt * e * e, a.se1_tail + wt * e1 * e1,
                        jnp.where(tail, jnp.maximum(a.max_e_tail, jnp.abs(e)), a.max_e_tail),
                        a.n_tail + wt, a.iae + w_ * dt * jnp.abs(e), a.ise + w_ * dt * e * e,
                        a.effort + w_ * dt * out.u * out.u, a.diverged | bad,
                        jnp.where(now_bad, t + dt, a.t_diverge), a.hh_se_tail, a.hh_last_bad,
                        a.hh_unexc_tail)
                if with_est:
                    dh = out.h_hat - out.h
                    off = live & (jnp.abs(dh) > HHAT_TOL * jnp.abs(out.h))
                    ex = out.h_excited
                    unexc = (jnp.asarray(jnp.nan, dtype) if isinstance(ex, tuple)
                             else (~ex).astype(dtype))
                    a = a._replace(hh_se_tail=a.hh_se_tail + wt * dh * dh,
                                   hh_last_bad=jnp.where(off, t + dt, a.hh_last_bad),
                                   hh_unexc_tail=a.hh_unexc_tail + wt * unexc)
                new[1] = pa.pack(a)
            else:  # a free twin is never frozen (it is renormalised instead)
                state = new_state
            new[0] = ps.pack(state)
            if tan:
                new[2] = pt.pack(tng)
            if grow:  # y into the block's buffer; segments are formed once per block (process)
                new[3] = pg.pack(stab.record(pg.unpack(carry[3]), dx, k - kg, w_proj, M))
            return tuple(new), out

        def opened(carry, kb):
            """Open a delay block at step ``kb`` (the tangent's lines too)."""
            state = ps.unpack(carry[0])
            if tan:
                state, tng, _ = stab.linearised(lambda s_: system.start(dsc, s_, kb), state,
                                                pt.unpack(carry[2]))
                return (ps.pack(state), carry[1], pt.pack(tng), carry[3])
            return (ps.pack(system.start(dsc, state, kb)),) + carry[1:]

        def renormalised(carry, k):
            g = pg.unpack(carry[3])
            tk = k.astype(dtype) * dt
            # a fixed block closes at the first renormalisation point at least seg_b steps on
            kw = dict(close_block=(tk - g.start_b) >= (seg_b - 0.5) * dt, T=grow_kw["T"],
                      t_center=grow_kw["t_center"])
            if tan:
                g, tng = stab.renormalise(g, pt.unpack(carry[2]), tk, **kw)
                return (carry[0], carry[1], pt.pack(tng), pg.pack(g))
            # a twin is linear and homogeneous: scaling its state scales its future
            state = ps.unpack(carry[0])
            leaves, tdef = jax.tree_util.tree_flatten(state)
            fl = stab.state_leaves(state)  # (exogenous leaves keep their scale)
            g, scaled = stab.renormalise(g, [leaves[i] for i in fl], tk, **kw)
            for i, v in zip(fl, scaled):
                leaves[i] = v
            return (ps.pack(jax.tree_util.tree_unflatten(tdef, leaves)), carry[1], carry[2],
                    pg.pack(g))

        def processed(carry, kg, count: int):
            """Form the growth segments of the ``count`` steps since ``kg``."""
            g = stab.process(pg.unpack(carry[3]), kg, count, M, **grow_kw)
            return carry[:3] + (pg.pack(g),)

        def plain_steps(carry, k0, count: int, want_first: bool, kg=None):
            """``count`` (static) steps from step ``k0``; the first step's outputs if asked.
            ``kg``: the step that opened the current renormalisation block."""
            ks = lambda a, c: a + jnp.arange(c, dtype=jnp.int32)  # noqa: E731
            body_ = lambda c, k: body(c, k, kg)  # noqa: E731
            quiet = lambda c, k: (body(c, k, kg)[0], None)  # noqa: E731
            if not D:
                if want_first:
                    carry, outs = lax.scan(body_, carry, ks(k0, count))
                    return carry, first(outs)
                return lax.scan(quiet, carry, ks(k0, count))[0], None

            def d_block(carry, kb):  # one delay block: open it, then D steps, no ring traffic
                carry = opened(carry, kb)
                if want_first:
                    carry, out0 = body_(carry, kb)
                    return lax.scan(quiet, carry, ks(kb + 1, D - 1))[0], out0
                return lax.scan(quiet, carry, ks(kb, D))[0], None

            nb, rest = divmod(count, D)
            outs = None
            if nb:
                carry, outs = lax.scan(d_block, carry,
                                       k0 + jnp.arange(nb, dtype=jnp.int32) * D)
            if rest:
                carry = lax.scan(quiet, opened(carry, k0 + nb * D), ks(k0 + nb * D, rest))[0]
            return carry, (first(outs) if want_first else None)

        def run_steps(carry, k0, count: int, want_first: bool):
            """As :func:`plain_steps`, with the growth estimate's renormalisation and
            segments every ``R`` steps."""
            if not grow:
                return plain_steps(carry, k0, count, want_first)
            r = min(R, count)
            groups, rest = divmod(count, r)

            def group(carry, kg):
                carry, out = plain_steps(renormalised(carry, kg), kg, r, want_first, kg)
                return processed(carry, kg, r), out

            carry, outs = lax.scan(group, carry, k0 + jnp.arange(groups, dtype=jnp.int32) * r)
            if rest:
                kr = k0 + groups * r
                carry, _ = plain_steps(renormalised(carry, kr), kr, rest, False, kr)
                carry = processed(carry, kr, rest)
            return carry, (first(outs) if want_first else None)

        def run_range(carry, k_start: int, k_end: int, trace: bool):
            """Steps ``k_start`` to ``k_end`` (static; ``k_start`` a multiple of the record or
            checkpoint block), in such blocks when asked; the trace of the blocks."""
            count = k_end - k_start
            if count <= 0:
                return carry, None
            if not block:
                return run_steps(carry, jnp.int32(k_start), count, False)[0], None
            n_blocks, rest = divmod(count, block)

            def run_block(carry, k0):
                return run_steps(carry, k0, block, trace and bool(record_every))

            if checkpoint_every:
                run_block = jax.checkpoint(run_block)
            tr = None
            if n_blocks:
                carry, tr = lax.scan(run_block, carry,
                                     k_start + jnp.arange(n_blocks, dtype=jnp.int32) * block)
            if rest:
                carry, _ = run_steps(carry, jnp.int32(k_start + n_blocks * block), rest, False)
            return carry, tr

        return run_range

    def concat(a, b):
        if a is None or b is None:
            return b if a is None else a
        return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)

    plain = runner(disc, acc=True)
    carry = (ps.pack(state0), pa.pack(acc0), None, None)
    if growth in (None, "spectrum"):
        carry, trace = plain(carry, 0, steps, True)
    else:
        carry, trace = plain(carry, 0, K0, True)
        at_K0 = ps.unpack(carry[0])
        g0 = stab.init(dtype, -(-R // M), K0 * dt)
        # (y's buffer stays a leaf of its own: packed, every step would rewrite the vector)
        pg = _Packer(g0, loose=(stab.GrowthAcc._fields.index("ybuf"),))
        if growth == "tangent":  # the tangent starts at the window's start, generic
            tan0 = stab.perturbation(at_K0)
            # (a leaf the loop never updates is no mode: not perturbed)
            tan0 = stab.without(tan0, stab.unmoved(_advance(system, disc, K0, dtype), at_K0,
                                                   tan0))
            pt = _Packer(tan0)
            carry, tr = runner(disc, acc=True, pt=pt, pg=pg)(
                carry[:2] + (pt.pack(tan0), pg.pack(g0)), K0, steps, True)
            g_fin = pg.unpack(carry[3])
        else:
            carry, tr = plain(carry, K0, steps, True)
            # the free twin: the scenario's state at the window's start with its states
            # perturbed, on homogeneous params (no reference, disturbance, offsets)
            disc_h = pooled_expm(system.discretise)(system.homogeneous(params))
            twin = runner(disc_h, acc=False, pg=pg)
            start = stab.perturbed(at_K0)
            # a leaf the loop never updates is no mode of it: held at 0 in the twin
            leaves, tdef = jax.tree_util.tree_flatten(start)
            fl = stab.float_leaves(start)
            frozen = stab.unmoved(_advance(system, disc_h, K0, dtype), start,
                                  [leaves[i] for i in fl])
            for i, v in zip(fl, stab.without([leaves[i] for i in fl], frozen)):
                leaves[i] = v
            start = jax.tree_util.tree_unflatten(tdef, leaves)
            tcarry, _ = twin((ps.pack(start), None, None, pg.pack(g0)), K0, steps, False)
            g_fin = pg.unpack(tcarry[3])
        trace = concat(trace, tr)
    state, acc = ps.unpack(carry[0]), pa.unpack(carry[1])
    grown = note = None
    if growth == "spectrum":
        grown, note = spectrum(system, params)
    elif growth:
        grown, note = stab.finalize(g_fin, dt=dt, diverged=acc.diverged, linear=linear)
    return Result(finalize(acc, grown, note), acc, trace, state)


def _advance(system, disc, k0: int, dtype):
    """``state -> state``: one delay block (``system.block`` steps from ``k0``, a multiple of
    it, the block opened first) or one step of the loop."""
    D = int(getattr(system, "block", 0) or 0)

    def one(s_, k):
        return system.step(disc, s_, (k, k.astype(dtype) * system.dt))[0], None

    def fn(state):
        k0_ = jnp.int32(k0)
        if not D:
            return one(state, k0_)[0]
        state = system.start(disc, state, k0_)
        return lax.scan(one, state, k0_ + jnp.arange(D, dtype=jnp.int32))[0]

    return fn


def _rotation(system, params, K: int, k0: int, D: int):
    """``(template, apply, sample)`` of :func:`rotation_map`: ``apply(v) -> (M v, x samples)``
    over the ``K`` steps from ``k0`` on the flat state, and ``advance(state, count)``."""
    dt = system.dt
    disc = pooled_expm(system.discretise)(system.homogeneous(params))
    template = system.init(disc)
    dtype = params.plant.x0.dtype
    sel = stab.state_leaves(template)
    sample = stab.sample_every(dt)

    def advance(state, count: int):
        def one(s_, k):
            s_, out = system.step(disc, s_, (k, k.astype(dtype) * dt))
            return s_, out.x

        if not D:
            return lax.scan(one, state, k0 + jnp.arange(count, dtype=jnp.int32))

        def blk(s_, kb):
            return lax.scan(one, system.start(disc, s_, kb), kb + jnp.arange(D, dtype=jnp.int32))

        s_, xs = lax.scan(blk, state, k0 + jnp.arange(count // D, dtype=jnp.int32) * D)
        return s_, xs.reshape((count,) + xs.shape[2:])

    def apply(v):
        s_, xs = advance(stab.unflat_state(template, sel, v), K)
        return stab.flat_state(s_, sel), xs[::sample]

    apply.advance = advance
    return template, apply, sample


def rotation_map(system, params):
    """The free loop's map over one rotation of its ring buffers, as a matrix-free operator on
    the flat state: ``(apply, v0, mask, K, sample)`` with ``apply(v) -> (M v, x samples)``
    (the plant's state every ``sample`` steps of the rotation, for ω and the reach test), a
    generic start ``v0`` and the :func:`fpjax.stability.live_mask` of the leaves the loop
    updates. The step is the scenario's own on ``system.homogeneous(params)``, block starts
    included; the rotation runs the ``K`` steps from ``k0`` (:func:`fpjax.stability.
    rotation_period`). The flat state is every floating state leaf (ring buffers, predictor
    sums, observer, integrator, held input; exogenous leaves keep their values)."""
    D = int(getattr(system, "block", 0) or 0)
    K, k0 = stab.rotation_period(int(system.capacity), D)
    template, apply, sample = _rotation(system, params, K, k0, D)
    sel = stab.state_leaves(template)
    mask = stab.live_mask(template, sel, lambda st: apply.advance(st, D or 1)[0])
    v0 = stab.flat_state(stab.perturbed(template), sel)
    return apply, v0, mask, K, sample


def rotation_operator(system, params):
    """:func:`rotation_map` without the live mask: ``(apply, v0, sizes, K, sample)`` with the
    flat state's leaf lengths ``sizes`` (:func:`fpjax.stability.arnoldi` finds the mask in its
    first rotation)."""
    D = int(getattr(system, "block", 0) or 0)
    K, k0 = stab.rotation_period(int(system.capacity), D)
    template, apply, sample = _rotation(system, params, K, k0, D)
    sel = stab.state_leaves(template)
    leaves = jax.tree_util.tree_leaves(template)
    sizes = tuple(int(np.prod(jnp.shape(leaves[i]), dtype=int)) for i in sel)
    v0 = stab.flat_state(stab.perturbed(template), sel)
    return apply, v0, sizes, K, sample


def spectrum(system, params, m: int = stab.ARNOLDI_STEPS, pre: int = stab.PRE_ROTATIONS):
    """``(Growth, note)`` of one scenario from the spectrum of its loop's rotation map
    (:func:`rotation_operator`, :func:`fpjax.stability.arnoldi`, :func:`fpjax.stability.
    spectral_growth`); ``pre`` rotations, then ``m`` Arnoldi steps."""
    apply, v0, sizes, K, sample = rotation_operator(system, params)
    sp = stab.arnoldi(apply, v0, sizes, m, pre)
    return stab.spectral_growth(sp, K=K, dt=system.dt, sample=sample)
