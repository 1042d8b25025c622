"""Oracles for the numerical core: closed forms, exactness properties, an independent solver."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import fpjax
from fpjax.delay import delay_line, split_delay
from fpjax.plant import PlantParams, lti_plant
from fpjax.predictor import ModelParams, predictor
from fpjax.observer import ObserverParams
from fpjax.presets import dcmotor_params, scalar_params
from fpjax.reference import steps_reference, sine_reference
from fpjax.batch import simulator as batch_simulator, stack
from fpjax.simulate import simulate

A_UNSTABLE = np.array([[0.0, 1.0], [-9.0, 3.0]])


def run_plant(plant, p, us, ks=None):
    c = plant.discretise(p)
    s = plant.init(p)
    xs = [np.asarray(s.x)]
    step = jax.jit(plant.step)
    for k, u in enumerate(us):
        s, (x, _) = step(c, s, (jnp.int32(k), jnp.asarray(u)))
        xs.append(np.asarray(x))
    return np.array(xs)


def test_split_delay_snaps_whole_steps():
    N, f = split_delay(1.0, 1e-3)
    assert int(N) == 1000 and float(f) == 0.0
    N, f = split_delay(0.35, 0.1)
    assert int(N) == 3 and abs(float(f) - 0.5) < 1e-12


@pytest.mark.parametrize("q", [2, 6, 12])
def test_expm_matches_scipy_for_every_norm(q):
    """fpjax's elementwise Padé-13 expm against SciPy's, batched, from tiny to large norms
    (0 to 9 squarings), on random, stiff (one fast eigenvalue) and nilpotent matrices."""
    from fpjax.types import expm

    rng = np.random.default_rng(q)
    mats = []
    for scale in (0.0, 1e-8, 1e-3, 0.5, 5.0, 60.0, 1e3):
        G = rng.standard_normal((q, q))
        mats.append(scale * G / max(np.abs(G).sum(0).max(), 1e-300))
    stiff = np.diag(-np.logspace(0, 2, q)) + 0.1 * np.triu(rng.standard_normal((q, q)), 1)
    mats += [stiff, np.triu(rng.standard_normal((q, q)), 1)]
    M = np.stack(mats)
    got = np.asarray(jax.jit(jax.vmap(expm))(jnp.asarray(M)))
    theirs = np.asarray(jax.jit(jax.vmap(jax.scipy.linalg.expm))(jnp.asarray(M)))
    for Mi, Gi, Ji in zip(M, got, theirs):
        ref = scipy.linalg.expm(Mi)
        size = max(1.0, np.max(np.abs(ref)))
        err, err_jax = np.max(np.abs(Gi - ref)) / size, np.max(np.abs(Ji - ref)) / size
        # round-off for well-scaled matrices; for large norms (non-normal, conditioning
        # grows) within 1e-13 ||M||_1 and no worse than JAX's own expm by more than 10x
        assert err <= 1e-13 * max(1.0, np.abs(Mi).sum(0).max()), (Mi, err)
        assert err <= 10 * err_jax + 1e-15, (Mi, err, err_jax)
    # beyond 16 squarings: NaN, as JAX's expm; gradients through it are finite
    # (compiled: op by op, every primitive of the algorithm would be compiled on its own)
    assert np.isnan(np.asarray(jax.jit(expm)(jnp.asarray(1e7 * np.eye(q) + 0.0)))).all()
    g = jax.jit(jax.grad(lambda a: jnp.sum(expm(a * jnp.asarray(M[4])))))(1.0)
    assert np.isfinite(float(g))


def test_lti_scalar_step_matches_closed_form_with_fractional_delay():
    a, b, d, U, x0, h, dt = -0.7, 2.0, 0.3, 1.5, 0.4, 0.35, 0.1
    plant = lti_plant(1, 1, dt, capacity=8)
    m11 = lambda v: jnp.array([[v]])  # noqa: E731
    p = PlantParams(m11(a), m11(b), m11(0.0), m11(0.0), jnp.array([d]), jnp.asarray(h),
                    jnp.array([x0]), jnp.array([0.0]))
    xs = run_plant(plant, p, [[U]] * 30)[:, 0]
    t = dt * np.arange(31)
    exact = (np.exp(a * t) * x0 + d * (np.exp(a * t) - 1) / a
             + (t >= h) * b * U * (np.exp(a * np.maximum(t - h, 0)) - 1) / a)
    np.testing.assert_allclose(xs, exact, rtol=1e-13, atol=1e-13)


def test_lti_matrix_plant_matches_independent_ode_solver():
    """2-state unstable plant, fractional delay, ΔA/ΔB: against scipy's RK45 at tight tolerance."""
    dt, h = 0.05, 0.123
    A, B = A_UNSTABLE, np.array([[0.0], [1.0]])
    dA, dB = 0.1 * np.eye(2), np.array([[0.05], [0.2]])
    d = np.array([0.3, -0.1])
    rng = np.random.default_rng(0)
    us = rng.normal(size=(40, 1))
    plant = lti_plant(2, 1, dt, capacity=6)
    p = PlantParams(*(jnp.asarray(v) for v in (A, B, dA, dB, d, h, [0.2, -0.1], [0.0])))
    xs = run_plant(plant, p, us)

    def u_of(t):
        k = math.floor((t - h) / dt + 1e-12)
        return us[k] if 0 <= k < len(us) else np.zeros(1)

    def rhs(t, x):
        return (A + dA) @ x + (B + dB) @ u_of(t) + d

    # integrate piecewise between input switching instants for accuracy
    x = np.array([0.2, -0.1])
    out = [x]
    for k in range(40):
        t0, t1 = k * dt, (k + 1) * dt
        knots = sorted({t0, t1, *(j * dt + h for j in range(-1, 41) if t0 < j * dt + h < t1)})
        for ta, tb in zip(knots[:-1], knots[1:]):
            tm = 0.5 * (ta + tb)
            sol = scipy.integrate.solve_ivp(lambda t, x: (A + dA) @ x + (B + dB) @ u_of(tm) + d,
                                            (ta, tb), x, rtol=1e-12, atol=1e-12)
            x = sol.y[:, -1]
        out.append(x)
    np.testing.assert_allclose(xs, np.array(out), rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("lag", [0, 1, 5, 7])
def test_delay_line_shifts_by_exactly_n(lag):
    line = delay_line(8, 2)
    buf = line.init(jnp.array([-1.0, -2.0]))
    got = []
    for k in range(20):
        buf, (row,) = line.step(buf, (jnp.int32(k), jnp.array([k, 10.0 * k]), (jnp.int32(lag),)))
        got.append(np.asarray(row))
    got = np.array(got)
    for k in range(20):
        want = [k - lag, 10.0 * (k - lag)] if k >= lag else [-1.0, -2.0]
        np.testing.assert_array_equal(got[k], want)


def _motor(**kw):
    base = dict(a=-1 / 1.1, b=894 / 1.1, h=0.5, reference=sine_reference())
    base.update(kw)
    return scalar_params(**base)


def test_standard_prediction_equals_future_state_exact_model():
    dt, T = 1e-2, 6.0
    sys = fpjax.closed_loop("fsa", n=1, m=1, dt=dt, capacity=80)
    p = _motor(h=0.5)
    tr = jax.jit(lambda p: simulate(sys, p, T, record_every=1).trace)(p)
    N = 50
    x, P = np.asarray(tr.x)[:, 0], np.asarray(tr.P)[:, 0]
    np.testing.assert_allclose(P[:-N], x[N:], rtol=1e-12, atol=1e-9)


def test_standard_prediction_exact_with_fractional_model_delay():
    dt, T, h = 1e-2, 4.0, 0.437
    sys = fpjax.closed_loop("fsa", n=1, m=1, dt=dt, capacity=80)
    p = _motor(h=h)
    tr = jax.jit(lambda p: simulate(sys, p, T, record_every=1).trace)(p)
    N, f = 43, 0.7
    a, b = -1 / 1.1, 894 / 1.1
    x, u, P = (np.asarray(v)[:, 0] for v in (tr.x, tr.u, tr.P))
    # x(t_k + h) = e^{a f dt} x_{k+N} + Γ(f dt) b u_{k-1}  (the input seen over that fraction)
    k = np.arange(1, len(x) - N)
    fut = np.exp(a * f * dt) * x[k + N] + (np.exp(a * f * dt) - 1) / a * b * u[k - 1]
    np.testing.assert_allclose(P[k], fut, rtol=1e-11, atol=1e-8)


def test_lechappe_prediction_equals_future_state_under_constant_disturbance():
    dt, T = 1e-2, 6.0
    sys = fpjax.closed_loop("lechappe", n=1, m=1, dt=dt, capacity=80)
    p = _motor(h=0.5, d=5.0)
    tr = jax.jit(lambda p: simulate(sys, p, T, record_every=1).trace)(p)
    N = 50
    x, X = np.asarray(tr.x)[:, 0], np.asarray(tr.X)[:, 0]
    np.testing.assert_allclose(X[N:-N], x[2 * N:], rtol=1e-12, atol=1e-9)
    # the standard prediction is biased under the same disturbance
    assert np.max(np.abs(np.asarray(tr.P)[N:-N, 0] - x[2 * N:])) > 1.0


def _direct_sum(A, B, us, dt, N):
    Phi = scipy.linalg.expm(A * dt)
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:] = A, np.eye(n)
    Gam = scipy.linalg.expm(M * dt)[:n, n:]
    W = [np.linalg.matrix_power(Phi, j - 1) @ Gam for j in range(1, N + 1)]
    out = []
    for k in range(len(us)):
        s = np.zeros(n)
        for j in range(1, N + 1):
            if k - j >= 0:
                s += W[j - 1] @ (B @ us[k - j])
        out.append(s)
    return np.array(out)


@pytest.mark.parametrize("resync,ok", [(None, True), (10 ** 9, False)])
def test_predictor_integral_exact_on_unstable_plant(resync, ok):
    """A = [[0,1],[-9,3]], h = 0.5 over 30 s: the O(1) recursion with periodic re-sync stays at
    round-off against the direct sum; without re-sync the hidden pole makes it drift."""
    dt, h, K = 0.01, 0.5, 60
    A, B = A_UNSTABLE, np.array([[0.0], [1.0]])
    pred = predictor("standard", 2, 1, dt, K, resync_every=resync)
    model = ModelParams(jnp.asarray(A), jnp.asarray(B), jnp.asarray(h))
    x0, uh = jnp.zeros(2), jnp.zeros(1)
    c = pred.discretise(model, ObserverParams(jnp.asarray(1.0)), uh, x0)
    s = pred.init(c, x0, uh)
    rng = np.random.default_rng(1)
    us = rng.normal(size=(3000, 1))

    def body(s, ku):
        k, u_prev = ku
        s, (X, P, _) = pred.step(c, s, (k, x0, u_prev))
        return s, P

    u_prev = np.concatenate([np.zeros((1, 1)), us[:-1]])
    _, P = jax.jit(lambda s: jax.lax.scan(body, s, (jnp.arange(3000), jnp.asarray(u_prev))))(s)
    ref = _direct_sum(A, B, us, dt, 50)
    err = np.max(np.abs(np.asarray(P) - ref)) / np.max(np.abs(ref))
    if ok:
        assert err < 1e-11
    else:
        assert err > 1e-6  # the naive sliding recursion is not exact on unstable A


def test_disturbance_predictor_recovers_constant_d1_exactly():
    dt, T = 1e-2, 40.0
    sys = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=60, r=2)
    p = _motor(h=0.5, d=5.0, reference=steps_reference((700.0,), ()), p0=2.0)
    run = jax.jit(lambda p: simulate(sys, p, T, record_every=10).trace)
    tr = run(p)
    dhat = np.asarray(tr.dhat)[:, 0]
    assert abs(dhat[-1] - 5.0) < 1e-9
    # and with parametric uncertainty d1 = Δa x + Δb u + d is still recovered at steady state
    p = _motor(h=0.5, d=5.0, da=0.1, db=30.0, reference=steps_reference((700.0,), ()), p0=2.0)
    tr = run(p)
    np.testing.assert_allclose(np.asarray(tr.dhat)[-1], np.asarray(tr.d1)[-1], rtol=1e-9)


def test_vmap_equals_python_loop_and_compiles_once():
    dt, T = 1e-2, 5.0
    sys = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=200, r=1)
    scen = [_motor(h=0.3, kp=1.5e-3, p0=2.0),
            _motor(h=0.8, h_model=0.7, ki=1e-3, p0=1.0, reference=steps_reference((650.0,), ())),
            _motor(h=1.2, da=0.1, db=80.0, d=3.0, reference=sine_reference(600.0, 50.0, 0.5)),
            _motor(h=0.05, lam=2.0)]
    fn = batch_simulator(sys, T, stability=False)  # (σ: tests/test_spectrum.py)
    met, acc, _ = fn(stack(scen))
    single = jax.jit(lambda p: simulate(sys, p, T, stability=False).metrics)
    for i, p in enumerate(scen):
        m1 = single(p)
        for name in ("rms_e_tail", "rms_e1_tail", "iae", "ise"):
            np.testing.assert_allclose(np.asarray(getattr(met, name))[i],
                                       np.asarray(getattr(m1, name)), rtol=1e-12)
    scen2 = [_motor(h=1.0, kp=1e-3), _motor(h=0.1, p0=5.0), _motor(h=0.4, d=-2.0),
             _motor(h=0.9, reference=sine_reference(100.0, 10.0, 2.0))]
    met2, _, _ = fn(stack(scen2))
    assert fn._cache_size() == 1
    assert not np.allclose(np.asarray(met.iae), np.asarray(met2.iae))


def test_matches_independent_numpy_implementation_for_every_scheme():
    """benchmarks/numpy_baseline.py is written independently from the paper's equations."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_baseline.py"
    spec = importlib.util.spec_from_file_location("numpy_baseline", path)
    nb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(nb)
    dt, T = 1e-2, 12.0
    a, b = -1 / 1.1, 894 / 1.1
    cases = [("pi", "sine"), ("fsa", "steps"), ("lechappe", "sine"), ("du", "steps"),
             ("proposed", "sine")]
    for scheme, ref in cases:
        if True:
            kw = dict(a=a, b=b, da=-0.2 * a, db=0.2 * b, d=5.0, h=0.7, r=1, p0=2.0)
            nref = (lambda t: (np.where(t >= 6.0, 300.0, 700.0), 0.0 * t)) if ref == "steps" \
                else ref
            want = nb.simulate_numpy(scheme, T, dt, reference=nref, **kw)
            sys = fpjax.closed_loop(scheme, n=1, m=1, dt=dt, capacity=100, r=1)
            rp = steps_reference((700.0, 300.0), (6.0,)) if ref == "steps" else sine_reference()
            p = scalar_params(a=a, b=b, da=-0.2 * a, db=0.2 * b, d=5.0, h=0.7, p0=2.0,
                              reference=rp)
            got = jax.jit(lambda p: simulate(sys, p, T, stability=False).metrics)(p)
            for name in ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "ise"):
                np.testing.assert_allclose(np.asarray(getattr(got, name))[0],
                                           np.asarray(want[name])[0], rtol=1e-9,
                                           err_msg=f"{scheme}/{ref}/{name}")


def test_paper_lechappe_sine_numbers_and_prop1():
    """the README's Table II study: [4] on the sine, Table II, dt = 1 ms, T = 100 s: e ≈ 17.2, e1 ≈ 11.5."""
    sys = fpjax.closed_loop("lechappe", n=1, m=1, dt=1e-3, capacity=1100)
    m = jax.jit(lambda p: simulate(sys, p, 100.0, stability=False).metrics)(dcmotor_params())
    assert abs(float(m.rms_e_tail[0]) - 17.17) < 0.05
    assert abs(float(m.rms_e1_tail[0]) - 11.48) < 0.05


def test_divergence_is_flagged_frozen_and_isolated():
    dt, T = 1e-2, 15.0
    sys = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=200, r=2)
    bad = dcmotor_params(p0=10.0)  # the seed's literal setting diverges (the README's analysis of the seed setting's inner loop)
    good = dcmotor_params(p0=1.0, db=0.0)
    fn = batch_simulator(sys, T, stability=False)
    met, acc, _ = fn(stack([bad, good]))
    assert bool(met.diverged[0]) and not bool(met.diverged[1])
    assert 2.0 < float(met.t_diverge[0]) < 10.0
    assert np.all(np.isfinite(np.asarray(acc.ise)))
    assert np.isnan(float(met.rms_e_tail[0, 0]))
    alone = jax.jit(lambda p: simulate(sys, p, T, stability=False).metrics)(good)
    # isolated: the diverged neighbour leaks nothing (a batched and an unbatched program may
    # contract multiply-adds differently in XLA, so round-off, not bits)
    np.testing.assert_allclose(np.asarray(met.ise)[1], np.asarray(alone.ise), rtol=1e-13)


def test_float32_runs_in_float32_and_agrees_with_float64():
    dt, T = 1e-2, 10.0
    sys = fpjax.closed_loop("lechappe", n=1, m=1, dt=dt, capacity=150)
    p64 = dcmotor_params()
    p32 = fpjax.cast(p64, jnp.float32)
    f = jax.jit(lambda p: simulate(sys, p, T, record_every=10, stability=False))
    r64, r32 = f(p64), f(p32)
    assert r32.trace.x.dtype == jnp.float32 and r64.trace.x.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(r32.metrics.iae), np.asarray(r64.metrics.iae),
                               rtol=1e-3)


def test_ring_buffer_is_not_copied_each_step():
    """Push first, then tap: the compiled batched loop must not copy a delay buffer."""
    dt, T, K, S = 1e-2, 1.0, 64, 16
    import re

    for scheme in ("lechappe", "proposed"):
        sys = fpjax.closed_loop(scheme, n=1, m=1, dt=dt, capacity=K, r=1)
        fn = batch_simulator(sys, T)
        P = stack([_motor(h=0.3)] * S)
        hlo = fn.lower(P).compile().as_text()
        # any copy whose result has the buffer's (batch, capacity, ...) shape
        copies = [ln for ln in hlo.splitlines()
                  if re.search(rf"\[{S},{K}(,\d+)?\]\{{[^}}]*\}} copy\(", ln)]
        assert not copies, "\n".join(copies[:5])


def test_varying_delay_path_reduces_to_constant_and_is_reproducible():
    """With zero variation the per-step (Taylor φ-function) split equals the expm split; with
    jitter the realised delay sequence depends only on the scenario's seed."""
    dt, T = 1e-2, 4.0
    const = fpjax.closed_loop("lechappe", n=1, m=1, dt=dt, capacity=120)
    vary = fpjax.closed_loop("lechappe", n=1, m=1, dt=dt, capacity=120, varying_delay=True)
    p0 = _motor(h=0.437)
    pv = _motor(h=0.437, delay_profile=(0.0, 5.0, 0.0, 0.0, (0, 7)))
    run_c = jax.jit(lambda p: simulate(const, p, T, record_every=1).trace)
    run_v = jax.jit(lambda p: simulate(vary, p, T, record_every=1).trace)
    np.testing.assert_allclose(np.asarray(run_v(pv).x), np.asarray(run_c(p0).x), rtol=1e-12)
    pj = _motor(h=0.6, delay_profile=(0.1, 2.0, 0.0, 0.05, (0, 3)))
    a, b = run_v(pj), run_v(pj)
    h = np.asarray(a.h)
    np.testing.assert_array_equal(h, np.asarray(b.h))
    assert 0.45 <= h.min() < h.max() <= 0.75 and np.std(np.diff(h)) > 1e-3
    pk = _motor(h=0.6, delay_profile=(0.1, 2.0, 0.0, 0.05, (0, 4)))
    assert not np.array_equal(np.asarray(run_v(pk).h), h)


def _squaring_loops(jaxpr) -> int:
    """How many matrix exponentials a jaxpr evaluates: :func:`fpjax.types.expm`'s squaring
    scan (length 16) counted, nested jaxprs included."""
    from jax.extend.core import jaxprs_in_params
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == "scan" and eqn.params.get("length") == 16
        n += sum(_squaring_loops(j) for j in jaxprs_in_params(eqn.params))
    return n


def _servo(scheme):
    """A two-state servo in the state-space family: the plant's and the predictor's
    exponentials (4 × 4) are padded to the observer's (12 × 12)."""
    from fpjax import families

    fam = families.get("statespace").for_plant([[0.0, 1.0], [0.0, -59.2]], [[0.0], [2121.8]],
                                               [[1.0, 0.0]])
    s = fam.structure({"dt": 1e-3, "h_max": 0.2, "controller.r": 1})
    P = stack([fam.make_params(fam.complete({
        "plant.h": h, "controller.h": 0.06, "controller.lam": 20.0, "plant.dB_rel.1.0": 0.1,
        "reference.levels": [0.0, 1.0], "reference.times": [0.2]})) for h in (0.05, 0.071)])
    return fam.system(scheme, s), P


@pytest.mark.parametrize("scheme,kw", [("du", {}), ("proposed", {}),
                                       ("proposed", {"disturbance": "finite_time"}),
                                       ("proposed", {"estimator": "gradient"}),
                                       ("du", {"servo": True})])
def test_pooled_exponentials_equal_the_separate_ones(scheme, kw):
    """A loop's discretisation with all its exponentials as one batched ``expm``
    (:func:`fpjax.types.pooled_expm`, how :func:`fpjax.simulate.simulate` discretises): one
    exponential in the program instead of one per component, and every coefficient the
    separate calls' to round-off (matrices of different sizes padded to one), under ``vmap``."""
    from fpjax.types import pooled_expm
    kw = dict(kw)  # the parametrize dict is shared: not popped in place
    if kw.pop("servo", False):
        loop, P = _servo(scheme)
    else:
        loop = fpjax.closed_loop(scheme, n=1, m=1, dt=0.01, capacity=160, r=2, **kw)
        est = {} if "estimator" in kw else None
        P = stack([dcmotor_params(h=0.47, h_model=0.55, p0=1.0, estimator=est),
                   dcmotor_params(h=1.23, h_model=1.0, p0=2.0, estimator=est)])
    plain, pooled = loop.discretise, pooled_expm(loop.discretise)
    p = jax.tree_util.tree_map(lambda a: a[0], P)
    assert _squaring_loops(jax.make_jaxpr(plain)(p).jaxpr) >= 2
    assert _squaring_loops(jax.make_jaxpr(pooled)(p).jaxpr) == 1
    want = jax.tree_util.tree_leaves(jax.jit(jax.vmap(plain))(P))
    got = jax.tree_util.tree_leaves(jax.jit(jax.vmap(pooled))(P))
    assert len(got) == len(want)
    for g, w in zip(got, want):
        g, w = np.asarray(g), np.asarray(w)
        if not np.issubdtype(w.dtype, np.floating):
            np.testing.assert_array_equal(g, w)
            continue
        scale = max(1.0, float(np.max(np.abs(w), initial=0.0)))
        np.testing.assert_allclose(g, w, rtol=1e-14, atol=1e-14 * scale)


def test_pooled_exponentials_leave_a_chained_discretisation_as_it_is():
    """Where one exponential's argument depends on another's result, pooling would feed it a
    placeholder: it is found from the jaxpr and the function runs unpooled (same numbers)."""
    from fpjax.types import expm_phi, expm_phis, pooled_expm

    def chained(A):
        (E, G), (E2, _) = expm_phis(A, (0.1, 0.3))
        F, _ = expm_phi(E @ A, 0.2)  # depends on the first result
        return F + E2, G

    def independent(A):
        (E, G), (E2, _) = expm_phis(A, (0.1, 0.3))
        F, _ = expm_phi(2.0 * A, 0.2)
        return E @ F + E2, G

    A = jnp.asarray([[0.0, 1.0], [-2.0, -0.5]])
    assert _squaring_loops(jax.make_jaxpr(pooled_expm(chained))(A).jaxpr) == 2
    assert _squaring_loops(jax.make_jaxpr(pooled_expm(independent))(A).jaxpr) == 1
    for fn in (chained, independent):
        for g, w in zip(jax.jit(pooled_expm(fn))(A), jax.jit(fn)(A)):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    ref = scipy.linalg.expm(scipy.linalg.expm(0.1 * np.asarray(A)) @ np.asarray(A) * 0.2)
    F = np.asarray(jax.jit(pooled_expm(chained))(A)[0]) - scipy.linalg.expm(0.3 * np.asarray(A))
    np.testing.assert_allclose(F, ref, rtol=1e-12, atol=1e-14)
