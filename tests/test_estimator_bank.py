"""The ``bank`` delay estimator (fpjax.estimator): a bank of exactly discretised models over
candidate delays sharing one least-squares estimate of the plant's parameters. Fast settings
(dt = 0.02 s, horizons of 20-30 s); the compiled loops are shared through module fixtures."""
import jax
import numpy as np
import pytest

import fpjax
from fpjax.estimator import bank_steps, estimator, estimator_params
from fpjax.families.scalar import FAMILY
from fpjax.validate import FpjaxInputError

DT, H_MAX, CAND = 0.02, 1.0, 51  # grid: every step in [0, 1] s
A, B = -0.9090909090909091, 812.7272727272727


def _values(est="bank", **over):
    v = {"plant.a": A, "plant.b": B, "plant.da_rel": 0.0, "plant.db_rel": 0.0,
         "disturbance.d": 0.0, "plant.h": 0.6, "controller.h": 0.4,
         "reference.levels": [700.0], "reference.amp": 100.0, "reference.omega": 0.3,
         "plant.delay.levels": [0.8], "plant.delay.times": [12.0],
         "estimator.h_max": H_MAX}
    if est == "bank":  # (the bank's own: refused on another estimator, which never reads it)
        v["estimator.mu"] = 0.98  # a 1-s error window at dt = 0.02 s (0.99 at dt = 0.01 s)
    v.update(over)
    return v


def _structure(est, **over):
    return dict(estimator__name=est, plant__delay__varying=True, dt=DT, h_max=H_MAX, **over)


class _Runner:
    """One compiled loop per structure; ``run(values)`` reuses it (traces counted)."""

    def __init__(self, scheme, est, T, **structure):
        self.structure = _structure(est, **structure)
        self.scheme = scheme
        self.est = est
        self.loop, _ = FAMILY.make(scheme, _values(est), **self.structure)
        self.traces = 0

        def sim(p):
            self.traces += 1
            return FAMILY.simulate(self.loop, p, T, record_every=1, stability=False)

        self.fn = jax.jit(sim)

    def params(self, **over):
        return FAMILY.make(self.scheme, _values(self.est, **over), **self.structure)[1]

    def run(self, **over):
        res = self.fn(self.params(**over))
        tr = res.trace
        return (res.metrics, np.ravel(np.asarray(tr.t)), np.ravel(np.asarray(tr.h)),
                np.ravel(np.asarray(tr.h_hat)))


@pytest.fixture(scope="module")
def bank():
    return _Runner("lechappe", "bank", 24.0, estimator__candidates=CAND)


@pytest.fixture(scope="module")
def gradient():
    return _Runner("lechappe", "gradient", 24.0)


def _settled(t, h, hh, t0, t1, tol=0.02):
    w = (t >= t0) & (t < t1)
    return np.max(np.abs(hh[w] - h[w]) / h[w])


GRID = H_MAX / (CAND - 1)  # the bank's grid step [s]


def _within(t, h, hh, t0, t1):
    """ĥ within 2 % of h or one grid step, whichever is larger, over [t0, t1)."""
    w = (t >= t0) & (t < t1)
    return bool(np.all(np.abs(hh[w] - h[w]) <= np.maximum(0.02 * h[w], GRID) + 1e-9))


def test_grid_is_uniform_on_multiples_of_dt():
    ep = estimator_params(h_min=0.1, h_max=1.0)
    N, S = bank_steps(ep, DT, 10)
    np.testing.assert_array_equal(np.asarray(N), 5 + 5 * np.arange(10))
    assert float(S) == 5.0


def test_exact_model_converges_to_the_true_delay(bank):
    """Δa = Δb = d = 0, ĥ(0) = 0.4 s against h = 0.6 s, then a step to 0.8 s at 12 s: ĥ within
    2 % of h (or one grid step, whichever is larger) within 5 s of the start and of the step,
    and it stays there."""
    m, t, h, hh = bank.run()
    assert not bool(np.ravel(m.diverged)[0])
    assert abs(hh[0] - 0.4) < 1e-12
    assert _within(t, h, hh, 5.0, 12.0)
    assert _within(t, h, hh, 17.0, 24.0)
    assert float(np.ravel(m.unexcited_tail)[0]) == 0.0


def test_under_plant_uncertainty_bank_converges_where_gradient_does_not(bank, gradient):
    """Δa = -0.2 a, Δb = +0.2 b, d = 5 (Table II's uncertainty): the bank still settles to
    2 % (or one grid step) within 5 s of each change; the nominal-model gradient estimator is
    off by more."""
    unc = {"plant.da_rel": -0.2, "plant.db_rel": 0.2, "disturbance.d": 5.0}
    m, t, h, hh = bank.run(**unc)
    assert not bool(np.ravel(m.diverged)[0])
    assert _within(t, h, hh, 5.0, 12.0)
    assert _within(t, h, hh, 17.0, 24.0)
    mg, tg, hg, hhg = gradient.run(**unc)
    worst = max(_settled(tg, hg, hhg, 5.0, 12.0), _settled(tg, hg, hhg, 17.0, 24.0))
    assert bool(np.ravel(mg.diverged)[0]) or worst > 0.05


def test_constant_input_holds_and_says_it_had_no_excitation(bank):
    """The loop at rest on a constant reference (x0 on it, the input history at the exact
    model's equilibrium, no disturbance, no delay step): the input stays constant, the
    information never leaves a line, ĥ holds its initial value and the metric says the whole
    tail had no excitation."""
    u_eq = -A * 700.0 / B
    m, t, h, hh = bank.run(**{"reference.amp": 0.0, "reference.omega": 0.0, "plant.x0": 700.0,
                              "plant.u_hist": u_eq, "plant.delay.levels": [0.6]})
    assert not bool(np.ravel(m.diverged)[0])
    np.testing.assert_array_equal(hh, np.full_like(hh, 0.4))
    assert float(np.ravel(m.unexcited_tail)[0]) == 1.0


def test_no_recompilation_across_gain_values(bank):
    bank.run()
    n = bank.traces
    for g in ({"estimator.lam": 0.999, "estimator.mu": 0.98},
              {"estimator.hyst": 0.5, "estimator.floor": 1e-6, "estimator.ridge": 1e-8},
              {"estimator.info_min": 0.5, "plant.da_rel": 0.1, "plant.h": 0.5}):
        bank.run(**g)
    assert bank.traces == n


def test_gains_reach_the_estimate(bank):
    """A threshold of excitation no loop reaches holds ĥ at its initial value."""
    _, _, _, hh = bank.run(**{"estimator.info_min": 0.999})
    assert np.all(hh == 0.4)


@pytest.mark.parametrize("over,match", [
    ({"estimator.h_min": -0.1}, "estimator.h_min"),
    ({"estimator.h_max": 1.5}, "estimator.h_max"),
    ({"estimator.lam": 0.0}, r"estimator.lam=\S+ .* \(0, 1\]"),
    ({"estimator.lam": 1.01}, r"estimator.lam=\S+ .* \(0, 1\]"),
    ({"estimator.mu": -0.5}, r"estimator.mu=\S+ .* \(0, 1\]"),
    ({"estimator.ridge": 0.0}, "estimator.ridge"),
    ({"estimator.h_min": 0.3, "estimator.h_max": 0.9}, "estimator.candidates"),
])
def test_bad_settings_are_refused_before_compiling(over, match):
    with pytest.raises(FpjaxInputError, match=match):
        FAMILY.make("lechappe", _values(**over), **_structure("bank", estimator__candidates=CAND))


def test_too_few_candidates_are_refused():
    with pytest.raises(FpjaxInputError, match="estimator.candidates"):
        FAMILY.make("lechappe", _values(), **_structure("bank", estimator__candidates=2))
    with pytest.raises(ValueError, match="estimator_candidates"):
        fpjax.closed_loop("lechappe", n=1, m=1, dt=DT, capacity=60, estimator="bank",
                          estimator_candidates=2)
    with pytest.raises(ValueError, match="candidates"):
        estimator("bank", 1, 1, DT, 60, candidates=1)


def test_state_space_plant_open_loop_converges_under_uncertainty():
    """The bank for any (n, m), driven open loop: a 2-state plant (A+ΔA, B+ΔB, d), a
    persistently exciting input (random steps every 0.5 s), delay 0.30 s, ĥ(0) = 0.10 s,
    nominal model 25 % off: after 15 s ĥ stays within one grid step (dt here) of h, its median
    within 1 %, for the measured states as they are and for seven copies perturbed at round-off
    (relative 1e-15). When it locks on depends on the last bits: the estimator's gates (the fit
    and the switch, thresholds on windowed errors) make the same data lock on after 6.8 s in
    some builds and perturbations and after 13.3 s in others."""
    import jax.numpy as jnp
    import scipy.linalg

    from fpjax.predictor import ModelParams

    dt, cap, K, N_true = DT, 60, 1000, 15
    A0 = np.array([[0.0, 1.0], [-2.0, -1.5]])
    B0 = np.array([[0.0], [1.0]])
    At, Bt, d = 1.25 * A0, 0.75 * B0, np.array([0.0, 0.3])
    M = scipy.linalg.expm(np.block([[At, np.eye(2)], [np.zeros((2, 4))]]) * dt)
    Phi, Gam = M[:2, :2], M[:2, 2:]
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(-1.0, 1.0, K // 25 + 1), 25)[:K, None]
    x = np.zeros((K, 2))
    for k in range(K - 1):
        ud = u[k - N_true] if k >= N_true else np.zeros(1)
        x[k + 1] = Phi @ x[k] + Gam @ (Bt @ ud + d)
    X = np.stack([x] + [x * (1.0 + 1e-15 * rng.standard_normal(x.shape)) for _ in range(7)])
    est = estimator("bank", 2, 1, dt, cap, candidates=CAND)
    ep = estimator_params(h_min=0.0, h_max=1.0)
    c = est.discretise(ep, ModelParams(jnp.asarray(A0), jnp.asarray(B0), jnp.asarray(0.1)))

    def body(s, inp):
        k, xk, up = inp
        s, hh = est.step(c, s, (k, xk, up, 0.0))
        return s, hh

    uprev = jnp.asarray(np.concatenate([np.zeros((1, 1)), u[:-1]]))

    def run(xs):
        s = est.init(c, xs[0], jnp.zeros((1,)))
        return jax.lax.scan(body, s, (jnp.arange(K), xs, uprev))[1]

    hh = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(X)))
    assert np.all(hh[:, 0] == 0.1)
    np.testing.assert_allclose(hh[:, 750:], N_true * dt, rtol=0, atol=dt)
    assert np.all(np.abs(np.median(hh[:, 750:], axis=1) - N_true * dt) < 0.01 * N_true * dt)
