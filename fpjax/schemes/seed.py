"""The seed's schemes on the scheme protocol (:mod:`fpjax.schemes`): a PI controller
(:func:`fpjax.controller.pi_controller`) on a prediction (:func:`fpjax.predictor.predictor`),
with the feedforwards of the seed's Table I.

- ``pi``: no prediction; ``fsa``: the standard (Manitius-Olbrot/Artstein) prediction;
- ``lechappe`` ([4], Table I): the corrected prediction X_p, static feedforward;
- ``du`` ([6], Table I): X_p3 with the disturbance prediction, current feedforward;
- ``proposed`` (Lee & Son, eq. 16-17): X_p2, error and feedforward previewed at t + ĥ, the
  disturbance prediction compensated; on the UAV family it is controller (19);
- ``sanz2017`` ([7], the UAV family only): X_p2 per axis, current references, r = 0.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from fpjax.controller import PIInputs, pi_controller
from fpjax.predictor import predictor, predictor_tv
from fpjax.schemes import Parts, Scheme, SchemeOut
from fpjax.types import pinv_left


class PredictorPIState(NamedTuple):
    pred: object  # the predictor's state (ring buffer ``buf``, sums, observer)
    integ: jnp.ndarray  # the PI's integral


def predictor_pi(kind: str, *, preview: bool, feedforward: str, compensate: bool):
    """``build`` of a PI on the prediction of :func:`fpjax.predictor.predictor` ``kind``."""

    def build(spec) -> Parts:
        n, m, dt, cap = spec.n, spec.m, spec.dt, spec.capacity
        if spec.estimator:
            pred = predictor_tv(kind, n, m, dt, cap, r=spec.r, gain_rule=spec.gain_rule,
                                resync_every=spec.resync_every)
        else:
            pred = predictor(kind, n, m, dt, cap, r=spec.r, gain_rule=spec.gain_rule,
                             resync_every=spec.resync_every, block=spec.block,
                             disturbance=spec.disturbance)
        ctrl = pi_controller(dt, preview=preview, feedforward=feedforward,
                             compensate_disturbance=compensate)

        def discretise(p):
            pp = p.plant
            return (pred.discretise(p.model, p.observer, pp.u_hist, pp.x0),
                    (p.gains, p.model.A, pinv_left(p.model.B)))

        def init(c, x0, u_hist):
            return PredictorPIState(pred.init(c[0], x0, u_hist), ctrl.init(n, x0.dtype))

        def step(c, s, z):
            pc, pi = c
            if spec.estimator:
                ps, (X, P, dhat, h_hat) = pred.step(pc, s.pred, (z.k, z.x, z.u_prev, z.h_in))
                refs = z.reference(h_hat)
            else:
                ps, (X, P, dhat) = pred.step(pc, s.pred, (z.k, z.x, z.u_prev))
                refs, h_hat = z.reference(), ()
            integ, u = ctrl.step(pi, s.integ, PIInputs(X, *refs, dhat))
            return PredictorPIState(ps, integ), SchemeOut(u, X, P, dhat, h_hat)

        def start(c, s, k0):
            return s._replace(pred=pred.start(c[0], s.pred, k0))

        return Parts(discretise, init, step,
                     start if pred.start is not None and not spec.estimator else None)

    return build


_OBS = ("controller.kp", "controller.ki", "controller.lam", "controller.p0")
_SEED = dict(block_lines=True, estimators=True)

PI = Scheme("pi", predictor_pi("none", preview=False, feedforward="static", compensate=False),
            "PI on x - x_r(t), no prediction", predicts="x",
            **{**_SEED, "estimators": False})  # no predictor, no preview: ĥ is never read
FSA = Scheme("fsa", predictor_pi("standard", preview=False, feedforward="static",
                                 compensate=False),
             "PI on the standard (Manitius-Olbrot/Artstein) prediction x_p - x_r(t)",
             predicts="x_p", **_SEED)
LECHAPPE = Scheme("lechappe", predictor_pi("lechappe", preview=False, feedforward="static",
                                           compensate=False),
                  "[4] Léchappé et al.: PI on X_p - x_r(t), u_r = -B⁺A x_r", predicts="X_p",
                  **_SEED)
DU = Scheme("du", predictor_pi("du", preview=False, feedforward="current", compensate=True),
            "[6] Du et al.: PI on X_p3 - x_r(t), u_r = B⁺(x_r' - A x_r) - B⁺ d̂1(t+h)",
            predicts="X_p3", uses_disturbance_predictor=True, tunable=_OBS, **_SEED)
PROPOSED = Scheme(
    "proposed", predictor_pi("sanz", preview=True, feedforward="preview", compensate=True),
    "Lee & Son: PI on X_p2 - x_r(t+h), u_r at t+h, - B⁺ d̂1(t+h)", predicts="X_p2",
    uses_disturbance_predictor=True, families=("scalar", "statespace", "uav"), tunable=_OBS,
    preview=True, notes={"uav": "Lee & Son (19): X_p2 per axis, references at t+h, "
                                "disturbance prediction d̂(t+h) of order r"}, **_SEED)
SANZ2017 = Scheme(
    "sanz2017", None,
    "[7] Sanz et al. 2017 as reconstructed (the README's UAV section): X_p2 per axis, current "
    "references, current d̂ (r = 0)", predicts="X_p2", uses_disturbance_predictor=True,
    families=("uav",), tunable=(), observer_order=0)
