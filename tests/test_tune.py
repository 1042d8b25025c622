"""fpjax.tune: gradients vs finite differences, one compilation, finite barrier, objectives,
reparameterisations, and the fpjax-tune app end to end (tuned file accepted by fpjax-sim)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import fpjax
from fpjax import tune as tu
from fpjax.validate import FpjaxInputError, capacity_for

A, B = -1.0 / 1.1, 894.0 / 1.1
KP0, KI0 = (2.0 + A) / B, 1.0 / B


def F64(v):
    """A float64 leaf as the CLI builds them (a weakly typed Python scalar would be another
    signature for jit, i.e. one more compilation)."""
    return jnp.asarray(v, jnp.float64)


def _base(**over):
    v = {"plant.a": A, "plant.b": B, "plant.da_rel": -0.2, "plant.db_rel": 0.2,
         "disturbance.d": 5.0, "plant.h": 1.0, "controller.h": 1.0, "reference.levels": [700.0],
         "reference.times": [], "reference.amp": 100.0, "reference.omega": 0.3,
         "controller.p0": 2.0, "sim.bound": 1e100}
    v.update(over)
    return tu.base_arrays(tu.complete_values(v))


def _problem(grad_mode):
    dt, T = 1e-2, 8.0
    system = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=capacity_for(1.2, dt), r=1)
    specs = (tu.ParamSpec("controller.kp", KP0), tu.ParamSpec("controller.ki", KI0),
             tu.ParamSpec("controller.p0", 2.0))
    sampler, lo, hi = tu.sampler_of({"plant.da_rel": (-0.3, 0.3), "plant.db_rel": (-0.2, 0.2),
                                     "disturbance.d": (0.0, 10.0)})
    prob = tu.Problem(system, specs, sampler, T, 3, cost="ise", risk="mean", checkpoint_every=50,
                      grad_mode=grad_mode)
    tn = tu.tuner(prob, tu.make_optimizer("adam", 0.05))
    data = tu.Data(_base(), tu.objective_nums(cap=1e12), lo, hi)
    return tn, data


@pytest.mark.slow
def test_block_mode_training_equals_per_step_lines():
    """fpjax-tune trains on block-mode delay lines when the delays allow (sim.block=auto): the
    objective and its reverse-mode gradient equal the per-step lines' (remat blocks rounded to
    a multiple of the delay block)."""
    from fpjax.validate import block_for

    dt, T = 1e-2, 8.0
    specs = (tu.ParamSpec("controller.kp", KP0), tu.ParamSpec("controller.ki", KI0))
    sampler, lo, hi = tu.sampler_of({"plant.da_rel": (-0.3, 0.3), "disturbance.d": (0.0, 10.0)})
    data = tu.Data(_base(), tu.objective_nums(cap=1e12), lo, hi)
    vals = {"controller.kp": F64(KP0), "controller.ki": F64(KI0)}
    key = jax.random.PRNGKey(3)
    out = []
    for block in (0, block_for(1.0, dt)):
        system = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=capacity_for(1.2, dt),
                                   r=1, block=block)
        prob = tu.Problem(system, specs, sampler, T, 3, cost="ise", risk="mean",
                          checkpoint_every=50)
        obj = tu.objective_fn(prob)
        out.append(jax.jit(jax.value_and_grad(lambda v: obj(v, key, data)[0]))(vals))
    assert out[1][0] == pytest.approx(float(out[0][0]), rel=1e-12)
    for k in vals:
        assert float(out[1][1][k]) == pytest.approx(float(out[0][1][k]), rel=1e-10)
    assert block_for(1.0, dt) == 64 and tu._checkpoint_every(prob) == 64


@pytest.fixture(scope="module")
def proposed():
    """Proposed controller (r = 1) on the DC motor with a 1 s delay, 3 sampled scenarios,
    dt = 1e-2, T = 8 s: one compiled step (reverse mode with remat, the default) and one
    compiled loss shared by the tests below."""
    return _problem("auto")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_gradient_matches_central_differences(proposed, mode):
    """d(mean ISE)/d(kp, ki, p0) through the whole delayed loop vs central differences, for
    forward mode (JVP lanes) and reverse mode (jax.checkpoint blocks)."""
    tn, data = proposed
    step = tn.step if mode == "reverse" else _problem("forward")[0].step
    key = jax.random.PRNGKey(3)
    st = tn.init()
    _, info = step(st, key, data)
    h = 1e-4  # in the log coordinates: relative steps of 1e-4
    for knob in ("controller.kp", "controller.ki", "controller.p0"):
        zp = dict(st.z, **{knob: st.z[knob] + h})
        zm = dict(st.z, **{knob: st.z[knob] - h})
        fd = (float(tn.loss(zp, key, data)[0]) - float(tn.loss(zm, key, data)[0])) / (2 * h)
        g = float(info.grad[knob])
        rel = abs(g - fd) / abs(fd)
        print(f"{mode} {knob}: grad {g:.10g} fd {fd:.10g} rel.err {rel:.2e}")
        assert abs(g) > 0
        assert rel < 1e-5, (knob, g, fd)


@pytest.mark.slow
def test_step_compiles_once_and_reduces_loss(proposed):
    tn, data = proposed
    st = tn.init()
    key = jax.random.PRNGKey(0)
    first = None
    for i in range(4):
        # new scenarios, new numbers of the objective and of the base scenario: no recompile
        d = data._replace(nums=data.nums._replace(cap=F64(1e12 + i)),
                          base=dict(data.base, **{"disturbance.d": F64(5.0 + i)}))
        st, info = tn.step(st, jax.random.fold_in(key, i % 2), d)
        first = float(info.loss) if first is None else first
    assert tn.step._cache_size() == 1
    # common random numbers: the objective on the step-0 batch went down
    d0 = data._replace(base=dict(data.base, **{"disturbance.d": F64(5.0)}))
    assert float(tn.loss(st.z, key, d0)[0]) < float(tn.loss(tn.init().z, key, d0)[0])


def test_diverging_scenario_gives_finite_informative_gradient(proposed):
    """A loop pushed far into instability (kp x 400) still gives a finite loss and gradient,
    with the barrier on, and the gradient points back to smaller gains."""
    tn, data = proposed
    key = jax.random.PRNGKey(1)
    st = tn.init()
    z = dict(st.z, **{"controller.kp": F64(math.log(400.0))})
    bad = tu.TuneState(z, st.opt_state, st.step)
    for bound in (1e4, 1e100):  # frozen by the simulator / growing under the training bound
        d = data._replace(base=dict(data.base, **{"sim.bound": F64(bound)}),
                          nums=data.nums._replace(cap=F64(1e5)))
        _, info = tn.step(bad, key, d)
        obj, (L, J, div) = tn.loss(z, key, d)
        assert np.isfinite(float(info.loss)) and np.isfinite(float(obj))
        assert all(np.isfinite(float(v)) for v in info.grad.values())
        assert float(info.grad["controller.kp"]) > 0  # descent lowers kp
        if bound == 1e4:
            assert bool(np.all(np.asarray(div)))
            assert float(obj) > 1e5  # above the cap: the barrier is paid
    assert tn.step._cache_size() == 1


def test_held_out_simulator_compiled_ahead_gives_the_same_metrics():
    """fpjax.tune.evaluate_ahead traces the held-out simulator now and compiles it in the
    background; evaluate then uses it (a second set of values of the same shapes too) and its
    metrics are those of the simulator compiled where it is used, bit for bit."""
    system = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-2, capacity=capacity_for(1.2, 1e-2),
                               r=1)
    sampler, lo, hi = tu.sampler_of({"plant.db_rel": (-0.2, 0.2)})
    cols = tu.sample_columns(sampler, jax.random.PRNGKey(4), 5, lo, hi, jnp.float64)
    sets = [{"controller.kp": KP0, "controller.ki": KI0}, {"controller.kp": 0.8 * KP0,
                                                          "controller.ki": KI0}]
    cache: dict = {}
    tu.evaluate_ahead(system, 4.0, _base(), cols, sets[0], chunk=4, fn_cache=cache)
    (entry,) = cache.values()
    assert hasattr(entry, "result")  # a Future until evaluate takes it
    ahead = [tu.evaluate(system, 4.0, _base(), cols, v, chunk=4, fn_cache=cache) for v in sets]
    assert not hasattr(next(iter(cache.values())), "result")
    here = [tu.evaluate(system, 4.0, _base(), cols, v, chunk=4) for v in sets]
    for a, b in zip(ahead, here):
        assert set(a) == set(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(ahead[0]["cost"], ahead[1]["cost"])
    # other shapes through the same cache (another chunk, fewer scenarios): the jitted program
    other = tu.evaluate(system, 4.0, _base(), cols, sets[0], chunk=2, fn_cache=cache)
    np.testing.assert_array_equal(other["cost"], ahead[0]["cost"])
    few = {k: v[:3] for k, v in cols.items()}
    np.testing.assert_array_equal(
        tu.evaluate(system, 4.0, _base(), few, sets[0], chunk=4, fn_cache=cache)["cost"],
        tu.evaluate(system, 4.0, _base(), few, sets[0], chunk=4)["cost"])


def test_reparameterisations():
    z = jnp.asarray(0.0)
    for tr in ("log", "softplus", "identity"):
        assert float(tu.to_value(tu.ParamSpec("controller.kp", 2e-3, tr), z)) == pytest.approx(2e-3)
    s = tu.ParamSpec("controller.p0", 2.0, "sigmoid", 0.5, 5.0)
    assert float(tu.to_value(s, z)) == pytest.approx(2.0)
    for zz in (-50.0, 50.0):
        v = float(tu.to_value(s, jnp.asarray(zz)))
        assert 0.5 <= v <= 5.0
        assert float(tu.to_value(tu.ParamSpec("controller.kp", 1e-3, "log"), zz)) > 0
        assert float(tu.to_value(tu.ParamSpec("controller.kp", 1e-3, "softplus"), zz)) >= 0
    with pytest.raises(FpjaxInputError, match="init must be > 0"):
        tu.check_specs([tu.ParamSpec("controller.kp", -1.0, "log")])
    with pytest.raises(FpjaxInputError, match="low < init < high"):
        tu.check_specs([tu.ParamSpec("controller.p0", 9.0, "sigmoid", 0.5, 5.0)])
    with pytest.raises(FpjaxInputError, match="both tuned and sampled"):
        tu.check_specs([tu.ParamSpec("plant.h", 1.0)], sampled=("plant.h",))
    with pytest.raises(FpjaxInputError, match="not a tunable"):
        tu.check_specs([tu.ParamSpec("controller.kq", 1.0)])


def test_risk_measures_and_soft_cap():
    L = jnp.asarray([1.0, 7.0, 3.0, 9.0, 2.0, 4.0, 8.0, 5.0])
    nums = tu.objective_nums(alpha=0.75, tau=0.01)
    assert float(tu.aggregate(L, "cvar", nums)) == pytest.approx(8.5)  # worst 2 of 8
    assert float(tu.aggregate(L, "cvar", nums._replace(alpha=jnp.asarray(0.0)))) == \
        pytest.approx(float(jnp.mean(L)))
    # fractional tail: worst 2.5 samples = (9 + 8 + 0.5 * 7) / 2.5
    assert float(tu.aggregate(L, "cvar", nums._replace(alpha=jnp.asarray(1 - 2.5 / 8)))) == \
        pytest.approx((9 + 8 + 3.5) / 2.5)
    assert tu.cvar_np(np.asarray(L), 0.75) == pytest.approx(8.5)
    assert float(tu.aggregate(L, "lse", nums)) == pytest.approx(9.0 - 0.01 * math.log(8), abs=1e-6)
    hot = float(tu.aggregate(L, "lse", nums._replace(tau=jnp.asarray(1e4))))
    assert hot == pytest.approx(float(jnp.mean(L)), rel=1e-3)
    g = jax.grad(lambda L: tu.aggregate(L, "cvar", nums))(L)
    assert np.allclose(np.asarray(g), [0, 0, 0, .5, 0, 0, .5, 0])
    cap = jnp.asarray(10.0)
    f = lambda J: tu.soft_cap(J, cap)  # noqa: E731
    assert float(f(jnp.asarray(5.0))) == 5.0
    assert float(f(jnp.asarray(10.0 * math.e))) == pytest.approx(20.0)
    assert float(jax.grad(f)(jnp.asarray(10.0 - 1e-9))) == pytest.approx(1.0)
    assert float(jax.grad(f)(jnp.asarray(10.0 + 1e-9))) == pytest.approx(1.0)
    assert np.isfinite(float(jax.grad(f)(jnp.asarray(1e300))))


def test_sampler_reproducible_and_in_range():
    sampler, lo, hi = tu.sampler_of({"plant.h": (0.5, 1.5), "disturbance.d": (0.0, 10.0)})
    a = tu.sample_columns(sampler, jax.random.PRNGKey(7), 64, lo, hi)
    b = tu.sample_columns(sampler, jax.random.PRNGKey(7), 64, lo, hi)
    assert np.array_equal(np.asarray(a["plant.h"]), np.asarray(b["plant.h"]))
    assert np.asarray(a["plant.h"]).min() >= 0.5 and np.asarray(a["plant.h"]).max() <= 1.5
    assert np.array_equal(np.asarray(a["controller.h"]), np.asarray(a["plant.h"]))  # ĥ = h
    with pytest.raises(FpjaxInputError, match="low <= high"):
        tu.sampler_of({"plant.h": (1.5, 0.5)})
    with pytest.raises(FpjaxInputError, match="not a scalar setting"):
        tu.sampler_of({"plant.hh": (0.5, 1.5)})


# ------------------------------------------------------------------------------------------
# The Hydra app
# ------------------------------------------------------------------------------------------
def _compose(name, overrides, extra_dir=None):
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir

    if extra_dir is not None:
        overrides = overrides + [f"hydra.searchpath=[file://{extra_dir}]"]
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose(name, overrides=overrides)


def test_configs_compose():
    cfg = _compose("tune", [])
    assert cfg.controller.name == "proposed" and cfg.tune.risk == "cvar"
    assert set(cfg.tune.params.controller) == {"kp", "ki"}
    cfg = _compose("tune", ["tune/params=gains_observer", "tune/optimizer=adam_cosine"])
    assert set(cfg.tune.params.controller) == {"kp", "ki", "p0"}
    opt = _compose("tune_optuna", [])
    assert opt.mode == "evaluate" and opt.tune.fresh is False and opt.tune.cap is not None


def test_bad_setting_is_a_clear_error():
    from fpjax.cli.tune import run_cfg

    cfg = _compose("tune", ["tune.uncertainty.ranges.plant.h=[0.5,3.0]"])
    with pytest.raises(FpjaxInputError, match="h_max"):
        run_cfg(cfg)
    cfg = _compose("tune", ["tune.risk=worst"])
    with pytest.raises(FpjaxInputError, match="tune.risk"):
        run_cfg(cfg)


@pytest.mark.slow
@pytest.mark.loose_promotion
def test_app_end_to_end_and_tuned_file_accepted_by_sim(tmp_path):
    """fpjax-tune (PI, tiny) writes its outputs; fpjax-sim runs the tuned file via +tuned=."""
    from fpjax.cli.tune import run_cfg

    cfg = _compose("tune", ["controller=pi", "T=4", "tune.steps=3", "tune.batch=4", "eval.n=6",
                            "tune.log_every=0", "tune.uncertainty.ranges.plant.h=[0.8,1.2]"])
    obj = run_cfg(cfg, tmp_path)
    assert np.isfinite(obj)
    for f in ("loss_curve.png", "before_after.png", "history.json", "metrics_before_after.json",
              "metrics_before_after.csv", "tuned/tuned.yaml"):
        assert (tmp_path / f).is_file(), f
    tuned = yaml.safe_load((tmp_path / "tuned/tuned.yaml").read_text())
    scfg = _compose("sim", ["+tuned=tuned", "T=2", "record_every=0", "plots=false"],
                    extra_dir=tmp_path)
    assert scfg.controller.name == "pi"
    assert float(scfg.controller.kp) == pytest.approx(tuned["controller"]["kp"])
    assert float(scfg.controller.ki) == pytest.approx(tuned["controller"]["ki"])
    from fpjax.cli import sim as sim_cli

    entries = sim_cli.execute(scfg, tmp_path / "sim")
    assert entries[0]["settings"]["controller.kp"] == pytest.approx(tuned["controller"]["kp"])
