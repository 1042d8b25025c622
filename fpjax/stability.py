"""Growth rate of a closed loop: σ [1/s], its frequency ω [rad/s], a verdict and a note.

Two methods (:func:`fpjax.simulate.growth_method` picks one):

- **spectrum** (LTI loops, the default there; :func:`arnoldi`, :func:`spectral_growth`,
  :func:`fpjax.simulate.rotation_map`): the free loop's step is linear in its state but moves
  the ring buffers' write index; the map over one whole rotation of the rings
  (:func:`rotation_period`) is one fixed linear operator, whose eigenvalues are ``μ = e^{sK dt}``
  for the loop's roots ``s``. Per scenario :data:`PRE_ROTATIONS` rotations from a generic
  state (a filter: most of a delay loop's ``|μ|`` are tiny), then :data:`ARNOLDI_STEPS` steps
  of Arnoldi; the rightmost Ritz value whose vector reaches x gives σ, ω and (from its
  residual) the tolerance. Leaves the loop never updates (found in the first rotation:
  :func:`leaf_moved`; :func:`live_mask` is the same test on its own) are held at 0.
- **trajectory** (every loop; the only one for nonlinear or time-varying loops): below.

Verdicts (:data:`VERDICTS`), both methods: stable if ``σ < -tol``, unstable if ``σ > tol``,
marginal if ``|σ| <= tol <= RESOLVED_TOL``, undetermined otherwise; the note (:data:`NOTES`)
says why a verdict is undetermined (or that the loop overflowed / diverged).

What the trajectory estimate measures
-------------------------------------
σ is the exponential rate of the loop's *free response as seen in the plant's state*, measured
over the *analysis window*, the last part of the run (:func:`window_start`): the fit window (the
last half of the run) and, before it, a transient of a quarter of the run, and at least 4
delays (the longest the loop's buffers hold) and 200 steps (the whole run if it is shorter; the
start rounded down to the scan's blocks). At the window's start :func:`fpjax.simulate.simulate` takes the scenario's
state, perturbs every state (plant, ring buffers, predictor sums, observer, integrator, held
input) with a generic draw (the same deterministic draw for every scenario; exogenous leaves
such as the reference's phase or a delay's random walk keep their values: they are inputs) and
runs it, in a scan of its own beside the scenario's, to the end of the run:

- For an LTI loop as a *free twin*: the same step on homogeneous params (reference,
  disturbance and every offset removed, ``system.homogeneous``), started from the perturbed
  state, is the free response. σ is then the spectral abscissa of the
  sampled-data closed loop (``log|λ_max| / dt`` of its one-step map), restricted to the modes
  that reach x: a mode that never reaches x (an integrator with ``ki = 0``, a predictor sum that
  the scheme does not use, an observer that feeds nothing back) moves the tangent but not ``δx``,
  and only ``δx`` is measured.
- For a nonlinear loop (the UAV, an estimator) as a *tangent* ``δs`` (``jax.jvp`` of the loop's
  own step, started from the perturbation): it follows the linearisation along the actual
  trajectory, and σ is the largest Lyapunov exponent seen in the state over the fit window.
  (For an LTI loop the tangent and the twin are the same free response.)

How
---
- The twin (or tangent) is divided by its norm every few hundred steps (a renormalisation block,
  :func:`renorm_steps`), the logarithms of the factors are summed, so it never overflows or
  underflows. Nothing but the growth estimate is computed on it (no metrics, no bound).
- ``y_k = wᵀ δx_k`` (a fixed generic projection, sampled every :func:`sample_every` steps) is
  cut into *half-periods* at its zero crossings (crossing times interpolated linearly) and, side
  by side, into fixed blocks of about ``T/32``. For a dominant pair
  ``s = σ ± jω`` the crossings are exactly ``π/ω`` apart and the energy ``Σ y²`` of successive
  half-periods grows by exactly ``e^{2σπ/ω}``: no oscillation is left in the fit. For a real
  dominant root (no crossings) the fixed blocks do the same; the half-periods are used where
  the fit window holds enough of them.
- ``log(E_j / L_j)`` of every segment is regressed on its start time (online sums, O(1)
  memory), separately for the four quarters of the horizon. σ is half the slope over the last
  two quarters that hold at least three segments each (normally the last half of the run); ω is
  ``π (n_c - 1) / (t_last - t_first)`` over the zero crossings in the same window (0 when there
  are fewer than two: a real root).

Accuracy and verdict
--------------------
``growth_tol = 3 SE + |σ_Q4 - σ_Q3| + 64 eps/dt``: three standard errors of the regression slope,
plus the difference of the slopes fitted on each quarter alone (an unconverged transient, two
close rightmost roots, or polynomial growth ``t^p`` of a marginal multiple root all show up
there), plus the round-off floor of the tangent. Verdict: ``stable`` if ``σ < -tol``,
``unstable`` if ``σ > tol``, ``marginal`` if ``|σ| <= tol <= RESOLVED_TOL``, else
``undetermined`` (note ``fit unresolved``). A leaf the loop carries but never updates is not
perturbed (:func:`unmoved`). What limits it:

- the horizon: the non-dominant modes must have died out by the start of the fit window, over
  the window's transient (a gap ``Δσ`` to the next root leaves a bias of order
  ``e^{-Δσ max(T/4, 4 h_cap)}``, ``h_cap`` the longest delay the buffers hold); a period ``2π/ω`` comparable to
  the fit window leaves few crossings and a coarse ω; :func:`min_horizon` is what
  :func:`fpjax.validate.check_horizon` demands (4 delays and 200 steps in the fit window);
- two rightmost roots with (nearly) equal real parts beat: σ stays right, ω is their mixture;
- float range: if a mode that never reaches x decays more slowly than the slowest mode that
  does (only the integrator of a P-only loop does this, at rate 0), ``δx`` sinks below the
  renormalised tangent by ``e^{σ t}``; segments whose energy is below ``sqrt(tiny)`` are skipped
  and the fit moves to the latest quarters that are still resolved (in float64 that holds down
  to about ``σ = -700 / T_w``, ``T_w`` the analysis window; in float32 to ``-44 / T_w``);
- a tangent that overflows within one renormalisation block (growth faster than about
  ``700 / (256 dt)`` 1/s) gives ``σ = +inf`` (unstable, ω undefined);
- a nonlinear loop that diverged (crossed the bound) has no trajectory to linearise along after
  that: σ is NaN and the verdict ``unstable``.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

VERDICTS = ("stable", "marginal", "unstable", "undetermined")
STABLE, MARGINAL, UNSTABLE, UNDETERMINED = range(4)
N_REGIONS = 4  # quarters of the horizon
N_BLOCKS = 32  # fixed blocks of about T / 32 (rounded to renormalisation blocks)
RENORM_STEPS = 256  # the tangent is renormalised at least this often (a multiple of the block)
EXOGENOUS_FIELDS = ("osc", "exo")  # state fields that are inputs, not states: never perturbed


class GrowthAcc(NamedTuple):
    """Online accumulators of the growth-rate estimate (one scenario). Two segmentations of
    ``y = wᵀ δx`` run side by side: half-periods between zero crossings (``*_c``) and fixed
    blocks of about ``T/32`` (``*_b``, for a real dominant root or a period too long for the
    horizon). Per step only ``y`` is stored (``ybuf``); the segments are formed once per
    renormalisation block (:func:`process`)."""

    logscale: jnp.ndarray  # () Σ log of the renormalisation factors
    y_prev: jnp.ndarray  # () last processed projection wᵀ δx (current scale)
    t_prev: jnp.ndarray  # () its time
    energy_c: jnp.ndarray  # () Σ y² of the open half-period (current scale)
    length_c: jnp.ndarray  # () its steps
    start_c: jnp.ndarray  # () its start time (the interpolated crossing)
    sums_c: jnp.ndarray  # (4 * 6,) per quarter: n, Σt, Σt², Σv, Σtv, Σv² of closed segments
    cross: jnp.ndarray  # (4 * 3,) per quarter: crossings, first and last crossing time
    energy_b: jnp.ndarray  # () Σ y² of the open fixed block (current scale)
    length_b: jnp.ndarray  # ()
    start_b: jnp.ndarray  # ()
    sums_b: jnp.ndarray  # (4 * 6,)
    ybuf: jnp.ndarray  # (R / M,) y of the current renormalisation block, every M-th step
    overflow: jnp.ndarray  # () bool: the tangent left the float range


class Growth(NamedTuple):
    rate: jnp.ndarray  # σ [1/s]
    freq: jnp.ndarray  # ω [rad/s]
    tol: jnp.ndarray  # the verdict's tolerance on σ [1/s]
    verdict: jnp.ndarray  # int32 index into VERDICTS


def min_horizon(h_max: float, dt: float) -> float:
    """The shortest horizon whose fit window (its last half) spans 4 delays and 200 steps."""
    return max(8.0 * float(h_max), 400.0 * float(dt))


def window_start(steps: int, dt: float, h_cap: float, full: bool = False) -> int:
    """First step of the analysis window, the part of a run of ``steps`` steps over which the
    free twin (or the tangent) runs: the fit window (the last half of the run) and, before it,
    a transient of a quarter of the run, and at least half :func:`min_horizon` for the longest
    delay the loop can hold (``h_cap``: 4 delays or 200 steps, whichever is longer); 0 if the
    run is shorter, or with ``full`` (``stability="full"``: the twin runs from the start, a
    transient of half the run), for loops whose slow dominant mode has faster neighbours."""
    if full:
        return 0
    transient = max(int(math.ceil(0.5 * min_horizon(h_cap, dt) / float(dt) - 1e-9)),
                    steps // 4)
    return max(0, steps - (steps + 1) // 2 - transient)


def renorm_steps(block: int) -> int:
    """Renormalisation block: the largest multiple of the delay block ``block`` not above
    :data:`RENORM_STEPS` (the delay block itself if longer)."""
    if block and block > 1:
        return block * max(1, RENORM_STEPS // block)
    return RENORM_STEPS


def _float(a) -> bool:
    return jnp.issubdtype(jnp.result_type(a), jnp.floating)


def float_leaves(state):
    """Indices of the floating leaves of a state (those that get a tangent)."""
    return [i for i, a in enumerate(jax.tree_util.tree_leaves(state)) if _float(a)]


def _exogenous_ids(state) -> set:
    """Leaf ids under a top-level field named in :data:`EXOGENOUS_FIELDS`."""
    ids = set()
    fields = getattr(state, "_fields", ())
    for f in fields:
        if f in EXOGENOUS_FIELDS:
            ids.update(id(a) for a in jax.tree_util.tree_leaves(getattr(state, f)))
    return ids


def perturbation(state) -> list:
    """A generic initial tangent for every floating state leaf (ring buffers included), the same
    deterministic standard-normal draw for every scenario; zero on exogenous leaves."""
    leaves = jax.tree_util.tree_leaves(state)
    exo = _exogenous_ids(state)
    out = []
    for j, i in enumerate(float_leaves(state)):
        a = leaves[i]
        if id(a) in exo:
            out.append(jnp.zeros_like(a))
        else:
            out.append(_draw(j, tuple(jnp.shape(a)), jnp.dtype(jnp.result_type(a)).name))
    return out


def _draw(j: int, shape: tuple, dtype: str):
    """The ``j``-th leaf's standard-normal draw, computed once, outside any trace (a constant
    of the compiled programs, not a random-number kernel in each of them). With JAX's
    partitionable threefry (its default) a draw of ``n`` values is the first ``n`` of any longer
    draw from the same key, so every leaf takes a prefix of one draw whose length is a power of
    two, at least 2^14 (:func:`_normal_prefix`): the same values as a draw of the leaf's own
    shape, from one or two eagerly compiled random kernels instead of one per leaf shape."""
    n = int(np.prod(shape, dtype=np.int64))
    if not jax.config.jax_threefry_partitionable:
        return _normal_prefix(j, shape, dtype)
    size = max(1 << 14, 1 << max(n - 1, 0).bit_length())
    return _normal_prefix(j, (size,), dtype)[:n].reshape(shape)


@functools.lru_cache(maxsize=512)
def _normal_prefix(j: int, shape: tuple, dtype: str) -> np.ndarray:
    with jax.ensure_compile_time_eval():
        key = jax.random.fold_in(jax.random.PRNGKey(20261216), j)
        return np.asarray(jax.random.normal(key, shape, jnp.dtype(dtype)))


def perturbed(state):
    """``state`` with every floating leaf replaced by :func:`perturbation`'s draw (the initial
    state of a free twin)."""
    leaves, treedef = jax.tree_util.tree_flatten(state)
    exo = _exogenous_ids(state)  # inputs keep their values (a delay profile's walk, a phase)
    for i, v in zip(float_leaves(state), perturbation(state)):
        if id(leaves[i]) not in exo:
            leaves[i] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


def state_leaves(state) -> list:
    """Indices of the floating leaves that are states, not exogenous inputs."""
    exo = _exogenous_ids(state)
    leaves = jax.tree_util.tree_leaves(state)
    return [i for i in float_leaves(state) if id(leaves[i]) not in exo]


def linearised(fn, state, tangent):
    """``(fn(state), tangent of its state part)`` with ``fn`` either ``state -> state`` or
    ``state -> (state, out)``; ``tangent`` lists the floating leaves' tangents. Returns the
    primal output, the new state's floating tangents and (for a pair) the output's tangent."""
    leaves, treedef = jax.tree_util.tree_flatten(state)
    idx = float_leaves(state)

    def f(fls):
        full = list(leaves)
        for i, v in zip(idx, fls):
            full[i] = v
        return fn(jax.tree_util.tree_unflatten(treedef, full))

    primal, dual = jax.jvp(f, ([leaves[i] for i in idx],), (list(tangent),))
    pair = isinstance(primal, tuple) and not hasattr(primal, "_fields")
    dstate = dual[0] if pair else dual
    dleaves = jax.tree_util.tree_leaves(dstate)
    new_tan = [dleaves[i] for i in idx]
    return primal, new_tan, (dual[1] if pair else None)


def unmoved(fn, state, tangent) -> list:
    """Per floating leaf of ``state`` (the order of :func:`float_leaves`): True where ``fn``
    (a few steps of the loop) returns the leaf's tangent bit for bit as it went in, from the
    generic ``tangent``: a leaf the loop carries but never updates (``fsa``'s disturbance
    prediction, an eigenvalue 1 of every map of the loop that is no mode of the scheme). Only
    state leaves (never the exogenous ones) and non-empty leaves count."""
    _, new_tan, _ = linearised(fn, state, tangent)
    leaves = jax.tree_util.tree_leaves(state)
    exo = _exogenous_ids(state)
    out = []
    for i, a, b in zip(float_leaves(state), tangent, new_tan):
        if id(leaves[i]) in exo or not jnp.size(a):
            out.append(jnp.zeros((), bool))
        else:
            out.append(jnp.all(a == b))
    return out


def without(tangent: list, frozen: list) -> list:
    """``tangent`` with the leaves flagged in ``frozen`` set to 0."""
    return [jnp.where(f, jnp.zeros_like(a), a) for a, f in zip(tangent, frozen)]


def projection(n: int, dtype) -> jnp.ndarray:
    """The fixed generic weights ``w_i = (-1)^i / sqrt(i + 1)`` of ``y = wᵀ δx``."""
    i = np.arange(n)
    return jnp.asarray((-1.0) ** i / np.sqrt(i + 1.0), dtype)


def sample_every(dt: float) -> int:
    """``M``: ``y`` is analysed every M-th step, the largest power of 2 with ``M dt <= 10 ms``
    (frequencies up to ``π / (M dt)`` resolved, 390 rad/s at dt = 1 ms; σ is unaffected)."""
    M = 1
    while 2 * M * float(dt) <= 0.01 + 1e-12:
        M *= 2
    return M


def init(dtype, slots: int, t0=0.0) -> GrowthAcc:
    """Empty accumulators for a tangent (or twin) started at time ``t0``."""
    z = jnp.zeros((), dtype)
    t0 = jnp.asarray(t0, dtype)
    cross = jnp.tile(jnp.asarray([0.0, jnp.inf, -jnp.inf], dtype), N_REGIONS)
    sums = jnp.zeros((N_REGIONS * 6,), dtype)
    return GrowthAcc(z, z, t0, z, z, t0, sums, cross, z, z, t0, sums,
                     jnp.zeros((slots,), dtype), jnp.zeros((), bool))


def record(g: GrowthAcc, dx, j, w, M: int) -> GrowthAcc:
    """Per step ``j`` of the block (shared by the batch): ``y = wᵀ δx`` into slot ``j // M``
    (each slot keeps the last of its M steps)."""
    y = jnp.sum(w * dx)
    return g._replace(ybuf=jax.lax.dynamic_update_slice(g.ybuf, y[None], (j // M,)))


def _segment(sums, energy, length, start, close, logscale, q, t_center):
    """Add the closing segment ``(start, log(energy/length))`` to quarter ``q``'s sums."""
    dtype = energy.dtype
    length = jnp.maximum(length, 1.0)
    valid = close & (energy > jnp.sqrt(jnp.finfo(dtype).tiny) * length)
    v = jnp.log(jnp.where(valid, energy / length, 1.0)) + 2.0 * logscale
    tau = start - t_center
    add = valid.astype(dtype) * jnp.stack([jnp.ones((), dtype), tau, tau * tau, v, tau * v,
                                           v * v])
    cur = jax.lax.dynamic_slice(sums, (q * 6,), (6,))
    return jax.lax.dynamic_update_slice(sums, cur + add, (q * 6,))


def _quarter(t, T):
    return jnp.clip(jnp.floor(N_REGIONS * t / T), 0, N_REGIONS - 1).astype(jnp.int32)


def renormalise(g: GrowthAcc, tangent: list, t, *, close_block, T: float, t_center):
    """At time ``t`` (a renormalisation point): close the fixed block if ``close_block``, then
    divide the tangent by the norm of its small leaves (at most 1-D: the ring buffers hold past
    values of these) so it never overflows, and rescale the open segments alike."""
    q = _quarter(t, T)
    sums_b = _segment(g.sums_b, g.energy_b, g.length_b, g.start_b, close_block, g.logscale, q,
                      t_center)
    g = g._replace(sums_b=sums_b, energy_b=jnp.where(close_block, 0.0, g.energy_b),
                   length_b=jnp.where(close_block, 0.0, g.length_b),
                   start_b=jnp.where(close_block, t, g.start_b))
    small = [a for a in tangent if jnp.ndim(a) <= 1]
    nrm = jnp.sqrt(sum(jnp.sum(a * a) for a in small))
    bad = ~jnp.isfinite(nrm)
    ok = (nrm > 0) & ~bad
    s = jnp.where(ok, nrm, 1.0)
    inv = 1.0 / s
    tangent = [jnp.where(bad, jnp.zeros_like(a), a * inv) for a in tangent]
    inv2 = inv * inv
    g = g._replace(logscale=g.logscale + jnp.log(s), y_prev=g.y_prev * inv,
                   energy_c=g.energy_c * inv2, energy_b=g.energy_b * inv2,
                   overflow=g.overflow | bad)
    return g, tangent


def process(g: GrowthAcc, k0, count: int, M: int, *, dt: float, T: float,
            t_center) -> GrowthAcc:
    """Form the segments of the samples of ``y`` recorded in the ``count`` (static) steps since
    step ``k0`` (one renormalisation block, all in one scale): half-periods closed at zero
    crossings (times interpolated), the fixed block's energy extended. Vectorised over the
    block's samples: each sample's last crossing before it and the energies between are
    masked sums over the (samples × samples) pairs, no per-sample loop."""
    dtype = g.energy_c.dtype
    n_s = -(-count // M)
    y = g.ybuf[:n_s]
    steps = np.minimum(np.arange(n_s) * M + M - 1, count - 1)
    t = k0.astype(dtype) * dt + jnp.asarray(steps * dt, dtype)
    yp = jnp.concatenate([g.y_prev[None], y[:-1]])
    tp = jnp.concatenate([g.t_prev[None], t[:-1]])
    cross = (y * yp) < 0
    den = jnp.where(cross, yp - y, 1.0)
    t_c = jnp.where(cross, tp + (t - tp) * yp / den, t)
    # sample i opens a new half-period at a crossing; the one it closes spans the samples from
    # the previous crossing (or the carried open one) to i - 1
    i = np.arange(n_s)
    before = jnp.asarray(i[None, :] < i[:, None])  # [i, j]: j < i
    lastc = jnp.max(jnp.where(before & cross[None, :], i[None, :], -1), axis=1)  # (n_s,)
    inseg = before & (i[None, :] >= lastc[:, None])  # [i, m]: m in [lastc_i, i)
    carried = lastc < 0
    y2 = y * y
    energy = jnp.sum(jnp.where(inseg, y2[None, :], 0.0), axis=1) + jnp.where(
        carried, g.energy_c, 0.0)
    length = jnp.where(carried, g.length_c + i, i - lastc).astype(dtype)
    start = jnp.where(carried, g.start_c, jnp.sum(
        jnp.where(i[None, :] == lastc[:, None], t_c[None, :], 0.0), axis=1))
    length = jnp.maximum(length, 1.0)
    valid = cross & (energy > jnp.sqrt(jnp.finfo(dtype).tiny) * length)
    v = jnp.log(jnp.where(valid, energy / length, 1.0)) + 2.0 * g.logscale
    tau = start - t_center
    q = jnp.clip(jnp.floor(N_REGIONS * t / T), 0, N_REGIONS - 1).astype(jnp.int32)
    hot = (q[:, None] == jnp.arange(N_REGIONS)[None, :]).astype(dtype)  # (n_s, 4)
    wv = valid.astype(dtype)
    feats = jnp.stack([wv, wv * tau, wv * tau * tau, wv * v, wv * tau * v, wv * v * v])
    add = jnp.einsum("fs,sq->qf", feats, hot, precision="highest")  # (4, 6)
    wc = cross.astype(dtype)[:, None] * hot
    C = g.cross.reshape(N_REGIONS, 3)
    big = jnp.asarray(jnp.inf, dtype)
    first = jnp.min(jnp.where(wc > 0, t_c[:, None], big), axis=0)
    lastt = jnp.max(jnp.where(wc > 0, t_c[:, None], -big), axis=0)
    C = jnp.stack([C[:, 0] + jnp.sum(wc, axis=0), jnp.minimum(C[:, 1], first),
                   jnp.maximum(C[:, 2], lastt)], axis=-1)
    # the half-period left open: from the block's last crossing (or the carried one) on
    lc = jnp.max(jnp.where(cross, i, -1))
    open_c = lc < 0
    tail = jnp.sum(jnp.where(i >= lc, y2, 0.0))
    return g._replace(
        y_prev=y[-1], t_prev=t[-1], sums_c=g.sums_c + add.reshape(-1), cross=C.reshape(-1),
        energy_c=tail + jnp.where(open_c, g.energy_c, 0.0),
        length_c=jnp.where(open_c, g.length_c + n_s, n_s - lc).astype(dtype),
        start_c=jnp.where(open_c, g.start_c, jnp.sum(jnp.where(i == lc, t_c, 0.0))),
        energy_b=g.energy_b + jnp.sum(y2), length_b=g.length_b + n_s)


def _fit(S):
    """Slope, its standard error and the count of ``v`` on ``t`` from the sums."""
    n, St, Stt, Sv, Stv, Svv = (S[..., i] for i in range(6))
    nn = jnp.maximum(n, 1.0)
    Sxx = Stt - St * St / nn
    Sxy = Stv - St * Sv / nn
    Syy = Svv - Sv * Sv / nn
    ok = (n >= 3) & (Sxx > 0)
    Sxx_ = jnp.where(ok, Sxx, 1.0)
    b = Sxy / Sxx_
    ssr = jnp.maximum(Syy - b * Sxy, 0.0)
    se = jnp.sqrt(ssr / jnp.maximum(n - 2.0, 1.0) / Sxx_)
    return jnp.where(ok, b, jnp.nan), jnp.where(ok, se, jnp.nan), ok


def finalize(g: GrowthAcc, *, dt: float, diverged=None, linear: bool = True):
    """``(Growth, note)``: σ, ω, the tolerance and the verdict from the accumulators (module
    doc), and the reason code of :data:`NOTES` (``fit unresolved``: the tolerance straddles 0
    and is wider than :data:`RESOLVED_TOL`; ``no fit``: no two consecutive quarters resolved;
    ``overflow``, ``diverged``)."""
    dtype = g.energy_c.dtype
    Sc = g.sums_c.reshape(N_REGIONS, 6)
    Sb = g.sums_b.reshape(N_REGIONS, 6)
    C = g.cross.reshape(N_REGIONS, 3)
    _, _, ok_c = _fit(Sc)
    _, _, ok_b = _fit(Sb)
    nan = jnp.full((), jnp.nan, dtype)
    rate = freq = tol = nan
    found = jnp.zeros((), bool)
    floor = 64.0 * jnp.finfo(dtype).eps / dt
    # the latest pair of consecutive quarters that are both resolved; half-periods first
    for a, b in [(N_REGIONS - 2 - j, N_REGIONS - 1 - j) for j in range(N_REGIONS - 1)]:
        for S, ok in ((Sc, ok_c), (Sb, ok_b)):
            use = ok[a] & ok[b] & ~found
            slope, se, _ = _fit(S[a] + S[b])
            sa, _, _ = _fit(S[a])
            sb, _, _ = _fit(S[b])
            t = 1.5 * se + 0.5 * jnp.abs(sb - sa) + floor
            n_c = C[a, 0] + C[b, 0]
            span = jnp.maximum(C[a, 2], C[b, 2]) - jnp.minimum(C[a, 1], C[b, 1])
            om = jnp.where(n_c >= 2, math.pi * (n_c - 1.0) / jnp.where(span > 0, span, 1.0),
                           0.0)
            rate, freq, tol = (jnp.where(use, 0.5 * slope, rate), jnp.where(use, om, freq),
                               jnp.where(use, t, tol))
            found = found | use
    # marginal only where the fit resolves the axis: a tolerance wider than RESOLVED_TOL that
    # straddles 0 is a fit that failed (undetermined), not a root on the axis
    resolved = tol <= RESOLVED_TOL
    verdict = jnp.where(rate < -tol, STABLE, jnp.where(
        rate > tol, UNSTABLE, jnp.where(resolved, MARGINAL, UNDETERMINED)))
    note = jnp.where(verdict == UNDETERMINED, NOTE_UNRESOLVED, NOTE_OK)
    verdict = jnp.where(found, verdict, UNDETERMINED)
    note = jnp.where(found, note, NOTE_NO_FIT)
    # a tangent that overflowed grows faster than the renormalisation can follow
    rate = jnp.where(g.overflow, jnp.inf, rate)
    freq = jnp.where(g.overflow, jnp.nan, freq)
    verdict = jnp.where(g.overflow, UNSTABLE, verdict)
    note = jnp.where(g.overflow, NOTE_OVERFLOW, note)
    if not linear and diverged is not None:
        rate = jnp.where(diverged, jnp.nan, rate)
        freq = jnp.where(diverged, jnp.nan, freq)
        tol = jnp.where(diverged, jnp.nan, tol)
        verdict = jnp.where(diverged, UNSTABLE, verdict)
        note = jnp.where(diverged, NOTE_DIVERGED, note)
    return Growth(rate, freq, tol, verdict.astype(jnp.int32)), note.astype(jnp.int32)


def verdict_names(codes) -> np.ndarray:
    """Verdict codes as strings (``stable``/``marginal``/``unstable``/``undetermined``)."""
    codes = np.asarray(codes, int)
    return np.asarray(VERDICTS, dtype=object)[np.clip(codes, 0, len(VERDICTS) - 1)]


# --------------------------------------------------------------------------------------------
# σ from the loop's own spectrum (LTI loops): Arnoldi on the map over one ring rotation
# --------------------------------------------------------------------------------------------

ARNOLDI_STEPS = 12  # Krylov dimension m: m rotations of the free loop per scenario, after
PRE_ROTATIONS = 4  # rotations before Arnoldi (the first finds the leaves never updated)
RESOLVED_TOL = 0.01  # [1/s] an estimate whose tolerance exceeds this cannot call a root marginal
REACH_TOL = 1e-8  # a Ritz vector whose x trajectory is below this (relative) never reaches x

# why a verdict is what it is (Metrics.growth_note, an index into NOTES)
NOTES = ("ok", "not measured", "fit unresolved", "no fit", "spectrum unconverged",
         "no mode reaches x", "overflow", "diverged")
(NOTE_OK, NOTE_OFF, NOTE_UNRESOLVED, NOTE_NO_FIT, NOTE_UNCONVERGED, NOTE_NO_MODE,
 NOTE_OVERFLOW, NOTE_DIVERGED) = range(len(NOTES))
METHODS = ("trajectory", "spectrum")


class Spectrum(NamedTuple):
    """What :func:`arnoldi` returns for one scenario: the Hessenberg matrix ``H`` ((m+1, m)) of
    the rotation map in the Krylov basis, and the sampled x trajectory of every basis vector
    over its rotation (``X``: (m, L, n))."""

    H: jnp.ndarray
    X: jnp.ndarray


def rotation_period(capacity: int, block: int) -> tuple[int, int]:
    """``(K, k0)``: the rotation map runs the ``K`` steps from step ``k0``. ``K`` is the ring's
    length (the capacity rounded up to whole delay blocks): after ``K`` steps every ring's write
    index is back where it was, so the map from step ``k0`` to ``k0 + K`` is one fixed linear
    operator on the state. ``k0 > 0`` is a multiple of the delay block and of the capacity (the
    predictor's re-sync restarts at ``k0``, the observer's first step, an identity, lies
    before it)."""
    cap = int(capacity)
    D = int(block) if block and int(block) > 1 else 1
    K = -(-cap // D) * D
    return K, math.lcm(cap, D)


def flat_state(state, sel):
    """The leaves ``sel`` of a state as one vector."""
    leaves = jax.tree_util.tree_leaves(state)
    return jnp.concatenate([jnp.ravel(leaves[i]) for i in sel])


def unflat_state(template, sel, vec):
    """``template`` with the leaves ``sel`` taken from ``vec`` (inverse of :func:`flat_state`)."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    off = 0
    for i in sel:
        size = int(np.prod(jnp.shape(leaves[i]), dtype=int))
        leaves[i] = vec[off:off + size].reshape(jnp.shape(leaves[i])).astype(
            jnp.result_type(leaves[i]))
        off += size
    return jax.tree_util.tree_unflatten(treedef, leaves)


def live_mask(template, sel, advance):
    """Per entry of the flat state: 1 on every leaf the loop updates, 0 on a leaf it carries
    but never updates (found structurally: ``advance`` (a few steps of the free loop) returns
    that leaf bit for bit unchanged from a generic random state). Such a leaf is an eigenvalue
    1 of the loop's maps that is no mode of the scheme (the disturbance prediction of a scheme
    that never predicts it); the spectrum is taken on the subspace where it is 0."""
    start = perturbed(template)
    after = advance(start)
    la, lb = jax.tree_util.tree_leaves(start), jax.tree_util.tree_leaves(after)
    parts = []
    for i in sel:
        moved = jnp.any(la[i] != lb[i]) if jnp.size(la[i]) else jnp.zeros((), bool)
        parts.append(jnp.broadcast_to(moved.astype(la[i].dtype), (int(jnp.size(la[i])),)))
    return jnp.concatenate(parts)


def leaf_moved(before, after, sizes) -> jnp.ndarray:
    """Per entry of a flat state: 1 on every leaf (``sizes``: the leaves' lengths in order)
    where ``after`` differs anywhere from ``before``, 0 on a leaf returned bit for bit."""
    parts, off = [], 0
    for size in sizes:
        seg = slice(off, off + size)
        moved = jnp.any(before[seg] != after[seg]) if size else jnp.zeros((), bool)
        parts.append(jnp.broadcast_to(moved.astype(before.dtype), (size,)))
        off += size
    return jnp.concatenate(parts)


def _cgs2(V, w, j):
    """Classical Gram-Schmidt applied twice: ``w`` made orthogonal to the rows of ``V`` (rows
    beyond ``j`` are 0); returns the projections ``h`` and the new ``w``."""
    h = V @ w
    w = w - V.T @ h
    h2 = V @ w
    w = w - V.T @ h2
    return h + h2, w


GS_TILE = 4  # scenarios per tile of the batched Gram-Schmidt (a tile's basis stays in cache)


@jax.custom_batching.custom_vmap
def _orthogonalise(V, w, j):
    return _cgs2(V, w, j)


@_orthogonalise.def_vmap
def _orthogonalise_batched(axis_size, in_batched, V, w, j):
    """Under ``vmap`` (a batch of scenarios) the same arithmetic per scenario, run over tiles of
    :data:`GS_TILE` scenarios (``lax.map``): the four passes over a tile's Krylov basis then read
    it from cache instead of streaming the whole batch's basis from memory four times."""
    bV, bw, bj = in_batched
    if bj:  # a batched step index: no tiling
        return jax.vmap(_cgs2)(*(a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)
                                 for a, b in zip((V, w, j), in_batched))), (True, True)
    V = V if bV else jnp.broadcast_to(V, (axis_size,) + V.shape)
    w = w if bw else jnp.broadcast_to(w, (axis_size,) + w.shape)
    out = jax.lax.map(lambda a: _cgs2(a[0], a[1], j), (V, w), batch_size=GS_TILE)
    return out, (True, True)


def arnoldi(apply, v0, sizes, m: int = ARNOLDI_STEPS, pre: int = PRE_ROTATIONS) -> Spectrum:
    """``pre`` rotations of the free loop from the generic state ``v0``, then ``m`` steps of
    Arnoldi (classical Gram-Schmidt, applied twice) on ``v ↦ mask · A(mask · v)``, where
    ``apply(v) -> (A v, x samples)`` is the rotation map and ``sizes`` the flat state's leaves.

    The first rotation also finds the leaves the loop never updates (returned bit for bit from
    ``v0``: :func:`leaf_moved`); ``mask`` is 0 on them. The pre-rotations (each result masked
    and normalised) start Arnoldi from ``mask · A^pre v0``: the Krylov space of ``m`` steps from
    there lies in that of ``pre + m`` steps from ``v0``, with the fast-decaying modes (``|μ|``
    small, most of a delay loop's spectrum) already filtered out, at the cost of rotations only.
    All ``pre + m`` rotations run in one loop through one call of ``apply`` (one compiled copy of
    the step). A breakdown (an invariant subspace) leaves the remaining basis vectors 0. Memory:
    ``(m + 1) · len(v0)`` floats for the basis (per scenario)."""
    dtype = v0.dtype
    N = v0.shape[0]
    pre = max(int(pre), 1)
    tiny = jnp.finfo(dtype).tiny
    xs_shape = jax.eval_shape(apply, v0)[1]
    V = jnp.zeros((m + 1, N), dtype)
    X = jnp.zeros((m,) + tuple(xs_shape.shape), dtype)
    H = jnp.zeros((m + 1, m), dtype)
    mask = jnp.ones((N,), dtype)

    def body(i, c):
        V, H, X, mask, cur = c
        rotating = i < pre
        j = jnp.maximum(i - pre, 0)
        vin = jnp.where(rotating, cur, jax.lax.dynamic_index_in_dim(V, j, 0, keepdims=False))
        w, xs = apply(vin)
        mask = jnp.where(i == 0, leaf_moved(vin, w, sizes), mask)
        w = w * mask
        h, u = jax.lax.cond(rotating, lambda: (jnp.zeros((m + 1,), dtype), w),
                            lambda: _orthogonalise(V, w, j))
        beta = jnp.linalg.norm(u)
        scale = jnp.maximum(jnp.max(jnp.abs(h)), beta)
        ok = rotating | (beta > 1e3 * jnp.finfo(dtype).eps * scale)
        vn = jnp.where(ok, u / jnp.maximum(beta, tiny), 0.0)
        rows = jnp.arange(m + 1)
        col = jnp.where(rows <= j, h, 0.0).at[j + 1].set(jnp.where(ok, beta, 0.0))
        col = jnp.where(rotating, 0.0, col)
        H = jax.lax.dynamic_update_slice(H, col[:, None], (0, j))
        V = jax.lax.dynamic_update_slice(V, vn[None], (jnp.where(rotating, 0, j + 1), 0))
        X = jax.lax.dynamic_update_slice(X, jnp.where(rotating, 0.0, xs[None].astype(dtype)),
                                         (j,) + (0,) * xs.ndim)
        return V, H, X, mask, vn

    V, H, X, _, _ = jax.lax.fori_loop(0, pre + m, body, (V, H, X, mask, v0))
    return Spectrum(H, X)


def _eig_host(H):
    w, v = np.linalg.eig(np.asarray(H))
    return w.astype(np.complex128), v.astype(np.complex128)


@jax.custom_batching.custom_vmap
def _eig(A):
    """``jnp.linalg.eig`` of one square matrix; under ``vmap`` one matrix after another
    (``lax.map``) instead of one batched call. jaxlib's batched CPU eigensolver splits a batch
    over the thread pool that XLA's host devices execute on and waits for the parts: with as many
    devices as pool threads (a sweep on every core), every thread can be waiting for parts that
    no free thread is left to run, and the program never returns (seen with 20 or more
    scenarios per device). One matrix at a time is the same LAPACK call per matrix: the same
    numbers bit for bit."""
    w, v = jnp.linalg.eig(A)
    return w, v


@_eig.def_vmap
def _eig_batched(axis_size, in_batched, A):
    if not in_batched[0]:
        return _eig(A), (False, False)
    return jax.lax.map(_eig, A), (True, True)


def _eig_each(A):
    """:func:`_eig` over any leading batch shape, one matrix at a time."""
    lead = A.shape[:-2]
    if not lead:
        return _eig(A)
    w, v = jax.lax.map(_eig, A.reshape((-1,) + A.shape[-2:]))
    return w.reshape(lead + w.shape[1:]), v.reshape(lead + v.shape[1:])


def ritz(H):
    """Eigenvalues and unit eigenvectors of the square part of ``H`` (any batch shape). On the
    CPU backend by XLA's own LAPACK eigensolver (``jnp.linalg.eig``, inside the program: no
    host callback, which with several XLA host devices can hang in the BLAS library when the
    devices call back at once), one matrix at a time (:func:`_eig`: a batched call can hang
    the same way); on other backends on the host (``numpy.linalg.eig`` through a callback:
    every backend, any batch)."""
    m = H.shape[-1]
    Hs = H[..., :m, :]
    ctype = jnp.complex128 if H.dtype == jnp.float64 else jnp.complex64
    if jax.default_backend() == "cpu":
        w, v = _eig_each(Hs)
        return w.astype(ctype), v.astype(ctype)
    shapes = (jax.ShapeDtypeStruct(Hs.shape[:-1], ctype), jax.ShapeDtypeStruct(Hs.shape, ctype))
    return jax.pure_callback(
        lambda a: tuple(np.asarray(r, ctype) for r in _eig_host(a)), shapes, Hs,
        vmap_method="expand_dims")


def spectral_growth(sp: Spectrum, *, K: int, dt: float,
                    sample: int) -> tuple[Growth, jnp.ndarray]:
    """σ, ω, the tolerance, the verdict and a note from the Arnoldi data of the rotation map
    (module doc of :func:`arnoldi`): the Ritz values ``θ`` of ``H``, restricted to the Ritz
    vectors whose x trajectory over the rotation is not zero (relative :data:`REACH_TOL`: a
    mode that never reaches x, such as an integrator with ``ki = 0``), the one of largest
    ``|θ|``: ``σ = log|θ| / (K dt)``; ``ω`` from ``arg θ / (K dt)`` with the aliasing
    ``2π q / (K dt)`` resolved by the phase advance of the Ritz vector's x samples (``sample``
    steps apart: unique for ``|ω| < π / (sample dt)``); tolerance ``r / (|θ| K dt)`` from the
    Ritz residual ``r = |h_{m+1,m} y_m|`` (first order for a well-conditioned eigenvalue).
    Stable if ``σ < -tol``, unstable if ``σ > tol``; marginal if ``|σ| <= tol`` with
    ``tol <= RESOLVED_TOL``; undetermined if the tolerance is wider than that (note
    ``spectrum unconverged``) or no Ritz vector reaches x (``no mode reaches x``). A rotation
    that left the float range (``H`` or ``X`` not finite: a unit vector grew beyond ~1e308
    over one rotation, as a tangent that overflows in the trajectory method) gives
    ``σ = +inf``, unstable, note ``overflow``."""
    H, X = sp.H, sp.X
    dtype = H.dtype
    m = H.shape[-1]
    blown = ~(jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(X)))
    H = jnp.where(blown, jnp.zeros_like(H), H)  # the eigensolver sees finite numbers
    X = jnp.where(blown, jnp.zeros_like(X), X)
    theta, Y = ritz(H)
    res = jnp.abs(H[m, m - 1]) * jnp.abs(Y[m - 1, :])  # (m,)
    xz = jnp.einsum("jln,ji->iln", X.astype(Y.dtype), Y)  # (m, L, n) Ritz vectors' x
    reach = jnp.sqrt(jnp.sum(jnp.abs(xz) ** 2, axis=(1, 2)))
    top = jnp.max(reach)
    mag = jnp.abs(theta)
    ok = (reach > REACH_TOL * top) & (mag > 0) & (top > 0)
    i = jnp.argmax(jnp.where(ok, mag, -1.0))
    any_ok = jnp.any(ok)
    th, r = theta[i], res[i]
    span = K * dt
    mag_i = jnp.where(any_ok, mag[i], 1.0)
    rate = jnp.log(mag_i) / span
    tol = r / mag_i / span + 64.0 * jnp.finfo(dtype).eps / dt
    z = xz[i]  # (L, n)
    adv = jnp.sum(jnp.conj(z[:-1]) * z[1:])
    om_fine = jnp.angle(adv) / (sample * dt)
    om_c = jnp.angle(th) / span
    q = jnp.round((om_fine - om_c) * span / (2 * math.pi))
    freq = jnp.abs(om_c + 2 * math.pi * q / span)
    resolved = tol <= RESOLVED_TOL
    verdict = jnp.where(rate < -tol, STABLE, jnp.where(rate > tol, UNSTABLE,
                                                       jnp.where(resolved, MARGINAL,
                                                                 UNDETERMINED)))
    note = jnp.where(verdict == UNDETERMINED, NOTE_UNCONVERGED, NOTE_OK)
    nan = jnp.full((), jnp.nan, dtype)
    rate = jnp.where(any_ok, rate, nan)
    freq = jnp.where(any_ok, freq, nan)
    tol = jnp.where(any_ok, tol, nan)
    verdict = jnp.where(any_ok, verdict, UNDETERMINED)
    note = jnp.where(any_ok, note, NOTE_NO_MODE)
    rate = jnp.where(blown, jnp.inf, rate)
    freq = jnp.where(blown, nan, freq)
    tol = jnp.where(blown, nan, tol)
    verdict = jnp.where(blown, UNSTABLE, verdict)
    note = jnp.where(blown, NOTE_OVERFLOW, note)
    return Growth(rate.astype(dtype), freq.astype(dtype), tol.astype(dtype),
                  verdict.astype(jnp.int32)), note.astype(jnp.int32)


def note_names(codes) -> np.ndarray:
    """Note codes (:data:`NOTES`) as strings."""
    codes = np.asarray(codes, int)
    return np.asarray(NOTES, dtype=object)[np.clip(codes, 0, len(NOTES) - 1)]
