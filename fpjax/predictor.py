"""State predictors for input-delay compensation (seed Table I; the paper's §II-III).

All share one exact building block, the predictor integral of a signal held over each step,
``I_k = ∫_{t_k-ĥ}^{t_k} e^{A(t_k-s)} v(s) ds = Σ_{j=1..N̂} W_j v_{k-j} + F v_{k-N̂-1}``, with
``W_j = e^{A(j-1)dt} Γ`` and, for a model delay ``ĥ = (N̂ + f̂) dt``, the fractional weight
``F = e^{A N̂ dt} Γ(f̂ dt)``. Only strictly past samples enter (no algebraic loop).

Cost O(1) amortised per step: the whole-step part follows the sliding recursion
``Σ_{k} = Γ v_{k-1} + e^{A dt} Σ_{k-1} - e^{A N̂ dt} Γ v_{k-1-N̂}``, which cancels a hidden pole
at λ(A) and drifts like ``eps · e^{λ t}`` on unstable A. So a second, fresh sum restarts every
``resync_every`` steps (at least ``capacity``) and accumulates by Horner's rule with no
subtraction; N̂ steps after its restart it equals the direct sum and replaces Σ, bounding the
drift to ``eps · e^{λ P dt}``. This costs one multiply-add per step and no branch (a per-step
``cond`` split the step's fusions and re-read the whole buffer at each re-sync).

Kinds (``kind=``):
- ``"none"``: no prediction, ``X = x``.
- ``"standard"``: Manitius–Olbrot / Artstein ``x_p = e^{Aĥ} x + ∫ e^{A(t-s)} B u(s) ds`` [1], [2].
- ``"lechappe"``: ``X_p = x_p + x - x_p(t-ĥ)`` [3], [4], eq. (4).
- ``"sanz"``: ``X_p2 = e^{Aĥ} x + ∫ e^{A(t-s)} [B u(s) + d̂1(s+ĥ)] ds`` [5] with the disturbance
  predictor of :mod:`fpjax.observer`; the ring buffer stores ``B u_k + d̂1(t_k+ĥ)`` (the
  prediction made at ``t_k``, eq. 11).
- ``"du"``: ``X_p3 = X_p2 + x - X_p2(t-ĥ)`` [6].
For a fractional model delay the past prediction ``P(t-ĥ)`` is linearly interpolated.

:func:`predictor_tv` is the same family with a time-varying model delay ĥ_k (an online delay
estimate, :mod:`fpjax.estimator`) as an input of each step; :func:`predictor` (constant ĥ) is
what a loop without an estimator runs.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax.numpy as jnp

from fpjax.delay import delay_line, split_delay
from fpjax.observer import (ObserverCoeffs, ObserverParams, disturbance_predictor,
                            make_observer, mv)
from fpjax.types import expm_phi, expm_phis

class KindFacts(NamedTuple):
    disturbance: bool  # predicts the disturbance (the prediction adds d̂1 to B u)
    corrected: bool  # corrected by the past prediction (X = P + x - P(t - ĥ))


# the predictor kinds and what each does (``"none"``: no memory, X = x)
KIND_FACTS = {"none": KindFacts(False, False), "standard": KindFacts(False, False),
              "lechappe": KindFacts(False, True), "sanz": KindFacts(True, False),
              "du": KindFacts(True, True)}
KINDS = tuple(KIND_FACTS)


class ModelParams(NamedTuple):
    """The controller's model of the plant: A (n,n), B (n,m), model delay h (ĥ, scalar)."""

    A: jnp.ndarray
    B: jnp.ndarray
    h: jnp.ndarray


class PredictorCoeffs(NamedTuple):
    eAh: jnp.ndarray  # e^{A ĥ}
    Phi: jnp.ndarray  # e^{A dt}
    Gam: jnp.ndarray  # Γ = ∫_0^dt e^{Aτ} dτ
    Wend: jnp.ndarray  # e^{A N̂ dt} Γ
    F: jnp.ndarray  # e^{A N̂ dt} Γ(f̂ dt)
    B: jnp.ndarray
    N: jnp.ndarray  # int32 N̂
    f: jnp.ndarray  # f̂
    S0: jnp.ndarray  # Σ_0 from the input history
    P0: jnp.ndarray  # prediction history P(s<0)
    obs: ObserverCoeffs | tuple


class PredictorState(NamedTuple):
    buf: jnp.ndarray  # rows [u (m), v (n), P (n)]
    S: jnp.ndarray
    R: jnp.ndarray  # fresh Horner sum since the last restart (the re-sync, see module doc)
    Z: jnp.ndarray
    x_prev: jnp.ndarray
    dhat: jnp.ndarray
    P_prev: jnp.ndarray


class Predictor(NamedTuple):
    kind: str
    discretise: Callable
    init: Callable
    step: Callable
    start: Callable | None = None


def predictor(kind: str, n: int, m: int, dt: float, capacity: int, *, r: int = 2,
              gain_rule: str = "binomial", resync_every: int | None = None,
              block: int = 0, disturbance: str = "sanz") -> Predictor:
    """Factory (structure only). ``discretise(model, obs_params, u_hist, x0) -> coeffs``;
    ``init(coeffs, x0, u_hist) -> state``; ``step(coeffs, state, (k, x_k, u_{k-1}))`` returns
    ``(state, (X, P, d̂1(t_k+ĥ)))``: the prediction the controller uses, the uncorrected
    prediction, and the disturbance prediction (zeros unless the kind predicts it).

    ``block = D > 1``: block-mode ring buffer (:mod:`fpjax.delay`); the model delay must then
    be at least ``D + 1`` steps and ``start(coeffs, state, k0)`` opens each block.
    ``disturbance``: the disturbance predictor of the ``sanz``/``du`` kinds,
    :func:`fpjax.observer.make_observer` (``"sanz"`` [5] or ``"finite_time"`` [16])."""
    if kind not in KINDS:
        raise ValueError(f"unknown predictor kind {kind!r}; choose one of {KINDS}")
    uses_obs, corrected = KIND_FACTS[kind]
    # the fresh sum must reach N̂ <= capacity - 2 samples before it restarts
    period = max(int(resync_every or capacity), capacity)
    width = m + 2 * n
    # the row of step k-1 is pushed at step k, so a row's ring index is the step that pushed it
    # (lag N̂ reads step k-1-N̂'s row); the taps use lags N̂+1, N̂ and, corrected, N̂-1
    line = delay_line(capacity, width, block, extra=2 if corrected else 1)
    obs = make_observer(disturbance, n, m, r, dt, gain_rule) if uses_obs else None

    def discretise(model: ModelParams, op: ObserverParams, u_hist, x0) -> PredictorCoeffs:
        A, B = model.A, model.B
        N, f = split_delay(model.h, dt)
        (Phi, Gam), (eN, GN), (_, Gf), (eAh, Gh) = expm_phis(A, (dt, N * dt, f * dt, model.h))
        Bu = B @ u_hist
        co = obs.discretise(op, A, B, model.h, f) if uses_obs else ()
        return PredictorCoeffs(eAh, Phi, Gam, eN @ Gam, eN @ Gf, B, N, f, GN @ Bu,
                               eAh @ x0 + Gh @ Bu, co)

    def init(c: PredictorCoeffs, x0, u_hist) -> PredictorState:
        zeros = jnp.zeros_like(x0)
        if kind == "none":  # no memory at all
            return PredictorState(jnp.zeros((0, width), x0.dtype), zeros, zeros, zeros[:0], x0,
                                  zeros, zeros)
        row = jnp.concatenate([u_hist, c.B @ u_hist, c.P0])
        Z = obs.init(c.obs, x0) if uses_obs else jnp.zeros((0,), x0.dtype)
        return PredictorState(line.init(row), c.S0, zeros, Z, x0, zeros, c.P0)

    def step(c: PredictorCoeffs, s: PredictorState, inputs):
        k, x, u_prev = inputs
        if kind == "none":
            return s, (x, x, jnp.zeros_like(x))
        v_prev = mv(c.B, u_prev) + s.dhat
        buf = line.push(s.buf, k, jnp.concatenate([u_prev, v_prev, s.P_prev]))
        row_N = line.tap_at(buf, k, c.N + 1, 1)  # the row of step k-1-N̂
        v_N = row_N[m:m + n]
        S = mv(c.Gam, v_prev) + mv(c.Phi, s.S) - mv(c.Wend, v_N)
        # Re-sync without a branch: R restarts (empty sum) every `period` steps and adds one
        # sample per step by Horner's rule, Σ_{j=1..k-k0} W_j v_{k-j}; once it spans the N̂
        # samples of the window it *is* the direct sum, and replaces the drifting S.
        phase = jnp.mod(k, period)
        R = jnp.where(phase == 0, jnp.zeros_like(s.R), mv(c.Gam, v_prev) + mv(c.Phi, s.R))
        S = jnp.where(phase == c.N, R, S)
        P = mv(c.eAh, x) + S + mv(c.F, v_N)
        if uses_obs:
            u_a = line.tap_at(buf, k, c.N + 1, 0)[:m]
            Z = obs.step(c.obs, s.Z, (k, s.x_prev, x, u_a, row_N[:m]))
            dhat, _ = obs.estimate(c.obs, Z, x)
        else:
            Z, dhat = s.Z, s.dhat
        if corrected:
            P_N = jnp.where(c.N == 0, P, line.tap_at(buf, k, c.N + 1, 2)[m + n:])
            P_back = (1.0 - c.f) * P_N + c.f * row_N[m + n:]
            X = P + x - P_back
        else:
            X = P
        return PredictorState(buf, S, R, Z, x, dhat, P), (X, P, dhat)

    def start(c: PredictorCoeffs, s: PredictorState, k0) -> PredictorState:
        if kind == "none":
            return s
        return s._replace(buf=line.start(s.buf, k0, c.N + 1))

    return Predictor(kind, discretise, init, step, start if block > 1 else None)


# --------------------------------------------------------------------------------------------
# Time-varying model delay ĥ(t) (an online delay estimate): same kinds, ĥ an input per step.
# --------------------------------------------------------------------------------------------


class TVPredictorCoeffs(NamedTuple):
    A: jnp.ndarray
    B: jnp.ndarray
    Phi: jnp.ndarray  # e^{A dt}
    Gam: jnp.ndarray  # Γ
    GamInv: jnp.ndarray  # e^{-A dt} Γ (W_N = e^{A N dt} e^{-A dt} Γ)
    h0: jnp.ndarray  # ĥ at t = 0
    E0: jnp.ndarray  # e^{A N̂_0 dt}
    N0: jnp.ndarray
    S0: jnp.ndarray
    P0: jnp.ndarray
    obs: ObserverCoeffs | tuple
    obsM: jnp.ndarray | tuple  # the observer's z-system matrix (input split per step)
    obsNu: jnp.ndarray | tuple


class TVPredictorState(NamedTuple):
    buf: jnp.ndarray  # rows [u (m), v (n), P (n)], as in the constant-ĥ predictor
    S: jnp.ndarray  # Σ_{j=1..N̂_{k-1}} W_j v_{k-1-j}
    R: jnp.ndarray
    Z: jnp.ndarray
    x_prev: jnp.ndarray
    dhat: jnp.ndarray
    P_prev: jnp.ndarray
    N: jnp.ndarray  # int32 N̂_{k-1}
    E: jnp.ndarray  # e^{A N̂_{k-1} dt}
    h: jnp.ndarray  # ĥ_{k-1} (after the rate limit)


def _obs_z_matrices(p0, A, B, r: int, rule: str):
    """The disturbance predictor's z-system ``M`` and input matrix ``Nu`` (as in
    :func:`fpjax.observer.disturbance_predictor`), for re-splitting the held input per step."""
    from fpjax.observer import observer_gains

    n = A.shape[0]
    c = observer_gains(p0, r, rule).astype(A.dtype)
    Ms = jnp.zeros((r + 1, r + 1), A.dtype).at[jnp.arange(r), jnp.arange(1, r + 1)].set(1.0)
    Ms = Ms.at[:, 0].add(-c)
    return jnp.kron(Ms, jnp.eye(n, dtype=A.dtype)), -jnp.kron(c[:, None], B)


def predictor_tv(kind: str, n: int, m: int, dt: float, capacity: int, *, r: int = 2,
                 gain_rule: str = "binomial", resync_every: int | None = None) -> Predictor:
    """Factory: the predictors of :func:`predictor` with a time-varying model delay ĥ_k, an
    input of each step: ``step(coeffs, state, (k, x_k, u_{k-1}, ĥ_k))`` returns ``(state, (X,
    P, d̂1(t_k+ĥ), ĥ_used))``.

    ĥ moves at most ``dt`` per step (``ĥ_used = clip(ĥ_k, ĥ_{k-1} - dt, ĥ_{k-1} + dt)`` within
    ``[0, (capacity - 2) dt]``): the window of the exact predictor integral then gains or
    loses at most one sample per step. The whole-step sum follows the sliding recursion with
    its last term(s) added or removed as N̂ moves (``S_k = Γ v_{k-1} + e^{A dt} S_{k-1}``
    minus the ``N̂_{k-1} + 1 - N̂_k`` oldest terms, 0, 1 or 2 of them), the fractional weight
    ``e^{A N̂ dt} Γ(f̂ dt)``, ``e^{A ĥ}`` and the past-prediction interpolation are evaluated
    per step (two small matrix exponentials), so the integral is exact for every ĥ sequence.
    The re-sync of the module doc carries over: the fresh Horner sum replaces ``S`` the first
    time its length reaches N̂ after a restart (one removal term when N̂ fell at that step).
    The disturbance predictor splits the held input of the interval it advances over,
    ``[t_{k-1}, t_k]``, at that interval's ĥ_{k-1}, and its Taylor horizon (ĥ^j / j!) is ĥ_k.
    With a constant ĥ the numbers equal :func:`predictor`'s to round-off (not bit for bit:
    this path exponentiates per step); the constant path stays the one used without an
    estimator.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown predictor kind {kind!r}; choose one of {KINDS}")
    from fpjax.types import expm

    uses_obs, corrected = KIND_FACTS[kind]
    period = max(int(resync_every or capacity), capacity)
    width = m + 2 * n
    line = delay_line(capacity, width)
    obs = disturbance_predictor(n, m, r, dt, gain_rule) if uses_obs else None
    h_top = (capacity - 2) * dt

    def discretise(model: ModelParams, op: ObserverParams, u_hist, x0) -> TVPredictorCoeffs:
        A, B = model.A, model.B
        N, f = split_delay(model.h, dt)
        (Phi, Gam), (Pinv, _), (eN, GN), (eAh, Gh) = expm_phis(A, (dt, -dt, N * dt, model.h))
        Bu = B @ u_hist
        if uses_obs:
            co = obs.discretise(op, A, B, model.h, f)
            M, Nu = _obs_z_matrices(op.p0, A, B, r, gain_rule)
        else:
            co, M, Nu = (), (), ()
        return TVPredictorCoeffs(A, B, Phi, Gam, Pinv @ Gam, model.h, eN, N, GN @ Bu,
                                 eAh @ x0 + Gh @ Bu, co, M, Nu)

    def init(c: TVPredictorCoeffs, x0, u_hist) -> TVPredictorState:
        zeros = jnp.zeros_like(x0)
        if kind == "none":
            return TVPredictorState(jnp.zeros((0, width), x0.dtype), zeros, zeros, zeros[:0],
                                    x0, zeros, zeros, c.N0, c.E0, c.h0)
        row = jnp.concatenate([u_hist, c.B @ u_hist, c.P0])
        Z = obs.init(c.obs, x0) if uses_obs else jnp.zeros((0,), x0.dtype)
        return TVPredictorState(line.init(row), c.S0, zeros, Z, x0, zeros, c.P0, c.N0, c.E0,
                                c.h0)

    def step(c: TVPredictorCoeffs, s: TVPredictorState, inputs):
        k, x, u_prev, h_in = inputs
        h = jnp.clip(jnp.clip(h_in, s.h - dt, s.h + dt), 0.0, h_top)
        if kind == "none":
            return s._replace(h=h), (x, x, jnp.zeros_like(x), h)
        N, f = split_delay(h, dt)
        N = jnp.clip(N, s.N - 1, s.N + 1)  # guards the snap tolerance; never binds otherwise
        E = expm(c.A * (N.astype(h.dtype) * dt))  # e^{A N̂_k dt}
        Ef, Gf = expm_phi(c.A, f * dt)
        v_prev = mv(c.B, u_prev) + s.dhat
        buf = line.push(s.buf, k, jnp.concatenate([u_prev, v_prev, s.P_prev]))
        row_N = line.tap(buf, k, N)  # the row of step k-1-N̂_k
        v_N = row_N[m:m + n]
        # the sum with N̂_{k-1} + 1 terms, then drop the oldest N̂_{k-1} + 1 - N̂_k of them
        T = mv(c.Gam, v_prev) + mv(c.Phi, s.S)
        v_a = line.tap(buf, k, s.N)[m:m + n]  # v_{k-1-N̂_{k-1}}: term W_{N̂_{k-1}+1}
        v_b = line.tap(buf, k, jnp.maximum(s.N - 1, 0))[m:m + n]  # v_{k-N̂_{k-1}}: W_{N̂_{k-1}}
        term_a = mv(s.E @ c.Gam, v_a)
        term_b = mv(s.E @ c.GamInv, v_b)
        dN = N - s.N
        S = T - jnp.where(dN <= 0, term_a, 0.0) - jnp.where(dN < 0, term_b, 0.0)
        phase = jnp.mod(k, period)
        R = jnp.where(phase == 0, jnp.zeros_like(s.R), mv(c.Gam, v_prev) + mv(c.Phi, s.R))
        first = (phase >= N) & ((phase == 0) | (phase - 1 < s.N))
        S = jnp.where(first, R - jnp.where(phase > N, term_b, 0.0), S)
        P = mv(E @ Ef, x) + S + mv(E @ Gf, v_N)
        if uses_obs:
            # the interval [t_{k-1}, t_k] just observed was under the model delay ĥ_{k-1};
            # the Taylor horizon is the current ĥ_k
            N_o, f_o = split_delay(s.h, dt)
            u_a = line.tap(buf, k, N_o + 1)[:m]
            u_b = line.tap(buf, k, N_o)[:m]
            Eb, Gb = expm_phi(c.obsM, (1.0 - f_o) * dt)
            _, Ga = expm_phi(c.obsM, f_o * dt)
            w = jnp.stack([h ** j / math.factorial(j) for j in range(r + 1)]).astype(h.dtype)
            co = c.obs._replace(Gua=Eb @ Ga @ c.obsNu, Gub=Gb @ c.obsNu, w=w)
            Z = obs.step(co, s.Z, (k, s.x_prev, x, u_a, u_b))
            dhat, _ = obs.estimate(co, Z, x)
        else:
            Z, dhat = s.Z, s.dhat
        if corrected:
            P_N = jnp.where(N == 0, P, line.tap(buf, k, jnp.maximum(N - 1, 0))[m + n:])
            P_back = (1.0 - f) * P_N + f * row_N[m + n:]
            X = P + x - P_back
        else:
            X = P
        return (TVPredictorState(buf, S, R, Z, x, dhat, P, N, E, h), (X, P, dhat, h))

    return Predictor(kind, discretise, init, step, None)
