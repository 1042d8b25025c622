"""RK4 nonlinear plant: delay-line exactness, agreement with the exact LTI plant, order 4."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.nonlinear import NLPlantParams, rk4_plant
from fpjax.plant import PlantParams, lti_plant


class LinParams(NamedTuple):
    A: jnp.ndarray
    B: jnp.ndarray


def linear_field(p, x, u):
    return p.A @ x + p.B @ u


def integrator_field(p, x, u):
    return p * u  # p: () gain


def run(plant, p, us, **kw):
    c = plant.discretise(p)
    s = plant.init(p)

    def body(s, ku):
        s, (x, u_seen) = plant.step(c, s, ku)
        return s, (x, u_seen)

    _, (xs, seen) = jax.lax.scan(body, s, (jnp.arange(len(us), dtype=jnp.int32), us))
    return jnp.concatenate([p.x0[None], xs]), seen


def test_delay_line_carries_vector_inputs_exactly():
    """x' = u(t-h) with a 2-vector input: RK4 is exact for a held input, so each step adds
    exactly dt·u_{k-N} (whole-step delay) or dt·(f u_{k-N-1} + (1-f) u_{k-N}) (fractional)."""
    dt, cap = 0.1, 12
    rng = np.random.default_rng(1)
    us = jnp.asarray(rng.normal(size=(25, 2)))
    hist = jnp.array([0.5, -0.25])
    plant = rk4_plant(integrator_field, 2, 2, dt, 1, cap)
    sim = jax.jit(lambda p: run(plant, p, us))
    for h, N, f in ((0.0, 0, 0.0), (0.3, 3, 0.0), (0.45, 4, 0.5)):
        p = NLPlantParams(jnp.asarray(1.0), jnp.asarray(h), jnp.zeros(2), hist)
        xs, seen = sim(p)
        padded = np.concatenate([np.tile(np.asarray(hist), (N + 1, 1)), np.asarray(us)])
        ub = padded[1:1 + len(us)]  # u_{k-N}
        ua = padded[:len(us)]  # u_{k-N-1}
        inc = dt * (f * ua + (1 - f) * ub)
        np.testing.assert_allclose(np.diff(np.asarray(xs), axis=0), inc, rtol=0, atol=1e-15)
        np.testing.assert_array_equal(np.asarray(seen), ua if f > 0 else ub)
    assert sim._cache_size() == 1  # the delay is a leaf: no recompilation


def test_rk4_plant_matches_exact_lti_plant_and_converges_at_fourth_order():
    """Linear vector field with a fractional delay: RK4 against the matrix-exponential plant;
    halving the sub-step cuts the error ~16×."""
    dt, h, cap = 0.2, 0.33, 8
    A = jnp.array([[0.0, 1.0], [-4.0, -0.4]])
    B = jnp.array([[0.0], [1.0]])
    us = jnp.asarray(np.sin(0.7 * np.arange(40))[:, None])
    x0 = jnp.array([1.0, 0.0])
    hist = jnp.array([0.2])
    exact, _ = run(lti_plant(2, 1, dt, cap), PlantParams(A, B, 0 * A, 0 * B, jnp.zeros(2),
                                                         jnp.asarray(h), x0, hist), us)
    errs = []
    for sub in (1, 2, 4):
        xs, _ = run(rk4_plant(linear_field, 2, 1, dt, sub, cap),
                    NLPlantParams(LinParams(A, B), jnp.asarray(h), x0, hist), us)
        errs.append(float(jnp.max(jnp.abs(xs - exact))))
    assert errs[-1] < 1e-5
    for a, b in zip(errs, errs[1:]):
        assert 12.0 < a / b < 20.0, errs


def test_varying_delay_input_and_vmap_over_delays():
    """A per-step delay input reproduces the constant-delay plant; vmap over delays agrees
    with a Python loop."""
    dt, cap = 0.1, 12
    rng = np.random.default_rng(2)
    us = jnp.asarray(rng.normal(size=(20, 1)))
    hist = jnp.array([0.0])
    const = rk4_plant(integrator_field, 1, 1, dt, 1, cap)
    vary = rk4_plant(integrator_field, 1, 1, dt, 1, cap, varying_delay=True)
    p = NLPlantParams(jnp.asarray(2.0), jnp.asarray(0.37), jnp.zeros(1), hist)
    xs_c, _ = run(const, p, us)
    c = vary.discretise(p)

    def body(s, ku):
        k, u = ku
        s, (x, _) = vary.step(c, s, (k, u, jnp.asarray(0.37)))
        return s, x

    _, xs_v = jax.lax.scan(body, vary.init(p), (jnp.arange(20, dtype=jnp.int32), us))
    np.testing.assert_allclose(np.asarray(xs_v), np.asarray(xs_c[1:]), atol=1e-15)
    hs = jnp.array([0.0, 0.25, 0.5, 1.0])
    batched = jax.vmap(lambda h: run(const, p._replace(h=h), us)[0])(hs)
    for i, h in enumerate(hs):
        np.testing.assert_allclose(np.asarray(batched[i]),
                                   np.asarray(run(const, p._replace(h=h), us)[0]), atol=1e-15)
