"""The finite-time disturbance predictor ([16], fpjax.observer.finite_time_predictor): exactness,
finite-time convergence, smooth regularisation, no recompilation, gains refused before compiling."""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fpjax
from fpjax.observer import (LEVANT_LAMBDA, ObserverParams, disturbance_predictor,
                            finite_time_predictor, implicit_root, levant_gains, reg_power)
from fpjax.presets import dcmotor_params, scalar_params
from fpjax.reference import steps_reference
from fpjax.batch import simulator as batch_simulator, stack
from fpjax.simulate import simulate
from fpjax.validate import FiniteTimeGainWarning, FpjaxInputError, check_params

DT = 1e-3
B = 800.0


def _plant_samples(d1, T, dt=DT, b=B):
    """x' = b u(t) + d1(t) with A = 0 and u held over each step: x is exact at the samples
    (d1 polynomial, integrated in closed form) and linear on each step when d1 is constant."""
    K = int(round(T / dt))
    t = np.arange(K + 1) * dt
    u = 0.1 * np.sin(3.0 * t)  # the plant's true input, held on [t_k, t_{k+1})
    D = d1(t, integral=True)
    x = np.concatenate([[0.0], np.cumsum(b * u[:-1] * dt)]) + D - D[0]
    return t, x, u


def _run_observer(obs, op, t, x, u, h_model=0.0):
    A, Bm = jnp.zeros((1, 1)), jnp.full((1, 1), B)
    co = obs.discretise(op, A, Bm, jnp.asarray(h_model), jnp.asarray(0.0))
    Z0 = obs.init(co, jnp.asarray(x[:1]))
    xp = np.concatenate([x[:1], x[:-1]])
    up = np.concatenate([u[:1], u[:-1]])  # the input in force over [t_{k-1}, t_k]

    def body(Z, inp):
        k, a, b, uk = inp
        Z = obs.step(co, Z, (k, a[None], b[None], uk[None], uk[None]))
        dh, xi = obs.estimate(co, Z, b[None])
        return Z, (dh[0], xi[:, 0])

    _, (dh, xi) = jax.jit(lambda Z: jax.lax.scan(body, Z, (
        jnp.arange(len(t)), jnp.asarray(xp), jnp.asarray(x), jnp.asarray(up))))(Z0)
    return np.asarray(dh), np.asarray(xi)


def _ft(L=10.0, eps=1e-3, lam=LEVANT_LAMBDA):
    return ObserverParams(jnp.asarray(10.0), jnp.asarray(L), jnp.asarray(eps), jnp.asarray(lam))


def _settle(t, err, tol):
    """The time after which |err| stays below tol."""
    bad = np.nonzero(np.abs(err) >= tol)[0]
    return t[min(bad[-1] + 1, len(t) - 1)] if len(bad) else t[0]


def const(t, integral=False):
    return 5.0 * t if integral else 5.0 + 0 * t


def ramp(t, integral=False):
    return 5.0 * t + t * t if integral else 5.0 + 2.0 * t


def test_levant_gains_match_the_recursive_form():
    k = np.asarray(levant_gains(jnp.asarray(LEVANT_LAMBDA), 4.0, 1))
    np.testing.assert_allclose(k, [1.5 * 2.0, 1.1 * 4.0])  # super-twisting: 1.5 √L, 1.1 L
    k = np.asarray(levant_gains(jnp.asarray(LEVANT_LAMBDA), 1.0, 2))
    np.testing.assert_allclose(k, [2.0, 1.5 * 2.0 ** 0.5, 1.1])
    # the recursive form's v_1 equals the non-recursive term for any error (n = 3)
    n, L, lam = 3, 7.0, np.asarray(LEVANT_LAMBDA)
    k = np.asarray(levant_gains(jnp.asarray(lam), L, n))
    for e in (-2.0, 0.3, 5.0):
        pw = lambda v, p: abs(v) ** p * np.sign(v)  # noqa: E731
        s0 = lam[n] * L ** (1 / 4) * pw(e, 3 / 4)  # z_1 - v_0
        s1 = lam[n - 1] * L ** (1 / 3) * pw(s0, 2 / 3)  # z_2 - v_1
        s2 = lam[n - 2] * L ** (1 / 2) * pw(s1, 1 / 2)
        np.testing.assert_allclose([s0, s1, s2], [k[j] * pw(e, (n - j) / (n + 1))
                                                  for j in range(3)], rtol=1e-12)


@pytest.mark.parametrize("r", [0, 1, 2])
def test_constant_d1_recovered_exactly(r):
    t, x, u = _plant_samples(const, 8.0)
    dh, xi = _run_observer(finite_time_predictor(1, 1, r, DT), _ft(L=10.0, eps=1e-7), t, x, u,
                            0.7)
    tail = t > 6.0
    # exact up to the round-off of (x_k - x_{k-1})/dt (~1e-11 here), which the sliding-mode
    # gains (k_j eps^(p_j - 1), large for a small eps) amplify somewhat
    np.testing.assert_allclose(xi[tail, 0], 5.0, rtol=0, atol=1e-8)
    np.testing.assert_allclose(dh[tail], 5.0, rtol=0, atol=1e-8)
    if r:
        assert np.max(np.abs(xi[tail, 1:])) < 1e-6  # no spurious derivative


def test_ramp_recovered_and_predicted_exactly_in_finite_time():
    t, x, u = _plant_samples(ramp, 8.0)
    h = 0.7
    dh, xi = _run_observer(finite_time_predictor(1, 1, 2, DT), _ft(L=10.0, eps=1e-7), t, x, u, h)
    tail = t > 6.0
    # ξ_0 is the step's midpoint value; the prediction d̂1(t + ĥ) is exact
    np.testing.assert_allclose(xi[tail, 0], ramp(t[tail] - DT / 2), rtol=0, atol=1e-8)
    np.testing.assert_allclose(xi[tail, 1], 2.0, rtol=0, atol=1e-7)
    np.testing.assert_allclose(dh[tail], ramp(t[tail] + h), rtol=0, atol=1e-7)
    # finite-time convergence: once the error is small it vanishes at once (the sliding
    # modes), where a linear observer needs ln(1e6)/p0 more seconds to go from 1e-3 to 1e-9
    err = xi[:, 0] - ramp(t - DT / 2)
    t3, t9 = _settle(t, err, 1e-3), _settle(t, err, 1e-9)
    assert 0.5 < t3 < 5.0
    assert t9 - t3 < 0.25 * t3, (t3, t9)
    # [5]'s linear observer with a pole placed so that it reaches 1e-3 at a similar time
    dh_s, xi_s = _run_observer(disturbance_predictor(1, 1, 2, DT), ObserverParams(
        jnp.asarray(4.0)), t, x, u, h)
    err_s = xi_s[:, 0] - ramp(t)
    s3, s9 = _settle(t, err_s, 1e-3), _settle(t, err_s, 1e-9)
    assert s9 - s3 > 0.5 * s3 and s9 - s3 > 3 * (t9 - t3), (s3, s9, t3, t9)


def test_larger_gain_converges_faster():
    t, x, u = _plant_samples(ramp, 8.0)
    times = []
    for L in (1.0, 10.0, 100.0):
        _, xi = _run_observer(finite_time_predictor(1, 1, 1, DT), _ft(L=L, eps=1e-7), t, x, u)
        times.append(_settle(t, xi[:, 0] - ramp(t - DT / 2), 1e-6))
    assert times[0] > times[1] > times[2]


def test_regularised_power_and_implicit_root():
    e = jnp.asarray([-3.0, -1e-2, 0.0, 1e-9, 0.5, 40.0])
    for p in (0.0, 0.25, 0.5, 2 / 3):
        for eps in (1e-3, 1e-8):
            v = np.asarray(reg_power(e, p, eps))
            big = np.abs(np.asarray(e)) > 1e3 * eps
            exact = np.abs(np.asarray(e)) ** p * np.sign(np.asarray(e))
            np.testing.assert_allclose(v[big], exact[big], rtol=1e-5)
            slope = jax.grad(lambda z: reg_power(z, p, eps))(0.0)
            np.testing.assert_allclose(float(slope), eps ** (p - 1), rtol=1e-12)
    powers = (0.75, 0.5, 0.25, 0.0)
    a = jnp.asarray([1e-3, 1e-5, 1e-8, 1e-10]) * jnp.asarray([3.0, 5.0, 4.0, 11.0])
    c = jnp.asarray([-2.0, -1e-7, 0.0, 3e-6, 0.4, 50.0])
    y = implicit_root(c, a, 1e-6, powers)
    res = y + sum(a[j] * reg_power(y, p, 1e-6) for j, p in enumerate(powers)) - c
    assert np.max(np.abs(np.asarray(res)) / (1e-300 + np.abs(np.asarray(c)))) < 1e-12
    assert float(y[2]) == 0.0
    # to round-off over extreme gains and widths (the two-sided iteration's fixed count)
    cc = jnp.asarray(np.concatenate([-np.logspace(-14, 4, 19), np.logspace(-14, 4, 19)]))
    for order in (1, 3, 5):
        pw = tuple((order - j) / (order + 1) for j in range(order + 1))
        for L in (1e-2, 1e2, 1e6):
            k = levant_gains(jnp.asarray(LEVANT_LAMBDA), L, order)
            aa = jnp.asarray([DT ** (j + 1) for j in range(order + 1)]) * k
            for ep in (1e-9, 1e-3, 1.0):
                yy = implicit_root(cc, aa, ep, pw)
                rr = yy + sum(aa[j] * reg_power(yy, q, ep) for j, q in enumerate(pw)) - cc
                assert float(jnp.max(jnp.abs(rr) / jnp.abs(cc))) < 1e-12, (order, L, ep)
    # its jvp is the implicit function's and agrees with a central difference
    for i in range(len(c)):
        dc = jnp.zeros_like(c).at[i].set(1.0)
        _, ty = jax.jvp(lambda c_: implicit_root(c_, a, 1e-6, powers), (c,), (dc,))
        hstep = 1e-6 * max(1e-3, abs(float(c[i])))
        fd = (implicit_root(c + hstep * dc, a, 1e-6, powers)
              - implicit_root(c - hstep * dc, a, 1e-6, powers)) / (2 * hstep)
        np.testing.assert_allclose(float(ty[i]), float(fd[i]), rtol=1e-4)


@pytest.mark.parametrize("eps", [1e-3, 1e-12])
def test_loop_step_jvp_is_finite_everywhere(eps):
    sys = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-2, capacity=60, r=2,
                            disturbance="finite_time")
    p = scalar_params(a=-1 / 1.1, b=894 / 1.1, da=0.1, db=30.0, d=5.0, h=0.5, p0=2.0, ft_eps=eps,
                      reference=steps_reference((700.0,), ()))
    # compiled, not op by op; disc an argument, so both eps share one program
    disc = jax.jit(sys.discretise)(p)
    s = jax.jit(sys.init)(disc)
    step = jax.jit(lambda d, s, k: sys.step(d, s, (k, k.astype(jnp.float64) * 1e-2)))
    for k in range(3):  # at k >= 1 the observer error sits at e = 0 exactly (no motion yet)
        s, _ = step(disc, s, jnp.int32(k))
        tang = jax.tree_util.tree_map(lambda a: jnp.ones_like(a), s)
        _, (ts, tout) = jax.jvp(lambda s_: step(disc, s_, jnp.int32(k + 1)), (s,), (tang,))
        leaves = jax.tree_util.tree_leaves((ts, tout))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in leaves
                   if np.asarray(v).dtype.kind == "f")
    # the gradient of a whole run with respect to the gains is finite as well
    def cost(L, e_):
        q = p._replace(observer=p.observer._replace(L=L, eps=e_))
        return simulate(sys, q, 3.0, stability=False).metrics.ise[0]
    g = jax.jit(jax.grad(cost, argnums=(0, 1)))(jnp.asarray(10.0), jnp.asarray(eps))
    assert all(np.isfinite(float(v)) for v in g)


def test_closed_loop_recovers_d1_at_steady_state():
    sys = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-2, capacity=60, r=2,
                            disturbance="finite_time")
    run = jax.jit(lambda p: simulate(sys, p, 40.0, record_every=10).trace)
    for da, db in ((0.0, 0.0), (0.1, 30.0)):
        p = scalar_params(a=-1 / 1.1, b=894 / 1.1, da=da, db=db, d=5.0, h=0.5, ft_L=1.0,
                          reference=steps_reference((700.0,), ()))
        tr = run(p)
        np.testing.assert_allclose(np.asarray(tr.dhat)[-1], np.asarray(tr.d1)[-1], rtol=1e-9)
        assert abs(float(np.asarray(tr.x)[-1, 0]) - 700.0) < 1e-6


def test_no_recompilation_across_gains_and_default_is_sanz():
    sys = fpjax.closed_loop("du", n=1, m=1, dt=1e-2, capacity=120, r=1,
                            disturbance="finite_time")
    fn = batch_simulator(sys, 5.0, stability=False)
    lam2 = (1.2, 1.6, 2.5, 3.0, 5.0, 8.0)
    m1, _, _ = fn(stack([dcmotor_params(ft_L=1.0), dcmotor_params(ft_L=30.0, ft_eps=1e-5)]))
    m2, _, _ = fn(stack([dcmotor_params(ft_L=3.0, ft_lam=lam2), dcmotor_params(ft_eps=0.1)]))
    assert fn._cache_size() == 1
    assert len(set(np.round(np.concatenate([np.asarray(m1.iae), np.asarray(m2.iae)]).ravel(), 9).tolist())) == 4
    # the finite-time gains do not touch [5]'s predictor
    sanz = batch_simulator(fpjax.closed_loop("du", n=1, m=1, dt=1e-2, capacity=120, r=1), 5.0,
                           stability=False)
    a, _, _ = sanz(stack([dcmotor_params(p0=1.0, ft_L=1.0), dcmotor_params(p0=1.0, ft_L=50.0)]))
    assert np.asarray(a.iae)[0, 0] == np.asarray(a.iae)[1, 0]


def test_bad_gains_refused_before_compiling():
    sys_kw = dict(dt=1e-3, capacity=1100, disturbance="finite_time", r=2)
    for kw, msg in ((dict(ft_L=0.0), "observer.L"), (dict(ft_eps=0.0), "observer.eps"),
                    (dict(ft_lam=(1.0, 1.5, 2, 3, 5, 8)), "λ_0"),
                    (dict(ft_lam=(1.1, -1.5, 2, 3, 5, 8)), "> 0")):
        with pytest.raises(FpjaxInputError, match=msg):
            check_params(dcmotor_params(**kw), **sys_kw)
    with pytest.raises(FpjaxInputError, match="orders up to 4"):
        check_params(dcmotor_params(), dt=1e-3, capacity=1100, disturbance="finite_time", r=5)
    with pytest.raises(ValueError, match="r <= 4"):
        finite_time_predictor(1, 1, 5, 1e-3)
    with pytest.warns(FiniteTimeGainWarning, match="λ_1"):
        check_params(dcmotor_params(ft_lam=(1.1, 1.2, 2, 3, 5, 8)), **sys_kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_params(dcmotor_params(), **sys_kw)  # Levant's choice: no warning
        # [5]'s predictor ignores the finite-time gains
        check_params(dcmotor_params(ft_L=-1.0), dt=1e-3, capacity=1100)
    with pytest.raises(ValueError, match="unknown disturbance predictor"):
        fpjax.closed_loop("proposed", n=1, m=1, dt=1e-3, capacity=10, disturbance="levant")


def test_knobs_reach_the_params():
    from fpjax.families.scalar import complete, make_batch

    cols = complete({"plant.a": -1.0, "plant.b": 2.0, "plant.h": 0.5, "reference.levels": np.array([1.0]),
                     "controller.ft.L": np.array([2.0, 3.0]), "controller.ft.eps": 1e-4,
                     "controller.ft.lam": np.array([[1.2, 1.5, 2, 3, 5, 8],
                                                    [1.3, 1.5, 2, 3, 5, 8]])})
    p = make_batch(cols)
    np.testing.assert_allclose(np.asarray(p.observer.L), [2.0, 3.0])
    np.testing.assert_allclose(np.asarray(p.observer.eps), [1e-4, 1e-4])
    np.testing.assert_allclose(np.asarray(p.observer.lam)[:, 0], [1.2, 1.3])


def test_uav_per_axis_finite_time_predictors_recover_the_constant_disturbances():
    from fpjax.families import uav as uav_family
    from fpjax.loops import uav as uav_model

    sys = uav_model.uav_loop("proposed", dt=0.01, capacity=202, r=2, disturbance="finite_time")
    # without drag the lumped per-axis disturbances are the constant external accelerations
    # (up to the small gyroscopic terms and the thrust direction's mean over a step)
    p = uav_family.make_params(uav_family.complete({"controller.ft.L": 10.0, "plant.drag": 0.0}))
    tr = jax.jit(lambda p: simulate(sys, p, 40.0, record_every=100).trace)(p)
    d = np.asarray(p.plant.f.d)  # position then attitude axes
    np.testing.assert_allclose(np.asarray(tr.dhat)[-1], d, atol=1e-3)
    assert not bool(np.any(np.isnan(np.asarray(tr.x))))
    uav_family.check_uav_params(p, dt=0.01, capacity=202, disturbance="finite_time")
    with pytest.raises(FpjaxInputError, match="controller.ft.eps"):
        uav_family.check_uav_params(uav_family.make_params(uav_family.complete({"controller.ft.eps": 0.0})), dt=0.01,
                             capacity=202, disturbance="finite_time")


def _compose(name, overrides=(), sweeps=False):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from fpjax.cli.paths import config_dir, sweeps_dir

    GlobalHydra.instance().clear()
    extra = [f"hydra.searchpath=[file://{config_dir()}]"] if sweeps else []
    with initialize_config_dir(config_dir=sweeps_dir() if sweeps else config_dir(),
                               version_base=None):
        return compose(config_name=name, overrides=[*extra, *overrides])


def test_cli_sim_plans_both_predictors_and_refuses_bad_gains():
    from fpjax.cli.sim import plan_runs, prepare

    cfg = _compose("sim", ["experiment=dcmotor_sine_disturbance"])
    runs = plan_runs(cfg)
    got = {(r["label"], str(r["cfg"].controller.disturbance), float(r["cfg"].controller.ft.L))
           for r in runs}
    assert ("proposed [[16] r=2 L=1]", "finite_time", 1.0) in got
    assert ("du [[5] r=2 p0=10]", "sanz", 10.0) in got
    cfg = _compose("sim", ["controller=proposed", "controller.disturbance=finite_time",
                           "controller.ft.L=2.5", "controller.ft.eps=1e-4"])
    _, (run,) = prepare(cfg)
    assert float(run["params"].observer.L) == 2.5 and float(run["params"].observer.eps) == 1e-4
    for over, words in ((["controller.ft.L=0"], "controller.ft.L = 0"),
                        (["controller.ft.eps=-1"], "controller.ft.eps"),
                        (["controller.ft.lam=[0.9,1.5,2,3,5,8]"], "controller.ft.lam"),
                        (["controller.r=5"], "controller.r=5"),
                        (["controller.disturbance=levant"], "controller.disturbance=levant")):
        cfg = _compose("sim", ["controller=proposed", "controller.disturbance=finite_time",
                               *over])
        with pytest.raises(FpjaxInputError, match=words):
            prepare(cfg)


def test_cli_sweep_gains_are_axes():
    from fpjax.cli.sweep import plan

    p = plan(_compose("dp_map_ft", sweeps=True))
    assert p["design"].n == 9 * 13
    np.testing.assert_allclose(np.unique(p["columns"]["controller.ft.L"]), np.logspace(-2, 2, 9))
    p = plan(_compose("dp_map_ft", ["~sweep.axes.controller.ft.L",
                                    "+sweep.axes.controller.ft.lam={1: [values, 1.5, 2.0]}"],
                      sweeps=True))
    assert p["design"].n == 2 * 13
    assert set(np.asarray(p["columns"]["controller.ft.lam"])[:, 1]) == {1.5, 2.0}
    with pytest.raises(FpjaxInputError, match="controller.ft.L"):
        plan(_compose("dp_map_ft", ["sweep.axes.controller.ft.L=[values,0.0,1.0]"], sweeps=True))
