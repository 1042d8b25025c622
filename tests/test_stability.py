"""Growth rate σ, frequency ω and verdict (fpjax.stability) against analytic stability results."""
import jax
import numpy as np
import pytest
from scipy.special import lambertw

import fpjax
from fpjax.presets import DCMOTOR, dcmotor_params
from fpjax.reference import steps_reference
from fpjax.report import pi_delay_margin
from fpjax.batch import simulator as batch_simulator, stack
from fpjax.simulate import simulate
from fpjax.stability import MARGINAL, STABLE, UNSTABLE, min_horizon
from fpjax.validate import FpjaxInputError, check_horizon

A, B = DCMOTOR["a"], DCMOTOR["b"]
A_T, B_T = A * (1 + DCMOTOR["da_rel"]), B * (1 + DCMOTOR["db_rel"])  # the true plant


def _growth(loop, params, T, stability="trajectory"):
    m = batch_simulator(loop, T, stability=stability)(stack(params))[0]
    return (np.asarray(m.growth_rate), np.asarray(m.growth_freq), np.asarray(m.growth_tol),
            np.asarray(m.verdict))


PI_CHUNK = 20  # scenarios per call of the shared pi program


@pytest.fixture(scope="module")
def pi_loop():
    """pi on Table II's plant (delays up to 2.1 s), constant reference, T = 40 s: σ by the
    trajectory from one program (20 scenarios per call), shared by the tests below."""
    loop = fpjax.closed_loop("pi", n=1, m=1, dt=1e-3, capacity=2100)
    fn = batch_simulator(loop, 40.0, stability="trajectory")

    def growth(params):
        out = []
        for i in range(0, len(params), PI_CHUNK):
            m = fn(stack(params[i:i + PI_CHUNK]))[0]
            out.append([np.asarray(getattr(m, f)) for f in ("growth_rate", "growth_freq",
                                                             "growth_tol", "verdict")])
        return tuple(np.concatenate(c) for c in zip(*out))

    return loop, growth


PI_REF = steps_reference((700.0,), ())


def test_sigma_is_the_rightmost_lambert_w_root_of_the_p_loop(pi_loop):
    """pi scheme with ki = 0 on the true plant of Table II, constant reference:
    x' = a x - c x(t - h), c = b kp; rightmost root s0 = a + W0(-c h e^{-a h}) / h."""
    pts = [(kp, h) for h in (0.3, 0.7, 1.0, 1.5, 2.0) for kp in (2e-4, 1e-3, 2e-3, 4e-3)]
    loop, growth = pi_loop
    params = [dcmotor_params(kp=kp, ki=0.0, h=h, reference=PI_REF) for kp, h in pts]
    assert len(params) == PI_CHUNK
    sig, om, tol, ver = growth(params)
    spec = _growth(loop, params, T=40.0, stability="spectrum")
    signs = set()
    for (kp, h), s, w, t, v, s2, w2 in zip(pts, sig, om, tol, ver, spec[0], spec[1]):
        c = B_T * kp
        s0 = A_T + complex(lambertw(-c * h * np.exp(-A_T * h), 0)) / h
        bound = max(0.02 * abs(s0), 0.01)
        assert abs(s - s0.real) <= bound, (kp, h, s, s0)
        assert abs(w - abs(s0.imag)) <= bound, (kp, h, w, s0)
        assert v == (STABLE if s0.real < -t else UNSTABLE if s0.real > t else MARGINAL)
        # the spectrum (the integrator with ki = 0 never reaches x: excluded) to O(dt)
        assert abs(s2 - s0.real) <= bound and abs(w2 - abs(s0.imag)) <= bound, (kp, h, s2, s0)
        signs.add(np.sign(s0.real))
    assert signs == {-1.0, 1.0}  # the points span stable and unstable loops


@pytest.mark.slow
def test_twin_equals_tangent_on_an_lti_loop():
    """The free twin (linear loops) and the jvp tangent (any loop) measure the same σ, ω."""
    loop = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-2, capacity=110, r=1)
    p = dcmotor_params(p0=1.0, h=0.6)
    a = jax.jit(lambda q: simulate(loop, q, 20.0, stability="trajectory").metrics)(p)
    b = jax.jit(lambda q: simulate(loop._replace(linear=False), q, 20.0,
                                   stability="trajectory").metrics)(p)
    np.testing.assert_allclose(float(a.growth_rate), float(b.growth_rate), rtol=1e-6)
    np.testing.assert_allclose(float(a.growth_freq), float(b.growth_freq), rtol=1e-6)
    # the scenario's own metrics are those of a run without the estimate
    c = jax.jit(lambda q: simulate(loop, q, 20.0, stability=False).metrics)(p)
    np.testing.assert_allclose(float(a.rms_e_tail[0]), float(c.rms_e_tail[0]), rtol=1e-12)
    assert np.isnan(float(c.growth_rate)) and int(c.verdict) == 3


DU = dict(n=1, m=1, dt=1e-3, capacity=1600, r=1)


@pytest.fixture(scope="module")
def du_block():
    """du with delay lines in blocks of 64 steps, two delays, T = 40 s, a decimated trace and σ
    by the trajectory: one run shared by the tests below."""
    loop = fpjax.closed_loop("du", block=64, **DU)
    p = stack([dcmotor_params(p0=1.0, h=h) for h in (0.3, 1.0)])
    return loop, p, batch_simulator(loop, 40.0, record_every=512, stability="trajectory")(p)


def _grow(m):
    return tuple(np.asarray(getattr(m, f)) for f in ("growth_rate", "growth_freq", "growth_tol",
                                                     "verdict"))


@pytest.mark.slow
def test_block_mode_measures_the_same_growth_rate(du_block):
    _, p, on = du_block
    # per-step lines, the same analysis window (the recorded runs round its start to 512 steps)
    s0 = _grow(batch_simulator(fpjax.closed_loop("du", **DU), 40.0, record_every=512,
                               stability="trajectory")(p)[0])
    s1 = _grow(on[0])
    assert np.all(np.abs(s1[0] - s0[0]) <= 3 * np.maximum(s0[2], 1e-3)), (s0, s1)


def test_slowly_growing_lechappe_loop_is_unstable_though_not_diverged():
    """[4] with h = 2 s and ĥ = 1 s grows slowly: over 60 s it never crosses the bound."""
    loop = fpjax.closed_loop("lechappe", n=1, m=1, dt=1e-3, capacity=2502)
    for st in ("trajectory", "spectrum"):
        m = jax.jit(lambda q: simulate(loop, q, 60.0, stability=st).metrics)(
            dcmotor_params(h=2.0, h_model=1.0))
        assert not bool(m.diverged)
        assert int(m.verdict) == UNSTABLE and float(m.growth_rate) > float(m.growth_tol) > 0


@pytest.mark.slow
def test_seed_setting_root_and_the_stable_setting():
    """The seed's r = 2, p0 = 10 with Δb/b = 0.2 is unstable near 1.72 ± 15.7j (the root of
    1 + (Δb/b) G(s) e^{-sh}); r = 1, p0 = 1 is stable."""
    seed = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-3, capacity=1100, r=2)
    m = jax.jit(lambda q: simulate(seed, q, 20.0).metrics)(dcmotor_params(p0=10.0))
    assert int(m.verdict) == UNSTABLE
    assert abs(float(m.growth_rate) - 1.72) <= 0.172 and abs(float(m.growth_freq) - 15.7) <= 1.57
    ok = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-3, capacity=1100, r=1)
    m = jax.jit(lambda q: simulate(ok, q, 40.0).metrics)(dcmotor_params(p0=1.0))
    assert int(m.verdict) == STABLE and float(m.growth_rate) < -0.1


def test_sigma_zero_contour_lies_on_the_pi_delay_margin(pi_loop):
    """pi_map: per kp, the first true delay with σ > 0 is within one grid cell of the delay
    margin of the continuous PI loop on the true plant (σ is the free loop's: the reference
    plays no part)."""
    hs = np.linspace(0.05, 2.0, 40)
    kps = np.geomspace(1e-3, 1e-2, 5)
    lam = 1.0
    ki = lam ** 2 / B
    P = [dcmotor_params(kp=kp, ki=ki, h=h, reference=PI_REF) for kp in kps for h in hs]
    sig = pi_loop[1](P)[0].reshape(len(kps), len(hs))
    margin = pi_delay_margin(kps, ki, A_T, B_T)
    cell = hs[1] - hs[0]
    for kp, row, hm in zip(kps, sig, margin):
        first = hs[np.argmax(row > 0)] if (row > 0).any() else np.inf
        assert abs(first - hm) <= 1.5 * cell, (kp, first, hm)


def test_no_recompile_across_values_and_horizon_check():
    loop = fpjax.closed_loop("lechappe", n=1, m=1, dt=1e-2, capacity=200)
    fn = batch_simulator(loop, 12.0)
    for h in (0.5, 1.2):
        fn(stack([dcmotor_params(h=h, kp=1e-3), dcmotor_params(h=h / 2)]))
    assert fn._cache_size() == 1
    assert min_horizon(1.5, 1e-3) == 12.0
    with pytest.raises(FpjaxInputError, match="at least 12 s"):
        check_horizon(10.0, 1.5, dt=1e-3)
    check_horizon(12.0, [0.5, 1.5], dt=1e-3)


@pytest.mark.slow
def test_growth_rate_gradient_matches_finite_differences():
    """d σ / d kp through the whole simulation (remat blocks) equals central differences; the
    tuning term built on it is finite."""
    from fpjax.tune import objective_nums, sigma_term

    loop = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-3, capacity=1100, r=1)

    def sig(kp):
        p = dcmotor_params(p0=1.0, h=0.8, kp=kp)
        return simulate(loop, p, 12.0, checkpoint_every=1000,
                        stability="trajectory").metrics.growth_rate

    nums = objective_nums(sigma_weight=10.0, sigma_margin=1.0)
    # one program: σ and d σ / d kp (reverse mode)
    value_and_grad = jax.jit(jax.value_and_grad(sig))
    kp, e = 1.342e-3, 1e-6
    s, g = value_and_grad(kp)
    fd = (value_and_grad(kp * (1 + e))[0] - value_and_grad(kp * (1 - e))[0]) / (2 * kp * e)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)
    # the tuning term's gradient through σ (the chain rule at the measured σ)
    term = jax.grad(lambda v: sigma_term(v, nums))(s) * g
    assert np.isfinite(float(term)) and float(term) != 0.0


@pytest.mark.slow
def test_analysis_window_measures_what_the_whole_run_measures():
    """The twin runs over the analysis window only (the fit window and a transient of T/4, at
    least 4 delays, before it); started at t = 0 instead (a loop whose buffers hold longer delays: the window
    is the whole run), σ and ω agree within the tolerance."""
    from fpjax.stability import window_start

    assert window_start(40000, 1e-3, 1.1) == 40000 - 20000 - 10000
    assert window_start(20000, 1e-3, 1.6) == 20000 - 10000 - 6400
    assert window_start(40000, 1e-3, 5.1) == 0
    p = [dcmotor_params(p0=10.0), dcmotor_params(p0=1.0, h=0.6)]
    part = _growth(fpjax.closed_loop("proposed", n=1, m=1, dt=1e-2, capacity=110, r=2), p, 40.0)
    big = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-2, capacity=510, r=2)
    m = batch_simulator(big, 40.0, stability="trajectory")(stack(p))[0]
    whole = [np.asarray(getattr(m, f)) for f in ("growth_rate", "growth_freq", "growth_tol",
                                                  "verdict")]
    tol = np.maximum(part[2], whole[2])
    assert np.all(np.abs(part[0] - whole[0]) <= tol), (part, whole)
    assert abs(part[1][0] - whole[1][0]) <= 0.01 * whole[1][0]
    assert part[3][0] == whole[3][0] == UNSTABLE


def test_scenario_metrics_and_trace_do_not_depend_on_the_estimate(du_block):
    """With σ (trajectory) the scenario's own scan is split at the window's start; its metrics
    and its decimated trajectory are those of the run without σ, bit for bit (block lines)."""
    loop, p, on = du_block
    off = batch_simulator(loop, 40.0, record_every=512, stability=False)(p)
    for f in ("rms_e_tail", "iae", "ise", "max_abs_e_tail", "t_diverge"):
        np.testing.assert_array_equal(np.asarray(getattr(on[0], f)), np.asarray(getattr(off[0], f)))
    for a, b in zip(jax.tree_util.tree_leaves(on[2]), jax.tree_util.tree_leaves(off[2])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(on[2].x).shape[1] == 40000 // 512
    assert np.all(np.isfinite(np.asarray(on[0].growth_rate)))
