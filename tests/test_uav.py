"""The multirotor study (seed §IV-B): model (18), predictor sums, hover, RK4 order, the
proposed controller (19) against the [7] baseline, batches over delays, the CLI outputs."""
import json
import re
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fpjax.families import uav as uav_family
from fpjax.loops import uav as uav_model
from fpjax.nonlinear import rk4_plant
from fpjax.predictor import ModelParams, predictor
from fpjax.simulate import simulate
from fpjax.observer import ObserverParams
from fpjax.validate import FpjaxInputError, capacity_for
from fpjax.families.uav import make_batch as uav_make_batch

DT = 0.01
CAP = capacity_for(2.0, DT)
_FNS = {}


def sim_fn(scheme, T, record_every=0):
    """One jitted simulator per (scheme, T): tests share compiled programs."""
    key = (scheme, T, record_every)
    if key not in _FNS:
        loop = uav_model.uav_loop(scheme, dt=DT, capacity=CAP)
        # (no σ: the tangent's compile is not what these tests check)
        _FNS[key] = jax.jit(lambda p: simulate(loop, p, T, record_every=record_every,
                                               stability=False))
    return _FNS[key]


def numpy_field(x, u, g=9.81, c=0.01, I=(0.032, 0.032, 0.064), d=(-0.3,) * 3 + (-0.2,) * 3):
    """Independent NumPy transcription of the corrected model (18) (the README's UAV section)."""
    x = np.asarray(x, float)
    v, (phi, th, psi), (p, q, r) = x[3:6], x[6:9], x[9:12]
    Re3 = np.array([np.cos(phi) * np.sin(th) * np.cos(psi) + np.sin(phi) * np.sin(psi),
                    np.cos(phi) * np.sin(th) * np.sin(psi) - np.sin(phi) * np.cos(psi),
                    np.cos(phi) * np.cos(th)])
    acc = Re3 * u[0] - np.array([0, 0, g]) - c * v + np.asarray(d[:3])
    Ixx, Iyy, Izz = I
    ang = np.array([u[1] - c * p + (Iyy - Izz) / Ixx * q * r,
                    u[2] - c * q + (Izz - Ixx) / Iyy * p * r,
                    u[3] - c * r + (Ixx - Iyy) / Izz * p * q]) + np.asarray(d[3:])
    return np.concatenate([v, acc, x[9:12], ang])


def test_vector_field_matches_numpy_model_and_mixing():
    p = uav_family.uav_params().plant.f
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=12) * 0.5
        u = np.array([9.81, 0, 0, 0]) + rng.normal(size=4)
        np.testing.assert_allclose(np.asarray(uav_model.uav_vector_field(p, jnp.asarray(x),
                                                                   jnp.asarray(u))),
                                   numpy_field(x, u), rtol=1e-13, atol=1e-13)
    lam = uav_model.mixing_matrix()
    F = uav_model.motor_forces(uav_model.hover_input(9.81), lam)
    np.testing.assert_allclose(np.asarray(F), 9.81 / (4 * 1.11) * np.ones(4), rtol=1e-14)
    x = jnp.asarray(rng.normal(size=12))
    mp = uav_model.MotorPhys(p, lam)
    np.testing.assert_allclose(np.asarray(uav_model.uav_motor_vector_field(mp, x, F)),
                               np.asarray(uav_model.uav_vector_field(p, x, lam @ F)), atol=1e-14)


def test_double_integrator_prediction_matches_core_predictor():
    """The two-window-sum X_p2 of each axis (whole and fractional ĥ) equals the core's
    matrix-exponential predictor on A = [[0,1],[0,0]], B = [0,1]ᵀ fed with the same inputs."""
    from fpjax.delay import delay_line, split_delay

    dt, cap = 0.05, 40
    ws = jnp.asarray(np.random.default_rng(3).normal(size=80))
    A = jnp.array([[0.0, 1.0], [0.0, 0.0]])
    B = jnp.array([[0.0], [1.0]])
    pr = predictor("standard", 2, 1, dt, cap)
    line = delay_line(cap, 1)

    @jax.jit
    def both(h):
        N, f = split_delay(h, dt)
        c = pr.discretise(ModelParams(A, B, h), ObserverParams(jnp.asarray(1.0)), jnp.zeros(1),
                          jnp.zeros(2))

        def body(carry, k):
            s, buf, S0, S1, x = carry
            w_prev = jnp.where(k > 0, ws[k - 1], 0.0)
            buf = line.push(buf, k - 1, w_prev[None])
            w_old = line.tap(buf, k - 1, N)[0]
            S0, S1 = uav_model.window_sums_update(S0, S1, w_prev, w_old, N)
            Xq, Xv = uav_model.double_integrator_prediction(x[0], x[1], S0, S1, w_old, h, N, f, dt)
            s, (X, _, _) = pr.step(c, s, (k, x, w_prev[None]))
            x = x + dt * jnp.array([x[1], 0.1])
            return (s, buf, S0, S1, x), (jnp.stack([Xq, Xv]), X)

        z = jnp.zeros(())
        carry = (pr.init(c, jnp.zeros(2), jnp.zeros(1)), line.init(jnp.zeros(1)), z, z,
                 jnp.array([0.3, -0.2]))
        return jax.lax.scan(body, carry, jnp.arange(len(ws), dtype=jnp.int32))[1]

    for h in (0.5, 0.735):
        mine, core = both(jnp.asarray(h))
        np.testing.assert_allclose(np.asarray(mine), np.asarray(core), rtol=0, atol=1e-13)
    assert both._cache_size() == 1


def test_rk4_uav_plant_converges_at_fourth_order():
    """Open-loop UAV with tumbling inputs (gyroscopic terms active), fractional delay: the
    error against a 16-sub-step reference falls ~16× per halving of the sub-step."""
    dt, h, steps = 0.05, 0.33, 60
    t = dt * np.arange(steps)
    us = jnp.asarray(np.stack([9.81 + np.sin(2 * t), 6 * np.sin(3 * t), 6 * np.cos(2.5 * t),
                               5 * np.sin(4 * t + 1)], axis=1))
    p = uav_family.uav_params().plant._replace(h=jnp.asarray(h))

    def final(sub):
        plant = rk4_plant(uav_model.uav_vector_field, 12, 4, dt, sub, 16)
        c = plant.discretise(p)
        s, _ = jax.lax.scan(lambda s, ku: (plant.step(c, s, ku)[0], None), plant.init(p),
                            (jnp.arange(steps, dtype=jnp.int32), us))
        return np.asarray(s.x)

    ref = final(16)
    errs = [np.max(np.abs(final(s) - ref)) for s in (1, 2, 4)]
    assert np.min(np.abs(ref[9:])) > 0.2  # it really rotates about every axis
    for a, b in zip(errs, errs[1:]):
        assert 12.0 < a / b < 20.0, errs
    assert errs[-1] < 1e-8


@pytest.mark.slow
def test_hover_holds_exactly_and_disturbance_is_recovered():
    """Zero reference motion, zero disturbance, exact model: z = 10 to round-off. With the
    constant disturbances on, the r = 2 predictor recovers them and the UAV settles at hover."""
    fn = sim_fn("proposed", 60.0, record_every=10)  # the program of the figure-eight test
    still = dict(plant__reference__x_amp=0.0, plant__reference__y_amp=0.0)
    res = fn(uav_family.uav_params(plant__disturbance__scale=0.0, **still))
    x = np.asarray(res.trace.x)
    assert np.max(np.abs(x[:, 2] - 10.0)) < 1e-12
    assert np.max(np.abs(np.delete(x, 2, axis=1))) < 1e-12
    res = fn(uav_family.uav_params(**still))
    assert not bool(res.metrics.diverged)
    np.testing.assert_allclose(np.asarray(res.trace.dhat[-1]), [-0.3] * 3 + [-0.2] * 3,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.final.plant.x[:3]), [0.0, 0.0, 10.0], atol=1e-3)
    assert fn._cache_size() == 1


@pytest.mark.slow
def test_proposed_tracks_figure_eight_far_better_than_baseline():
    """Fig. 6: the proposed controller (references at t+h, r = 2) against [7] (current
    references, r = 0). Prop. 1 shows in [7]: it tracks the *delayed* reference."""
    p = uav_family.uav_params()
    mp = sim_fn("proposed", 60.0, record_every=10)(p).metrics  # the hover test's program
    mb = sim_fn("sanz2017", 60.0)(p).metrics
    rp, rb = np.asarray(mp.rms_e_tail), np.asarray(mb.rms_e_tail)
    assert not bool(mp.diverged) and not bool(mb.diverged)
    assert np.all(rp[:2] < 0.1 * rb[:2]), (rp, rb)
    assert rb[0] > 0.5 and rb[1] > 0.25  # the baseline lags by about h
    assert np.all(np.asarray(mb.rms_e1_tail)[:2] < 0.1 * rb[:2])


@pytest.mark.slow
def test_batch_of_1000_delays_is_one_program():
    """10^3 scenarios with different true (and model) delays: one compiled program, results
    differ per scenario, no recompilation for a second set of delays.

    XLA CPU's concurrency-optimised scheduler, with which a 10^3-scenario UAV batch sometimes
    deadlocked (all threads asleep in futex waits; benchmarks/RESULTS.md, "UAV (issue 5)"), is
    off in every process that imports fpjax (``fpjax/__init__.py``, before JAX starts)."""
    import os

    from fpjax.batch import simulator as batch_simulator

    assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in os.environ["XLA_FLAGS"]
    loop = uav_model.uav_loop("proposed", dt=0.01, capacity=capacity_for(2.0, 0.01))
    fn = batch_simulator(loop, 2.0, stability=False)
    hs = np.linspace(0.0, 1.5, 1000)
    m1 = fn(uav_make_batch({**uav_family.DEFAULTS, "plant.h": hs}))[0]
    m2 = fn(uav_make_batch({**uav_family.DEFAULTS, "plant.h": hs[::-1] * 0.9}))[0]
    one = fn(uav_make_batch({**uav_family.DEFAULTS, "plant.h": np.full(1000, hs[500] * 0.9)}))[0]
    assert fn._cache_size() == 1
    iae = np.asarray(m1.iae)
    assert iae.shape == (1000, 3) and np.all(np.isfinite(iae))
    assert len(np.unique(np.round(iae[:, 0], 12))) > 900
    # entry 500 of the reversed second set has h = hs[500] * 0.9: same as a batch of only that h
    np.testing.assert_allclose(np.asarray(m2.iae)[::-1][500], np.asarray(one.iae)[0],
                               rtol=1e-12)


@pytest.mark.slow
def test_cli_experiment_writes_contract(tmp_path):
    """fpjax-sim experiment=paper_uav (short horizon) writes metrics.json with per-axis lists,
    trajectory.npz with a leading run axis, and the Fig. 6 figures; bad input fails early."""
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir
    from fpjax.cli.sim import execute

    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        cfg = compose("sim", overrides=["experiment=paper_uav", "T=3", "variants=null"])
        bad = compose("sim", overrides=["experiment=paper_uav", "plant.h=2.5"])
        bad2 = compose("sim", overrides=["experiment=paper_uav", "compare=[proposed,du]"])
    entries = execute(cfg, tmp_path, log=lambda *a, **k: None)
    assert [e["controller"] for e in entries] == ["proposed", "sanz2017"]
    meta = json.loads((tmp_path / "metrics.json").read_text())
    assert meta["output_names"] == ["x", "y", "z"]
    assert len(meta["runs"][0]["metrics"]["rms_e_tail"]) == 3
    tr = np.load(tmp_path / "trajectory.npz")
    assert tr["x"].shape == (2, len(tr["t"]), 12) and tr["x_r"].shape[2] == 3
    assert list(tr["labels"]) == ["proposed", "sanz2017"]
    for f in ("uav_path.png", "uav_tracking.png", "summary.md"):
        assert (tmp_path / f).exists()
    with pytest.raises(FpjaxInputError, match="h_max"):
        execute(bad, tmp_path / "bad")
    with pytest.raises(FpjaxInputError, match="sanz2017"):
        execute(bad2, tmp_path / "bad2")


def test_kind_follows_swept_delay_and_rejects_unknown_knobs():
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir
    from fpjax.cli.common import plant_kind

    UAV = plant_kind("uav")

    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        cfg = compose("sim", overrides=["plant=uav", "controller=proposed", "dt=0.01"])
        fixed = compose("sim", overrides=["plant=uav", "controller=proposed", "controller.h=0.8"])
    vals = UAV.complete(UAV.values(cfg))
    assert "controller.h" not in vals  # ĥ = ${plant.h}: follows h per scenario
    assert math.isclose(vals["plant.reference.x_omega"], 0.1 * math.pi)
    params = jax.vmap(lambda c: UAV.make_params(c))(
        {k: jnp.full((3,), v) for k, v in {**vals, "plant.h": 0.0}.items()}
        | {"plant.h": jnp.array([0.2, 0.5, 1.0])})
    np.testing.assert_allclose(np.asarray(params.h_model), [0.2, 0.5, 1.0])
    assert UAV.values(fixed)["controller.h"] == 0.8
    with pytest.raises(KeyError, match="plant.nope"):
        UAV.complete({"plant.nope": 1.0})


def test_uav_is_a_closed_loop_and_block_mode_lines_match_per_step():
    """The UAV loop is a ClosedLoop run by fpjax.simulate with the one freeze; block-mode delay
    lines (plant and controller) give the per-step lines' numbers to round-off (the window
    sums are re-synchronised branchlessly instead of from the ring), fractional delays and a
    model-delay mismatch included; a block longer than the delays allow is refused."""
    from fpjax.loops.lti import ClosedLoop, freeze_state

    D, T = 16, 4.0
    per = uav_model.uav_loop("proposed", dt=DT, capacity=CAP)
    blk = uav_model.uav_loop("proposed", dt=DT, capacity=CAP, block=D)
    assert isinstance(blk, ClosedLoop) and blk.freeze is freeze_state and blk.block == D
    assert blk.n_out == 3 and not blk.linear
    p = uav_make_batch({**uav_family.DEFAULTS, "plant.h": np.array([0.5, 0.735]),
                        "controller.h": np.array([0.5, 0.7])})
    uav_family.check_uav_params(p, dt=DT, capacity=CAP, block=D)

    def run(loop):
        f = jax.jit(jax.vmap(lambda q: simulate(loop, q, T, record_every=D, stability=False)))
        return f(p)

    a, b = run(per), run(blk)
    xa, xb = np.asarray(a.trace.x), np.asarray(b.trace.x)
    assert np.all(np.isfinite(xa)) and np.max(np.abs(xa[:, -1, :3] - xa[:, 0, :3])) > 0.1
    np.testing.assert_allclose(xb, xa, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(b.metrics.iae), np.asarray(a.metrics.iae),
                               rtol=1e-9)
    with pytest.raises(FpjaxInputError, match="sim.block"):
        uav_family.check_uav_params(p, dt=DT, capacity=CAP, block=64)


@pytest.mark.slow
def test_uav_gains_tune_through_the_library_tuner():
    """fpjax.tune on the UAV loop (its own make_batch and knob names): a few adam steps on the
    position and attitude gains lower the loss, and the reverse-mode gradient of one gain
    matches a central finite difference of the same objective (same scenarios)."""
    from fpjax import tune as tu

    loop = uav_model.uav_loop("proposed", dt=DT, capacity=capacity_for(1.0, DT))
    specs = (tu.ParamSpec("plant.control.k1p", 0.15), tu.ParamSpec("plant.control.k2p", 6.0))
    tu.check_specs(specs, ("plant.h",), knobs=uav_family.KNOBS)
    with pytest.raises(FpjaxInputError, match="plant.control.k1p"):
        tu.check_specs((tu.ParamSpec("controller.kp", 1.0),), knobs=uav_family.KNOBS)
    sampler, lo, hi = tu.sampler_of({"plant.h": (0.3, 0.5)}, knobs=uav_family.KNOBS)
    base = tu.base_arrays({**uav_family.complete({}), "sim.bound": 1e100})
    prob = tu.Problem(loop, specs, sampler, T=4.0, batch=2, make_batch=uav_make_batch)
    data = tu.Data(base, tu.objective_nums(), lo, hi)
    opt = tu.make_optimizer("adam", 0.1)
    tn = tu.tuner(prob, opt)
    key = jax.random.PRNGKey(0)  # common random numbers: the loss sequence is comparable
    st, losses = tn.init(), []
    for _ in range(4):
        st, info = tn.step(st, key, data)
        losses.append(float(info.loss))
        if len(losses) == 1:
            g0 = float(info.grad["plant.control.k1p"])
    assert np.all(np.diff(losses) < 0), losses
    assert float(info.values["plant.control.k1p"]) > 0.15  # moved (the gain was too low)

    def loss_at(dz):  # the compiled step's loss at a shifted z (no second program)
        z0 = tn.init()
        z = {**z0.z, "plant.control.k1p": z0.z["plant.control.k1p"] + dz}
        return float(tn.step(z0._replace(z=z, opt_state=opt.init(z)), key, data)[1].loss)

    eps = 1e-5
    fd = (loss_at(eps) - loss_at(-eps)) / (2 * eps)
    assert abs(g0) > 0.1
    np.testing.assert_allclose(g0, fd, rtol=1e-6)
    assert tn.step._cache_size() == 1


def test_uav_figures_are_library_functions_of_arrays(tmp_path):
    """fpjax.plots draws the Fig. 6 equivalents from plain arrays (no Hydra, no simulation);
    a diverged run is drawn up to its divergence time and says so in its title."""
    from fpjax import plots

    t = np.linspace(0.0, 10.0, 101)
    ref = np.stack([5 * np.sin(0.1 * np.pi * t), 5 * np.sin(0.05 * np.pi * t),
                    np.full_like(t, 10.0)], axis=1)
    x = np.concatenate([ref + 0.01, np.zeros((101, 9))], axis=1)
    ok = {"label": "proposed", "t": t, "x": x, "x_r": ref, "x_r_delayed": ref - 0.1,
          "t_diverge": None, "rms_e_tail": [0.01, 0.01, 0.01]}
    bad = dict(ok, label="sanz2017", t_diverge=4.0)
    assert "RMS x/y/z 0.01/0.01/0.01 m" in plots.uav_title(ok)
    assert "DIVERGED at 4.00 s" in plots.uav_title(bad)
    assert plots._until(bad, t) == slice(0, 40)
    plots.uav_path_figure([ok, bad], tmp_path / "uav_path.png")
    plots.uav_tracking_figure(t, [ok, bad], tmp_path / "uav_tracking.png")
    plots.uav_error_figure(t, [ok, bad], tmp_path / "uav_errors.png")
    for f in ("uav_path.png", "uav_tracking.png", "uav_errors.png"):
        assert (tmp_path / f).stat().st_size > 10_000


def test_one_freeze_for_lti_and_uav_states():
    """fpjax.loops.lti.freeze_state on an LTI LoopState (block-mode lines, an estimator with
    a buffer) and on the UAV's state: a stopped scenario keeps every small leaf, while its
    ring buffers and exogenous signals take the new values; a live one takes everything."""
    from fpjax.loops.lti import UNFROZEN_FIELDS, closed_loop, freeze_state
    from fpjax.families.scalar import complete, make_params

    rng = np.random.default_rng(1)
    noisy = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.asarray(rng.normal(size=np.shape(a)), a.dtype)
        if jnp.issubdtype(a.dtype, jnp.floating) else a, t)

    def leaves(tree, path=()):  # (field path, leaf) pairs
        if hasattr(tree, "_fields"):
            return [x for f in tree._fields for x in leaves(getattr(tree, f), path + (f,))]
        return [(path, a) for a in jax.tree_util.tree_leaves(tree)]

    p_lti = make_params(complete({"plant.a": -1.0, "plant.b": 2.0, "plant.h": 0.5,
                                  "reference.levels": np.array([1.0])}, estimator=True))
    states = []
    for kw in (dict(scheme="du", block=8), dict(scheme="proposed", estimator="gradient")):
        loop = closed_loop(n=1, m=1, dt=1e-3, capacity=600, **kw)
        states.append(jax.jit(lambda p, lp=loop: lp.init(lp.discretise(p)))(p_lti))
    loop = uav_model.uav_loop("proposed", dt=DT, capacity=CAP, block=8)
    states.append(jax.jit(lambda p: loop.init(loop.discretise(p)))(uav_family.uav_params()))
    freeze = jax.jit(freeze_state)  # one program per state structure, not op by op
    for s in states:
        old, new = noisy(s), noisy(s)
        kept = leaves(freeze(old, new, jnp.asarray(True)))
        for (path, a), (_, o), (_, n) in zip(kept, leaves(old), leaves(new)):
            passes = any(f in UNFROZEN_FIELDS for f in path)
            np.testing.assert_array_equal(a, n if passes else o, err_msg=str(path))
        assert any(any(f in UNFROZEN_FIELDS for f in pth) for pth, _ in kept)
        for (_, a), (_, n) in zip(leaves(freeze(old, new, jnp.asarray(False))),
                                  leaves(new)):
            np.testing.assert_array_equal(a, n)


def test_command_line_settings_the_uav_never_reads_are_refused():
    """The UAV's reference and disturbances are its own (plant.*), its controller reads a few
    keys: reference=steps, disturbance=none or controller.kp=1 on it ran as if unset."""
    from hydra import compose, initialize_config_dir

    from fpjax.cli.common import check_unread_overrides, plant_kind
    from fpjax.cli.paths import config_dir

    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        cfg = compose("sim", overrides=["plant=uav", "controller=proposed"])
    kind = plant_kind(cfg)
    for over, words in (("reference=steps", "reference=steps has no effect on plant family uav"),
                        ("disturbance=none", "reads no disturbance.* setting"),
                        ("controller.kp=1", "controller.kp has no effect on plant family uav"),
                        ("+reference.amp=3", "reference.amp has no effect")):
        with pytest.raises(FpjaxInputError, match=re.escape(words)):
            check_unread_overrides(kind, ["T=3", over])
    check_unread_overrides(kind, ["controller=proposed", "controller.p0=2", "plant.h=0.5"])


def test_an_order_the_scheme_fixes_is_unused():
    """sanz2017 runs its disturbance predictor at r = 0 whatever controller.r says (it ran as
    if unset); proposed reads it."""
    fam = uav_family.FAMILY
    why = fam.unused({}, {"controller.r": 3}, "sanz2017")
    assert "fixes its disturbance predictor's order at r = 0" in why["controller.r"]
    assert "controller.r" not in fam.unused({}, {"controller.r": 3}, "proposed")
