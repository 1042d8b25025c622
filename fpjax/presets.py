"""Named plant presets and a one-call constructor of :class:`fpjax.loops.lti.Params`.

``dcmotor`` is the seed's Table II: ``a = -1/1.1 s⁻¹``, ``b = 894/1.1``, ``Δa = -0.2 a``,
``Δb = +0.2 b``, ``d = 5``, ``h = 1 s``, ``ω(0) = 0`` (r/min).
"""
from __future__ import annotations

import jax.numpy as jnp

from fpjax.loops.lti import DelayProfile, Params
from fpjax.controller import PIParams, double_pole_gains
from fpjax.estimator import estimator_params
from fpjax.observer import LEVANT_LAMBDA, ObserverParams
from fpjax.plant import PlantParams
from fpjax.predictor import ModelParams
from fpjax.reference import RefParams, sine_reference

DCMOTOR = dict(a=-1.0 / 1.1, b=894.0 / 1.1, da_rel=-0.2, db_rel=0.2, d=5.0, h=1.0, x0=0.0)

PRESETS = {"dcmotor": DCMOTOR}


def scalar_params(*, a, b, da=0.0, db=0.0, d=0.0, h=1.0, h_model=None, x0=0.0, u_hist=0.0,
                  kp=None, ki=None, lam=1.0, p0=10.0, ft_L=10.0, ft_eps=1e-3, ft_lam=None,
                  reference: RefParams | None = None,
                  bound=1.0e4, tail_fraction=1.0 / 3.0, delay_profile=None, estimator=None,
                  dtype=jnp.float64) -> Params:
    """Params of a scalar plant ``x' = (a+da) x + (b+db) u(t-h) + d`` with model (a, b, ĥ).

    Gains default to the double-pole rule with ``λ = lam``; ``h_model`` defaults to ``h``.
    ``p0`` is [5]'s observer pole; ``ft_L``, ``ft_eps``, ``ft_lam`` (default Levant's λ) the
    finite-time predictor's gains (:class:`fpjax.observer.ObserverParams`).
    ``delay_profile``: the fields of :class:`fpjax.loops.lti.DelayProfile` in order (a
    tuple, or a dict by name); ``estimator``: a dict of :class:`fpjax.estimator.
    EstimatorParams` gains (defaults filled).
    """
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    m11 = lambda v: jnp.asarray(v, dtype).reshape(1, 1)  # noqa: E731
    kp0, ki0 = double_pole_gains(a, b, lam)
    kp = kp0 if kp is None else kp
    ki = ki0 if ki is None else ki
    h_model = h if h_model is None else h_model
    ref = sine_reference() if reference is None else reference
    ref = RefParams(*(jnp.asarray(v, dtype) for v in ref))
    plant = PlantParams(m11(a), m11(b), m11(da), m11(db), f([d]), f(h), f([x0]), f([u_hist]))
    model = ModelParams(m11(a), m11(b), f(h_model))
    if isinstance(delay_profile, dict):
        base = dict(amp=0.0, period=1.0, phase=0.0, jitter=0.0, key=(0, 0))
        delay_profile = DelayProfile(**{**base, **delay_profile})
    dp = () if delay_profile is None else DelayProfile(*(
        v if isinstance(v, tuple) and i > 4 else
        jnp.asarray(v, jnp.uint32) if i == 4 else f(v) for i, v in enumerate(delay_profile)))
    obs = ObserverParams(f(p0), f(ft_L), f(ft_eps),
                         f(LEVANT_LAMBDA if ft_lam is None else ft_lam))
    ep = () if estimator is None else estimator_params(dtype, **estimator)
    return Params(plant, model, PIParams(m11(kp), m11(ki)), obs, ref,
                  f(bound), f(tail_fraction), dp, ep)


def dcmotor_params(*, da=None, db=None, d=None, h=None, **kw) -> Params:
    """Table II with optional overrides (Δa, Δb absolute; defaults -0.2a, +0.2b)."""
    P = DCMOTOR
    a, b = P["a"], P["b"]
    return scalar_params(a=a, b=b, da=P["da_rel"] * a if da is None else da,
                         db=P["db_rel"] * b if db is None else db,
                         d=P["d"] if d is None else d, h=P["h"] if h is None else h, **kw)
