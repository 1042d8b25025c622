"""The batch layer's compile-ahead path: the Future's program is the one ``.compile()`` gives
(same results, bit for bit), an error while compiling reaches ``result()``, tracing stays on the
caller's thread (so under its thread-local JAX settings), and an error in the caller drops the
compiles not started."""
import os
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax.batch import Batched, cancel_on_error, compile_ahead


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

    # Batched.lower traces where it is called (here: a thread of the test's own), and only the
    # compile goes to the pool
    traced = []

    def many(c):
        traced.append(threading.current_thread().name)
        return {"y": c["x"] * 2}

    got = {}
    caller = threading.Thread(target=lambda: got.update(
        fut=Batched(many).lower({"x": jnp.arange(3.0)}).compile_ahead()), name="the-caller")
    caller.start()
    caller.join()
    assert traced == ["the-caller"]
    np.testing.assert_array_equal(got["fut"].result()({"x": jnp.arange(3.0)})["y"],
                                  [0.0, 2.0, 4.0])


def test_an_error_cancels_the_compiles_not_started():
    """Leaving a block on an error does not wait for the queued compiles: those not started are
    cancelled (one already running finishes)."""
    class Slow:
        def compile(self):
            time.sleep(0.3)
            return "done"

    futs = []
    with pytest.raises(KeyboardInterrupt):
        with cancel_on_error(futs):
            futs.extend(compile_ahead(Slow()) for _ in range(4 * (os.cpu_count() or 1)))
            raise KeyboardInterrupt
    assert any(f.cancelled() for f in futs)
    assert all(f.cancelled() or f.result() == "done" for f in futs)
