"""The closed loop: measurement → scheme (predictor → PI) → delay line → exact plant step.

``closed_loop(scheme, ...)`` composes a scheme (:mod:`fpjax.schemes`: its ``init``/``step``
run between the measurement and the command) with the plant and its delay line into one
``init``/``step`` pair over a :class:`Params` pytree. The controller's model (A, B, ĥ) and
the plant's truth (A+ΔA, B+ΔB, h) are separate leaves, so model–plant mismatch (delay mismatch
included) is just data.

The true delay may follow a profile (:class:`DelayProfile`, ``varying_delay=True``) and the
model delay an online estimate (``estimator=``, :mod:`fpjax.estimator`). Channel semantics: the
plant over ``[t_k, t_k + dt)`` applies the command issued at ``t_k - h_k`` (split-step ZOH at
``h_k``, held over the step), read from the command history like a stateless channel (not a
FIFO): when h grows faster than time, commands already applied are applied again (older ones
after newer ones); when it drops, the commands in between are skipped.

The seed's schemes (:mod:`fpjax.schemes.seed`): ``"pi"`` (no prediction), ``"fsa"`` (PI on the
standard prediction), ``"lechappe"`` ([4], Table I), ``"du"`` ([6], Table I) and ``"proposed"``
(the seed, eq. 16-17); any registered or user-defined scheme runs the same way.
"""
from __future__ import annotations

import math
from typing import Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp

from fpjax.controller import PIParams
from fpjax.estimator import EstimatorParams, estimator as make_estimator
from fpjax.observer import ObserverParams
from fpjax.plant import PlantParams, lti_plant
from fpjax.predictor import ModelParams
from fpjax.reference import RefParams, RefShifts, phase, reference3, rotate, shifts
from fpjax.validate import check_params


class _SchemeView(Mapping):
    """Read-only view of the registry (:mod:`fpjax.schemes`): the schemes of the scalar family
    that run block-mode delay lines (the seed's five), name → :class:`fpjax.schemes.Scheme`.
    Kept for existing code; new code asks :func:`fpjax.schemes.get` / ``names``."""

    def _names(self):
        from fpjax import schemes

        return [n for n in schemes.names("scalar") if schemes.get(n).block_lines]

    def __getitem__(self, name):
        if name not in self._names():
            raise KeyError(name)
        from fpjax import schemes

        return schemes.get(name)

    def __iter__(self):
        return iter(self._names())

    def __len__(self):
        return len(self._names())


SCHEMES = _SchemeView()


class DelayProfile(NamedTuple):
    """Time variation of the plant's true delay (``varying_delay=True`` only), a sum of
    sweepable parts clipped to ``[0, h_max]``::

        h_k = h + amp sin(2π t/period + phase) + jitter · U_k          (periodic, jitter)
              + Σ_i (levels_i - levels_{i-1}) 1[t >= times_i]            (steps, levels_{-1} = h)
              + rate · clip(t - ramp_start, 0, ramp_end - ramp_start)   (a ramp)
              + w_k                                                      (a bounded random walk)

    ``U_k ~ U(-1, 1)`` is drawn from ``fold_in(key, k)``; the walk ``w_{k+1} = clip(w_k +
    walk sqrt(dt) ξ_k, -walk_bound, walk_bound)``, ``w_0 = 0``, ``ξ_k ~ N(0, 1)`` from
    ``fold_in(fold_in(key, k), 1)``: both reproducible from the scenario's key. The walk is the
    loop's only carried exogenous state (``LoopState.exo``). The parts after ``key`` default to
    ``()`` (absent); :func:`fpjax.validate.check_params` refuses a profile whose bound leaves
    ``[0, h_max]`` before anything compiles."""

    amp: jnp.ndarray
    period: jnp.ndarray
    phase: jnp.ndarray
    jitter: jnp.ndarray
    key: jnp.ndarray  # uint32 (2,)
    levels: jnp.ndarray | tuple = ()  # (L,) absolute delays after each switching time
    times: jnp.ndarray | tuple = ()  # (L,) switching times, increasing
    rate: jnp.ndarray | tuple = ()  # () ramp slope [s/s]
    ramp_start: jnp.ndarray | tuple = ()
    ramp_end: jnp.ndarray | tuple = ()
    walk: jnp.ndarray | tuple = ()  # () random-walk intensity [s/√s]
    walk_bound: jnp.ndarray | tuple = ()  # () |w| <= walk_bound


def profile_delay(dp: DelayProfile, h0, k, t, walk=()):
    """The true delay of profile ``dp`` around ``h0`` at step ``k`` (time ``t``), unclipped;
    ``walk`` is the random walk's current value (``()`` without one)."""
    u01 = jax.random.uniform(jax.random.fold_in(dp.key, k), (), t.dtype, -1.0, 1.0)
    h = h0 + dp.amp * jnp.sin(2 * jnp.pi * t / dp.period + dp.phase) + dp.jitter * u01
    if not isinstance(dp.levels, tuple):
        prev = jnp.concatenate([jnp.reshape(h0, (1,)), dp.levels[:-1]])
        h = h + jnp.sum((dp.levels - prev) * (t >= dp.times).astype(t.dtype))
    if not isinstance(dp.rate, tuple):
        h = h + dp.rate * jnp.clip(t - dp.ramp_start, 0.0,
                                   jnp.maximum(dp.ramp_end - dp.ramp_start, 0.0))
    if not isinstance(walk, tuple):
        h = h + walk
    return h


def walk_init(dp, dtype):
    """Initial exogenous state of a profile: the random walk at 0 (``()`` without a walk)."""
    if not isinstance(dp, DelayProfile) or isinstance(dp.walk, tuple):
        return ()
    return jnp.zeros((), dtype)


def walk_step(dp: DelayProfile, w, k, dt):
    """``w_{k+1}`` of the bounded random walk (module doc of :class:`DelayProfile`)."""
    if isinstance(w, tuple):
        return w
    xi = jax.random.normal(jax.random.fold_in(jax.random.fold_in(dp.key, k), 1), (), w.dtype)
    return jnp.clip(w + dp.walk * jnp.sqrt(jnp.asarray(dt, w.dtype)) * xi, -dp.walk_bound,
                    dp.walk_bound)


class Params(NamedTuple):
    """Every number of one scenario. A sweep stacks these leaves and vmaps."""

    plant: PlantParams
    model: ModelParams
    gains: PIParams
    observer: ObserverParams
    reference: RefParams
    bound: jnp.ndarray  # () divergence bound on max |x|
    tail_fraction: jnp.ndarray  # () tail window for the *_tail metrics (1/3)
    delay_profile: DelayProfile | tuple = ()
    estimator: EstimatorParams | tuple = ()  # gains of the online delay estimator, if any
    scheme: object = ()  # the scheme's own knobs (fpjax.schemes: Scheme.params), if any


class Discretised(NamedTuple):
    params: Params
    plant: object
    ctrl: object  # the scheme's coefficients (and the estimator's, with one)
    ref: RefShifts


class LoopState(NamedTuple):
    plant: object
    ctrl: object  # the scheme's state
    u_prev: jnp.ndarray
    osc: jnp.ndarray | tuple = ()  # block mode: (sin θ, cos θ) of the reference at t_k
    est: object = ()  # the delay estimator's state, where it depends on the loop
    exo: object = ()  # exogenous carried state: (random walk of the delay, an estimator
    #                   that reads only the true delay), not perturbed by stability analysis


class StepOut(NamedTuple):
    t: jnp.ndarray
    x: jnp.ndarray  # x(t_k)
    u: jnp.ndarray  # u_k
    X: jnp.ndarray  # the prediction the controller uses
    P: jnp.ndarray  # the uncorrected prediction (x_p or X_p2)
    dhat: jnp.ndarray  # d̂1(t_k + ĥ)
    d1: jnp.ndarray  # true lumped disturbance d1(t_k) = ΔA x + ΔB u(t_k - h) + d
    x_r: jnp.ndarray  # x_r(t_k)
    x_r_ahead: jnp.ndarray  # x_r(t_k + ĥ)
    x_r_delayed: jnp.ndarray  # x_r(t_k - h)
    h: jnp.ndarray  # true delay in force at t_k
    x_next: jnp.ndarray
    h_hat: jnp.ndarray | tuple = ()  # model delay ĥ(t_k) the predictor used (estimator loops)
    h_excited: jnp.ndarray | tuple = ()  # the estimator had excitation at t_k (kinds that say)


class ClosedLoop(NamedTuple):
    scheme: str
    n: int
    m: int
    dt: float
    capacity: int
    r: int
    varying_delay: bool
    discretise: Callable
    init: Callable
    step: Callable
    freeze: Callable
    block: int = 0
    start: Callable | None = None  # block mode: start(disc, state, k0) opens a block
    linear: bool = True  # the step is affine in the state (fpjax.stability: σ is exact)
    homogeneous: Callable | None = None  # params of the free response (no ref, d, offsets)
    estimator: str = "none"
    track: Callable | None = None  # the output the metrics follow (None: the state x)
    outputs: int = 0  # its size (0: n)
    # check(params, batched=False): host-side checks of concrete params for this loop (its
    # delays inside the buffer, ...; fpjax.validate.check_run), raising FpjaxInputError
    check: Callable | None = None

    @property
    def n_out(self) -> int:
        """Components of the tracked output (:func:`fpjax.simulate.simulate`'s metrics)."""
        return int(self.outputs) or int(self.n)


# ring buffers (a block-mode line included) and exogenous signals are never frozen
UNFROZEN_FIELDS = ("buf", "ubuf", "osc", "exo")


def freeze_state(old, new, stop):
    """Keep ``old`` where ``stop`` (a diverged scenario) in every leaf of a loop state (a
    NamedTuple of NamedTuples: :class:`LoopState`, the UAV's), except fields named in
    :data:`UNFROZEN_FIELDS`: the ring buffers (selecting a whole buffer each step would be a
    pass over it, an XLA copy, and once every small state is frozen what the buffers receive
    no longer reaches any metric) and the exogenous signals (the reference's phase, a rotation,
    always finite; the delay's random walk)."""
    if not hasattr(new, "_fields"):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(stop, a, b), old, new)
    return type(new)(*(getattr(new, f) if f in UNFROZEN_FIELDS
                       else freeze_state(getattr(old, f), getattr(new, f), stop)
                       for f in new._fields))


def closed_loop(scheme, *, n: int, m: int, dt: float, capacity: int, r: int = 2,
                gain_rule: str = "binomial", resync_every: int | None = None,
                varying_delay: bool = False, block: int = 0,
                disturbance: str = "sanz", estimator: str = "none",
                estimator_candidates: int = 41) -> ClosedLoop:
    """Factory (structure only: scheme name, dimensions, step, delay-buffer capacity, observer
    order and gain rule). ``discretise(params)`` computes every matrix exponential once per
    scenario; ``init(disc) -> state``; ``step(disc, state, (k, t)) -> (state, StepOut)``.

    ``block = D > 1`` runs both delay lines in block mode (:mod:`fpjax.delay`, the same numbers
    bit for bit, no ring-buffer traffic inside a block): every true and model delay must then
    be at least ``(D + 1) dt`` (checked by :func:`fpjax.validate.check_params` with ``block``);
    :func:`fpjax.simulate.simulate` calls ``start`` at every multiple of ``D``.

    ``disturbance`` picks the disturbance predictor of the schemes that use one (``du``,
    ``proposed``):
    ``"sanz"`` ([5], gains ``observer.p0``) or ``"finite_time"`` ([16], gains ``observer.L``,
    ``.eps``, ``.lam``; :func:`fpjax.observer.finite_time_predictor`).


    ``estimator`` (``"none"``, or a kind of :mod:`fpjax.estimator`) closes an online delay
    estimate into the loop: ĥ(t) then feeds the predictor (:func:`fpjax.predictor.predictor_tv`,
    its integral window, fractional weight, past-prediction interpolation and the disturbance
    predictor's Taylor horizon) and the preview reference ``x_r(t + ĥ)``; ``Params.estimator``
    holds its gains and ``controller.h`` (``model.h``) is its initial value. Without one the
    constant-ĥ path runs unchanged. ``estimator_candidates``: the size of a sized estimator
    (``bank``: models in the bank), structural."""
    from fpjax import schemes

    try:
        sch = schemes.get(scheme, "scheme")
    except schemes.FpjaxInputError as e:
        raise ValueError(str(e)) from None
    if sch.build is None:
        raise ValueError(f"scheme {sch.name} has no LTI loop (it runs on {list(sch.families)})")
    if not (math.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"dt={dt!r} must be a finite number of seconds > 0 (the control step)")
    block = int(block) if int(block) > 1 else 0
    if disturbance != "sanz" and not sch.uses_disturbance_predictor:
        raise ValueError(f"scheme {sch.name} has no disturbance predictor: "
                         f"disturbance={disturbance!r} would have no effect (leave it 'sanz')")
    tv = estimator != "none"
    if tv and block:
        raise ValueError("an online delay estimator needs per-step delay lines: use block=0")
    if tv and not sch.estimators:
        raise ValueError(f"scheme {sch.name} takes no online delay estimate: use "
                         "estimator='none'")
    plant = lti_plant(n, m, dt, capacity, varying_delay, block)
    if tv:
        if disturbance != "sanz":
            raise ValueError(f"disturbance={disturbance!r} with an online delay estimator is not "
                             "supported yet: use the sanz disturbance predictor or no estimator")
        est = make_estimator(estimator, n, m, dt, capacity, candidates=estimator_candidates)
    # a scheme whose own delay lines take no block mode keeps them per step (the plant's line
    # runs in blocks all the same: the numbers are those of per-step lines, bit for bit)
    spec = schemes.LoopSpec(n, m, dt, capacity, r, gain_rule, resync_every,
                            block if sch.block_lines else 0, disturbance, tv)
    parts = sch.build(spec)
    h_max = (capacity - 2) * dt

    def discretise(p: Params) -> Discretised:
        pp = p.plant
        pc = parts.discretise(p)
        if tv:
            pc = (pc, est.discretise(p.estimator, p.model))
        return Discretised(p, plant.discretise(pp), pc, shifts(p.reference, p.model.h, pp.h, dt))

    def init(c: Discretised) -> LoopState:
        pp = c.params.plant
        osc = phase(c.params.reference, 0.0) if block else ()
        walk = walk_init(c.params.delay_profile, pp.x0.dtype) if varying_delay else ()
        if not tv:
            return LoopState(plant.init(pp), parts.init(c.ctrl, pp.x0, pp.u_hist), pp.u_hist,
                             osc, (), walk)
        pc, ec = c.ctrl
        e0 = est.init(ec, pp.x0, pp.u_hist)
        exo = (walk, e0) if est.exogenous else walk
        return LoopState(plant.init(pp), parts.init(pc, pp.x0, pp.u_hist), pp.u_hist, osc,
                         () if est.exogenous else e0, exo)

    def true_delay(p: Params, k, t, walk=()):
        if not varying_delay:
            return p.plant.h
        return jnp.clip(profile_delay(p.delay_profile, p.plant.h, k, t, walk), 0.0, h_max)

    def step(c: Discretised, s: LoopState, inputs):
        k, t = inputs
        p = c.params
        x = s.plant.x
        walk = (s.exo[0] if est.exogenous else s.exo) if tv else s.exo
        h_k = true_delay(p, k, t, walk)

        def reference(ahead=None):
            # x_r(t), x_r(t + ahead) (ahead None: the model delay ĥ) and x_r(t - h); block
            # mode carries the phase, rotated each step and re-set exactly at each block
            if ahead is None:
                ref_sh, ahead = c.ref, p.model.h
            else:  # the preview x_r(t + ĥ) follows ĥ(t)
                w = p.reference.omega
                ref_sh = c.ref._replace(cos_ahead=jnp.cos(w * ahead),
                                        sin_ahead=jnp.sin(w * ahead))
            return reference3(p.reference, ref_sh, t, ahead, p.plant.h,
                              s.osc if block else None)

        def refs(ahead=None):
            (r_now, dr_now), (r_ahead, dr_ahead), _ = reference(ahead)
            return schemes.Refs(r_now, dr_now, r_ahead, dr_ahead)

        if tv:
            pc, ec = c.ctrl
            e_state = s.exo[1] if est.exogenous else s.est
            e_state, h_in = est.step(ec, e_state, (k, x, s.u_prev, h_k))
            h_exc = est.excited(ec, e_state) if est.excited is not None else ()
        else:
            pc, h_in, h_exc = c.ctrl, (), ()
        ctrl_state, o = parts.step(pc, s.ctrl, schemes.SchemeInputs(k, t, x, s.u_prev, h_in,
                                                                    refs))
        u, X = o.u, o.X
        P = X if isinstance(o.P, tuple) else o.P
        dhat = jnp.zeros_like(x) if isinstance(o.dhat, tuple) else o.dhat
        h_hat = o.h_hat if tv else ()
        (r_now, _), (r_ahead, _), r_delayed = reference(h_hat if tv else None)
        plant_in = (k, u, h_k) if varying_delay else (k, u)
        plant_state, (x_next, u_seen) = plant.step(c.plant, s.plant, plant_in)
        d1 = p.plant.dA @ x + p.plant.dB @ u_seen + p.plant.d
        out = StepOut(t, x, u, X, P, dhat, d1, r_now, r_ahead, r_delayed, h_k, x_next, h_hat,
                      h_exc)
        osc = rotate(s.osc, c.ref) if block else ()
        walk = walk_step(p.delay_profile, walk, k, dt) if varying_delay else ()
        if tv:
            est_s, exo = ((), (walk, e_state)) if est.exogenous else (e_state, walk)
        else:
            est_s, exo = (), walk
        return LoopState(plant_state, ctrl_state, u, osc, est_s, exo), out

    def start(c: Discretised, s: LoopState, k0) -> LoopState:
        t0 = k0.astype(s.u_prev.dtype) * dt
        ctrl = s.ctrl if parts.start is None else parts.start(c.ctrl, s.ctrl, k0)
        return s._replace(plant=plant.start(c.plant, s.plant, k0), ctrl=ctrl,
                          osc=phase(c.params.reference, t0))

    # an estimator, a nonlinear scheme or the finite-time observer's powers make the step
    # nonlinear (σ from the tangent)
    linear = bool(not tv and sch.affine and not (sch.uses_disturbance_predictor
                                                 and disturbance == "finite_time"))
    def check(params, batched: bool = False) -> None:
        check_params(params, dt=dt, capacity=capacity, batched=batched, block=block,
                     disturbance=disturbance if sch.uses_disturbance_predictor else "sanz", r=r,
                     names={"h_max": "capacity"})

    return ClosedLoop(sch.name, n, m, dt, capacity, r, varying_delay, discretise, init, step,
                      freeze_state, block, start if block else None, linear, homogeneous,
                      estimator, check=check)


def homogeneous(p: Params) -> Params:
    """The same scenario with every exogenous signal and offset removed (reference, constant
    disturbance, initial state and input history at 0): the loop's step is then linear in its
    state, and its response from a perturbed state is the free response (fpjax.stability)."""
    z = jnp.zeros_like
    ref = p.reference._replace(levels=z(p.reference.levels), amp=z(p.reference.amp))
    plant = p.plant._replace(d=z(p.plant.d), x0=z(p.plant.x0), u_hist=z(p.plant.u_hist))
    return p._replace(plant=plant, reference=ref)
