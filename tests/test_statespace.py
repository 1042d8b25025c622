"""The state-space family: Table II as a 1-state plant reproduces the scalar family, an n = 2
oracle (the standard predictor with an exact model is the delay-free loop shifted by h), the
unstable plant's stability by growth rate, one compile across numeric values, bad input."""
from pathlib import Path

import jax
import numpy as np
import pytest
import scipy.linalg
from hydra import compose, initialize_config_dir

from fpjax import families
from fpjax.cli.common import plant_kind
from fpjax.cli.paths import config_dir
from fpjax.families.statespace import derived_reference, rule_gains
from fpjax.simulate import simulate, simulate_batch
from fpjax.validate import FpjaxInputError

CFG = Path(config_dir())
SS = families.get("statespace")
SERVO_A = [[0.0, 1.0], [0.0, -59.223671168380626]]
SERVO_B = [[0.0], [2121.7940775616407]]
SERVO = {"plant.A": SERVO_A, "plant.B": SERVO_B, "plant.C": [[1.0, 0.0]], "plant.h": 0.05,
         "controller.lam": 20.0, "reference.levels": [0.0, 1.0], "reference.times": [0.2],
         "reference.amp": 0.2, "reference.omega": 3.0}
PENDULUM = {"plant.A": [[0.0, 1.0], [9.81, 0.0]], "plant.B": [[0.0], [1.0]],
            "plant.C": [[1.0, 0.0]], "plant.h": 0.1, "controller.lam": 5.0,
            "controller.p0": 10.0, "reference.levels": [0.0, 0.2], "reference.times": [1.0]}


def _compose(name, *overrides):
    with initialize_config_dir(config_dir=str(CFG), version_base=None):
        return compose(config_name=name, overrides=list(overrides))


def _params_from_cfg(cfg, scheme):
    kind = plant_kind(cfg)
    values = kind.complete(kind.values(cfg), cfg)
    kind.check_values(values, cfg)
    params = kind.make_params(values)
    kind.family.check_params(params, kind.structure(cfg), scheme)
    return kind, params


def test_dcmotor_ss_reproduces_the_scalar_family_on_the_paper_sine():
    """[4] on the sine, experiment=paper_dcmotor_sine, from both families' YAML: the params are
    the same numbers, and rms e / e1 (17.17 / 11.48 r/min in the README) agree to 1e-9."""
    res = {}
    for plant in ("dcmotor", "dcmotor_ss"):
        cfg = _compose("sim", f"plant={plant}", "experiment=paper_dcmotor_sine",
                       "controller=lechappe")
        assert cfg.plant.name == plant       # the experiment does not force plant=dcmotor
        kind, params = _params_from_cfg(cfg, "lechappe")
        assert kind.name == ("scalar" if plant == "dcmotor" else "statespace")
        res[plant] = (kind, params)
    p_sc, p_ss = res["dcmotor"][1], res["dcmotor_ss"][1]
    for a, b in zip(jax.tree.leaves(p_sc), jax.tree.leaves(p_ss)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    kind, _ = res["dcmotor_ss"]
    loop = kind.system(cfg, "lechappe")
    run = jax.jit(lambda p: simulate(loop, p, 100.0, stability=False).metrics)
    m_sc, m_ss = run(p_sc), run(p_ss)
    for name in ("rms_e_tail", "rms_e1_tail"):
        np.testing.assert_allclose(np.asarray(getattr(m_ss, name)),
                                   np.asarray(getattr(m_sc, name)), rtol=1e-9)
    assert round(float(m_ss.rms_e_tail[0]), 2) == 17.17
    assert round(float(m_ss.rms_e1_tail[0]), 2) == 11.48


def test_rule_places_every_pole_of_the_augmented_delay_free_loop_at_minus_lambda():
    A, B, C = np.array(SERVO_A), np.array(SERVO_B), np.array([[1.0, 0.0]])
    lam = 20.0
    kp, ki = (np.asarray(v) for v in rule_gains(jax.numpy.asarray(A), jax.numpy.asarray(B),
                                                jax.numpy.asarray(C), lam))
    kz = ki[:, :1]                                   # ki = k_z C
    np.testing.assert_allclose(ki, kz @ C, atol=0)
    Acl = np.block([[A - B @ kp, -B @ kz], [C, np.zeros((1, 1))]])
    np.testing.assert_allclose(np.poly(Acl), np.poly([-lam] * 3), rtol=1e-9)
    # m = n without C: each state's error a double pole at -λ
    A2 = np.array([[0.3, 1.0], [-2.0, -1.0]])
    B2 = np.array([[1.0, 0.5], [0.2, 2.0]])
    kp2, ki2 = (np.asarray(v) for v in rule_gains(jax.numpy.asarray(A2),
                                                  jax.numpy.asarray(B2), None, 3.0))
    Acl2 = np.block([[A2 - B2 @ kp2, -B2 @ ki2], [np.eye(2), np.zeros((2, 2))]])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(Acl2).real), [-3.0] * 4, atol=1e-6)


def test_derived_reference_is_a_trajectory_of_the_plant_with_the_given_output():
    from fpjax.reference import reference

    fam = SS.for_plant(np.array(SERVO_A), np.array(SERVO_B), np.array([[1.0, 0.0]]))
    p = fam.make_params(fam.complete({k: v for k, v in SERVO.items()
                                      if k not in ("plant.A", "plant.B", "plant.C")}))
    A, B = np.array(SERVO_A), np.array(SERVO_B)
    Bp = np.linalg.pinv(B)
    for t in (0.1, 0.37, 1.3):
        x, dx = (np.asarray(v) for v in reference(p.reference, t))
        y = (1.0 if t >= 0.2 else 0.0) + 0.2 * np.sin(3.0 * t)
        np.testing.assert_allclose(x[0], y, rtol=1e-12)          # C x_r = y_r
        resid = dx - A @ x                                        # x_r' - A x_r ∈ range(B)
        np.testing.assert_allclose(resid, B @ (Bp @ resid), atol=1e-9)
    # the pendulum has no integrator: its levels need u* ≠ 0, the same algebra
    lv, amp, ph = derived_reference(*(jax.numpy.asarray(np.array(PENDULUM[k]))
                                      for k in ("plant.A", "plant.B", "plant.C")),
                                    jax.numpy.asarray([[0.0, 0.2]]),
                                    jax.numpy.asarray([0.1]), 2.0, jax.numpy.asarray([0.3]))
    np.testing.assert_allclose(np.asarray(lv), [[0.0, 0.2], [0.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(np.asarray(amp), [0.1, 0.2], rtol=1e-12)   # θ, θ' = ω θ
    np.testing.assert_allclose(np.asarray(ph), [0.3, 0.3 + np.pi / 2], rtol=1e-12)


def test_standard_predictor_with_exact_model_is_the_delay_free_loop_shifted_by_h():
    """n = 2 oracle: with ĥ = h = N dt, no disturbance and an exact model, the standard
    prediction is x(t + h), so the plant's state is the delay-free sampled loop delayed by N
    steps; here the delay-free loop is an independent NumPy recursion with SciPy's expm."""
    dt, N, K = 1e-3, 50, 400
    loop, p = SS.make("fsa", SERVO, h_max=0.2, dt=dt)
    tr = jax.jit(lambda q: simulate(loop, q, (N + K) * dt, record_every=1,
                                    stability=False).trace)(p)
    x = np.asarray(tr.x)
    A, B = np.array(SERVO_A), np.array(SERVO_B)
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * dt)
    Phi, Gam = M[:2, :2], M[:2, 2:]
    kp, ki = np.asarray(p.gains.kp), np.asarray(p.gains.ki)
    ref = p.reference
    lv, tm = np.asarray(ref.levels), np.asarray(ref.times)
    amp, om, ph = (np.asarray(v) for v in (ref.amp, ref.omega, ref.phase))
    Bp = np.linalg.solve(B.T @ B, B.T)
    z, integ = np.zeros(2), np.zeros(2)
    for k in range(K):
        t = k * dt
        r = lv[:, 0] + (lv[:, 1] - lv[:, 0]) * (t >= tm[0]) + amp * np.sin(om * t + ph)
        np.testing.assert_allclose(x[k + N], z, rtol=1e-9, atol=1e-12)
        err = z - r
        integ = integ + dt * err
        u = -kp @ err - ki @ integ - Bp @ (A @ r)
        z = Phi @ z + Gam @ u
    assert np.max(np.abs(x[N + K // 2:, 0])) > 0.5      # it did move (the step to 1 rad)


@pytest.mark.slow
def test_unstable_plant_is_stable_nominally_and_destabilised_by_delay_mismatch():
    """The linearised pendulum (open-loop poles ±3.13 1/s), proposed scheme: σ < 0 with ĥ = h,
    σ > 0 (measured growth, not only divergence) with ĥ = 0.8 h."""
    fam = SS.for_plant(*(np.array(PENDULUM[k]) for k in ("plant.A", "plant.B", "plant.C")))
    vals = fam.complete({k: v for k, v in PENDULUM.items()
                         if k not in ("plant.A", "plant.B", "plant.C")})
    cols = {k: np.stack([np.asarray(v, float)] * 2) for k, v in vals.items()}
    cols["controller.h"] = np.array([0.1, 0.08])
    P = fam.make_batch(cols)
    s = fam.check_structure({"h_max": 0.3, "controller.r": 1}, ["proposed"])
    fam.check_params(P, s, "proposed", batched=True)
    loop = fam.system("proposed", s)
    m = jax.jit(lambda q: simulate_batch(loop, q, 20.0).metrics)(P)
    sigma, verdict = np.asarray(m.growth_rate), np.asarray(m.verdict)
    assert sigma[0] < -1.0 and verdict[0] == 0, sigma
    assert sigma[1] > 0.1 and verdict[1] == 2, sigma
    assert not bool(m.diverged[0])


def test_no_recompilation_across_matrix_entries_and_uncertainty_knobs():
    fam = SS.for_plant(np.array(SERVO_A), np.array(SERVO_B), np.array([[1.0, 0.0]]))
    base = fam.complete({"plant.h": 0.02, "controller.lam": 20.0, "reference.levels": [1.0]})
    loop = fam.system("lechappe", fam.structure({"h_max": 0.05}))
    fn = jax.jit(lambda c: simulate_batch(loop, fam.make_batch(c), 0.1,
                                          stability=False).metrics.iae)

    def cols(**over):
        c = {k: np.stack([np.asarray(v, float)] * 3) for k, v in base.items()}
        c.update({k: np.asarray(v, float) for k, v in over.items()})
        return c

    a = fn(cols())
    b = fn(cols(**{"plant.A.1.1": [-50.0, -59.0, -70.0], "plant.dA.1.0": [0.0, -1.0, 1.0],
                   "plant.dB_rel.1.0": [0.1, -0.2, 0.3], "plant.C.0.1": [0.0, 0.01, 0.02]}))
    assert fn._cache_size() == 1
    assert not np.allclose(np.asarray(a), np.asarray(b))


class _StandIn:
    """What python-control's StateSpace offers: .A .B .C .D."""

    def __init__(self, A, B, C, D):
        self.A, self.B, self.C, self.D = A, B, C, D


def test_python_control_like_objects_and_arrays_give_the_same_params():
    A, B, C = np.array(SERVO_A), np.array(SERVO_B), np.array([[1.0, 0.0]])
    fam = SS.for_plant(_StandIn(A, B, C, np.zeros((1, 1))))
    assert fam.dims == (2, 1, 1, True)
    rest = {k: v for k, v in SERVO.items() if k not in ("plant.A", "plant.B", "plant.C")}
    p1 = fam.make_params(fam.complete(rest))
    _, p2 = SS.make("lechappe", SERVO, h_max=0.2)            # unbound: binds from the values
    for x, y in zip(jax.tree.leaves(p1), jax.tree.leaves(p2)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # an identity C (python-control's default output) means "track the state"
    assert SS.for_plant(_StandIn(A, B, np.eye(2), np.zeros((2, 1)))).dims == (2, 1, 2, False)
    with pytest.raises(FpjaxInputError, match="D = 0"):
        SS.for_plant(_StandIn(A, B, C, np.ones((1, 1))))


@pytest.mark.parametrize("change, words", [
    ({"plant.A": [[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]}, "plant.A must be square"),
    ({"plant.B": [[0.0], [1.0], [2.0]]}, "plant.B must have n = 2 rows"),
    ({"plant.C": [[1.0, 0.0, 0.0]]}, "plant.C must have n = 2 columns"),
    ({"plant.C": [[1.0, 0.0], [0.0, 1.0]]}, "plant.C has 2 row"),
    ({"plant.dA": [[0.0, 0.1]]}, "plant.dA must be 2×2"),
    ({"controller.kp": [[1.0]]}, "controller.kp must be 1×2"),
    ({"plant.x0": [0.0, 0.0, 1.0]}, "plant.x0 must have 2 entries"),
    ({"disturbance.d": 5.0}, r"disturbance.d must have 2 entries.*disturbance=none"),
    ({"plant.dA.2.0": 0.1}, r"plant.dA.2.0 \(the plant has n = 2 states"),
    ({"controller.kp": [[1.0, 0.1]]}, "give both gain matrices"),
    ({"reference.omega": [1.0, 2.0]}, "reference.omega needs 1 number"),
    ({"plant.C": None, "reference.levels": None, "reference.amp": None,   # m = 1 < n, no C
      "reference.omega": None,
      "reference.levels.0": [0.0, 1.0], "reference.levels.1": [0.0, 0.0]},
     "controller.kp: no finite gain"),
    ({"plant.C": [[0.0, 1.0]]}, "plant.C: the state reference cannot be derived"),
])
def test_bad_input_is_refused_before_compiling_with_the_setting_named(change, words):
    vals = {k: v for k, v in {**SERVO, **change}.items() if v is not None}
    with pytest.raises((FpjaxInputError, KeyError), match=words):
        SS.make("lechappe", vals, h_max=0.2)


def test_a_relative_error_of_a_zero_entry_is_refused_as_having_no_effect():
    fam = families.get("statespace").for_plant([[0.0, 1.0], [0.0, -59.2]], [[0.0], [2121.8]],
                                                [[1.0, 0.0]])
    base = {"plant.h": 0.05, "reference.levels": [0.0, 1.0], "reference.times": [0.5]}
    fam.make("lechappe", {**base, "plant.dA_rel.1.1": 0.3}, h_max=0.2)  # a nonzero entry
    for k, fix in (("plant.dA_rel.0.0", "plant.dA.0.0"), ("plant.dB_rel.0.0", "plant.dB.0.0")):
        with pytest.raises(FpjaxInputError, match=rf"{k}=0.5 has no effect: the nominal .* is "
                                                  rf"0.*use {fix} for an absolute error"):
            fam.make("lechappe", {**base, k: 0.5}, h_max=0.2)


def test_rank_deficient_b_is_refused_with_the_setting_named():
    vals = {"plant.A": [[0.0, 1.0], [-1.0, -1.0]], "plant.B": [[1.0, 2.0], [2.0, 4.0]],
            "plant.h": 0.1, "controller.kp": [[1.0, 0.0], [0.0, 1.0]],
            "controller.ki": [[0.0, 0.0], [0.0, 0.0]],
            "reference.levels.0": [0.0], "reference.levels.1": [0.0]}
    with pytest.raises(FpjaxInputError, match="plant.B has rank 1 < m = 2"):
        SS.make("lechappe", vals)


def test_config_matrices_are_lists_of_rows_and_uncertainty_entries_are_axes():
    with pytest.raises(FpjaxInputError, match=r"plant.dA_rel must be written as a list of rows"):
        plant_kind(_compose("sim", "plant=dcmotor_ss", "+plant.dA_rel=0.1"))
    with pytest.raises(FpjaxInputError, match=r"plant.A must be a matrix of numbers"):
        plant_kind(_compose("sim", "plant=servo", "disturbance=none", "plant.A=[[0,1],[0]]"))
    cfg = _compose("sim", "plant=servo", "disturbance=none")
    kind = plant_kind(cfg)
    assert kind.name == "statespace" and kind.family.dims == (2, 1, 1, True)
    assert {"plant.dA_rel.1.1", "plant.dB_rel.1.0", "plant.dA.0.1", "plant.A.1.1",
            "plant.x0.1"} <= set(kind.table.axis_names({"plant.x0": 2}))
    with pytest.raises(FpjaxInputError, match="disturbance.d must have 2 entries"):
        plant_kind(_compose("sim", "plant=servo"))             # Table II's d = 5 is one number


@pytest.mark.slow
@pytest.mark.parametrize("study", ["unstable_mc"])  # servo_map: its own test below
def test_studies_run_from_the_cli_with_a_report(study, tmp_path, sweep_cli):
    # a smoke run of the study's config: σ from the CLI is in the servo_map test
    over = {"unstable_mc": ["sweep.samples=4", "sweep.stability=false",
                            "report.trajectories=0"]}[study]
    out = tmp_path / study
    sweep_cli(tmp_path, f"study={study}", *over, f"hydra.run.dir={out}")
    assert (out / "report.md").is_file() and (out / "results.csv").is_file()


def test_block_delay_lines_give_the_per_step_numbers_on_a_two_state_plant():
    """fpjax-sweep runs state-space studies with delay lines in blocks (sim.block=auto): the
    same rows as per-step lines, to round-off."""
    from fpjax.simulate import simulate as sim

    fam = SS.for_plant(np.array(SERVO_A), np.array(SERVO_B), np.array([[1.0, 0.0]]))
    p = fam.make_params(fam.complete({k: v for k, v in SERVO.items()
                                      if k not in ("plant.A", "plant.B", "plant.C")}
                                     | {"controller.h": 0.045, "plant.dB_rel.1.0": 0.1}))
    s = fam.structure({"h_max": 0.2, "controller.r": 1})
    fam.check_params(p, s, "proposed", block=8)
    out = {}
    for block in (0, 8):
        loop = fam.system("proposed", s, block=block)
        out[block] = jax.jit(lambda q, loop=loop: sim(loop, q, 0.4, stability=False)
                             .metrics)(p)
    for name in ("rms_e_tail", "iae", "ise"):
        np.testing.assert_allclose(np.asarray(getattr(out[8], name)),
                                   np.asarray(getattr(out[0], name)), rtol=1e-9)


@pytest.mark.slow
def test_servo_study_from_python_gives_the_cli_rows(tmp_path, sweep_cli):
    """study=servo_map (four cells) runs from the CLI with a report, and through the Hydra-free
    study API, with a report, gives the same rows as fpjax-sweep."""
    from fpjax.studies import SweepSpec, run_sweep

    axes = {"plant.h": ["linspace", 0.02, 0.06, 2], "controller.h_ratio": ["values", 0.8, 1.0]}
    cli = tmp_path / "cli"
    # the CLI in this process (its devices): the API run below reuses its compiled loops
    # (rows across device counts: test_sweep's killed-sweep test)
    sweep_cli(tmp_path, "study=servo_map", "sweep.axes.plant.h=[linspace,0.02,0.06,2]",
              "sweep.axes.controller.h_ratio=[values,0.8,1.0]", "report.trajectories=2",
              f"hydra.run.dir={cli}")
    assert (cli / "report.md").is_file() and (cli / "results.csv").is_file()
    A = [[0.0, 1.0], [0.0, -59.223671168380626]]
    fam = families.get("statespace").for_plant(A, [[0.0], [2121.7940775616407]], [[1.0, 0.0]])
    spec = SweepSpec(
        family=fam, scheme="lechappe", T=3.0, axes=axes,
        values={"plant.h": 0.05, "controller.lam": 20.0,
                "reference.levels": [0.0, 1.0], "reference.times": [0.5],
                "reference.amp": 0.2, "reference.omega": 3.0},
        structure={"dt": 1e-3, "h_max": 0.2},  # (the study's r = 1: lechappe has no
        report={"trajectories": 2, "worst": 4})  # disturbance predictor to read it)
    py = tmp_path / "py"
    run_sweep(spec, py)
    assert (py / "report.md").is_file()
    with np.load(cli / "results.npz") as a, np.load(py / "results.npz") as b:
        assert set(a.files) == set(b.files) and "growth_rate" in a.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
