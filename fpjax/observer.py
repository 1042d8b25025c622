"""Disturbance predictors: Sanz et al. [5] (seed §IV-A, "[5, Lemma 6]") and a finite-time one [16].

:func:`disturbance_predictor` is [5]'s linear observer (below); :func:`finite_time_predictor`
is the finite-time alternative the seed names beside it ("or a finite-time disturbance predictor
[16]"), documented in its own docstring. :func:`make_observer` picks one by name
(:data:`DISTURBANCE_METHODS`); both follow the same protocol (``discretise``, ``init``,
``step``, ``estimate``), so the predictors, the closed loop and the UAV take either.

[5]'s observer:

States ξ_0..ξ_r estimate d1 and its r derivatives (each an n-vector, n = state dimension):
``ξ_j' = ξ_{j+1} + c_j (d1 - ξ_0)``, ``ξ_r' = c_r (d1 - ξ_0)`` with the "measured"
``d1 = x' - A x - B u(t-ĥ)``. No derivative of x is taken: with ``z_j = ξ_j - c_j x``,
``z_j' = ξ_{j+1} - c_j ξ_0 - c_j (A x + B u(t-ĥ))``. The prediction is the Taylor step
``d̂1(t+ĥ) = Σ_j ĥ^j/j! ξ_j``.

Discretisation: the z-system is LTI, driven by x(t) and the held u(t-ĥ). Holding x constant over
a step turns ``ξ = z + c x`` into a differentiator with a half-step mismatch (a spurious
``≈ (C_H c)(dt/2) x'`` in d̂1, the README's analysis of the seed setting's inner loop). Here x is a causal first-order hold instead: at
step k, when x_k is measured, the observer advances over ``[t_{k-1}, t_k]`` with x linear
between x_{k-1} and x_k, exactly (one block matrix exponential at discretisation time). The
model delay's fraction splits the held input exactly as in the plant. A constant d1 is then a
fixed point and is recovered exactly (``tests/test_observer.py``).
"""
from __future__ import annotations

import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.types import expm_foh, expm_phis

GAIN_RULES = ("binomial", "factorial")


def mv(M, v):
    """``M @ v`` as a broadcast multiply and a sum over the short axis. Under ``vmap`` a small
    matrix-vector product otherwise becomes a batched ``dot``, which XLA CPU runs as a library
    call of its own (one more pass over the batch per step, fused with nothing)."""
    return jnp.sum(M * v[None, :], axis=-1)


# Levant's (2003) parameter choice for the recursive differentiator, λ_0..λ_5 (λ_0 multiplies
# the sign term), stated there as valid for differentiation orders up to 5.
LEVANT_LAMBDA = (1.1, 1.5, 2.0, 3.0, 5.0, 8.0)
FT_MAX_ORDER = len(LEVANT_LAMBDA) - 2  # r <= 4: the observer differentiates x to order r + 1


class ObserverParams(NamedTuple):
    """Gains of both disturbance predictors (each uses its own; the others ride along as
    leaves, so one Params pytree serves both methods)."""

    p0: jnp.ndarray  # () [5]: observer pole (all r+1 poles at -p0)
    L: jnp.ndarray | float = 10.0  # () [16]: gain scale, the bound on |d1^(r+1)| of the proof
    eps: jnp.ndarray | float = 1e-3  # () [16]: regularisation width of |e|^p sign(e) (state units)
    lam: jnp.ndarray | np.ndarray = np.asarray(LEVANT_LAMBDA)  # (6,) [16]: Levant's λ_0..λ_5


class ObserverCoeffs(NamedTuple):
    E: jnp.ndarray  # (q, q)
    Gx0: jnp.ndarray  # (q, n)
    Gx1: jnp.ndarray  # (q, n)
    Gua: jnp.ndarray  # (q, m) weight of u(t-ĥ) on the first fraction of the interval
    Gub: jnp.ndarray  # (q, m)
    c: jnp.ndarray  # (r+1,)
    w: jnp.ndarray  # (r+1,) Taylor weights ĥ^j / j!


class Observer(NamedTuple):
    r: int
    discretise: Callable
    init: Callable
    step: Callable
    estimate: Callable


def observer_gains(p0, r: int, rule: str = "binomial"):
    """Injection gains from p0: ``binomial`` puts all r+1 poles at -p0
    (``c_j = C(r+1, j+1) p0^(j+1)``; r = 2, p0 = 10 gives [30, 300, 1000]); ``factorial`` is
    the public reproduction's ``c_j = (r+1)!/(j+1)! p0^(j+1)`` (same for r <= 1)."""
    if rule not in GAIN_RULES:
        raise ValueError(f"unknown observer gain rule {rule!r}; use one of {GAIN_RULES}")
    if rule == "binomial":
        coef = [math.comb(r + 1, j + 1) for j in range(r + 1)]
    else:
        coef = [math.factorial(r + 1) // math.factorial(j + 1) for j in range(r + 1)]
    p0 = jnp.asarray(p0)
    return jnp.stack([coef[j] * p0 ** (j + 1) for j in range(r + 1)])


def disturbance_predictor(n: int, m: int, r: int, dt: float, rule: str = "binomial") -> Observer:
    """Factory (structure: dimensions, order r, step, gain rule). Numbers: p0 and the model
    (A, B, ĥ), passed to ``discretise(obs_params, A, B, h_model, f_model)``.

    ``step(coeffs, Z, (k, x_prev, x, u_a, u_b))`` advances over ``[t_{k-1}, t_k]`` (identity at
    k = 0); ``estimate(coeffs, Z, x) -> (d̂1(t+ĥ), ξ)``.
    """
    if r < 0:
        raise ValueError(f"observer order r must be >= 0, got {r}")
    q = (r + 1) * n

    def discretise(p: ObserverParams, A, B, h_model, f_model) -> ObserverCoeffs:
        dtype = A.dtype
        c = observer_gains(p.p0, r, rule).astype(dtype)
        eye_n = jnp.eye(n, dtype=dtype)
        Ms = jnp.zeros((r + 1, r + 1), dtype).at[jnp.arange(r), jnp.arange(1, r + 1)].set(1.0)
        Ms = Ms.at[:, 0].add(-c)
        M = jnp.kron(Ms, eye_n)
        c_next = jnp.concatenate([c[1:], jnp.zeros((1,), dtype)])
        Nx = jnp.kron((c_next - c * c[0])[:, None], eye_n) - jnp.kron(c[:, None], A)
        Nu = -jnp.kron(c[:, None], B)
        E, Psi0, Psi1 = expm_foh(M, dt)
        (Eb, Gb), (_, Ga) = expm_phis(M, ((1.0 - f_model) * dt, f_model * dt))
        w = jnp.stack([h_model ** j / math.factorial(j) for j in range(r + 1)]).astype(dtype)
        return ObserverCoeffs(E, Psi0 @ Nx, Psi1 @ Nx, Eb @ Ga @ Nu, Gb @ Nu, c, w)

    def init(co: ObserverCoeffs, x0):
        return -jnp.kron(co.c, x0)  # ξ(0) = 0

    def step(co: ObserverCoeffs, Z, inputs):
        k, x_prev, x, u_a, u_b = inputs
        Zn = (mv(co.E, Z) + mv(co.Gx0, x_prev) + mv(co.Gx1, x - x_prev) + mv(co.Gua, u_a)
              + mv(co.Gub, u_b))
        return jnp.where(k > 0, Zn, Z)

    def estimate(co: ObserverCoeffs, Z, x):
        xi = Z.reshape(r + 1, n) + co.c[:, None] * x[None, :]
        return co.w @ xi, xi

    return Observer(r, discretise, init, step, estimate)


def observer_transfer(omega, r: int, p0: float, h: float, rule: str = "binomial"):
    """``G(jω)``, the transfer from d1 to the prediction d̂1(t+h) of the continuous observer
    (NumPy, for stability maps): ``G = wᵀ (jω I - J + c e_0ᵀ)⁻¹ c``. The inner loop that the
    seed's setting closes is ``1 + (Δb/b) G(s) e^{-sh}`` (the README's analysis of the seed setting's inner loop)."""
    c = np.asarray(observer_gains(p0, r, rule), dtype=float)
    J = np.diag(np.ones(r), 1)
    Mc = J.copy()
    Mc[:, 0] -= c
    w = np.array([h ** j / math.factorial(j) for j in range(r + 1)])
    omega = np.atleast_1d(np.asarray(omega, float))
    out = np.empty(omega.shape, complex)
    for i, om in enumerate(omega):
        out[i] = w @ np.linalg.solve(1j * om * np.eye(r + 1) - Mc, c)
    return out


# --------------------------------------------------------------------------------------------
# The finite-time disturbance predictor ([16], reconstructed: see finite_time_predictor)
# --------------------------------------------------------------------------------------------
DISTURBANCE_METHODS = ("sanz", "finite_time")
_NEWTON_ITERS = 10  # to round-off for L up to 1e6, eps down to 1e-9, dt = 1 ms (tested)


class FTCoeffs(NamedTuple):
    A: jnp.ndarray  # (n, n) model
    B: jnp.ndarray  # (n, m)
    f: jnp.ndarray  # () fraction of the model delay (splits the held input, as the plant does)
    a: jnp.ndarray  # (r+2,) dt^(j+1) k_j: the implicit step's weights
    kdt: jnp.ndarray  # (r+2,) dt k_j
    dtp: jnp.ndarray  # (r+1,) dt^i
    eps: jnp.ndarray  # ()
    w: jnp.ndarray  # (r+1,) Taylor weights (ĥ + dt/2)^j / j!


def levant_gains(lam, L, order: int):
    """Gains ``k_j = λ̃_j L^((j+1)/(n+1))``, j = 0..n (n = ``order``), of the non-recursive
    form ``z_j' = z_{j+1} - k_j |z_0 - f|^((n-j)/(n+1)) sign(z_0 - f)`` that equals Levant's
    recursive differentiator (Levant 2003, eq. (1) there) with parameters λ: substituting the
    recursion gives ``λ̃_0 = λ_n``, ``λ̃_j = λ_{n-j} λ̃_{j-1}^((n-j)/(n-j+1))`` (n = 1:
    1.5 √L, 1.1 L, the super-twisting differentiator; n = 2: 2, 2.12, 1.1)."""
    n = order
    lam = jnp.asarray(lam)
    kt = [lam[n]]
    for j in range(1, n + 1):
        kt.append(lam[n - j] * kt[j - 1] ** ((n - j) / (n - j + 1)))
    return jnp.stack([kt[j] * L ** ((j + 1) / (n + 1)) for j in range(n + 1)])


def reg_power(e, p: float, eps):
    """``|e|^p sign(e)`` regularised as ``e (e² + ε²)^((p-1)/2)``: odd, increasing, smooth,
    slope ``ε^(p-1)`` at 0 (finite for ε > 0), within a factor ``(1 + ε²/e²)^((p-1)/2)`` of
    the exact power for |e| >> ε (p = 0: the sign becomes ``e / sqrt(e² + ε²)``)."""
    return e * jnp.exp(0.5 * (p - 1.0) * jnp.log(e * e + eps * eps))


def _residual(y, c, a, eps, powers):
    return y + sum(a[j] * reg_power(y, pj, eps) for j, pj in enumerate(powers)) - c


def _h_and_slope(y, C, a, eps, powers):
    """``h(y) = y + Σ_j a_j φ_j(y) - C`` and ``h'(y)`` for y >= 0 (one log, one exp per term)."""
    s = y * y + eps * eps
    ls = jnp.log(s)
    val, der = y - C, jnp.ones_like(y)
    for j, pj in enumerate(powers):
        t = jnp.exp(0.5 * (pj - 1.0) * ls)
        val = val + a[j] * y * t
        der = der + a[j] * t * (pj * y * y + eps * eps) / s
    return val, der


def _newton(c, a, eps, powers, iters: int = _NEWTON_ITERS):
    """The root of ``y + Σ_j a_j φ_j(y) = c`` (a_j >= 0, φ_j odd increasing: one root, of the
    sign of c). On |y| the left side h is increasing and concave, which gives a two-sided
    bracket that both ends shrink: Newton from below stays below the root (the tangent lies
    above a concave h), starting at the tangent at 0, ``C / h'(0)``; the chord through the two
    ends stays above it, starting at ``C``. Fixed iteration count (branch-free); the end with
    the smaller residual is returned."""
    C = jnp.abs(c)
    slope0 = 1.0 + sum(a[j] * eps ** (pj - 1.0) for j, pj in enumerate(powers))
    lo, hi = C / slope0, C
    h_lo, d_lo = _h_and_slope(lo, C, a, eps, powers)
    h_hi, _ = _h_and_slope(hi, C, a, eps, powers)
    for _ in range(iters):
        lo_n = lo - h_lo / d_lo
        gap = h_hi - h_lo
        chord = jnp.where(gap > 0, lo - h_lo * (hi - lo) / jnp.where(gap > 0, gap, 1.0), hi)
        hi = jnp.clip(chord, jnp.minimum(lo_n, hi), hi)
        lo = jnp.clip(lo_n, 0.0, hi)
        h_lo, d_lo = _h_and_slope(lo, C, a, eps, powers)
        h_hi, _ = _h_and_slope(hi, C, a, eps, powers)
    y = jnp.where(jnp.abs(h_lo) <= jnp.abs(h_hi), lo, hi)
    return jnp.sign(c) * y


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def implicit_root(c, a, eps, powers):
    """``e`` with ``e + Σ_j a_j φ_j(e) = c`` elementwise (φ_j = :func:`reg_power` with
    exponent ``powers[j]``). Its derivative is the implicit function's,
    ``ė = (ċ - Σ ȧ_j φ_j - Σ a_j ∂_ε φ_j ε̇) / (1 + Σ a_j φ_j'(e))``: finite everywhere
    (the denominator is >= 1), whatever the iteration did."""
    return _newton(c, a, eps, powers)


@implicit_root.defjvp
def _implicit_root_jvp(powers, primals, tangents):
    c, a, eps = primals
    y = _newton(c, a, eps, powers)
    _, r_dot = jax.jvp(lambda c_, a_, e_: _residual(y, c_, a_, e_, powers), primals, tangents)
    _, dy = jax.jvp(lambda y_: _residual(y_, c, a, eps, powers), (y,), (jnp.ones_like(y),))
    return y, -r_dot / dy


def finite_time_predictor(n: int, m: int, r: int, dt: float) -> Observer:
    """The finite-time disturbance predictor of [16] (S.-M. Lee, M. Shin, H. Son, IEEE TIE
    70(8), 2023) as reconstructed here. Factory (structure: dimensions, order r, step); numbers
    (``ObserverParams.L``, ``.eps``, ``.lam`` and the model A, B, ĥ) in ``discretise``.

    **What is [16]'s and what is reconstructed.** The seed names [16]'s predictor as the
    alternative to [5]'s but gives no equations, and [16]'s text was not available. The
    construction below is the standard finite-time disturbance observer on which such
    predictors are built: Levant's arbitrary-order robust exact differentiator (A. Levant,
    "Higher-order sliding modes, differentiation and output-feedback control", Int. J. Control
    76(9/10), 2003, eq. (1) there, recursive form, and its parameter choice λ = 1.1, 1.5, 2, 3,
    5, 8) in observer form on x, then [5]'s Taylor step. The order, the gains, the
    regularisation and the discretisation are choices made here.

    Continuous form (order n = r + 1 in x, non-recursive, :func:`levant_gains`), e = x̂ - x:

        x̂'  = A x + B u(t-ĥ) + ξ_0 - k_0 φ_0(e)
        ξ_j' = ξ_{j+1} - k_{j+1} φ_{j+1}(e)       (j < r),     ξ_r' = -k_{r+1} φ_{r+1}(e)
        φ_j(e) = |e|^((n-j)/(n+1)) sign(e),  k_j = λ̃_j L^((j+1)/(n+1)),
        d̂1(t+ĥ) = Σ_j ĥ^j/j! ξ_j

    The errors ``σ_0 = e``, ``σ_{j+1} = ξ_j - d1^(j)`` obey Levant's error dynamics with the
    perturbation ``-d1^(r+1)``: if ``|d1^(r+1)| <= L`` (and λ is an admissible choice, e.g.
    Levant's), ξ_j = d1^(j) exactly after a finite time, for r <= 4 (the orders λ covers).

    **Regularisation** (needed for finite jvps/gradients; the growth-rate estimation linearises
    the step): φ_j is :func:`reg_power` with width ``eps`` (ObserverParams.eps, in the units of
    x): convergence is finite-time down to |e| ~ eps and exponential (a high-gain linear
    observer of slopes ``k_j eps^(p_j - 1)``) inside it; eps -> 0 recovers the sliding-mode
    observer, and its jvp, ``ε^(p-1)``, grows without bound. eps must be > 0.

    **Discretisation** (the same care as for [5]'s observer: no derivative of x, x a causal
    first-order hold between samples, the held input split at the model delay's fraction):
    over ``[t_{k-1}, t_k]`` the measured disturbance is its step average
    ``m̄_k = (x_k - x_{k-1})/dt - A (x_{k-1} + x_k)/2 - B (f̂ u_a + (1 - f̂) u_b)`` (exact for x
    linear on the step; the plant's true input enters as u_a, u_b), and the observer takes one
    backward (implicit) Euler step in (e, ξ). Given e_k the ξ_j follow by back-substitution, and
    e_k solves ``e + Σ_j dt^(j+1) k_j φ_j(e) = e_{k-1} + dt (Σ_i dt^i ξ_i - m̄_k)``, one
    monotone scalar equation per component (:func:`implicit_root`). Implicit Euler is the
    usual remedy for the chattering of explicitly discretised sliding-mode differentiators; it
    needs no sub-steps, and the step is well posed for any L, eps and dt (one root, by
    monotonicity). A constant d1 (x and u constant) is a fixed point (e = 0, ξ_0 = d1,
    ξ_j = 0) and so is recovered exactly; a ramp of d1 is an exact trajectory for
    r >= 1 with ξ_0 the value at the step's midpoint, which the Taylor step accounts for by
    predicting over ``ĥ + dt/2`` (weights ``(ĥ + dt/2)^j / j!``): no spurious derivative, no
    half-step lag.

    State ``Z = [e, ξ_0, ..., ξ_r]`` (each an n-vector), ``init`` gives zeros (ξ(0) = 0,
    x̂(0) = x(0)). ``step(coeffs, Z, (k, x_prev, x, u_a, u_b))`` (identity at k = 0),
    ``estimate(coeffs, Z, x) -> (d̂1(t+ĥ), ξ)``.
    """
    if r < 0:
        raise ValueError(f"observer order r must be >= 0, got {r}")
    if r > FT_MAX_ORDER:
        raise ValueError(f"the finite-time predictor supports r <= {FT_MAX_ORDER} (Levant's "
                         f"parameters cover differentiation orders up to 5), got r = {r}")
    order = r + 1
    powers = tuple((order - j) / (order + 1) for j in range(order + 1))

    def discretise(p: ObserverParams, A, B, h_model, f_model) -> FTCoeffs:
        dtype = A.dtype
        k = levant_gains(jnp.asarray(p.lam, dtype), jnp.asarray(p.L, dtype), order)
        dtj = jnp.asarray([dt ** (j + 1) for j in range(order + 1)], dtype)
        hh = h_model + 0.5 * dt
        w = jnp.stack([hh ** j / math.factorial(j) for j in range(r + 1)]).astype(dtype)
        return FTCoeffs(A, B, jnp.asarray(f_model, dtype), dtj * k, dt * k,
                        jnp.asarray([dt ** i for i in range(r + 1)], dtype),
                        jnp.asarray(p.eps, dtype), w)

    def init(co: FTCoeffs, x0):
        return jnp.zeros(((r + 2) * n,), x0.dtype)

    def step(co: FTCoeffs, Z, inputs):
        k, x_prev, x, u_a, u_b = inputs
        e, xi = Z[:n], Z[n:].reshape(r + 1, n)
        m_bar = ((x - x_prev) / dt - mv(co.A, 0.5 * (x_prev + x))
                 - mv(co.B, co.f * u_a + (1.0 - co.f) * u_b))
        c = e + dt * (co.dtp @ xi - m_bar)
        e_new = implicit_root(c, co.a, co.eps, powers)
        new = [None] * (r + 1)
        new[r] = xi[r] - co.kdt[order] * reg_power(e_new, powers[order], co.eps)
        for j in range(r - 1, -1, -1):
            new[j] = xi[j] + dt * new[j + 1] - co.kdt[j + 1] * reg_power(e_new, powers[j + 1],
                                                                          co.eps)
        Zn = jnp.concatenate([e_new] + new)
        return jnp.where(k > 0, Zn, Z)

    def estimate(co: FTCoeffs, Z, x):
        xi = Z[n:].reshape(r + 1, n)
        return co.w @ xi, xi

    return Observer(r, discretise, init, step, estimate)


def make_observer(method: str, n: int, m: int, r: int, dt: float,
                  rule: str = "binomial") -> Observer:
    """The disturbance predictor named ``method`` (:data:`DISTURBANCE_METHODS`): ``"sanz"``
    ([5], :func:`disturbance_predictor`, gain ``rule``) or ``"finite_time"`` ([16],
    :func:`finite_time_predictor`)."""
    if method == "sanz":
        return disturbance_predictor(n, m, r, dt, rule)
    if method == "finite_time":
        return finite_time_predictor(n, m, r, dt)
    raise ValueError(f"unknown disturbance predictor {method!r}; choose one of "
                     f"{DISTURBANCE_METHODS}")
