"""The closed loops: structure and arithmetic of each family's model, no settings.

- :mod:`fpjax.loops.lti`: the LTI loop (measurement → scheme → delay line → exact plant step)
  shared by the scalar and the state-space families: :func:`~fpjax.loops.lti.closed_loop`,
  :class:`~fpjax.loops.lti.ClosedLoop`, :class:`~fpjax.loops.lti.Params`;
- :mod:`fpjax.loops.uav`: the multirotor of seed §IV-B (vehicle, controller (19), RK4 plant):
  :func:`~fpjax.loops.uav.uav_loop`, :class:`~fpjax.loops.uav.UAVParams`.

A family (:mod:`fpjax.families`) declares its settings and maps them to one of these loops'
params; :func:`fpjax.simulate.simulate` runs any :class:`~fpjax.loops.lti.ClosedLoop`.
"""
