"""Disturbance predictor of Sanz et al. [5] (seed §IV-A, "[5, Lemma 6]"; methods.md §3).

States ξ_0..ξ_r estimate d1 and its r derivatives (each an n-vector, n = state dimension):
``ξ_j' = ξ_{j+1} + c_j (d1 - ξ_0)``, ``ξ_r' = c_r (d1 - ξ_0)`` with the "measured"
``d1 = x' - A x - B u(t-ĥ)``. No derivative of x is taken: with ``z_j = ξ_j - c_j x``,
``z_j' = ξ_{j+1} - c_j ξ_0 - c_j (A x + B u(t-ĥ))``. The prediction is the Taylor step
``d̂1(t+ĥ) = Σ_j ĥ^j/j! ξ_j``.

Discretisation: the z-system is LTI, driven by x(t) and the held u(t-ĥ). Holding x constant over
a step turns ``ξ = z + c x`` into a differentiator with a half-step mismatch (a spurious
``≈ (C_H c)(dt/2) x'`` in d̂1, methods.md §3). Here x is a causal first-order hold instead: at
step k, when x_k is measured, the observer advances over ``[t_{k-1}, t_k]`` with x linear
between x_{k-1} and x_k, exactly (one block matrix exponential at discretisation time). The
model delay's fraction splits the held input exactly as in the plant. A constant d1 is then a
fixed point and is recovered exactly (``tests/test_observer.py``).
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from fpjax.types import expm_foh, expm_phi

GAIN_RULES = ("binomial", "factorial")


def mv(M, v):
    """``M @ v`` as a broadcast multiply and a sum over the short axis. Under ``vmap`` a small
    matrix-vector product otherwise becomes a batched ``dot``, which XLA CPU runs as a library
    call of its own (one more pass over the batch per step, fused with nothing)."""
    return jnp.sum(M * v[None, :], axis=-1)


class ObserverParams(NamedTuple):
    p0: jnp.ndarray  # () observer pole (all r+1 poles at -p0)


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
        Eb, Gb = expm_phi(M, (1.0 - f_model) * dt)
        _, Ga = expm_phi(M, f_model * dt)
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
    seed's setting closes is ``1 + (Δb/b) G(s) e^{-sh}`` (methods.md §3)."""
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
