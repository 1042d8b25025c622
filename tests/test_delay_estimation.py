"""Time-varying true delay (profiles, input-delay semantics), the time-varying model delay in
every predictor, and the online delay estimators."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import fpjax
from fpjax.observer import ObserverParams
from fpjax.predictor import ModelParams, predictor, predictor_tv
from fpjax.simulate import simulate

A_UNSTABLE = np.array([[0.0, 1.0], [-9.0, 3.0]])


def _hhat_sequence(K, dt, h0, rng, every=3):
    """A model delay that changes every few steps by up to one step (fractions included)."""
    h = [h0]
    for k in range(1, K):
        if k % every == 0:
            h.append(float(np.clip(h[-1] + rng.uniform(-1.0, 1.0) * dt, 0.05, 0.9)))
        else:
            h.append(h[-1])
    return np.array(h)


def _split(h, dt):
    """NumPy twin of :func:`fpjax.split_delay` (whole steps snapped within a few ulps)."""
    q = h / dt
    near = round(q)
    if abs(q - near) <= 64 * np.finfo(float).eps * max(1.0, abs(q)):
        return int(near), 0.0
    return int(math.floor(q)), q - math.floor(q)


def _direct_integral(A, B, us, hs, dt):
    """Σ_{j=1..N_k} e^{A(j-1)dt} Γ B u_{k-j} + e^{A N_k dt} Γ(f_k dt) B u_{k-N_k-1}, u_{<0} = 0."""
    n = A.shape[0]

    def phi(s):
        M = np.zeros((2 * n, 2 * n))
        M[:n, :n], M[:n, n:] = A, np.eye(n)
        E = scipy.linalg.expm(M * s)
        return E[:n, :n], E[:n, n:]

    _, Gam = phi(dt)
    Phi = scipy.linalg.expm(A * dt)
    W = [Gam]
    for _ in range(200):
        W.append(Phi @ W[-1])
    u = lambda i: us[i] if i >= 0 else np.zeros(B.shape[1])  # noqa: E731
    out = []
    for k, h in enumerate(hs):
        N, f = _split(h, dt)
        s = sum((W[j - 1] @ (B @ u(k - j)) for j in range(1, N + 1)), np.zeros(n))
        _, Gf = phi(f * dt)
        s = s + scipy.linalg.expm(A * N * dt) @ Gf @ (B @ u(k - N - 1))
        out.append(s)
    return np.array(out)


def test_tv_predictor_integral_equals_direct_sum_on_unstable_A():
    """ĥ changing every 3 steps by up to ±dt (fractional parts included), A unstable, 30 s:
    the O(1) recursion with per-step window edits and the re-sync stays at round-off."""
    dt, K = 0.01, 3000
    A, B = A_UNSTABLE, np.array([[0.0], [1.0]])
    rng = np.random.default_rng(2)
    hs = _hhat_sequence(K, dt, 0.437, rng)
    us = rng.normal(size=(K, 1))
    pred = predictor_tv("standard", 2, 1, dt, 100)
    model = ModelParams(jnp.asarray(A), jnp.asarray(B), jnp.asarray(hs[0]))
    x0, uh = jnp.zeros(2), jnp.zeros(1)
    c = pred.discretise(model, ObserverParams(jnp.asarray(1.0)), uh, x0)
    s = pred.init(c, x0, uh)
    u_prev = np.concatenate([np.zeros((1, 1)), us[:-1]])

    def body(s, inp):
        k, up, h = inp
        s, (X, P, _, h_used) = pred.step(c, s, (k, x0, up, h))
        return s, (P, h_used)

    _, (P, h_used) = jax.jit(lambda s: jax.lax.scan(
        body, s, (jnp.arange(K), jnp.asarray(u_prev), jnp.asarray(hs))))(s)
    np.testing.assert_allclose(np.asarray(h_used), hs, rtol=0, atol=1e-15)
    ref = _direct_integral(A, B, us, hs, dt)  # step k sees u_{k-1}, u_{k-2}, ... (u_prev)
    err = np.max(np.abs(np.asarray(P) - ref)) / np.max(np.abs(ref))
    assert err < 1e-11


def _motor(**kw):
    from fpjax.presets import dcmotor_params

    return dcmotor_params(**kw)


def _run(loop, p, T, rec=1):
    # (metrics and traces only: no σ measured)
    return jax.jit(lambda p: simulate(loop, p, T, record_every=rec, stability=False))(p)


def test_delay_profiles_steps_ramp_walk_reproducible_and_bounded():
    """Each profile part as documented; the walk is reproducible from the key and bounded."""
    dt, T = 1e-2, 6.0
    loop = fpjax.closed_loop("lechappe", n=1, m=1, dt=dt, capacity=250, varying_delay=True)
    run = jax.jit(lambda p: simulate(loop, p, T, record_every=1).trace.h)  # one compile

    def prof(h0, **kw):  # every part present (one structure), the unused ones at rest
        base = dict(levels=[h0, h0], times=[99.0, 99.0], rate=0.0, ramp_start=0.0,
                    ramp_end=0.0, walk=0.0, walk_bound=0.0)
        return _motor(h=h0, delay_profile={**base, **kw})

    t = np.arange(int(round(T / dt))) * dt
    h = np.asarray(run(prof(1.0, levels=[1.3, 0.8], times=[2.0, 4.0])))
    want = np.where(t >= 4.0, 0.8, np.where(t >= 2.0, 1.3, 1.0))
    np.testing.assert_array_equal(h, want)
    h = np.asarray(run(prof(0.5, rate=0.1, ramp_start=1.0, ramp_end=3.0)))
    np.testing.assert_allclose(h, 0.5 + 0.1 * np.clip(t - 1.0, 0.0, 2.0), rtol=0, atol=1e-15)
    walk = dict(walk=0.2, walk_bound=0.15, key=(0, 5))
    a = np.asarray(run(prof(0.6, **walk)))
    b = np.asarray(run(prof(0.6, **walk)))
    c = np.asarray(run(prof(0.6, **{**walk, "key": (0, 6)})))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a[0] == 0.6 and np.all(np.abs(a - 0.6) <= 0.15 + 1e-15) and np.std(a) > 0.01
    # a random walk: increments of size walk·sqrt(dt)·N(0,1) where it is not at its bound
    d = np.diff(a)[np.abs(a[1:] - 0.6) < 0.149]
    assert 0.5 < np.std(d) / (0.2 * math.sqrt(dt)) < 1.5


def test_input_delay_semantics_step_up_repeats_step_down_skips():
    """The plant at t_k applies the command issued at t_k - h(t_k) (a stateless channel, not
    a FIFO): when h jumps up by 3 steps, the 3 commands just applied are applied again (older
    commands after newer ones: reordered); when it drops by 5 steps, 5 commands are never
    applied (skipped)."""
    from fpjax.plant import PlantParams, lti_plant

    dt, K = 0.1, 40
    plant = lti_plant(1, 1, dt, 30, varying_delay=True)
    one = lambda v: jnp.asarray(v, float).reshape(1, 1)  # noqa: E731
    p = PlantParams(one(-1.0), one(1.0), one(0.0), one(0.0), jnp.zeros(1), jnp.asarray(1.0),
                    jnp.zeros(1), jnp.asarray([-1.0]))
    c, s = plant.discretise(p), plant.init(p)
    hs = np.where(np.arange(K) >= 25, 0.5, np.where(np.arange(K) >= 15, 1.3, 1.0))
    seen = []
    for k in range(K):
        s, (_, u_seen) = plant.step(c, s, (jnp.int32(k), jnp.asarray([float(k)]),
                                           jnp.asarray(hs[k])))
        seen.append(float(u_seen[0]))
    seen = np.array(seen)
    issued = np.arange(K) - np.round(hs / dt)
    np.testing.assert_array_equal(seen, np.where(issued >= 0, issued, -1.0))
    assert list(seen[13:17]) == [3.0, 4.0, 2.0, 3.0]  # step up at k = 15: 2, 3, 4 again
    assert list(seen[24:26]) == [11.0, 20.0]  # step down at k = 25: 12..19 never applied


@pytest.mark.slow
@pytest.mark.parametrize("scheme,est", [("lechappe", "timestamp"), ("du", "supertwisting"),
                                        ("proposed", "timestamp")])
def test_estimator_at_the_true_constant_delay_reproduces_fixed_model_delay(scheme, est):
    """Constant true delay, estimator started at it (time stamps without quantisation, the
    super-twisting probe): the time-varying-ĥ loop equals the fixed-ĥ loop to round-off."""
    dt, T = 1e-2, 8.0
    fixed = fpjax.closed_loop(scheme, n=1, m=1, dt=dt, capacity=150, r=1)
    want = _run(fixed, _motor(p0=1.0, h=0.737), T, 1)
    loop = fpjax.closed_loop(scheme, n=1, m=1, dt=dt, capacity=150, r=1, estimator=est)
    got = _run(loop, _motor(p0=1.0, h=0.737, estimator=dict(quantum=0.0)), T, 1)
    np.testing.assert_allclose(np.asarray(got.trace.x), np.asarray(want.trace.x),
                               rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(got.trace.h_hat), 0.737)
    assert float(got.metrics.rms_hhat_tail) == 0.0 and float(got.metrics.t_settle_h) == 0.0


@pytest.mark.slow
def test_paper_lechappe_numbers_through_the_time_varying_path():
    """README's [4] sine numbers (rms e 17.17, e1 11.48, dt = 1 ms, T = 100 s) through the
    estimator path at the true constant delay."""
    loop = fpjax.closed_loop("lechappe", n=1, m=1, dt=1e-3, capacity=1100, estimator="timestamp")
    m = jax.jit(lambda p: simulate(loop, p, 100.0, stability=False).metrics)(
        _motor(estimator=dict(quantum=0.0)))
    fixed = fpjax.closed_loop("lechappe", n=1, m=1, dt=1e-3, capacity=1100)
    w = jax.jit(lambda p: simulate(fixed, p, 100.0, stability=False).metrics)(_motor())
    np.testing.assert_allclose(float(m.rms_e_tail[0]), float(w.rms_e_tail[0]), rtol=1e-9)
    assert abs(float(m.rms_e_tail[0]) - 17.17) < 0.005
    assert abs(float(m.rms_e1_tail[0]) - 11.48) < 0.005


@pytest.mark.slow
def test_estimators_follow_a_delay_step():
    """Step 0.5 -> 0.7 s at 5 s: time stamps settle after lag + the 1 s/s rate limit, the
    super-twisting estimate to within 2 % shortly after."""
    from fpjax.estimator import settling_times

    dt, T = 1e-2, 7.0
    prof = dict(levels=[0.7], times=[5.0])
    for est, tmax in (("timestamp", 0.3), ("supertwisting", 0.3)):
        loop = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=100, r=1,
                                 estimator=est, varying_delay=True)
        tr = _run(loop, _motor(p0=1.0, h=0.5, delay_profile=prof, estimator={}), T).trace
        st = settling_times(tr.t, tr.h, tr.h_hat, [5.0])[0]
        assert 0.2 <= st <= tmax, (est, st)
        hh = np.asarray(tr.h_hat)
        assert np.max(np.abs(np.diff(hh))) <= dt + 1e-12  # the predictor's rate limit


def test_gradient_estimator_freezes_without_excitation_and_has_finite_jvp():
    """u constant => no information: ĥ stays where it started. The step's jvp is finite."""
    dt = 1e-2
    loop = fpjax.closed_loop("lechappe", n=1, m=1, dt=dt, capacity=100, estimator="gradient")
    p = _motor(h=0.5, h_model=0.6, d=0.0, da=0.0, db=0.0, p0=1.0, estimator={},
               reference=fpjax.steps_reference((0.0,), ()))
    tr = _run(loop, p, 5.0).trace
    np.testing.assert_array_equal(np.asarray(tr.h_hat), 0.6)
    c = loop.discretise(p)
    s = loop.init(c)
    step = jax.jit(loop.step)
    for k in range(3):
        s, _ = step(c, s, (jnp.int32(k), jnp.asarray(k * dt)))
    f = lambda st: loop.step(c, st, (jnp.int32(3), jnp.asarray(3 * dt)))[0]  # noqa: E731
    tang = jax.tree.map(lambda a: jnp.ones_like(a) if jnp.issubdtype(a.dtype, jnp.floating)
                        else np.zeros(a.shape, jax.dtypes.float0), s)
    _, out = jax.jit(lambda s, t: jax.jvp(f, (s,), (t,)))(s, tang)
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(out)
               if jnp.issubdtype(a.dtype, jnp.floating))


def test_supertwisting_step_has_finite_jvp_at_zero_error():
    from fpjax.estimator import estimator, estimator_params

    est = estimator("supertwisting", 1, 1, 1e-2, 100)
    model = ModelParams(jnp.eye(1), jnp.eye(1), jnp.asarray(0.5))
    c = est.discretise(estimator_params(), model)
    s = est.init(c, jnp.zeros(1), jnp.zeros(1))
    f = lambda h: est.step(c, s._replace(h=h), (0, jnp.zeros(1), jnp.zeros(1), 0.5))[1]  # noqa
    _, d = jax.jvp(f, (jnp.asarray(0.5),), (jnp.asarray(1.0),))
    assert np.isfinite(float(d))


def test_bad_estimator_gains_and_profiles_refused_before_compiling():
    from fpjax.validate import FpjaxInputError, check_params

    dt, cap = 1e-2, 162
    ok = _motor(estimator=dict(h_max=1.6))
    check_params(ok, dt=dt, capacity=cap)
    for bad, msg in ((dict(reg=0.0), "estimator.reg"), (dict(gamma=-1.0), "estimator.gamma"),
                     (dict(l=200.0), "estimator.l"), (dict(h_min=1.2, h_max=1.1), "h_max"),
                     (dict(h_max=5.0), "beyond the delay buffer"),
                     (dict(h_min=1.1, h_max=1.5), "controller.h")):
        with pytest.raises(FpjaxInputError, match=msg):
            check_params(_motor(estimator={"h_max": 1.6, **bad}), dt=dt, capacity=cap)
    for prof, msg in ((dict(levels=[1.8], times=[3.0]), "can reach 1.8"),
                      (dict(rate=-1.0, ramp_start=0.0, ramp_end=2.0), "fall to -1"),
                      (dict(walk=0.1, walk_bound=0.7), "can reach 1.7")):
        with pytest.raises(FpjaxInputError, match=msg):
            check_params(_motor(delay_profile=prof), dt=dt, capacity=cap)


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        return compose(config_name="sim", overrides=list(overrides))


def test_cli_estimator_groups_compose_and_bad_values_are_refused():
    from fpjax.cli.sim import plan_runs, prepare
    from fpjax.validate import FpjaxInputError

    for est in ("none", "gradient", "supertwisting", "timestamp", "bank"):
        kind, runs = prepare(_compose(f"estimator={est}", "controller=proposed"))
        assert (runs[0]["params"].estimator == ()) == (est == "none")
    runs = plan_runs(_compose("experiment=delay_estimation"))
    assert len(runs) == 15 and runs[1]["cfg"].estimator.name == "timestamp"
    assert runs[4]["cfg"].estimator.name == "bank" and runs[4]["cfg"].estimator.candidates == 101
    for over, msg in ((["estimator=supertwisting", "estimator.reg=0"], "estimator.reg"),
                      (["estimator=gradient", "estimator.l=5000"], "estimator.l"),
                      (["estimator=timestamp", "estimator.h_max=3"], "estimator.h_max"),
                      (["estimator=bank", "estimator.h_max=3"], "estimator.h_max"),
                      (["estimator=bank", "estimator.h_min=-0.1"], "estimator.h_min"),
                      (["estimator=bank", "estimator.lam=1.5"], "estimator.lam"),
                      (["estimator=bank", "estimator.lam=0"], "estimator.lam"),
                      (["estimator=bank", "estimator.mu=0"], "estimator.mu"),
                      (["estimator=bank", "estimator.candidates=2"], "estimator.candidates"),
                      (["estimator=bank", "estimator.candidates=2500"], "estimator.candidates"),
                      (["estimator=kalman"], None),
                      (["plant.delay.varying=true", "plant.delay.levels=[2.5]",
                        "plant.delay.times=[1.0]"], "can reach 2.5"),
                      (["plant.delay.varying=true", "plant.delay.levels=[1.0]",
                        "plant.delay.times=[]"], "one time per level")):
        if msg is None:  # an unknown group option: Hydra refuses it while composing
            with pytest.raises(Exception):
                _compose(*over)
            continue
        with pytest.raises(FpjaxInputError, match=msg):
            prepare(_compose(*over))


def test_cli_writes_h_hat_and_estimator_metrics(tmp_path):
    from fpjax.cli.sim import execute

    cfg = _compose("controller=proposed", "controller.r=1", "controller.p0=1",
                   "estimator=timestamp", "plant.delay.varying=true",
                   "plant.delay.levels=[1.2]", "plant.delay.times=[2.0]", "T=4", "dt=0.01",
                   "record_every=1", "plots=false")
    entries = execute(cfg, tmp_path, log=lambda *a: None)
    m = entries[0]["metrics"]
    assert {"rms_hhat_tail", "t_settle_h", "settle_h_after_steps"} <= set(m)
    assert 0.2 < m["settle_h_after_steps"][0] < 0.3  # lag 0.05 s + 0.2 s at 1 s/s
    z = np.load(tmp_path / "trajectory.npz")
    assert z["h_hat"].shape == z["h"].shape
    assert z["h_hat"][0, 0] == 1.0 and abs(z["h_hat"][0, -1] - 1.2) < 1e-12


def test_disturbance_predictor_and_preview_follow_the_estimate():
    """Exact model, constant d, true delay ramping at 0.04 s/s, measured without lag: the
    preview reference is x_r(t + ĥ(t)) (sine), and on a constant reference the disturbance
    predictor (input split re-made each step, Taylor horizon ĥ_k) recovers d1 = d exactly
    once the loop is at rest."""
    dt, T = 1e-2, 32.0
    loop = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=250, r=2,
                             estimator="timestamp", varying_delay=True)
    run = jax.jit(lambda p: simulate(loop, p, T, record_every=1).trace)
    kw = dict(h=0.5, da=0.0, db=0.0, d=5.0, p0=4.0, estimator=dict(lag=0.0, quantum=0.0),
              delay_profile=dict(rate=0.04, ramp_start=0.0, ramp_end=T))  # 0.5 -> 1.78 s
    tr = run(_motor(**kw))
    hh, h = np.asarray(tr.h_hat), np.asarray(tr.h)
    np.testing.assert_allclose(hh, h, rtol=0, atol=1e-15)
    assert np.ptp(hh) > 1.2
    t = np.asarray(tr.t)
    want = 700.0 + 100.0 * np.sin(0.3 * (t + hh))
    np.testing.assert_allclose(np.asarray(tr.x_r_ahead)[:, 0], want, rtol=1e-12)
    flat = run(_motor(**kw, reference=fpjax.sine_reference(offset=700.0, amp=0.0)))
    # measured: 1.6e-9 with the ramp, 9e-11 at a constant delay (ξ = z + c x cancels ~5e4)
    np.testing.assert_allclose(np.asarray(flat.dhat)[-50:, 0], 5.0, rtol=0, atol=1e-8)


def test_settling_needs_more_than_the_windows_last_samples():
    """A settling time after a switch is the time until ĥ stays within 2 % of h up to the next
    switch: reached only in the window's last tenth (jitter crossing the band at the end),
    it is no settling (NaN), not the window's length."""
    from fpjax.estimator import settling_times

    t = np.arange(0.0, 20.0, 0.01)
    h = np.where(t < 10.0, 1.0, 1.3)
    hh = np.where(t < 12.0, 1.0, 1.3)                  # settles 2 s after the switch at 10 s
    hh_late = np.where(t < 19.95, 1.0, 1.3)            # in the band for the last 5 samples only
    np.testing.assert_allclose(settling_times(t, h, hh, [10.0]), [2.0], atol=1e-9)
    assert np.isnan(settling_times(t, h, hh_late, [10.0])[0])
    assert settling_times(t, h, np.where(t < 10.0, 1.0, 1.3), [10.0]) == [0.0]
