"""LTI plant with input delay, advanced exactly: ``x' = (A+ΔA) x + (B+ΔB) u(t-h) + d`` (eq. 1).

The plant owns its input delay line (the channel): every step pushes the new command and taps
the two held commands that the interval ``[t_k, t_k + dt)`` sees through the delay. With
``h = (N + f) dt`` the step splits at ``f dt`` (split-step ZOH, modified z-transform):
``x_{k+1} = Φ x_k + Γ_a u_{k-N-1} + Γ_b u_{k-N} + Γ_d d``, all from matrix exponentials of the
*true* matrices computed in the graph, so ΔA, ΔB and h are ordinary batchable leaves.

With ``varying_delay=True`` the true delay ``h_k`` arrives as a per-step input (the profiles
of :class:`fpjax.loops.lti.DelayProfile`), held over ``[t_k, t_k + dt)``: the step applies the
commands issued at ``t - h_k``, read from the command history (commands may repeat when h grows
faster than time, or be skipped when it drops); ``Γ_b(f_k)`` is then evaluated each step by a
Taylor series of the φ-function, exact to round-off while ``‖A+ΔA‖ dt <= 0.5`` (checked before
compiling).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from fpjax.delay import delay_line, split_delay
from fpjax.types import expm_phis

PHI_TAYLOR_ORDER = 14


class PlantParams(NamedTuple):
    """The plant's truth. Shapes: A (n,n), B (n,m), dA (n,n), dB (n,m), d (n,), h (), x0 (n,),
    u_hist (m,) = the input held before t = 0."""

    A: jnp.ndarray
    B: jnp.ndarray
    dA: jnp.ndarray
    dB: jnp.ndarray
    d: jnp.ndarray
    h: jnp.ndarray
    x0: jnp.ndarray
    u_hist: jnp.ndarray


class PlantCoeffs(NamedTuple):
    At: jnp.ndarray  # true A + ΔA
    Bt: jnp.ndarray  # true B + ΔB
    Phi: jnp.ndarray
    Gam: jnp.ndarray  # ∫_0^dt e^{At τ} dτ
    Ga: jnp.ndarray
    Gb: jnp.ndarray
    N: jnp.ndarray  # int32 whole steps of the (constant) delay
    f: jnp.ndarray  # fraction
    Gd: jnp.ndarray  # Γ d, the constant disturbance's contribution per step


class PlantState(NamedTuple):
    x: jnp.ndarray
    ubuf: jnp.ndarray


class Plant(NamedTuple):
    n: int
    m: int
    discretise: Callable
    init: Callable
    step: Callable
    start: Callable | None = None


def phi1_taylor(A, s, order: int = PHI_TAYLOR_ORDER):
    """``∫_0^s e^{Aτ} dτ = s Σ_i (A s)^i / (i+1)!`` by Horner; accurate while ``‖A s‖ <= 0.5``."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    acc = eye / float(_fact(order + 1))
    for i in range(order - 1, -1, -1):
        acc = eye / float(_fact(i + 1)) + (A * s) @ acc
    return acc * s


def _fact(i):
    out = 1
    for j in range(2, i + 1):
        out *= j
    return out


def lti_plant(n: int, m: int, dt: float, capacity: int, varying_delay: bool = False,
              block: int = 0) -> Plant:
    """Factory (structure only): an n-state, m-input LTI plant with an input delay line of
    ``capacity`` slots at step ``dt``. Numbers live in :class:`PlantParams`.

    ``step(coeffs, state, inputs)`` takes ``inputs = (k, u_k)`` (or ``(k, u_k, h_k)`` with
    ``varying_delay``) and returns ``(state, (x_next, u_delayed))`` where ``u_delayed`` is the
    input the plant saw at ``t_k`` (``u(t_k - h)``).

    ``block = D > 1`` runs the delay line in block mode (:mod:`fpjax.delay`): the delay must
    then be at least ``D`` steps and ``start(coeffs, state, k0)`` opens each block.
    """
    if block > 1 and varying_delay:
        raise ValueError("block mode needs a constant delay: use block=0 with varying_delay")
    line = delay_line(capacity, m, block, extra=1)

    def discretise(p: PlantParams) -> PlantCoeffs:
        At, Bt = p.A + p.dA, p.B + p.dB
        N, f = split_delay(p.h, dt)
        (Phi, Gam), (Eb, Gb_), (_, Ga_) = expm_phis(At, (dt, (1.0 - f) * dt, f * dt))
        Gb = Gb_ @ Bt
        Ga = Eb @ Ga_ @ Bt
        return PlantCoeffs(At, Bt, Phi, Gam, Ga, Gb, N, f, Gam @ p.d)

    def init(p: PlantParams) -> PlantState:
        return PlantState(p.x0, line.init(p.u_hist))

    def step(c: PlantCoeffs, s: PlantState, inputs):
        k, u = inputs[0], inputs[1]
        ubuf = line.push(s.ubuf, k, u)
        if varying_delay:
            N, f = split_delay(inputs[2], dt)
            Gb = phi1_taylor(c.At, (1.0 - f) * dt) @ c.Bt
            Ga = c.Gam @ c.Bt - Gb
        else:
            N, f, Ga, Gb = c.N, c.f, c.Ga, c.Gb
        u_b = line.tap_at(ubuf, k, N + 1, 1)  # u_{k-N}
        u_a = line.tap_at(ubuf, k, N + 1, 0)  # u_{k-N-1}
        x_next = c.Phi @ s.x + Ga @ u_a + Gb @ u_b + c.Gd
        u_seen = jnp.where(f > 0, u_a, u_b)  # the input at exactly t_k - h
        return PlantState(x_next, ubuf), (x_next, u_seen)

    def start(c: PlantCoeffs, s: PlantState, k0) -> PlantState:
        return s._replace(ubuf=line.start(s.ubuf, k0, c.N + 1))  # taps at lags N + 1 and N

    return Plant(n, m, discretise, init, step, start if block > 1 else None)

