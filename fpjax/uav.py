"""The multirotor UAV (seed §IV-B), under its earlier name: the loop lives in
:mod:`fpjax.loops.uav`, its settings (knob table, :func:`make_params`, the checks) in the UAV
family, :mod:`fpjax.families.uav`; this module re-exports both for existing code
(``fpjax.uav.uav_loop``, ``fpjax.uav.uav_params(plant__h=0.5)``)."""
from fpjax.families.uav import (DEFAULTS, KNOBS, TABLE, check_uav_params, complete, make_batch,
                                make_params, uav_params)
from fpjax.loops.uav import (AXES, G, MIX_GAINS, MIX_SIGNS, N_INPUT, N_STATE, OUTPUT_NAMES,
                             WIDTH, CtrlCoeffs, CtrlOut, CtrlState, MotorPhys, UAVDisc,
                             UAVGains, UAVParams, UAVPhys, UAVRef, UAVState, UAVStepOut,
                             double_integrator_prediction, hover_input, mixing_matrix,
                             motor_forces, thrust_direction, uav_controller, uav_loop,
                             uav_motor_vector_field, uav_reference, uav_vector_field,
                             window_sums_restart, window_sums_update)

__all__ = ["DEFAULTS", "KNOBS", "TABLE", "check_uav_params", "complete", "make_batch",
           "make_params", "uav_params", "AXES", "G", "MIX_GAINS", "MIX_SIGNS", "N_INPUT",
           "N_STATE", "OUTPUT_NAMES", "WIDTH", "CtrlCoeffs", "CtrlOut", "CtrlState",
           "MotorPhys", "UAVDisc", "UAVGains", "UAVParams", "UAVPhys", "UAVRef", "UAVState",
           "UAVStepOut", "double_integrator_prediction", "hover_input", "mixing_matrix",
           "motor_forces", "thrust_direction", "uav_controller", "uav_loop",
           "uav_motor_vector_field", "uav_reference", "uav_vector_field",
           "window_sums_restart", "window_sums_update"]
