"""The batch layer's compile-ahead path: the Future's program is the one ``.compile()`` gives
(same results, bit for bit), an error while compiling reaches ``result()``, and tracing stays
on the caller's thread (so under its thread-local JAX settings)."""
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax.batch import Batched, compile_ahead


def _many(c):
    x = c["x"]
    return {"y": jnp.cumsum(jnp.sin(x) * c["a"][:, None], axis=1)}


def test_compile_ahead_gives_the_program_compile_gives():
    rng = np.random.default_rng(0)
    batch = {"x": rng.normal(size=(5, 7)), "a": rng.normal(size=5)}
    b = Batched(_many, min_rows=2)
    ahead = b.lower(batch).compile_ahead()
    now = b.lower(batch).compile()
    got, want = ahead.result()(batch), now(batch)
    np.testing.assert_array_equal(got["y"], want["y"])
    np.testing.assert_array_equal(got["y"], b(batch)["y"])
    # a compiled program takes only the shapes it was compiled for
    with pytest.raises(Exception):
        ahead.result()({"x": batch["x"][:, :3], "a": batch["a"]})


def test_compile_ahead_hands_over_the_compile_error_and_traces_here():
    seen = []

    class Lowered:
        def compile(self):
            seen.append(threading.current_thread().name)
            raise RuntimeError("no room")

    fut = compile_ahead(Lowered())
    with pytest.raises(RuntimeError, match="no room"):
        fut.result()
    assert seen and seen[0].startswith("fpjax-compile")  # XLA's part ran in the background

    traced = []

    def f(x):
        traced.append(threading.current_thread() is threading.main_thread())
        return x * 2

    prog = compile_ahead(jax.jit(f).lower(jnp.arange(3.0)))
    np.testing.assert_array_equal(prog.result()(jnp.arange(3.0)), [0.0, 2.0, 4.0])
    assert traced == [True]
