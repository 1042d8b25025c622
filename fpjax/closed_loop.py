"""The LTI closed loop, under its earlier name: it lives in :mod:`fpjax.loops.lti` (this
module re-exports it for existing code: ``from fpjax.closed_loop import Params``)."""
from fpjax.loops.lti import (SCHEMES, UNFROZEN_FIELDS, ClosedLoop, DelayProfile, Discretised,
                             LoopState, Params, StepOut, closed_loop, freeze_state, homogeneous,
                             profile_delay, walk_init, walk_step)

__all__ = ["SCHEMES", "UNFROZEN_FIELDS", "ClosedLoop", "DelayProfile", "Discretised",
           "LoopState", "Params", "StepOut", "closed_loop", "freeze_state", "homogeneous",
           "profile_delay", "walk_init", "walk_step"]
