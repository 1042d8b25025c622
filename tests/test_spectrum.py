"""σ from the loop's spectrum (stability="spectrum") against an exact eigenvalue computation.

The exact reference is the dense matrix of the same linear operator, the free loop's map over
one ring rotation (built column by column from unit vectors), its eigenvalues by NumPy,
restricted like the estimate to the leaves the loop updates and to the eigenvectors whose x
trajectory is not zero. For ``pi`` also the continuous PI loop's rightmost root (a 2-state
retarded DDE with one delay) from ``tdcpy``'s spectral solver (skipped where it is absent).
Small dt and short delays keep the states at a few hundred entries; one compiled function per
scheme, shared by the cases through module-scoped fixtures.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fpjax
from fpjax.loops.lti import Params
from fpjax.controller import PIParams
from fpjax.observer import ObserverParams
from fpjax.plant import PlantParams
from fpjax.predictor import ModelParams
from fpjax.presets import DCMOTOR, dcmotor_params
from fpjax.reference import steps_reference
from fpjax.batch import simulator as batch_simulator, stack
from fpjax.simulate import rotation_map, spectrum
from fpjax.stability import (MARGINAL, REACH_TOL, STABLE, UNDETERMINED, UNSTABLE,
                             RESOLVED_TOL)
from fpjax.validate import FpjaxInputError

SCHEMES = ("pi", "fsa", "lechappe", "du", "proposed")
DT = 0.04  # coarse: the dense oracle's matrix has a few hundred rows (eig per cell)
CAP = 2 + int(round(3.0 / DT))  # delays (true and model) up to 3 s
T = 24.0  # >= 8 × the longest delay the buffers hold (the trajectory estimate)
# scalar family (Table II's plant, mismatched): delay × ĥ/h, crossing stable and unstable
SCALAR_GRID = [(h, r) for h in (0.4, 1.0, 2.0) for r in (0.5, 1.0, 1.5)]
# a 2-state servo-like family: x1' = x2, x2' = -2 x2 + 2 (1 + 0.2) u(t - h), PI on x1 (the
# integral of x2 has ki = 0: a mode that never reaches x)
SS_GRID = [(h, r) for h in (0.2, 0.8, 1.4) for r in (0.7, 1.0, 1.3)]


def ss_params(h, ratio, kp=(1.5, 0.5), ki=(0.5, 0.0), dtype=jnp.float64):
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    A = f([[0.0, 1.0], [0.0, -2.0]])
    B = f([[0.0], [2.0]])
    plant = PlantParams(A, B, jnp.zeros_like(A), 0.2 * B, f([0.0, 0.0]), f(h), f([0.0, 0.0]),
                        f([0.0]))
    model = ModelParams(A, B, f(ratio * h))
    ref = steps_reference((1.0,), (), n=2)
    ref = type(ref)(*(f(v) for v in ref))
    obs = ObserverParams(f(1.0), f(10.0), f(1e-3), f(np.asarray(ObserverParams._field_defaults
                                                                ["lam"])))
    return Params(plant, model, PIParams(f([list(kp)]), f([list(ki)])), obs, ref, f(1e6),
                  f(1.0 / 3.0), (), ())


def scalar_params(h, ratio):
    return dcmotor_params(h=h, h_model=ratio * h, p0=1.0)


def exact_parts(loop):
    """Jitted: the dense rotation map (masked), its x samples per unit vector, K."""

    def parts(p):
        apply, v0, mask, K, sample = rotation_map(loop, p)
        E = jnp.eye(v0.shape[0], dtype=v0.dtype) * mask[None, :]
        cols, xs = jax.vmap(apply)(E)
        return (cols * mask[None, :]).T, xs.reshape(v0.shape[0], -1).T

    return jax.jit(parts)


def exact_sigma(parts, p, K):
    """Rightmost eigenvalue of the dense rotation map whose eigenvector reaches x."""
    M, Xs = (np.asarray(a) for a in parts(p))
    w, V = np.linalg.eig(M)
    reach = np.linalg.norm(Xs @ V, axis=0)
    ok = (reach > REACH_TOL * reach.max()) & (np.abs(w) > 0)
    mu = w[ok][np.argmax(np.abs(w[ok]))]
    return np.log(np.abs(mu)) / (K * DT), w, ok


class Case:
    def __init__(self, loop, grid, make):
        self.loop, self.grid = loop, grid
        self.P = stack([make(h, r) for h, r in grid])
        self.K = int(-(-loop.capacity // max(loop.block, 1)) * max(loop.block, 1))
        parts = exact_parts(loop)
        self.exact = np.array([exact_sigma(parts, make(h, r), self.K)[0] for h, r in grid])
        g = jax.jit(jax.vmap(lambda p: spectrum(loop, p)))(self.P)
        self.spec, self.note = g
        self._traj = None

    def trajectory(self):
        if self._traj is None:
            self._traj = batch_simulator(self.loop, T, stability="trajectory")(self.P)[0]
        return self._traj


@pytest.fixture(scope="module", params=SCHEMES)
def scalar_case(request):
    loop = fpjax.closed_loop(request.param, n=1, m=1, dt=DT, capacity=CAP, r=1)
    return Case(loop, SCALAR_GRID, scalar_params)


@pytest.fixture(scope="module", params=SCHEMES)
def ss_case(request):
    loop = fpjax.closed_loop(request.param, n=2, m=1, dt=DT, capacity=CAP, r=1)
    return Case(loop, SS_GRID, ss_params)


def _check_spectrum(case):
    sig = np.asarray(case.spec.rate)
    tol = np.asarray(case.spec.tol)
    ver = np.asarray(case.spec.verdict)
    np.testing.assert_allclose(sig, case.exact, atol=1e-7, rtol=1e-7)
    assert np.all(tol <= 1e-6), tol
    want = np.where(case.exact < -tol, STABLE, np.where(case.exact > tol, UNSTABLE, MARGINAL))
    np.testing.assert_array_equal(ver, want)
    assert np.all(np.asarray(case.note) == 0)


def test_spectrum_equals_the_dense_eigenvalues_scalar(scalar_case):
    _check_spectrum(scalar_case)


def test_the_scalar_grid_crosses_stable_and_unstable():
    """Over the five schemes the scalar grid holds stable and unstable cells (the comparison
    above is not one-sided)."""
    loop = fpjax.closed_loop("lechappe", n=1, m=1, dt=DT, capacity=CAP, r=1)
    K = loop.capacity
    parts = exact_parts(loop)
    s = [exact_sigma(parts, scalar_params(h, r), K)[0] for h, r in SCALAR_GRID]
    assert min(s) < -0.1 and max(s) > 0.01, s


@pytest.mark.slow
def test_spectrum_equals_the_dense_eigenvalues_state_space(ss_case):
    _check_spectrum(ss_case)


def _check_trajectory(case):
    """Where the trajectory estimate decides (stable, unstable) its verdict is the exact one;
    marginal only where the exact root is within 0.02 1/s of the axis; σ within 3 tolerances
    (and 2 %) where it decides."""
    m = case.trajectory()
    sig, tol, ver = (np.asarray(m.growth_rate), np.asarray(m.growth_tol),
                     np.asarray(m.verdict))
    ex = case.exact
    for s, t, v, e, cell in zip(sig, tol, ver, ex, case.grid):
        if v == STABLE:
            assert e < 0, (cell, s, t, e)
        elif v == UNSTABLE:
            assert e > 0, (cell, s, t, e)
        elif v == MARGINAL:
            assert abs(e) < 0.02 and t <= RESOLVED_TOL, (cell, s, t, e)
        if v in (STABLE, UNSTABLE) and t <= 0.05:
            assert abs(s - e) <= 3 * t + 0.02 * abs(e) + 1e-3, (cell, s, t, e)


@pytest.mark.slow
def test_trajectory_estimate_where_it_decides_scalar(scalar_case):
    _check_trajectory(scalar_case)


@pytest.mark.slow
def test_trajectory_estimate_where_it_decides_state_space(ss_case):
    _check_trajectory(ss_case)


def test_fsa_carried_disturbance_leaf_is_no_mode():
    """fsa carries the disturbance prediction it never updates (an eigenvalue 1 that reaches
    x): found structurally and excluded; with it, the dense map has an eigenvalue 1."""
    loop = fpjax.closed_loop("fsa", n=1, m=1, dt=DT, capacity=CAP)
    p = scalar_params(1.0, 1.0)
    mask = np.asarray(jax.jit(lambda q: rotation_map(loop, q)[2])(p))
    assert 0 < np.sum(mask == 0) <= 2  # the leaf d̂ (n = 1 entry), nothing else
    parts = exact_parts(loop)
    s, w, ok = exact_sigma(parts, p, loop.capacity)
    assert s < -0.5  # stable, as the difference of two runs shows (about -0.9 1/s)
    # without the mask the map has the eigenvalue 1 of the frozen leaf
    def unmasked(q):
        apply, v0, _, _, _ = rotation_map(loop, q)
        return jax.vmap(apply)(jnp.eye(v0.shape[0], dtype=v0.dtype))[0].T

    M = np.asarray(jax.jit(unmasked)(p))
    assert np.min(np.abs(np.linalg.eigvals(M) - 1.0)) < 1e-9


def test_spectrum_resolves_omega_beyond_the_rotation_alias():
    """ω of a root far above π / (K dt): the seed's unstable root 1.72 ± 15.7j (r = 2, p0 = 10)
    at dt = 1 ms, K dt = 1.1 s (alias limit 2.9 rad/s)."""
    loop = fpjax.closed_loop("proposed", n=1, m=1, dt=1e-3, capacity=1100, r=2)
    g, note = jax.jit(lambda q: spectrum(loop, q))(dcmotor_params(p0=10.0))
    assert int(g.verdict) == UNSTABLE and int(note) == 0
    assert abs(float(g.rate) - 1.72) <= 0.05 and abs(float(g.freq) - 15.7) <= 0.2


def test_bad_stability_values_fail_before_compiling():
    loop = fpjax.closed_loop("pi", n=1, m=1, dt=DT, capacity=CAP)
    P = stack([scalar_params(0.4, 1.0)])
    with pytest.raises(FpjaxInputError, match="not an option"):
        batch_simulator(loop, T, stability="exact")(P)
    nl = loop._replace(linear=False)
    with pytest.raises(FpjaxInputError, match="linear time-invariant"):
        batch_simulator(nl, T, stability="spectrum")(P)
    vd = fpjax.closed_loop("pi", n=1, m=1, dt=DT, capacity=CAP, varying_delay=True)
    with pytest.raises(FpjaxInputError, match="varies in time"):
        batch_simulator(vd, T, stability="spectrum")(P)


DT_PI = 0.02  # the sampled loop's σ approaches the continuous one's as O(dt)


@pytest.fixture(scope="module")
def pi_case():
    loop = fpjax.closed_loop("pi", n=1, m=1, dt=DT_PI, capacity=2 + int(round(2.2 / DT_PI)))
    pts = [(kp, h) for kp in (1e-3, 2e-3) for h in (0.3, 0.8, 1.4, 2.0)]
    P = stack([dcmotor_params(kp=kp, h=h) for kp, h in pts])
    g, _ = jax.jit(jax.vmap(lambda p: spectrum(loop, p)))(P)
    return pts, np.asarray(g.rate)


def test_pi_spectrum_against_the_continuous_dde_roots(pi_case):
    """The sampled PI loop's σ against the rightmost root of the continuous loop
    x' = a x - b kp x(t-h) - b ki ξ(t-h), ξ' = x (tdcpy's spectral solver), to O(dt)."""
    tdcpy = pytest.importorskip("tdcpy")
    a = DCMOTOR["a"] * (1 + DCMOTOR["da_rel"])
    b = DCMOTOR["b"] * (1 + DCMOTOR["db_rel"])
    ki = 1.0 / DCMOTOR["b"]  # the double-pole rule with λ = 1
    pts, sig = pi_case
    signs = set()
    for (kp, h), s in zip(pts, sig):
        A0 = np.array([[a, 0.0], [1.0, 0.0]])
        A1 = np.array([[-b * kp, -b * ki], [0.0, 0.0]])
        sys_ = tdcpy.RDDE(A=np.stack([A0, A1], axis=-1), hA=np.array([0.0, h]))
        s0 = float(tdcpy.spectral_abscissa(sys_, r=-1.5))  # every rightmost root here > -1 1/s
        assert abs(s - s0) <= 2.0 * DT_PI * (1.0 + abs(s0)), (kp, h, s, s0)
        signs.add(np.sign(s0))
    assert signs == {-1.0, 1.0}


def test_block_lines_have_the_same_spectrum():
    """Block-mode delay lines (D = 5: the ring of 77 slots rounds up to 80, k0 = lcm(77, 5))
    give the spectrum of the per-step lines."""
    P = stack([scalar_params(h, r) for h, r in ((0.4, 1.0), (1.0, 1.5), (2.0, 0.5))])
    out = []
    for block in (0, 5):
        loop = fpjax.closed_loop("du", n=1, m=1, dt=DT, capacity=CAP, r=1, block=block)
        out.append(jax.jit(jax.vmap(lambda p: spectrum(loop, p)))(P)[0])
    np.testing.assert_allclose(np.asarray(out[1].rate), np.asarray(out[0].rate), atol=1e-8)
    np.testing.assert_allclose(np.asarray(out[1].freq), np.asarray(out[0].freq), atol=1e-6)


def test_ritz_values_come_from_one_eigensolver_call_per_matrix():
    """Under vmap (and for a stacked batch) the Ritz values are LAPACK calls on one matrix each:
    jaxlib's batched eigensolver splits a batch over the thread pool the host devices run on,
    which hung with every device of a sweep in it at once (tests/test_parallel.py runs that).
    The values are those of NumPy's eig, matrix by matrix."""
    from fpjax.stability import ritz

    rng = np.random.default_rng(3)
    H = jnp.asarray(rng.normal(size=(6, 9, 8)))
    for f in (jax.jit(jax.vmap(ritz)), jax.jit(ritz)):
        hlo = f.lower(H).as_text()
        calls = [ln for ln in hlo.splitlines() if "dgeev" in ln and "custom_call" in ln]
        assert calls and all("tensor<8x8xf64>" in ln and "tensor<6x8x8xf64>" not in ln
                             for ln in calls), calls
        w, v = f(H)
        for i in range(6):
            wn = np.linalg.eigvals(np.asarray(H[i, :8, :]))
            np.testing.assert_allclose(np.sort_complex(np.asarray(w[i])), np.sort_complex(wn),
                                       rtol=1e-12, atol=1e-12)


def test_a_rotation_that_overflows_is_unstable_not_undetermined():
    """A loop whose free response leaves the float range within one rotation of its buffers
    ([4]'s predictor with kp = -1000 on Table II's motor, dt = 10 ms: the prediction removes
    the delay, so the positive feedback multiplies the state by ~8000 each step): the
    spectrum's Arnoldi data are not finite; σ = +inf, unstable, note overflow, as for a tangent
    that overflows in the trajectory method (it was NaN, 'no mode reaches x')."""
    import fpjax
    from fpjax import families
    from fpjax.stability import NOTES, UNSTABLE

    loop, p = families.get("scalar").make(
        "lechappe", {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.h": 0.5,
                     "reference.levels": [700.0], "controller.kp": -1000.0}, dt=0.01,
        h_max=1.0)
    met = fpjax.simulate(loop, p, 4.0, stability="spectrum").metrics
    assert np.isposinf(float(met.growth_rate)) and int(met.verdict) == UNSTABLE
    assert NOTES[int(met.growth_note)] == "overflow"
