"""References with analytic derivative and preview: piecewise-constant levels plus a sinusoid.

One family covers both of the paper's references, so the reference *kind* is data too:
``x_r(t) = levels[:, 0] + Σ_i (levels[:, i+1] - levels[:, i]) 1[t >= times[i]]
+ amp sin(omega t + phase)``. Steps (700 → 300 → 500 r/min at 30 s and 60 s) have ``amp = 0``;
the sine ``700 + 100 sin(0.3 t)`` has one level and ``amp = 100``. The derivative of the steps is
taken as 0 (no impulses, methods.md §5). Preview is just evaluation at ``t + ĥ``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class RefParams(NamedTuple):
    """Reference leaves (n = state dimension, L = number of levels)."""

    levels: jnp.ndarray  # (n, L)
    times: jnp.ndarray  # (L - 1,) switching times, increasing
    amp: jnp.ndarray  # (n,)
    omega: jnp.ndarray  # (n,) rad/s
    phase: jnp.ndarray  # (n,) rad


def reference(p: RefParams, t):
    """``(x_r(t), x_r'(t))`` at a scalar time ``t`` (each of shape (n,))."""
    t = jnp.asarray(t, p.amp.dtype)
    jumps = p.levels[:, 1:] - p.levels[:, :-1]  # (n, L-1)
    on = (t >= p.times).astype(p.amp.dtype)  # (L-1,)
    arg = p.omega * t + p.phase
    x = p.levels[:, 0] + jumps @ on + p.amp * jnp.sin(arg)
    dx = p.amp * p.omega * jnp.cos(arg)
    return x, dx


def steps_reference(levels=(700.0, 300.0, 500.0), times=(30.0, 60.0), n: int = 1) -> RefParams:
    """The paper's step reference (one row per state), Fig. 2."""
    lv = jnp.broadcast_to(jnp.asarray(levels, float), (n, len(levels)))
    return RefParams(lv, jnp.asarray(times, float), jnp.zeros(n), jnp.zeros(n), jnp.zeros(n))


def sine_reference(offset=700.0, amp=100.0, omega=0.3, phase=0.0, n: int = 1) -> RefParams:
    """The paper's sinusoidal reference ``700 + 100 sin(0.3 t)``, Fig. 3-4."""
    full = lambda v: jnp.full((n,), float(v))  # noqa: E731
    return RefParams(full(offset).reshape(n, 1), jnp.zeros((0,)), full(amp), full(omega),
                     full(phase))
