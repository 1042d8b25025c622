"""The machine's roofline for the closed loop's memory pattern: a minimal JAX loop.

Per scenario and step it does only what every delay-compensated loop must do: push one value
into a ring buffer of the same capacity as the real loop's, tap it at the scenario's own lag
(push first, then tap: no buffer copy), and a scalar update ``x <- a x + b u_{k-N} + 1``.
``vmap`` over scenarios, ``lax.scan`` over steps, one ``jit`` -- the same structure as
:func:`fpjax.simulate.batch_simulator`, with nothing else in the step. A controller's
scenario-steps/s divided by this loop's, at the same batch, is the fraction of the machine's
limit for this access pattern that it reaches.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def roofline_loop(capacity: int, steps: int):
    """``f(lags, a, b) -> x_final``, jitted, batched over the leading axis of its arguments."""

    def one(lag, a, b):
        def body(carry, k):
            buf, x = carry
            buf = lax.dynamic_update_slice(buf, x[None], (jnp.mod(k, capacity),))
            u = buf[jnp.mod(k - lag, capacity)]
            return (buf, a * x + b * u + 1.0), None

        init = (jnp.zeros((capacity,), a.dtype), jnp.zeros((), a.dtype))
        (_, x), _ = lax.scan(body, init, jnp.arange(steps, dtype=jnp.int32))
        return x

    return jax.jit(jax.vmap(one))
