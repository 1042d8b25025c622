"""The multirotor UAV loop (seed §IV-B, eqs. 18-19, Fig. 6; the README's UAV section).

Plant (the corrected model (18), 12 states ``x = [p, v, η, η']``, ``η = (φ, θ, ψ)``), all four
virtual inputs ``U = (U1, U2, U3, U4)`` arriving ``h`` late, hover history ``U(t<0) = (g, 0, 0, 0)``:

    v'  = k_T R(η) e3 U1(t-h) - g e3 - c_{1..3} v + d_pos
    φ'' = k_I U2(t-h) - c4 φ' + (Iyy - Izz)/Ixx θ'ψ' + d_φ      (the seed's "U2 - c4 θ'" for θ''
    θ'' = k_I U3(t-h) - c5 θ' + (Izz - Ixx)/Iyy φ'ψ' + d_θ       is a typo, the README's UAV section)
    ψ'' = k_I U4(t-h) - c6 ψ' + (Ixx - Iyy)/Izz φ'θ' + d_ψ

``k_T = m̂/m`` and ``k_I = Î/I`` are the mass and inertia errors (1 for an exact model: the
virtual inputs are accelerations computed with the nominal mass and inertia). The disturbances
are constant external accelerations (-0.3 per position axis, -0.2 per angular axis).
:func:`mixing_matrix` gives Λ (``U = Λ F``) for users who simulate motor forces
(:func:`uav_motor_vector_field`).

Controller (19): six per-axis double integrators ``q'' = u + d`` (x, y, z with ``u = a_c`` the
commanded acceleration; φ, θ, ψ with ``u = τ_c`` the commanded angular acceleration), each with
the ``X_p2`` predictor of [5] and the disturbance predictor of the README's analysis of the seed setting's inner loop (the core's
:func:`fpjax.observer.disturbance_predictor` with n = 1, vmapped over the axes). The predictor
integral for ``A = [[0,1],[0,0]]``, ``B = [0,1]ᵀ`` is exact with two window sums of
``w = u + d̂(·+ĥ)``: ``I = [Δ² Σ_j (j - 1/2) w_{k-j}, Δ Σ_j w_{k-j}]`` (plus the fractional piece of
ĥ), kept by sliding recursions and re-synchronised directly from the ring buffer every
``resync_every`` steps (in block mode by the core predictor's branchless restart). This is the
core predictor's integral (:mod:`fpjax.predictor`, ``e^{A(j-1)dt} Γ`` for this A, B) written
with scalar weights; both agree to round-off (``tests/test_uav.py``), and the window-sum form
is the one the UAV runs: the matrix form would change the UAV's numbers in the last bits.
Position: ``a_c = -K1 (X_p2,pos - x_d1(τ)) + p_d''(τ) - d̂1(t+ĥ)``,
thrust-vector inversion ``T = a_c + g e3``, ``U1 = |T|``, ``φ_d = asin((T_x sψ_d - T_y cψ_d)/U1)``,
``θ_d = atan2(T_x cψ_d + T_y sψ_d, T_z)``, ``ψ_d = 0``. Attitude:
``τ_c = -K2 (X_p2,att - [η_d; η_d']) + η_d'' - d̂2(t+ĥ)``, with ``η_d', η_d''`` from filtered
differences (a dirty derivative of time constant ``rate_tau``, weighted by ``rate_ff``).

The position observer uses the *realised* input ``R(η(t)) e3 U1(t-ĥ) - g e3`` from the measured
attitude (the commanded ``a_c(t-ĥ)`` makes the cascade diverge, the README's UAV section): over each step
the thrust direction is the mean of its two end values and ``U1(t-ĥ)`` is the held command in force
on each piece of the step (split at the model delay's fraction, like the torques). Pairing the
direction with the command that starts at the step's end instead adds ``≈ (dt/2) U1'`` to the
measured disturbance, which the r = 2 Taylor step amplifies into divergence (the half-step trap
of the README's analysis of the seed setting's inner loop).

Schemes (those of the registry, :mod:`fpjax.schemes`, that name the uav family): ``"proposed"``
(the seed: references previewed at ``t + ĥ``, disturbance prediction of order r) and
``"sanz2017"`` (the baseline [7] as the README's UAV section reconstructs it: the same
predictor feedback on the *current* references, ``τ = t``, with a current disturbance
estimate, r = 0).

The loop (:func:`uav_loop`) is a :class:`fpjax.loops.lti.ClosedLoop` on the core's pieces: the
delay lines of :mod:`fpjax.delay` (block mode available), the RK4 plant of
:mod:`fpjax.nonlinear`, the observers of :mod:`fpjax.observer` and the one
:func:`fpjax.loops.lti.freeze_state`. :func:`fpjax.simulate.simulate` /
:func:`fpjax.simulate.simulate_batch` run it (metrics on the position, σ from a tangent).

This module holds the vehicle, the controller and the loop: structure and arithmetic only. Its
settings (the knob table, config keys → :class:`UAVParams`, the checks) are the UAV family's,
:mod:`fpjax.families.uav` (``FAMILY.make(scheme, values)`` gives the loop and its params).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from fpjax.loops.lti import ClosedLoop, freeze_state
from fpjax.delay import delay_line, split_delay
from fpjax.nonlinear import NLPlantParams, rk4_plant
from fpjax.observer import ObserverParams, make_observer

G = 9.81
MIX_GAINS = (1.11, 5.16, 5.16, 2.34)
# "+" frame sign pattern [G]: the seed's Λ lost its signs (the README's UAV section)
MIX_SIGNS = ((1.0, 1.0, 1.0, 1.0), (0.0, -1.0, 0.0, 1.0), (-1.0, 0.0, 1.0, 0.0),
             (1.0, -1.0, 1.0, -1.0))
AXES = ("x", "y", "z", "phi", "theta", "psi")
OUTPUT_NAMES = ("x", "y", "z")
N_STATE, N_INPUT = 12, 4


# ---------------------------------------------------------------------------------------------
# Plant
# ---------------------------------------------------------------------------------------------
class UAVPhys(NamedTuple):
    """The vehicle's truth (leaves): g (), drag (6,) c_1..c_6, inertia (3,) true (Ixx, Iyy, Izz),
    thrust_gain () = m̂/m, torque_gain (3,) = Î/I per axis, d (6,) constant external
    accelerations (x, y, z, φ, θ, ψ)."""

    g: jnp.ndarray
    drag: jnp.ndarray
    inertia: jnp.ndarray
    thrust_gain: jnp.ndarray
    torque_gain: jnp.ndarray
    d: jnp.ndarray


def thrust_direction(eta):
    """``R(η) e3`` for ZYX Euler angles: the body z axis in the world frame."""
    phi, th, psi = eta[0], eta[1], eta[2]
    cf, sf, ct, st, cp, sp = (jnp.cos(phi), jnp.sin(phi), jnp.cos(th), jnp.sin(th),
                              jnp.cos(psi), jnp.sin(psi))
    return jnp.stack([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct])


def uav_vector_field(p: UAVPhys, x, u):
    """The corrected model (18): ``x' = f(p, x, U(t-h))`` with drag and gyroscopic terms."""
    v, eta, w = x[3:6], x[6:9], x[9:12]
    Ixx, Iyy, Izz = p.inertia[0], p.inertia[1], p.inertia[2]
    e3 = jnp.zeros((3,), x.dtype).at[2].set(1.0)
    acc = p.thrust_gain * u[0] * thrust_direction(eta) - p.g * e3 - p.drag[:3] * v + p.d[:3]
    gyro = jnp.stack([(Iyy - Izz) / Ixx * w[1] * w[2], (Izz - Ixx) / Iyy * w[0] * w[2],
                      (Ixx - Iyy) / Izz * w[0] * w[1]])
    alpha = p.torque_gain * u[1:4] - p.drag[3:] * w + gyro + p.d[3:]
    return jnp.concatenate([v, acc, w, alpha])


def mixing_matrix(gains=MIX_GAINS, dtype=jnp.float64):
    """Λ with ``U = Λ F`` (motor forces F → virtual inputs): ``diag(1.11, 5.16, 5.16, 2.34) S``,
    S the "+" frame sign pattern (the README's UAV section, [G]). Hover: ``F_i = g / (4 · 1.11)``."""
    return jnp.diag(jnp.asarray(gains, dtype)) @ jnp.asarray(MIX_SIGNS, dtype)


def motor_forces(U, lam):
    """The motor forces that realise virtual inputs ``U`` (``Λ⁻¹ U``)."""
    return jnp.linalg.solve(lam, U)


class MotorPhys(NamedTuple):
    """:class:`UAVPhys` plus the mixing matrix, for plants driven by motor forces."""

    base: UAVPhys
    lam: jnp.ndarray  # (4, 4)


def uav_motor_vector_field(p: MotorPhys, x, F):
    """Model (18) driven by motor forces F (``U = Λ F``): use with ``rk4_plant(..., m=4)``."""
    return uav_vector_field(p.base, x, p.lam @ F)


def hover_input(g, dtype=jnp.float64):
    """``U = (g, 0, 0, 0)``: the input history before t = 0 (the README's UAV section)."""
    return jnp.zeros((N_INPUT,), dtype).at[0].set(g)


# ---------------------------------------------------------------------------------------------
# Reference (figure eight at constant altitude) with analytic derivatives
# ---------------------------------------------------------------------------------------------
class UAVRef(NamedTuple):
    """``p_d(t) = offset + amp sin(omega t + phase)`` per position axis (each (3,))."""

    offset: jnp.ndarray
    amp: jnp.ndarray
    omega: jnp.ndarray
    phase: jnp.ndarray


def uav_reference(p: UAVRef, t):
    """``(p_d, p_d', p_d'')`` at a scalar time t."""
    t = jnp.asarray(t, p.amp.dtype)
    arg = p.omega * t + p.phase
    s, c = jnp.sin(arg), jnp.cos(arg)
    return p.offset + p.amp * s, p.amp * p.omega * c, -p.amp * p.omega * p.omega * s


# ---------------------------------------------------------------------------------------------
# Controller (19) and the baseline [7]
# ---------------------------------------------------------------------------------------------
# The controllers are schemes of the registry (fpjax.schemes.seed: PROPOSED, SANZ2017) that
# name the uav family; the loop reads their ``preview`` (references at t + ĥ) and
# ``observer_order`` (a fixed disturbance-predictor order, None: the configured r).


class UAVGains(NamedTuple):
    """K1 = [k1p I, k1d I] (position), K2 = [k2p I, k2d I] (attitude); each ()."""

    k1p: jnp.ndarray
    k1d: jnp.ndarray
    k2p: jnp.ndarray
    k2d: jnp.ndarray


class UAVParams(NamedTuple):
    """Every number of one UAV scenario (a sweep stacks these leaves and vmaps)."""

    plant: NLPlantParams  # f = UAVPhys
    h_model: jnp.ndarray  # () model delay ĥ
    g_model: jnp.ndarray  # () gravity the controller assumes
    gains: UAVGains
    observer: ObserverParams
    reference: UAVRef
    rate_ff: jnp.ndarray  # () weight of the η_d', η_d'' feedforward (0: off, 1: on)
    rate_tau: jnp.ndarray  # () dirty-derivative time constant [s]
    bound: jnp.ndarray  # () divergence bound on max |x|
    tail_fraction: jnp.ndarray  # ()


class CtrlCoeffs(NamedTuple):
    N: jnp.ndarray
    f: jnp.ndarray
    obs: object
    alpha: jnp.ndarray  # e^{-dt/rate_tau}
    beta: jnp.ndarray  # first-order-hold weight 1 - rate_tau (1 - alpha) / dt


class CtrlState(NamedTuple):
    buf: jnp.ndarray  # rows [u (6), w = u + d̂ (6), U1 (1)] per step
    S0: jnp.ndarray  # Σ_{j=1..N̂} w_{k-j}
    S1: jnp.ndarray  # Σ_{j=1..N̂} j w_{k-j}
    Z: jnp.ndarray  # (6, r+1) observer states per axis ((6, r+2) for the finite-time one)
    vel_prev: jnp.ndarray  # (6,) [v, η'] at t_{k-1}
    dir_prev: jnp.ndarray  # (3,) thrust direction R(η) e3 at t_{k-1}
    dhat: jnp.ndarray  # (6,) d̂(t_{k-1} + ĥ)
    u_prev: jnp.ndarray  # (6,) [a_c, τ_c] of step k-1
    U1_prev: jnp.ndarray  # ()
    lp1: jnp.ndarray  # (3,) low-passed η_d
    lp2: jnp.ndarray  # (3,) low-passed η_d' estimate
    eta_d_prev: jnp.ndarray  # (3,) η_d of step k-1
    rate_prev: jnp.ndarray  # (3,) η_d' estimate of step k-1
    R0: jnp.ndarray | tuple = ()  # block mode: the fresh sums of the re-sync (module doc)
    R1: jnp.ndarray | tuple = ()


class CtrlOut(NamedTuple):
    U: jnp.ndarray  # (4,) virtual inputs sent
    X: jnp.ndarray  # (12,) the predictions, in state order
    dhat: jnp.ndarray  # (6,)
    eta_d: jnp.ndarray  # (3,)
    p_target: jnp.ndarray  # (3,) the position reference the error is formed on


WIDTH = 13


def window_sums_update(S0, S1, w_new, w_old, N):
    """Slide ``S0 = Σ_{j=1..N} w_{k-j}`` and ``S1 = Σ_{j=1..N} j w_{k-j}`` by one step:
    ``w_new = w_{k-1}`` enters with weight 1, every weight grows by 1, ``w_old = w_{k-1-N}``
    leaves (weight N + 1). Polynomial weights: round-off grows only slowly (no hidden pole)."""
    Nf = N.astype(S0.dtype)
    return S0 + w_new - w_old, S1 + S0 + w_new - (Nf + 1.0) * w_old


def double_integrator_prediction(q, qd, S0, S1, w_old, h, N, f, dt):
    """``X_p2 = e^{Aĥ}[q; q'] + ∫_{t-ĥ}^{t} e^{A(t-s)} B w(s) ds`` per axis for
    ``A = [[0,1],[0,0]]``, ``B = [0,1]ᵀ``, ``w`` held over each step, ``ĥ = (N + f) dt``: the
    exact sum ``Σ_j W_j w_{k-j}``, ``W_j = [(j - 1/2) dt², dt]ᵀ`` (the predictor module doc), plus the
    fractional piece ``e^{A N dt} Γ(f dt) B w_{k-N-1} = [(f²/2 + N f) dt², f dt]ᵀ w_{k-N-1}``."""
    Nf = N.astype(q.dtype)
    Iq = dt * dt * (S1 - 0.5 * S0) + (0.5 * f * f + Nf * f) * dt * dt * w_old
    Iv = dt * S0 + f * dt * w_old
    return q + h * qd + Iq, qd + Iv


def window_sums_restart(R0, R1, w_new, phase):
    """The fresh sums of the branchless re-sync (block mode): empty at ``phase == 0``, then
    ``R0 = Σ_{j=1..phase} w_{k-j}``, ``R1 = Σ_{j=1..phase} j w_{k-j}`` (no subtraction), the
    direct window sums once ``phase`` reaches N̂ (the core predictor's re-sync,
    :mod:`fpjax.predictor`, in window-sum form)."""
    z = jnp.zeros_like(R0)
    fresh = phase == 0
    return jnp.where(fresh, z, R0 + w_new), jnp.where(fresh, z, R1 + R0 + w_new)


def uav_controller(scheme: str, dt: float, capacity: int, *, r: int = 2,
                   gain_rule: str = "binomial", resync_every: int | None = None,
                   disturbance: str = "sanz", block: int = 0):
    """Factory (structure only) of the controller (19) (``scheme="proposed"``) or the baseline
    [7] (``"sanz2017"``). ``discretise(params) -> coeffs``; ``init(coeffs, params) -> state``;
    ``step(params, coeffs, state, (k, t, x_k)) -> (state, CtrlOut)``;
    ``start(coeffs, state, k0) -> state`` opens a delay block (``block = D > 1``, else None).
    ``disturbance``: the per-axis disturbance predictor, ``"sanz"`` ([5]) or ``"finite_time"``
    ([16], :func:`fpjax.observer.finite_time_predictor`; gains ``observer.L``, ``.eps``,
    ``.lam``).

    Per-step delay line (``block = 0``): the window sums are re-synchronised from the ring
    every ``resync_every`` steps (default ``capacity``). Block mode (:mod:`fpjax.delay`, every
    delay at least ``(D + 1) dt``): the ring is not read inside a block, so the
    re-sync is the core predictor's branchless one (:func:`window_sums_restart`, period
    ``max(resync_every, capacity)``); the numbers then equal the per-step line's to round-off
    (the sums are the same, added in another order)."""
    from fpjax import schemes

    try:
        sch = schemes.get(scheme, "scheme")
    except schemes.FpjaxInputError as e:
        raise ValueError(str(e)) from None
    if "uav" not in sch.families:
        raise ValueError(f"unknown UAV controller {sch.name!r}; choose one of "
                         f"{schemes.names('uav')}")
    r = sch.observer_order if sch.observer_order is not None else int(r)
    obs = make_observer(disturbance, 1, 1, r, dt, gain_rule)
    block = int(block) if int(block) > 1 else 0
    line = delay_line(capacity, WIDTH, block, extra=1)
    period = int(resync_every or capacity)
    if block:
        period = max(period, capacity)
    # vmapped over the six axes; the coefficients (A = 0, B = 1 per axis) are shared
    obs_step = jax.vmap(obs.step, in_axes=(None, 0, (None, 0, 0, 0, 0)))
    obs_est = jax.vmap(obs.estimate, in_axes=(None, 0, 0))

    def discretise(p: UAVParams) -> CtrlCoeffs:
        dtype = p.h_model.dtype
        N, f = split_delay(p.h_model, dt)
        co = obs.discretise(p.observer, jnp.zeros((1, 1), dtype), jnp.ones((1, 1), dtype),
                            p.h_model, f)
        alpha = jnp.exp(-dt / p.rate_tau)
        return CtrlCoeffs(N, f, co, alpha, 1.0 - p.rate_tau * (1.0 - alpha) / dt)

    def init(c: CtrlCoeffs, p: UAVParams) -> CtrlState:
        x0 = p.plant.x0
        dtype = x0.dtype
        z6, z3 = jnp.zeros((6,), dtype), jnp.zeros((3,), dtype)
        U1h = p.plant.u_hist[0]
        # hover history: a_c = 0, τ_c = 0, d̂ = 0, so w = 0 and both window sums start at 0
        row = jnp.concatenate([z6, z6, U1h[None]])
        vel0 = jnp.concatenate([x0[3:6], x0[9:12]])
        Z0 = jax.vmap(obs.init, in_axes=(None, 0))(c.obs, vel0[:, None])
        fresh = (z6, z6) if block else ()
        return CtrlState(line.init(row), z6, z6, Z0, vel0, thrust_direction(x0[6:9]), z6, z6,
                         U1h, z3, z3, z3, z3, *fresh)

    def direct_sums(c: CtrlCoeffs, buf, k_last):
        """S0, S1 straight from the ring buffer (the row of step k_last has weight j = 1)."""
        pos = jnp.arange(capacity, dtype=jnp.int32)
        j = jnp.mod(k_last - pos, capacity) + 1
        mask = (j <= c.N).astype(buf.dtype)
        w = buf[:, 6:12]
        return (mask[:, None] * w).sum(0), ((mask * j.astype(buf.dtype))[:, None] * w).sum(0)

    def step(p: UAVParams, c: CtrlCoeffs, s: CtrlState, inputs):
        k, t, x = inputs
        dtype = x.dtype
        # the row of step k-1 goes to ring index k - 1 (per step) or k (block mode: a block's
        # rows are pushed inside it); the taps are lags N̂ (step k-1-N̂) and N̂ + 1 from there
        ki = k if block else k - 1
        w_prev = s.u_prev + s.dhat  # the prediction made at t_{k-1} (eq. 11)
        buf = line.push(s.buf, ki, jnp.concatenate([s.u_prev, w_prev, s.U1_prev[None]]))
        row_N = line.tap_at(buf, ki, c.N + 1, 1)  # step k-1-N̂
        w_old = row_N[6:12]
        S0, S1 = window_sums_update(s.S0, s.S1, w_prev, w_old, c.N)
        if block:
            phase = jnp.mod(k, period)
            R0, R1 = window_sums_restart(s.R0, s.R1, w_prev, phase)
            at_n = phase == c.N
            S0, S1 = jnp.where(at_n, R0, S0), jnp.where(at_n, R1, S1)
            fresh = (R0, R1)
        else:
            S0, S1 = lax.cond(jnp.mod(k, period) == 0, lambda: direct_sums(c, buf, ki),
                              lambda: (S0, S1))
            fresh = ()
        # disturbance predictor over [t_{k-1}, t_k]
        q = jnp.concatenate([x[0:3], x[6:9]])
        vel = jnp.concatenate([x[3:6], x[9:12]])
        # realised input over [t_{k-1}, t_k]: U1_{k-2-N̂} on the first f̂ of it, then U1_{k-1-N̂}
        dir_now = thrust_direction(x[6:9])
        dir_mean = 0.5 * (s.dir_prev + dir_now)
        e3g = jnp.zeros((3,), dtype).at[2].set(p.g_model)
        row_N1 = line.tap_at(buf, ki, c.N + 1, 0)  # step k-2-N̂
        u_a = jnp.concatenate([dir_mean * row_N1[12] - e3g, row_N1[3:6]])
        u_b = jnp.concatenate([dir_mean * row_N[12] - e3g, row_N[3:6]])
        Z = obs_step(c.obs, s.Z, (k, s.vel_prev[:, None], vel[:, None], u_a[:, None],
                                  u_b[:, None]))
        dhat = obs_est(c.obs, Z, vel[:, None])[0][:, 0]
        hm = p.h_model
        Xq, Xv = double_integrator_prediction(q, vel, S0, S1, w_old, hm, c.N, c.f, dt)
        # position loop
        tau = t + hm if sch.preview else t
        pd, vd, ad = uav_reference(p.reference, tau)
        gn = p.gains
        a_c = -gn.k1p * (Xq[:3] - pd) - gn.k1d * (Xv[:3] - vd) + ad - dhat[:3]
        T = a_c + jnp.zeros((3,), dtype).at[2].set(p.g_model)
        U1 = jnp.sqrt(T @ T)
        psi_d = jnp.zeros((), dtype)
        sp, cp = jnp.sin(psi_d), jnp.cos(psi_d)
        phi_d = jnp.arcsin(jnp.clip((T[0] * sp - T[1] * cp) / U1, -1.0, 1.0))
        th_d = jnp.arctan2(T[0] * cp + T[1] * sp, T[2])
        eta_d = jnp.stack([phi_d, th_d, psi_d])
        # η_d', η_d'' by two dirty derivatives s/(τs+1), each advanced exactly with the signal
        # linear between samples (a ZOH would bias the rate by ≈ dt/(2τ)); reset at k = 0
        def dirty(lp, y_prev, y):
            lp = c.alpha * lp + (1.0 - c.alpha) * y_prev + c.beta * (y - y_prev)
            return lp, (y - lp) / p.rate_tau

        first = k == 0
        lp1n, rate = dirty(s.lp1, s.eta_d_prev, eta_d)
        lp1n, rate = jnp.where(first, eta_d, lp1n), jnp.where(first, 0.0, rate)
        lp2n, accd = dirty(s.lp2, s.rate_prev, rate)
        lp2n, accd = jnp.where(first, rate, lp2n), jnp.where(first, 0.0, accd)
        etad_d, etad_dd = p.rate_ff * rate, p.rate_ff * accd
        # attitude loop (the setpoint computed at t is the target for t + ĥ)
        tau_c = (-gn.k2p * (Xq[3:] - eta_d) - gn.k2d * (Xv[3:] - etad_d) + etad_dd
                 - dhat[3:])
        u_axis = jnp.concatenate([a_c, tau_c])
        U = jnp.concatenate([U1[None], tau_c])
        X = jnp.concatenate([Xq[:3], Xv[:3], Xq[3:], Xv[3:]])
        new = CtrlState(buf, S0, S1, Z, vel, dir_now, dhat, u_axis, U1, lp1n, lp2n, eta_d, rate,
                        *fresh)
        return new, CtrlOut(U, X, dhat, eta_d, pd)

    def start(c: CtrlCoeffs, s: CtrlState, k0) -> CtrlState:
        return s._replace(buf=line.start(s.buf, k0, c.N + 1))  # taps at lags N̂ + 1 and N̂

    return r, discretise, init, step, (start if block else None)


class UAVDisc(NamedTuple):
    params: UAVParams
    plant: object
    ctrl: CtrlCoeffs


class UAVState(NamedTuple):
    plant: object
    ctrl: CtrlState


class UAVStepOut(NamedTuple):
    t: jnp.ndarray
    x: jnp.ndarray  # (12,) x(t_k)
    u: jnp.ndarray  # (4,) U_k
    X: jnp.ndarray  # (12,) predictions (state order)
    dhat: jnp.ndarray  # (6,) d̂(t_k + ĥ) per axis
    eta_d: jnp.ndarray  # (3,) attitude setpoint
    x_r: jnp.ndarray  # (3,) p_d(t_k)
    x_r_ahead: jnp.ndarray  # (3,) p_d(t_k + ĥ)
    x_r_delayed: jnp.ndarray  # (3,) p_d(t_k - h)
    x_next: jnp.ndarray


def _position(x):
    return x[:3]


def uav_loop(scheme: str, *, dt: float, capacity: int, substeps: int = 1, r: int = 2,
             gain_rule: str = "binomial", resync_every: int | None = None,
             disturbance: str = "sanz", block: int = 0) -> ClosedLoop:
    """Factory (structure only) of the UAV closed loop: controller → delay line → RK4 plant,
    as a :class:`fpjax.loops.lti.ClosedLoop` (``discretise(params)``, ``init(disc)``,
    ``step(disc, state, (k, t)) -> (state, UAVStepOut)``, the one
    :func:`fpjax.loops.lti.freeze_state`), so :func:`fpjax.simulate.simulate`,
    :func:`fpjax.simulate.simulate_batch` / :func:`fpjax.batch.simulator` and
    :mod:`fpjax.tune` run it as they run the LTI loops. The metrics follow the position
    (``track``, 3 outputs); the step is nonlinear, so σ comes from a tangent of the state.

    ``block = D > 1`` runs the plant's and the controller's delay lines in block mode
    (:mod:`fpjax.delay`): every true and model delay must then be at least ``(D + 1) dt``
    (:func:`check_uav_params` with ``block``; :func:`fpjax.validate.block_for` picks D) and the
    controller re-synchronises its window sums without reading the ring
    (:func:`uav_controller`)."""
    block = int(block) if int(block) > 1 else 0
    plant = rk4_plant(uav_vector_field, N_STATE, N_INPUT, dt, substeps, capacity, block=block)
    r_used, c_disc, c_init, c_step, c_start = uav_controller(
        scheme, dt, capacity, r=r, gain_rule=gain_rule, resync_every=resync_every,
        disturbance=disturbance, block=block)

    def discretise(p: UAVParams) -> UAVDisc:
        return UAVDisc(p, plant.discretise(p.plant), c_disc(p))

    def init(c: UAVDisc) -> UAVState:
        return UAVState(plant.init(c.params.plant), c_init(c.ctrl, c.params))

    def step(c: UAVDisc, s: UAVState, inputs):
        k, t = inputs
        p = c.params
        x = s.plant.x
        cs, co = c_step(p, c.ctrl, s.ctrl, (k, t, x))
        ps, (x_next, _) = plant.step(c.plant, s.plant, (k, co.U))
        pd_now = uav_reference(p.reference, t)[0]
        pd_ahead = uav_reference(p.reference, t + p.h_model)[0]
        pd_late = uav_reference(p.reference, t - p.plant.h)[0]
        out = UAVStepOut(t, x, co.U, co.X, co.dhat, co.eta_d, pd_now, pd_ahead, pd_late, x_next)
        return UAVState(ps, cs), out

    def start(c: UAVDisc, s: UAVState, k0) -> UAVState:
        return UAVState(plant.start(c.plant, s.plant, k0), c_start(c.ctrl, s.ctrl, k0))

    return ClosedLoop(getattr(scheme, "name", scheme), N_STATE, N_INPUT, dt, capacity, r_used,
                      False, discretise, init, step, freeze_state, block, start if block else None, linear=False,
                      homogeneous=None, estimator="none", track=_position,
                      outputs=len(OUTPUT_NAMES))
