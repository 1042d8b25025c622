"""Online delay estimators on the state-space family (fpjax.families.statespace): the bank on
the 2-state position servo (configs/plant/servo.yaml), closed loop with the proposed scheme,
from Python and from fpjax-sim; bad settings refused before compiling. Short horizons
(dt = 2 ms, T = 6 s); one compiled loop shared through a module fixture."""
import jax
import numpy as np
import pytest

from fpjax.families.statespace import StateSpaceFamily
from fpjax.validate import FpjaxInputError

A = np.array([[0.0, 1.0], [0.0, -59.223671168380626]])
B = np.array([[0.0], [2121.7940775616407]])
C = np.array([[1.0, 0.0]])
DT, H_MAX, CAND, T = 0.002, 0.1, 51, 6.0  # grid: every step in [0, 0.1] s
GRID = H_MAX / (CAND - 1)
H, H0 = 0.05, 0.03  # true delay, initial estimate

FAM = StateSpaceFamily.for_plant(A, B, C)


def _values(**over):
    v = {"plant.h": H, "controller.h": H0, "controller.lam": 5.0,
         "reference.levels": [0.0, 1.0], "reference.times": [4.0], "reference.amp": 0.3,
         "reference.omega": 3.0, "estimator.h_max": H_MAX}
    v.update(over)
    return v


def _structure(**over):
    return {**dict(dt=DT, h_max=H_MAX, controller__r=1, estimator__name="bank",
                   estimator__candidates=CAND), **over}


@pytest.fixture(scope="module")
def servo():
    loop, _ = FAM.make("proposed", _values(), **_structure())
    traces = []

    def sim(p):
        traces.append(1)
        return FAM.simulate(loop, p, T, record_every=1, stability=False)

    fn = jax.jit(sim)

    def run(**over):
        res = fn(FAM.make("proposed", _values(**over), **_structure())[1])
        return res.metrics, np.ravel(np.asarray(res.trace.t)), np.ravel(
            np.asarray(res.trace.h_hat))

    run.traces = traces
    return run


def test_family_offers_the_estimators_with_the_scalar_familys_knobs():
    from fpjax.families.scalar import ESTIMATOR_KNOBS, TABLE

    assert FAM.estimators
    for name in ESTIMATOR_KNOBS + ("estimator.name", "estimator.candidates"):
        assert FAM.table[name] is TABLE[name]  # declared once, shared
    loop, p = FAM.make("proposed", _values(), **_structure())
    assert loop.estimator == "bank" and loop.n == 2
    assert float(p.estimator.h_max) == H_MAX and float(p.model.h) == H0


def test_bank_converges_to_the_true_delay_on_an_exact_two_state_model(servo):
    """No mismatch, a sine on the angle plus a step (persistently exciting): ĥ moves from
    0.03 s to the true 0.05 s with the first response and stays within 2 % of h (or one grid
    step) from 1 s on; the excitation metric says the tail was excited."""
    m, t, hh = servo()
    assert not bool(np.ravel(m.diverged)[0])
    assert hh[0] == H0
    late = t >= 1.0
    assert np.max(np.abs(hh[late] - H)) <= max(0.02 * H, GRID) + 1e-12
    assert float(np.ravel(m.rms_hhat_tail)[0]) < 1e-3
    assert float(np.ravel(m.unexcited_tail)[0]) == 0.0


def test_bank_holds_on_a_constant_input_and_says_it_had_no_excitation(servo):
    """The servo at rest on a zero reference: the input stays 0, ĥ holds its initial value and
    the whole tail is marked unexcited."""
    m, t, hh = servo(**{"reference.levels": [0.0], "reference.times": [],
                        "reference.amp": 0.0, "reference.omega": 0.0})  # (no sine at all)
    assert not bool(np.ravel(m.diverged)[0])
    np.testing.assert_array_equal(hh, np.full_like(hh, H0))
    assert float(np.ravel(m.unexcited_tail)[0]) == 1.0


def test_no_recompilation_across_estimator_gains(servo):
    servo()
    n = len(servo.traces)
    servo(**{"estimator.hyst": 0.5, "estimator.lam": 0.999, "plant.h": 0.04})
    assert len(servo.traces) == n


@pytest.mark.parametrize("over,structure,match", [
    ({"estimator.lam": 0.0}, {}, r"estimator.lam=\S+ .* \(0, 1\]"),
    ({"estimator.h_max": 0.5}, {}, "estimator.h_max"),
    ({"estimator.h_min": 0.02, "estimator.h_max": 0.1}, {}, "estimator.candidates"),
    ({"controller.h": 0.2}, {}, "controller.h"),
    ({"estimator.fit_tol": -0.1}, {}, "estimator.fit_tol"),
    ({}, {"estimator__candidates": 2}, "estimator.candidates"),
    ({}, {"controller__disturbance": "finite_time"}, "controller.disturbance"),
])
def test_bad_settings_are_refused_before_compiling(over, structure, match):
    with pytest.raises(FpjaxInputError, match=match):
        FAM.make("proposed", _values(**over), **_structure(**structure))


@pytest.mark.slow
def test_cli_servo_with_the_bank(tmp_path):
    """fpjax-sim plant=servo estimator=bank: the same run from the config (the servo's own
    config, the bank's config group), ĥ at the true delay at the end."""
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir
    from fpjax.cli.sim import execute

    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        cfg = compose(config_name="sim", overrides=[
            "plant=servo", "controller=proposed", "estimator=bank",
            f"estimator.candidates={CAND}", f"controller.h={H0}", "controller.r=1",
            "controller.lam=5", f"dt={DT}", f"h_max={H_MAX}", "T=3", "reference.levels=[0,1]",
            "reference.times=[2]", "reference.amp=0.3", "reference.omega=3",
            "disturbance=none", "record_every=1", "plots=false", "sim.stability=false"])
    entries = execute(cfg, tmp_path, log=lambda *a: None)
    m = entries[0]["metrics"]
    assert m["unexcited_tail"] == 0.0 and m["rms_hhat_tail"] < 1e-3
    z = np.load(tmp_path / "trajectory.npz")
    assert z["h_hat"][0, 0] == H0
    assert abs(z["h_hat"][0, -1] - H) <= max(0.02 * H, GRID)


@pytest.mark.parametrize("over,match", [
    (["estimator.lam=0"], "estimator.lam"),
    (["estimator.candidates=2"], "estimator.candidates"),
    (["estimator.h_max=0.5"], "estimator.h_max"),
    (["controller.disturbance=finite_time"], "controller.disturbance"),
])
def test_cli_bad_settings_are_refused_in_config_keys(over, match):
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir
    from fpjax.cli.sim import prepare

    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        cfg = compose(config_name="sim", overrides=[
            "plant=servo", "controller=proposed", "estimator=bank", f"dt={DT}",
            f"h_max={H_MAX}", "controller.h=0.03", "disturbance=none", *over])
    with pytest.raises(FpjaxInputError, match=match):
        prepare(cfg)
