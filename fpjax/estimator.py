"""Online estimators of the input delay, feeding the predictors' model delay ĥ(t).

The seed paper notes that the delay "could be measured by time-stamped packets [14] and
estimated by utilizing control inputs u(t) and u(t−h) [4], [15]". The exact update laws of
[4] and [15] were not available to us; what is implemented here is said for each kind, with
the choices we made (and tested, ``tests/test_delay_estimation.py``). Kinds (``kind=``):

- ``"gradient"`` (in the spirit of [4], which estimates h from u(t) and u(t−h); *a standard
  construction, not [4]'s own law*): a parallel model of the nominal plant driven by the
  held input seen through ĥ, exactly discretised like the plant (split-step ZOH at f̂),
  with output injection ``l`` and a disturbance integrator ``lz``::

      x̂⁻_k = e^{A dt} x̂_{k-1} + Γ_a(f̂) u_{k-2-N̂} + Γ_b(f̂) u_{k-1-N̂} + Γ ẑ_{k-1},
      e_k = x_k - x̂⁻_k,   x̂_k = x̂⁻_k + l dt e_k,   ẑ_k = ẑ_{k-1} + lz dt e_k,

  and the exact sensitivity ``s = ∂x̂⁻/∂ĥ`` of that recursion (the held input's jump
  ``u_{k-1-N̂} - u_{k-2-N̂}`` enters at ``t - ĥ``: ``-e^{A(1-f̂)dt} B (u_b - u_a)``, the
  discrete form of ``-B u̇(t - ĥ)``). ĥ takes a normalised gradient step on ``|e_k|²``:
  ``ĥ_k = ĥ_{k-1} + clip(gamma dt eᵀs / (eps + sᵀs), -dt, dt)``, projected on
  ``[h_min, h_max]``. It needs excitation: with u constant, s → 0 and ĥ freezes.
- ``"supertwisting"`` ([15] sends a known external signal along with the control input and
  drives ĥ with the super-twisting algorithm; *its exact equations were not available: the
  standard super-twisting law is used*): the probe is a ramp ``p(t) = t`` (our choice), the
  plant side returns ``p(t - h(t))``, the sliding variable is ``σ = p(t - ĥ) - p(t - h) =
  h - ĥ`` and ``ĥ' = k1 φ1(σ) + z``, ``z' = k2 φ2(σ)`` (explicit Euler at dt), with the
  sign functions regularised so that the step has a finite derivative everywhere:
  ``φ1(σ) = σ (σ² + reg²)^(-1/4)`` (for ``|σ|^(1/2) sign σ``) and ``φ2(σ) = σ / (σ² +
  reg²)^(1/2)`` (for ``sign σ``).
- ``"timestamp"`` ([14], time-stamped packets): the controller learns the delay ``lag``
  seconds late, quantised to the clock tick ``quantum``: ``ĥ_k = quantum · round(h(t_k - lag)
  / quantum)`` (no quantisation when ``quantum = 0``); before ``t = lag`` it holds the
  initial model delay.

- ``"bank"`` (the delay read from the plant's input and response jointly with the plant's
  own uncertain parameters; *a standard construction*: a grid search over the delay with
  least squares for the parameters, i.e. separable least squares on a bank of models, not
  the seed's references' own law): ``candidates`` (structural) models, one per candidate
  delay ``h_j = N_j dt`` on a grid of multiples of dt spanning ``[h_min, h_max]``
  (:func:`bank_steps`), each the exact discretisation of ``x' = A x + B u(t - h_j) + d``
  (any A, B, d: the plant's A+ΔA, B+ΔB and constant disturbance as that discretisation sees
  them)::

      x_k = Θᵀ φ_j,k,   φ_j,k = [x_{k-1}; u_{k-1-N_j}; 1],   Θ = [e^{A dt}; Γ B; Γ d]ᵀ.

  The candidates share one parameter estimate Θ (``n + m + 1`` rows), fitted by least
  squares with forgetting ``lam`` per step on the chosen model's regressor (information
  form ``R = lam R + φφᵀ``, ``r = lam r + φ xᵀ``, solved each step with a regularisation
  ``ridge · diag R`` toward the previous Θ, so that unexcited directions hold), and only in
  steps where (a) the chosen model is the best one up to ``fit_tol`` both in this step's
  error and in the window (the samples between a change of the delay and its detection stay
  out of Θ) and (b) its regressor is excited (below). Every model's a-priori error
  ``e_j = x_k - Θᵀ φ_j,k``, with the floor ``floor · S`` added (S the window's mean
  ``|x_k - x_{k-1}|²``), enters a window of the mean squared error ``W_j = mu W_j + (1 - mu)
  |e_j|²``, started from the first step's mean over all models (the same for every model, so
  that a few samples alone do not decide); it is an arithmetic mean, so the large errors of a
  mis-timed input change decide, not the quiet samples where every model is nearly right.
  The chosen model changes to the best one when that is below ``(1 - hyst)`` times the chosen
  one's, and ĥ is the vertex of the parabola through the chosen model's and its neighbours'
  windowed errors (at most one grid step off the chosen candidate; no refinement at the
  grid's ends). The excitation measure is the determinant of the unit-diagonal normalisation
  of the chosen regressor's information (the product of its eigenvalues, in [0, 1]: 0 when
  the regressor has stayed in a subspace within the memory of ``lam``, e.g. a constant input,
  or before the first command has reached the chosen model); below ``info_min`` ĥ holds and
  Θ is not fitted (:attr:`Estimator.excited`, the metric ``unexcited_tail``). Why (b): a model
  whose input has not moved yet explains the plant's response by its pole and offset alone
  (e^{A dt} above 1, a large offset), and the pair (Θ, ĥ) then locks onto a wrong point; with
  a strong hysteresis a choice moves only on clear evidence (a 5-fold error ratio at the
  default 0.8), so that the weak evidence of a slow sinusoid does not move ĥ along the curve
  below. Assumptions: the delay lies in ``[h_min, h_max]``; the plant's
  parameters are constant or drift slowly against the memory ``1/(1 - lam)`` steps, and the
  delay is piecewise constant, changing at most about once per error window ``1/(1 - mu)``
  steps (a change is detected within a few windows; between grid points the model is
  exact only to first order in the offset, and ĥ may stay one grid step off until the
  evidence beats the hysteresis); the input must excite: a single steady sinusoid
  leaves (Θ, h) undetermined along a curve, so the parameters are learnt from the loop's
  transients (its start, the changes of the delay) and then hold. Cost per step: the
  ``candidates`` dot products of size ``n + m + 1`` (one gather of ``candidates`` rows from the
  input line), two ``(n + m + 1)``-square Cholesky factorisations (unrolled: the fit and the
  excitation measure) and a few reductions over the candidates.
  The parameter estimates are not offered to the schemes' models (the predictors keep the
  nominal A, B).

Every gain is an array leaf of :class:`EstimatorParams` (sweepable, tunable); all kinds share
one params type. The estimate is clipped to ``[h_min, h_max]``. ``timestamp`` and
``supertwisting`` depend on the true delay only (their state is exogenous to the loop,
``exogenous = True``); ``gradient`` and ``bank`` depend on the loop's state and input.
The predictor follows ĥ at most ``dt`` per step (:func:`fpjax.predictor.predictor_tv`).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from fpjax.delay import delay_line, split_delay
from fpjax.observer import mv
from fpjax.types import expm_phi

KINDS = ("none", "gradient", "supertwisting", "timestamp", "bank")
EXOGENOUS = {"gradient": False, "supertwisting": True, "timestamp": True, "bank": False}
# the leaves each kind reads (the others are carried but unused)
USES = {"gradient": ("gamma", "eps", "l", "lz", "h_min", "h_max"),
        "supertwisting": ("k1", "k2", "reg", "h_min", "h_max"),
        "timestamp": ("lag", "quantum", "h_min", "h_max"),
        "bank": ("lam", "mu", "hyst", "floor", "ridge", "info_min", "fit_tol", "h_min",
                 "h_max")}
# kinds whose size is structural (``candidates``: models in the bank), and the smallest size
SIZED = {"bank": 3}
DEFAULT_CANDIDATES = 101


class EstimatorParams(NamedTuple):
    """Gains of every estimator kind (each kind reads its own, :data:`USES`)."""

    gamma: jnp.ndarray  # gradient: adaptation rate [1/s]
    eps: jnp.ndarray  # gradient: normalisation floor of sᵀs
    l: jnp.ndarray  # gradient: output injection [1/s]
    lz: jnp.ndarray  # gradient: disturbance integrator [1/s²]
    k1: jnp.ndarray  # super-twisting: proportional gain [s^½/s]
    k2: jnp.ndarray  # super-twisting: integral gain [1/s]
    reg: jnp.ndarray  # super-twisting: regularisation of sign(·) [s]
    lag: jnp.ndarray  # time stamps: the delay is known this late [s]
    quantum: jnp.ndarray  # time stamps: clock tick [s] (0: exact)
    h_min: jnp.ndarray  # projection of ĥ [s] (bank: the first candidate)
    h_max: jnp.ndarray  # (bank: the last candidate)
    lam: jnp.ndarray  # bank: forgetting factor of each model's least squares, per step, (0, 1]
    mu: jnp.ndarray  # bank: forgetting factor of the prediction-error window, per step, (0, 1]
    hyst: jnp.ndarray  # bank: hysteresis, a candidate must beat the current one by this share
    floor: jnp.ndarray  # bank: error floor, a share of the window's mean |Δx|²
    ridge: jnp.ndarray  # bank: regularisation toward the previous estimate (share of diag R)
    info_min: jnp.ndarray  # bank: excitation threshold on the normalised information, [0, 1)
    fit_tol: jnp.ndarray  # bank: the chosen model is fitted while within this share of the best


DEFAULTS = dict(gamma=5.0, eps=1.0, l=20.0, lz=25.0, k1=3.0, k2=10.0, reg=1e-3, lag=0.05,
                quantum=0.01, h_min=0.0, h_max=2.0, lam=0.9999, mu=0.99, hyst=0.8,
                floor=1e-8, ridge=1e-10, info_min=1e-6, fit_tol=0.9)


class GradState(NamedTuple):
    buf: jnp.ndarray  # past commands (row pushed at k holds u_{k-1})
    xh: jnp.ndarray
    z: jnp.ndarray
    s: jnp.ndarray
    sz: jnp.ndarray
    h: jnp.ndarray


class STAState(NamedTuple):
    h: jnp.ndarray
    z: jnp.ndarray


class StampState(NamedTuple):
    buf: jnp.ndarray  # past true delays (row pushed at k holds h_k)
    h: jnp.ndarray


class BankState(NamedTuple):
    buf: jnp.ndarray  # past commands (row pushed at k holds u_{k-1})
    x_prev: jnp.ndarray  # x_{k-1}
    R: jnp.ndarray  # (p, p) information of the parameters (forgotten at lam)
    r: jnp.ndarray  # (p, n) Σ lam^i φ xᵀ
    theta: jnp.ndarray  # (p, n) parameter estimate [Φ; ΓB; Γd] shared by every model
    W: jnp.ndarray  # (M,) window of the squared a-priori prediction errors (mean, forgotten at mu)
    S: jnp.ndarray  # () windowed mean |x_k - x_{k-1}|² (the error floor's scale)
    j: jnp.ndarray  # () index of the chosen model (carried as a float)
    h: jnp.ndarray  # () the estimate
    info: jnp.ndarray  # () normalised information of the data, in [0, 1]
    Re: jnp.ndarray  # (p, p) information of the chosen model's regressor, every step


class Estimator(NamedTuple):
    """``discretise(ep, model) -> coeffs``; ``init(coeffs, x0, u_hist) -> state``;
    ``step(coeffs, state, (k, x_k, u_{k-1}, h_k)) -> (state, ĥ_k)`` (``h_k``: the true delay
    in force at ``t_k``, read only by the kinds that measure it)."""

    kind: str
    exogenous: bool
    discretise: Callable
    init: Callable
    step: Callable
    excited: Callable | None = None  # excited(state) -> bool: had the estimator excitation


def estimator(kind: str, n: int, m: int, dt: float, capacity: int,
              candidates: int = DEFAULT_CANDIDATES) -> Estimator:
    """Factory (structure only: kind, dimensions, step, buffer capacity, and for ``bank`` the
    number of ``candidates``); numbers live in :class:`EstimatorParams` and the controller's
    model (A, B, initial ĥ)."""
    if kind not in KINDS or kind == "none":
        raise ValueError(f"unknown delay estimator {kind!r}; choose one of {KINDS[1:]}")
    if kind in SIZED and int(candidates) < SIZED[kind]:
        raise ValueError(f"candidates={candidates} (closed_loop's estimator_candidates): the "
                         f"{kind} estimator needs at least {SIZED[kind]} candidate delays (a "
                         "best one and its two neighbours for the refinement); raise it")
    h_top = (capacity - 2) * dt

    def project(ep, h):
        return jnp.clip(h, jnp.maximum(ep.h_min, 0.0), jnp.minimum(ep.h_max, h_top))

    if kind == "gradient":
        line = delay_line(capacity, m)

        def discretise(ep, model):
            Phi, Gam = expm_phi(model.A, dt)
            return (ep, model.A, model.B, Phi, Gam, model.h)

        def init(c, x0, u_hist):
            ep, A, B, Phi, Gam, h0 = c
            z = jnp.zeros_like(x0)
            return GradState(line.init(u_hist), x0, z, z, z, project(ep, h0))

        def step(c, s: GradState, inputs):
            ep, A, B, Phi, Gam, _ = c
            k, x, u_prev, _h = inputs
            buf = line.push(s.buf, k, u_prev)
            N, f = split_delay(s.h, dt)
            u_b = line.tap(buf, k, N)  # u_{k-1-N̂}
            u_a = line.tap(buf, k, N + 1)  # u_{k-2-N̂}
            Eb, Gb = expm_phi(A, (1.0 - f) * dt)
            _, Ga = expm_phi(A, f * dt)
            xm = mv(Phi, s.xh) + mv(Eb @ Ga @ B, u_a) + mv(Gb @ B, u_b) + mv(Gam, s.z)
            sm = mv(Phi, s.s) + mv(Gam, s.sz) - mv(Eb @ B, u_b - u_a)
            e = x - xm
            step_h = ep.gamma * dt * jnp.sum(e * sm) / (ep.eps + jnp.sum(sm * sm))
            h = project(ep, s.h + jnp.clip(step_h, -dt, dt))
            live = k > 0  # no interval has elapsed at k = 0
            new = GradState(buf, xm + ep.l * dt * e, s.z + ep.lz * dt * e,
                            (1.0 - ep.l * dt) * sm, s.sz - ep.lz * dt * sm, h)
            keep = lambda a, b: jnp.where(live, b, a)  # noqa: E731
            out = GradState(buf, *(keep(a, b) for a, b in zip(s[1:], new[1:])))
            return out, out.h

    elif kind == "supertwisting":

        def discretise(ep, model):
            return (ep, model.h)

        def init(c, x0, u_hist):
            ep, h0 = c
            return STAState(project(ep, h0), jnp.zeros_like(h0))

        def step(c, s: STAState, inputs):
            ep, _ = c
            k, x, u_prev, h_true = inputs
            sig = h_true - s.h  # p(t - ĥ) - p(t - h) for the ramp probe p(t) = t
            r2 = ep.reg * ep.reg
            phi1 = sig * (sig * sig + r2) ** -0.25
            phi2 = sig * (sig * sig + r2) ** -0.5
            h = project(ep, s.h + dt * (ep.k1 * phi1 + s.z))
            return STAState(h, s.z + dt * ep.k2 * phi2), h

    elif kind == "bank":
        return _bank(n, m, dt, capacity, int(candidates), project)

    else:  # timestamp
        line = delay_line(capacity, 1)

        def discretise(ep, model):
            return (ep, model.h)

        def init(c, x0, u_hist):
            ep, h0 = c
            return StampState(line.init(jnp.reshape(h0, (1,))), project(ep, h0))

        def step(c, s: StampState, inputs):
            ep, h0 = c
            k, x, u_prev, h_true = inputs
            buf = line.push(s.buf, k, jnp.reshape(h_true, (1,)))
            L = jnp.round(ep.lag / dt).astype(jnp.int32)
            late = jnp.where(k >= L, line.tap(buf, k, L)[0], h0)
            q = ep.quantum
            safe = jnp.where(q > 0, q, 1.0)
            h = project(ep, jnp.where(q > 0, safe * jnp.round(late / safe), late))
            return StampState(buf, h), h

    return Estimator(kind, EXOGENOUS[kind], discretise, init, step)


def estimator_params(dtype=jnp.float64, **values) -> EstimatorParams:
    """EstimatorParams from :data:`DEFAULTS` overridden by ``values``."""
    unknown = set(values) - set(DEFAULTS)
    if unknown:
        raise KeyError(f"unknown estimator gain(s) {sorted(unknown)}; known: {list(DEFAULTS)}")
    vals = {**DEFAULTS, **values}
    return EstimatorParams(**{k: jnp.asarray(vals[k], dtype) for k in EstimatorParams._fields})


def settling_times(t, h, h_hat, times, tol: float = 0.02, hold: float = 0.1):
    """Settling time of ĥ after each switching time (NumPy, from a recorded trajectory): the
    time from ``times[i]`` until ĥ stays within ``tol · h`` of h before the next switch (or
    the end); NaN where it never settles in that window, or settles only for its last
    ``hold`` share (a sample or a few in tolerance at the window's end are no settling)."""
    import numpy as np

    t, h, h_hat = (np.asarray(a, float) for a in (t, h, h_hat))
    edges = list(np.asarray(times, float)) + [np.inf]
    out = []
    for i in range(len(edges) - 1):
        win = (t >= edges[i]) & (t < edges[i + 1])
        if not win.any():
            out.append(float("nan"))
            continue
        tw = t[win]
        step = float(tw[1] - tw[0]) if tw.size > 1 else 0.0
        end = tw[-1] + step  # the window's end (the next switch, or the run's)
        bad = np.abs(h_hat[win] - h[win]) > tol * np.abs(h[win])
        if not bad.any():
            out.append(0.0)
            continue
        last = np.nonzero(bad)[0][-1]
        if last + 1 >= tw.size or end - tw[last + 1] < hold * (end - edges[i]):
            out.append(float("nan"))
        else:
            out.append(float(tw[last + 1] - edges[i]))
    return out


def bank_steps(ep, dt: float, candidates: int):
    """The bank's candidate delays in steps (floats, exact integers): ``N_j = round(N_lo + j
    (N_hi - N_lo) / (candidates - 1))``, ``N_lo = round(h_min/dt)``, ``N_hi = round(h_max/dt)``:
    multiples of dt spanning ``[h_min, h_max]``, uniform where ``candidates - 1`` divides
    ``N_hi - N_lo`` (else neighbours differ by one step; :func:`check_bank` refuses a grid finer
    than dt). Also returns the mean spacing [steps]."""
    lo = jnp.round(ep.h_min / dt)
    hi = jnp.round(ep.h_max / dt)
    S = (hi - lo) / (candidates - 1)
    return jnp.round(lo + S * jnp.arange(candidates, dtype=lo.dtype)), S


def check_bank(ep, candidates: int, dt: float, *, names: dict | None = None,
               where: str = "") -> None:
    """NumPy checks of the bank's grid (before anything compiles): at least 3 candidates and a
    grid step of at least dt (``h_max - h_min >= (candidates - 1) dt``). ``names`` maps
    ``candidates``, ``h_min``, ``h_max`` and ``dt`` to the caller's setting names (library:
    argument names, CLI: config keys)."""
    import numpy as np

    from fpjax.validate import FpjaxInputError

    nm = {"candidates": "candidates", "h_min": "h_min", "h_max": "h_max", "dt": "dt",
          **(names or {})}
    if int(candidates) < SIZED["bank"]:
        raise FpjaxInputError(
            f"{nm['candidates']} = {candidates}{where}: the bank estimator needs at least "
            f"{SIZED['bank']} candidate delays (a best one and its two neighbours); raise "
            f"{nm['candidates']}")
    get = (lambda k: np.asarray(ep[k], float)) if isinstance(ep, dict) else (  # noqa: E731
        lambda k: np.asarray(getattr(ep, k), float))
    span = np.min(get("h_max") - get("h_min"))
    if span < (int(candidates) - 1) * dt - 1e-12:
        raise FpjaxInputError(
            f"the bank's candidate grid [{nm['h_min']}, {nm['h_max']}] spans {span:g} s{where}, "
            f"less than ({nm['candidates']} - 1) x {nm['dt']} = {(int(candidates) - 1) * dt:g} s "
            f"(candidates must be at least one step apart): lower {nm['candidates']} or widen "
            f"[{nm['h_min']}, {nm['h_max']}]")


def _chol_solve(A, B):
    """Solve ``A X = B`` for symmetric positive definite ``A`` (..., p, p), ``B`` (..., p, q) by
    a Cholesky factorisation unrolled over the static size p (no LAPACK call per step; p is
    small). Returns ``(X, pivots)``: the squared diagonal of the factor, whose product is
    det A."""
    p = A.shape[-1]
    L = [[None] * p for _ in range(p)]
    piv = []
    for i in range(p):
        for j in range(i + 1):
            acc = A[..., i, j]
            for q in range(j):
                acc = acc - L[i][q] * L[j][q]
            if i == j:
                piv.append(acc)
                L[i][i] = jnp.sqrt(jnp.maximum(acc, 1e-300))
            else:
                L[i][j] = acc / L[j][j]
    y = [None] * p
    for i in range(p):
        acc = B[..., i, :]
        for q in range(i):
            acc = acc - L[i][q][..., None] * y[q]
        y[i] = acc / L[i][i][..., None]
    x = [None] * p
    for i in reversed(range(p)):
        acc = y[i]
        for q in range(i + 1, p):
            acc = acc - L[q][i][..., None] * x[q]
        x[i] = acc / L[i][i][..., None]
    return jnp.stack(x, axis=-2), jnp.stack(piv, axis=-1)


def _bank(n: int, m: int, dt: float, capacity: int, M: int, project) -> Estimator:
    """The ``bank`` kind (module doc): ``M`` exactly discretised models, one per candidate
    delay on multiples of dt, sharing one least-squares estimate of the plant's parameters,
    identified at the selected delay."""
    import jax

    line = delay_line(capacity, m)
    p = n + m + 1
    eye = jnp.eye(p)

    def discretise(ep, model):
        Phi, Gam = expm_phi(model.A, dt)
        N, S = bank_steps(ep, dt, M)
        N = jnp.clip(N, 0.0, capacity - 3.0)
        theta0 = jnp.concatenate([Phi.T, (Gam @ model.B).T, jnp.zeros((1, n), Phi.dtype)])
        return (ep, N, S, theta0, model.h)

    def init(c, x0, u_hist):
        ep, N, S, theta0, h0 = c
        dtp = x0.dtype
        h = project(ep, h0)
        j = jnp.argmin(jnp.abs(N * dt - h)).astype(dtp)
        return BankState(line.init(u_hist), x0, jnp.zeros((p, p), dtp), jnp.zeros((p, n), dtp),
                         theta0.astype(dtp), jnp.zeros((M,), dtp), jnp.zeros((), dtp), j, h,
                         jnp.zeros((), dtp), jnp.zeros((p, p), dtp))

    def regressor(x_prev, u):
        return jnp.concatenate([x_prev, u, jnp.ones((1,), x_prev.dtype)])

    def step(c, s: BankState, inputs):
        ep, N, S, theta0, _ = c
        k, x, u_prev, _h = inputs
        buf = line.push(s.buf, k, u_prev)
        U = jax.vmap(lambda L: line.tap(buf, k, L))(N.astype(jnp.int32))  # u_{k-1-N_j}
        phi = jax.vmap(lambda u: regressor(s.x_prev, u))(U)  # (M, p)
        e = x[None, :] - phi @ s.theta  # every candidate's a-priori error, shared parameters
        dx = x - s.x_prev
        Sx = ep.mu * s.S + (1.0 - ep.mu) * jnp.sum(dx * dx)
        e2 = jnp.sum(e * e, axis=1) + ep.floor * Sx + 1e-300  # floored squared errors
        # the window's mean squared error (an arithmetic mean: the large errors of a mis-timed
        # transient decide, not the quiet samples where every model is nearly right), started
        # from the first step's mean over the models, the same for all (a prior worth one
        # window: the first few samples alone do not decide)
        W = ep.mu * jnp.where(k <= 1, jnp.mean(e2), s.W) + (1.0 - ep.mu) * e2
        J = jnp.log(W)
        # the choice: smallest windowed error, with hysteresis, only when excited
        cur = s.j.astype(jnp.int32)
        best = jnp.argmin(J)
        excited = s.info >= ep.info_min
        switch = excited & (J[best] < jnp.log1p(-ep.hyst) + J[cur])
        jn = jnp.where(switch, best, cur)
        # refinement: the vertex of the parabola through the chosen model's and its
        # neighbours' windowed errors (relative to the chosen one's)
        jm, jp = jnp.maximum(jn - 1, 0), jnp.minimum(jn + 1, M - 1)
        Jm = jnp.exp(jnp.minimum(J[jm] - J[jn], 60.0))
        Jp = jnp.exp(jnp.minimum(J[jp] - J[jn], 60.0))
        J0 = 1.0
        a, b = N[jn] - N[jm], N[jp] - N[jn]  # the neighbours' distances [steps]
        sa = (J0 - Jm) / jnp.where(a > 0, a, 1.0)  # slopes of the two chords
        sb = (Jp - J0) / jnp.where(b > 0, b, 1.0)
        inner = (jn > 0) & (jn < M - 1) & (sb > sa)
        den = Jm - 2.0 * J0 + Jp
        uni = jnp.where(inner & (den > 0), 0.5 * (Jm - Jp) / jnp.where(den > 0, den, 1.0), 0.0)
        gen = -0.5 * a - sa * 0.5 * (a + b) / jnp.where(inner, sb - sa, 1.0)
        off = jnp.where(a == b, jnp.clip(uni, -1.0, 1.0) * a,
                        jnp.where(inner, jnp.clip(gen, -a, b), 0.0))
        h = jnp.where(excited, project(ep, (N[jn] + off) * dt), s.h)
        # the parameters: least squares with forgetting on the chosen model (exact there),
        # updated only while that model is the best one up to fit_tol, in the window
        # and in this step's error (so that the samples between a change of the delay and its
        # detection stay out)
        ph = phi[jn]
        fit = ((e2[jn] <= (1.0 + ep.fit_tol) * jnp.min(e2))
               & (J[jn] <= jnp.log1p(ep.fit_tol) + J[best]))
        # excitation: the information of the chosen model's regressor over the memory of lam
        # (every step), its determinant normalised by its diagonal, a regressor that has
        # stayed (nearly) zero counting as unexcited (its diagonal floored at 1e-12 of the
        # largest)
        Re = ep.lam * s.Re + ph[:, None] * ph[None, :]
        De = jnp.diagonal(Re)
        _, piv = _chol_solve(Re + (ep.ridge * De + 1e-300)[:, None] * eye, jnp.zeros((p, 1)))
        info = jnp.prod(piv / (De * (1.0 + ep.ridge) + 1e-12 * jnp.max(De) + 1e-300))
        # ... and only with excitation (this step's information included): before the first
        # command has reached the chosen model, or while its regressor stays in a subspace, a
        # fit would explain the plant's response by the pole and the offset alone
        fit = fit & (info >= ep.info_min)
        R = ep.lam * s.R + ph[:, None] * ph[None, :]
        r = ep.lam * s.r + ph[:, None] * x[None, :]
        D = jnp.diagonal(R)
        w = ep.ridge * D + 1e-300
        theta, _ = _chol_solve(R + w[:, None] * eye, r + w[:, None] * s.theta)
        R, r, theta = (jnp.where(fit, a, b) for a, b in ((R, s.R), (r, s.r), (theta, s.theta)))
        live = k > 0  # no interval has elapsed at k = 0
        new = BankState(buf, x, R, r, theta, W, Sx, jn.astype(s.j.dtype), h, info, Re)
        keep = lambda a, b: jnp.where(live, b, a)  # noqa: E731
        out = BankState(buf, *(keep(a, b) for a, b in zip(s[1:], new[1:])))
        return out, out.h

    def excited(c, s: BankState):
        return s.info >= c[0].info_min

    return Estimator("bank", EXOGENOUS["bank"], discretise, init, step, excited)
