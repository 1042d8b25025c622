"""Checks of user input that run on concrete values, before anything is traced or compiled.

Every message names the setting and says what to change.
"""
from __future__ import annotations

import math
import warnings

import jax
import numpy as np


class FiniteTimeGainWarning(UserWarning):
    """Finite-time predictor gains the method accepts but Levant's documented parameter choice
    does not cover (finite-time convergence is then not guaranteed by the proof)."""


class FpjaxInputError(ValueError):
    """Bad input: the message names the setting and the fix."""


class UnknownSetting(FpjaxInputError, KeyError):
    """A setting no knob table knows (or a needed one missing): an :class:`FpjaxInputError`
    that is also a ``KeyError`` (a lookup that failed), its message printed as written."""

    __str__ = BaseException.__str__


def whole_number(value):
    """An integer, or None (``2.5``, ``True``, ``"abc"``, ``nan`` are not)."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return int(value) if math.isfinite(value) and float(value).is_integer() else None
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            return None
    return None


def positive_number(value):
    """A finite float > 0, or None (``True``, ``"abc"``, ``0``, ``nan``, ``inf`` are not)."""
    if isinstance(value, bool):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def check_positive(name: str, value, hint: str = ""):
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise FpjaxInputError(f"{name} must be a finite number > 0, got {value!r}. {hint}".strip())


def check_horizon_steps(T, dt: float, key: str = "T") -> float:
    """``T`` a finite number of seconds holding at least one step of ``dt``."""
    v = positive_number(T)
    if v is None or round(v / float(dt)) < 1:
        raise FpjaxInputError(f"{key}={T!r} must be a finite number of seconds of at least one "
                              f"step (dt = {float(dt):g} s): e.g. {key}=20")
    return v


def check_run(system, params, *, batched: bool = False) -> None:
    """What a simulation checks of its params before it runs: nothing under a trace (inside a
    ``jit`` the values are not known), else the loop's own ``system.check(params, batched=)``
    where it has one (the LTI loops: :func:`check_params` with their step, buffer, block and
    disturbance predictor)."""
    chk = getattr(system, "check", None)
    if chk is None or any(isinstance(x, jax.core.Tracer)
                          for x in jax.tree_util.tree_leaves(params)):
        return
    chk(params, batched=batched)


def capacity_for(h_max: float, dt: float) -> int:
    """Delay-buffer slots needed for delays up to ``h_max`` at step ``dt``."""
    return int(math.floor(h_max / dt + 1e-9)) + 2


BLOCK_MAX = 64  # the longest delay block used (longer blocks buy nothing: see the benchmarks)


def block_for(h_min: float, dt: float, cap: int = BLOCK_MAX) -> int:
    """The delay block (:mod:`fpjax.delay`) for a batch whose shortest true or model delay is
    ``h_min``: the largest ``D <= cap`` with ``(D + 1) dt <= h_min``; 0 (per-step delay lines)
    when that is below 2 steps."""
    if not math.isfinite(float(h_min)):
        return 0
    D = min(int(cap), int(math.floor(float(h_min) / float(dt) + 1e-9)) - 1)
    return D if D >= 2 else 0


def check_block(block: int, h, *, dt: float, key: str = "plant.h",
                block_key: str = "sim.block") -> None:
    """Block mode needs every delay to be at least ``(block + 1) dt``."""
    if not block:
        return
    h_min = float(np.min(np.asarray(h, float)))
    if h_min + 1e-12 < (block + 1) * dt:
        fit = block_for(h_min, dt)
        raise FpjaxInputError(
            f"{block_key}={block} needs every delay >= (block + 1) dt = {(block + 1) * dt:g} s, "
            f"but {key} = {h_min:g} s: set {block_key}={fit} (or {block_key}=auto, or 0 for "
            "per-step delay lines)")


def resolve_block(block, delays, *, dt: float, varying: bool = False, estimator: bool = False,
                  key: str = "sim.block") -> int:
    """The delay block of a batch (0: per-step delay lines). ``block="auto"`` picks the longest
    block the shortest of ``delays`` (setting name -> array of the batch's true or model
    delays) allows (:func:`block_for`), 0 with a time-varying delay (``varying``), an online
    delay estimator (``estimator``) or no delays; a whole number ``>= 0`` is checked against
    them (:func:`check_block`). ``key`` names the setting in messages."""
    delays = dict(delays or {})
    if str(block) == "auto":
        if varying or estimator or not delays:
            return 0
        return block_for(min(float(np.min(v)) for v in delays.values()), dt)
    b = whole_number(block)
    if b is None or b < 0:
        raise FpjaxInputError(f"{key}={block!r} must be auto or a whole number >= 0")
    if b > 1 and varying:
        raise FpjaxInputError(f"{key} needs a constant delay: set {key}=0 (or auto) with a "
                              "time-varying delay (plant.delay.varying=true)")
    if b > 1 and estimator:
        raise FpjaxInputError(f"{key} needs a constant model delay: set {key}=0 (or auto) "
                              "with an estimator")
    if delays and b > 1:  # name the shortest delay, whose block the message suggests
        k = min(delays, key=lambda k: float(np.min(delays[k])))
        check_block(b, delays[k], dt=dt, key=k, block_key=key)
    return b if b > 1 else 0


def check_record_every(record_every, T, dt: float, *, block: int = 0,
                       key: str = "record_every", T_key: str = "T", dt_key: str = "dt") -> int:
    """``record_every`` (keep every n-th step of the trajectory; 0: none) as a whole number:
    at most the run's ``round(T / dt)`` steps (a longer one would record no sample at all) and,
    with delay lines in blocks of ``block`` steps, a multiple of it. ``key`` / ``T_key`` /
    ``dt_key`` name the settings in messages."""
    rec = whole_number(record_every)
    if rec is None or rec < 0:
        raise FpjaxInputError(f"{key}={record_every!r} must be a whole number >= 0 (0 records "
                              "nothing, n keeps every n-th step)")
    if not rec:
        return 0
    steps = int(round(float(T) / float(dt)))
    if rec > steps:
        eg = max(1, steps // 100)
        raise FpjaxInputError(
            f"{key}={rec} is more than the run's {steps} step(s) ({T_key}={float(T):g} at "
            f"{dt_key}={float(dt):g}), so not one sample would be recorded: set {key} <= "
            f"{steps} (e.g. {key}={eg}), {key}=0 to record nothing, or raise {T_key}")
    block = int(block or 0)
    if block > 1 and rec % block:
        fit = max(block, rec // block * block)
        raise FpjaxInputError(
            f"{key}={rec} must be a multiple of the loop's delay block ({block} steps: its delay "
            f"lines advance a block at a time): set {key}={fit}, or build the loop with "
            "per-step delay lines (block=0)")
    return rec


def check_delay(key: str, h, *, dt: float, capacity: int, h_max_key: str = "h_max",
                where: str = "") -> None:
    """A delay (or an array of them) must lie in ``[0, (capacity - 2) dt]``, what the ring
    buffers hold; the message names the setting and the ``h_max`` that would fit."""
    h = np.asarray(h, float)
    h_cap = (capacity - 2) * dt
    if np.any(h < 0):
        raise FpjaxInputError(f"{key} = {h.min():g}{where} must be >= 0 (a delay in seconds)")
    if np.any(h > h_cap + 1e-12):
        fix = (f"build the loop with capacity >= {capacity_for(h.max(), dt)} (slots of dt)"
               if h_max_key == "capacity" else
               f"raise {h_max_key} to at least {h.max():g} (e.g. "
               f"{h_max_key}={math.ceil(h.max() * 1.25 * 10) / 10:g})")
        raise FpjaxInputError(
            f"{key} = {h.max():g} s{where} is beyond the delay buffer, which holds delays up "
            f"to {h_cap:g} s at dt = {dt:g}: {fix}, or lower {key}")


def check_finite_time(L, eps, lam, *, r: int, names: dict | None = None,
                      where: str = "") -> None:
    """Gains of the finite-time disturbance predictor ([16],
    :func:`fpjax.observer.finite_time_predictor`), checked on concrete values (arrays of them
    for a batch). Errors (outside what the finite-time proof requires): ``L <= 0`` (L bounds
    ``|d1^(r+1)|``), ``eps <= 0`` (no regularisation: the step's derivative is infinite at
    e = 0), any ``λ_j <= 0`` (j <= r + 1), ``λ_0 <= 1`` (the sign term ``λ_0 L`` must dominate
    the perturbation bound L), ``r > 4`` (no documented λ). A :class:`FiniteTimeGainWarning`
    where some ``λ_j`` (j <= r + 1) is below Levant's documented choice 1.1, 1.5, 2, 3, 5, 8:
    the recursion's "sufficiently large in the list order" is then unverified."""
    from fpjax.observer import FT_MAX_ORDER, LEVANT_LAMBDA

    names = {"observer.L": "observer.L", "observer.eps": "observer.eps",
             "observer.lam": "observer.lam", "r": "r", **(names or {})}
    if r > FT_MAX_ORDER:
        raise FpjaxInputError(
            f"{names['r']}={r}: the finite-time disturbance predictor supports orders up to "
            f"{FT_MAX_ORDER} (Levant's parameters cover differentiation orders <= 5): lower "
            f"{names['r']}")
    for key, val in (("observer.L", L), ("observer.eps", eps)):
        v = np.asarray(val, float)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            what = ("bounds |d1^(r+1)| in the finite-time proof" if key == "observer.L" else
                    "regularises |e|^p sign(e) (0 makes the derivative infinite at e = 0)")
            bad = v.ravel()[~(np.isfinite(v.ravel()) & (v.ravel() > 0))][0]
            raise FpjaxInputError(
                f"{names[key]} = {bad:g}{where} must be a finite number > 0: it {what}; e.g. "
                f"{names[key]}={10.0 if key == 'observer.L' else 1e-3:g}")
    lam = np.asarray(lam, float)
    if lam.shape[-1] != len(LEVANT_LAMBDA):
        raise FpjaxInputError(f"{names['observer.lam']} must list {len(LEVANT_LAMBDA)} values "
                              f"λ_0..λ_5 (e.g. {list(LEVANT_LAMBDA)}), got shape {lam.shape}")
    used = lam[..., :r + 2]
    if np.any(used <= 0):
        raise FpjaxInputError(f"{names['observer.lam']}: λ_0..λ_{r + 1} must all be > 0{where}, "
                              f"got {used.reshape(-1, r + 2)[0].tolist()}")
    if np.any(used[..., 0] <= 1.0):
        raise FpjaxInputError(
            f"{names['observer.lam']}: λ_0 = {float(np.min(used[..., 0])):g}{where} must be > 1 "
            "(the sign term λ_0 L must dominate |d1^(r+1)| <= L); Levant's choice is 1.1")
    low = used < np.asarray(LEVANT_LAMBDA[:r + 2])
    if np.any(low):
        j = int(np.argmax(low.reshape(-1, r + 2).any(0)))
        warnings.warn(
            f"{names['observer.lam']}: λ_{j} = {float(np.min(used[..., j])):g} is below Levant's "
            f"documented choice {LEVANT_LAMBDA[j]:g}; finite-time convergence of the "
            f"order-{r + 1} differentiator is then not covered by that proof",
            FiniteTimeGainWarning, stacklevel=2)
def profile_bounds(h, amp=0.0, jitter=0.0, levels=(), rate=0.0, ramp_start=0.0,
                   ramp_end=0.0, walk_bound=0.0):
    """``(lowest, highest)`` true delay a profile (:class:`fpjax.loops.lti.DelayProfile`)
    can reach, per scenario (NumPy; conservative: every part at its extreme at once)."""
    h = np.asarray(h, float)
    lv = np.asarray(levels, float)
    det_hi, det_lo = h, h
    if lv.size:
        det_hi = np.maximum(h, np.max(lv, axis=-1))
        det_lo = np.minimum(h, np.min(lv, axis=-1))
    span = np.asarray(rate, float) * np.maximum(np.asarray(ramp_end, float)
                                                - np.asarray(ramp_start, float), 0.0)
    var = np.abs(np.asarray(amp, float)) + np.abs(np.asarray(jitter, float)) + np.abs(
        np.asarray(walk_bound, float))
    return det_lo + np.minimum(span, 0.0) - var, det_hi + np.maximum(span, 0.0) + var


def _check_profile_range(lo, hi, h_cap, h_max_key, where=""):
    parts = ("plant.h, plant.delay.levels, plant.delay.rate x (ramp_end - ramp_start), "
             "|plant.delay.amp|, |plant.delay.jitter|, plant.delay.walk_bound")
    if np.any(hi > h_cap + 1e-12):
        raise FpjaxInputError(
            f"the time-varying delay can reach {np.max(hi):g} s{where} ({parts}), beyond the "
            f"buffer's {h_cap:g} s: raise {h_max_key} or shrink the variation.")
    if np.any(lo < -1e-12):
        raise FpjaxInputError(
            f"the time-varying delay can fall to {np.min(lo):g} s{where} ({parts}): a delay "
            "must stay >= 0; raise plant.h or the levels, or shrink the variation.")


def check_profile_settings(ramp_start=0.0, ramp_end=0.0, walk=0.0, walk_bound=0.0,
                           where: str = "", rate=0.0) -> None:
    """The delay profile's settings that would otherwise be ignored without a word (values or
    batch columns): a ramp that ends before it starts (no ramp at all), a rate with no time to
    ramp in, a random walk held at 0 by a zero bound."""
    rs, re_ = np.asarray(ramp_start, float), np.asarray(ramp_end, float)
    idle = (np.asarray(rate, float) != 0) & (re_ == rs)
    if np.any(idle):
        i = np.flatnonzero(np.broadcast_to(idle, np.broadcast(rate, rs, re_).shape).ravel())[0]
        raise FpjaxInputError(
            f"plant.delay.rate={float(np.broadcast_to(rate, idle.shape).ravel()[i]):g} with "
            f"plant.delay.ramp_start = plant.delay.ramp_end = "
            f"{float(np.broadcast_to(rs, idle.shape).ravel()[i]):g}{where} never ramps: set "
            "plant.delay.ramp_end > plant.delay.ramp_start (the ramp rises at plant.delay.rate "
            "between them), or leave plant.delay.rate at 0")
    bad = re_ < rs
    if np.any(bad):
        i = np.flatnonzero(np.broadcast_to(bad, np.broadcast(rs, re_).shape).ravel())[0]
        a = float(np.broadcast_to(rs, bad.shape).ravel()[i])
        b = float(np.broadcast_to(re_, bad.shape).ravel()[i])
        raise FpjaxInputError(
            f"plant.delay.ramp_end={b:g} is before plant.delay.ramp_start={a:g}{where}, so the "
            "ramp would never run: set plant.delay.ramp_end > plant.delay.ramp_start (the ramp "
            "rises at plant.delay.rate between them)")
    w, wb = np.asarray(walk, float), np.asarray(walk_bound, float)
    held = (w > 0) & (wb == 0)
    if np.any(held):
        i = np.flatnonzero(np.broadcast_to(held, np.broadcast(w, wb).shape).ravel())[0]
        raise FpjaxInputError(
            f"plant.delay.walk={float(np.broadcast_to(w, held.shape).ravel()[i]):g} with "
            f"plant.delay.walk_bound=0{where} holds the random walk at 0: set "
            "plant.delay.walk_bound > 0 (the walk's bound in s, e.g. plant.delay.walk_bound=0.2) "
            "or plant.delay.walk=0")


EST_RULES = (
    ("gamma", lambda v, dt: v >= 0, "must be >= 0 (adaptation rate, 1/s)"),
    ("eps", lambda v, dt: v > 0, "must be > 0 (normalisation floor)"),
    ("l", lambda v, dt: (v >= 0) & (v * dt < 1), "must satisfy 0 <= l and l * dt < 1 "
     "(output injection per step below 1)"),
    ("lz", lambda v, dt: v >= 0, "must be >= 0 (disturbance integrator gain)"),
    ("k1", lambda v, dt: v >= 0, "must be >= 0 (super-twisting gain)"),
    ("k2", lambda v, dt: v >= 0, "must be >= 0 (super-twisting gain)"),
    ("reg", lambda v, dt: v > 0, "must be > 0 (regularisation of sign(.): 0 has an "
     "infinite derivative)"),
    ("lag", lambda v, dt: v >= 0, "must be >= 0 (seconds)"),
    ("quantum", lambda v, dt: v >= 0, "must be >= 0 (0: no quantisation)"),
    ("h_min", lambda v, dt: v >= 0, "must be >= 0 (the estimate's lower bound; bank: the first "
     "candidate delay)"),
    ("lam", lambda v, dt: (v > 0) & (v <= 1), "must lie in (0, 1] (the bank's least-squares "
     "forgetting factor per step; 1: no forgetting), e.g. 0.9999"),
    ("mu", lambda v, dt: (v > 0) & (v <= 1), "must lie in (0, 1] (the bank's error-window "
     "forgetting factor per step), e.g. 0.99"),
    ("hyst", lambda v, dt: (v >= 0) & (v < 1), "must lie in [0, 1) (the bank's hysteresis, a "
     "share of the current model's error)"),
    ("floor", lambda v, dt: v >= 0, "must be >= 0 (the bank's error floor)"),
    ("ridge", lambda v, dt: v > 0, "must be > 0 (the bank's regularisation, e.g. 1e-8)"),
    ("info_min", lambda v, dt: (v >= 0) & (v < 1), "must lie in [0, 1) (the bank's excitation "
     "threshold on the normalised information)"),
    ("fit_tol", lambda v, dt: v >= 0, "must be >= 0 (the bank fits its parameters while the "
     "chosen model's error is within (1 + fit_tol) of the best one's), e.g. 0.9"),
)


def check_estimator(ep, h_model, *, dt: float, capacity: int, h_max_key: str = "h_max",
                    h_model_key: str = "controller.h", where: str = "") -> None:
    """Gains of :class:`fpjax.estimator.EstimatorParams` (or a dict of them) that make sense:
    signs, ``l dt < 1``, ``reg > 0``, ``h_min < h_max <=`` the buffer, the lag inside the
    buffer, the initial ĥ (``h_model``) inside ``[h_min, h_max]``."""
    get = (lambda k: np.asarray(ep[k], float)) if isinstance(ep, dict) else (  # noqa: E731
        lambda k: np.asarray(getattr(ep, k), float))
    for key, ok, msg in EST_RULES:
        v = get(key)
        if not np.all(ok(v, dt)):
            bad = v.ravel()[~np.ravel(np.broadcast_to(ok(v, dt), v.shape))]
            shown = f"{bad[0]:g}" + (f" (and {bad.size - 1} more)" if bad.size > 1 else "")
            raise FpjaxInputError(f"estimator.{key}={shown}{where} {msg}")
    h_cap = (capacity - 2) * dt
    lo, hi = get("h_min"), get("h_max")
    if np.any(hi <= lo):
        raise FpjaxInputError(f"estimator.h_max ({np.min(hi):g}) must be > estimator.h_min "
                              f"({np.max(lo):g}){where}")
    if np.any(hi > h_cap + 1e-12):
        raise FpjaxInputError(f"estimator.h_max = {np.max(hi):g} s{where} is beyond the delay "
                              f"buffer ({h_cap:g} s): lower it or raise {h_max_key}")
    if np.any(get("lag") > h_cap + 1e-12):
        raise FpjaxInputError(f"estimator.lag = {np.max(get('lag')):g} s{where} is beyond the "
                              f"buffer ({h_cap:g} s): lower it or raise {h_max_key}")
    hm = np.asarray(h_model, float)
    bad = (hm < lo - 1e-12) | (hm > hi + 1e-12)
    if np.any(bad):
        i = int(np.argmax(bad.ravel()))  # the first scenario out of its bounds
        pick = lambda a: float(np.broadcast_to(a, bad.shape).ravel()[i])  # noqa: E731
        raise FpjaxInputError(
            f"{h_model_key} = {pick(hm):g} s (the estimator's initial value) must lie in "
            f"[estimator.h_min, estimator.h_max] = [{pick(lo):g}, {pick(hi):g}]{where}: "
            f"lower estimator.h_min or change {h_model_key}")


def check_params(params, *, dt: float, capacity: int, names: dict | None = None,
                 batched: bool = False, block: int = 0, disturbance: str = "sanz",
                 r: int | None = None):
    """Validate a :class:`fpjax.loops.lti.Params` (one scenario, or a batch if ``batched``).

    Checks: every leaf finite; shapes consistent (A (n,n), B (n,m), ...); true and model
    delays within ``[0, (capacity-2) dt]`` (and at least ``(block + 1) dt`` for a loop in
    block mode); observer pole, divergence bound, tail fraction sensible; with
    ``disturbance="finite_time"`` (and the order ``r``) the finite-time predictor's gains
    (:func:`check_finite_time`). ``names`` maps a role to the config key a user sets (for the
    messages).
    """
    names = {"plant.h": "plant.h", "controller.h": "controller.h", "h_max": "h_max",
             **(names or {})}
    check_positive("dt", dt, "Set dt to the controller step in seconds, e.g. dt=0.001.")
    flat, _ = jax.tree_util.tree_flatten_with_path(params)
    for path, leaf in flat:
        arr = np.asarray(leaf)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            key = jax.tree_util.keystr(path)
            raise FpjaxInputError(
                f"parameter {key} has non-finite values ({arr.ravel()[:4]}...); every numeric "
                "setting must be a finite number: give the setting it comes from a finite "
                "value")
    lead = (slice(None),) if batched else ()
    pp, model = params.plant, params.model
    A, B = np.asarray(pp.A), np.asarray(pp.B)
    sh = A.shape[1:] if batched else A.shape
    if len(sh) != 2 or sh[0] != sh[1]:
        raise FpjaxInputError(f"plant A must be square (n, n), got shape {sh}")
    n = sh[0]
    shB = B.shape[1:] if batched else B.shape
    if len(shB) != 2 or shB[0] != n:
        raise FpjaxInputError(f"plant B must have shape (n, m) = ({n}, m), got {shB}")
    m = shB[1]
    expect = {"plant.dA": (pp.dA, (n, n)), "plant.dB": (pp.dB, (n, m)), "plant.d": (pp.d, (n,)),
              "plant.x0": (pp.x0, (n,)), "plant.u_hist": (pp.u_hist, (m,)),
              "model.A": (model.A, (n, n)), "model.B": (model.B, (n, m)),
              "gains.kp": (params.gains.kp, (m, n)), "gains.ki": (params.gains.ki, (m, n))}
    for key, (val, shape) in expect.items():
        got = np.shape(val)[1:] if batched else np.shape(val)
        if tuple(got) != shape:
            raise FpjaxInputError(f"{key} must have shape {shape} for n={n}, m={m}, got {got}")
    h_cap = (capacity - 2) * dt
    for role, h in ((names["plant.h"], pp.h), (names["controller.h"], model.h)):
        check_delay(role, h, dt=dt, capacity=capacity, h_max_key=names["h_max"])
        check_block(block, h, dt=dt, key=role)
    dp = params.delay_profile
    if dp != ():
        opt = lambda v, d=0.0: d if isinstance(v, tuple) else v  # noqa: E731
        lo, hi = profile_bounds(pp.h, dp.amp, dp.jitter, opt(dp.levels, ()), opt(dp.rate),
                                opt(dp.ramp_start), opt(dp.ramp_end), opt(dp.walk_bound))
        _check_profile_range(lo, hi, h_cap, names["h_max"])
        check_profile_settings(opt(dp.ramp_start), opt(dp.ramp_end), opt(dp.walk),
                               opt(dp.walk_bound), rate=opt(dp.rate))
        if np.any(np.asarray(dp.period) <= 0):
            raise FpjaxInputError("delay profile period must be > 0")
        At = np.asarray(pp.A) + np.asarray(pp.dA)
        norm = np.max(np.abs(np.linalg.eigvals(At.reshape(-1, n, n)))) * dt
        if norm > 0.5:
            raise FpjaxInputError(f"time-varying delay needs ‖A+ΔA‖·dt <= 0.5 (got {norm:.3g}): "
                                  "lower dt")
    if getattr(params, "estimator", ()) != ():
        check_estimator(params.estimator, model.h, dt=dt, capacity=capacity,
                        h_max_key=names["h_max"], h_model_key=names["controller.h"])
    if np.any(np.asarray(params.observer.p0) <= 0):
        raise FpjaxInputError("observer p0 must be > 0 (the observer's poles sit at -p0)")
    if disturbance == "finite_time":
        ob = params.observer
        check_finite_time(ob.L, ob.eps, ob.lam, r=2 if r is None else int(r), names=names)
    if np.any(np.asarray(params.bound) <= 0):
        raise FpjaxInputError("the divergence bound must be > 0")
    tf = np.asarray(params.tail_fraction)
    if np.any((tf <= 0) | (tf > 1)):
        raise FpjaxInputError(f"tail_fraction must lie in (0, 1], got {tf}")
    BtB = np.asarray(model.B).reshape(-1, n, m)
    if np.any(np.linalg.matrix_rank(BtB) < m):  # every scenario's at once
        raise FpjaxInputError("model B must have full column rank (B⁺ = (BᵀB)⁻¹Bᵀ is used)")
    return n, m


def check_values(values: dict, where: str = "") -> None:
    """Every knob value finite (config keys in the message)."""
    for key, val in values.items():
        try:
            arr = np.asarray(val, dtype=float) if not isinstance(val, (int, np.integer)) \
                else None
        except (TypeError, ValueError):
            raise FpjaxInputError(f"{key} = {val!r}{where} is not a number: set {key} to a "
                                  "number (or, for a vector setting, a list of numbers)") from None
        if arr is not None and not np.all(np.isfinite(arr)):
            raise FpjaxInputError(f"{key} = {val!r}{where} is not a finite number: set {key} to a "
                                  "finite value in the config or on the command line")


def check_scalar_values(values: dict, *, dt: float, capacity: int, where: str = "") -> None:
    """NumPy-only checks of a scalar-plant scenario's knob values (nothing is compiled):
    finite numbers, delays inside the buffer, sensible observer pole, bound and tail."""
    check_values(values, where)
    h_cap = (capacity - 2) * dt
    for key in ("plant.h", "controller.h"):
        if key in values:
            check_delay(key, values[key], dt=dt, capacity=capacity, where=where)
    if "plant.delay.amp" in values:
        g = lambda k, d=0.0: values.get(f"plant.delay.{k}", d)  # noqa: E731
        lo, hi = profile_bounds(values["plant.h"], g("amp"), g("jitter"), g("levels", ()),
                                g("rate"), g("ramp_start"), g("ramp_end"), g("walk_bound"))
        _check_profile_range(lo, hi, h_cap, "h_max", where)
        lv, tm = np.asarray(g("levels", ()), float), np.asarray(g("times", ()), float)
        if lv.shape[-1:] != tm.shape[-1:]:
            raise FpjaxInputError(f"plant.delay.levels ({lv.shape[-1:]}) and plant.delay.times "
                                  f"({tm.shape[-1:]}) need one time per level{where}")
        if tm.size and np.any(np.diff(tm, axis=-1) < 0):
            raise FpjaxInputError(f"plant.delay.times = {tm} must be increasing{where}")
        if np.any(np.asarray(g("walk"), float) < 0) or np.any(
                np.asarray(g("walk_bound"), float) < 0):
            raise FpjaxInputError(f"plant.delay.walk and plant.delay.walk_bound must be >= 0"
                                  f"{where}")
        check_profile_settings(g("ramp_start"), g("ramp_end"), g("walk"), g("walk_bound"), where,
                               rate=g("rate"))
        if np.any(np.asarray(values["plant.delay.period"], float) <= 0):
            raise FpjaxInputError("plant.delay.period must be > 0 (seconds)")
    if "estimator.gamma" in values:
        check_estimator({k.split(".", 1)[1]: v for k, v in values.items()
                         if k.startswith("estimator.")},
                        values.get("controller.h", values["plant.h"]), dt=dt,
                        capacity=capacity, where=where)
    rules = (("plant.b", lambda v: v != 0, "must be non-zero (the input gain)"),
             ("controller.p0", lambda v: v > 0, "must be > 0 (observer poles sit at -p0)"),
             ("sim.bound", lambda v: v > 0, "must be > 0"),
             ("sim.tail_fraction", lambda v: (v > 0) & (v <= 1), "must lie in (0, 1]"))
    for key, ok, msg in rules:
        if key in values and not np.all(ok(np.asarray(values[key], float))):
            raise FpjaxInputError(f"{key} = {values[key]}{where} {msg}")


def check_horizon(T: float, h, *, dt: float, key: str = "T", off: str = "sim.stability=false"):
    """The growth-rate estimate fits the last half of the run, which must span 4 delays and 200
    steps (:func:`fpjax.stability.min_horizon`): say how long ``T`` must be, or how to turn the
    estimate off."""
    from fpjax.stability import min_horizon

    h_top = float(np.max(np.asarray(h, float))) if np.size(h) else 0.0
    need = min_horizon(h_top, dt)
    if float(T) + 1e-9 < need:
        raise FpjaxInputError(
            f"{key}={T:g} is too short to measure the growth rate: with delays up to {h_top:g} s "
            f"at dt = {dt:g} it must be at least {need:g} s (8 delays, and 400 steps): set "
            f"{key}={need:g} or more, or {off} to skip the estimate")
