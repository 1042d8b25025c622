"""Ring-buffer delay line with static capacity and traced integer lags.

The buffer holds ``capacity`` rows of ``width`` values. The write position is derived from the
global step index ``k`` (an input, identical across a batch), not from a per-scenario cursor:
under ``vmap`` the write then stays one ``dynamic_update_slice`` on a shared index, and only the
reads (whose lags differ per scenario) gather. Always push first, then tap: on XLA CPU a read
followed by an unrelated write can be fused into a copy of the whole buffer every step
(``tests/test_delay.py`` checks the compiled HLO).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
from jax import lax


class DelayLine(NamedTuple):
    """A delay line: ``init(fill) -> buf``, ``push(buf, k, row) -> buf``, ``tap(buf, k, lag)``,
    and the protocol form ``step(buf, (k, row, lags)) -> (buf, rows)`` (push, then tap)."""

    capacity: int
    width: int
    init: Callable
    push: Callable
    tap: Callable
    step: Callable


def delay_line(capacity: int, width: int) -> DelayLine:
    """Factory: a ring buffer of ``capacity`` slots of ``width`` values.

    ``tap(buf, k, lag)`` returns the row pushed at step ``k - lag`` (``lag = 0`` is the row just
    pushed at ``k``); lags must satisfy ``0 <= lag < capacity`` (checked before compiling by
    :func:`fpjax.validate.check_params`).
    """
    if capacity < 1 or width < 1:
        raise ValueError(f"delay_line needs capacity >= 1 and width >= 1, got {capacity}, {width}")

    def init(fill):
        fill = jnp.asarray(fill)
        return jnp.broadcast_to(fill.reshape(1, width), (capacity, width)).astype(fill.dtype)

    def push(buf, k, row):
        pos = jnp.mod(k, capacity).astype(jnp.int32)
        return lax.dynamic_update_slice(buf, row.reshape(1, width).astype(buf.dtype),
                                        (pos, jnp.int32(0)))

    def tap(buf, k, lag):
        pos = jnp.mod(k - lag, capacity).astype(jnp.int32)
        return lax.dynamic_slice(buf, (pos, jnp.int32(0)), (1, width))[0]

    def step(buf, inputs):
        k, row, lags = inputs
        buf = push(buf, k, row)
        return buf, tuple(tap(buf, k, lag) for lag in lags)

    return DelayLine(capacity, width, init, push, tap, step)


def split_delay(h, dt):
    """Split a delay into whole steps and a fraction: ``h = (N + f) dt`` with ``0 <= f < 1``.

    Runs in the graph (``h`` may be traced). A value within a few ulps of a whole number of
    steps is snapped to it, so ``1.0 / 1e-3`` gives ``N = 1000, f = 0`` and not ``999, 0.9999…``.
    """
    h = jnp.asarray(h)
    q = h / dt
    tol = 64 * jnp.finfo(q.dtype).eps * jnp.maximum(1.0, jnp.abs(q))
    nearest = jnp.round(q)
    snapped = jnp.abs(q - nearest) <= tol
    n_whole = jnp.where(snapped, nearest, jnp.floor(q))
    frac = jnp.where(snapped, jnp.zeros_like(q), q - n_whole)
    return n_whole.astype(jnp.int32), jnp.clip(frac, 0.0, 1.0)
