"""Studies from Python, without Hydra: the same runs the CLIs make, from plain values.

- :class:`SweepSpec` / :func:`run_sweep` (:mod:`fpjax.studies.sweep`): a delay-robustness
  sweep or Monte-Carlo study of any plant family (:mod:`fpjax.families`) into a directory, in
  resumable atomic chunks, with ``manifest.json``, ``results.csv`` / ``results.npz``,
  ``summary.json``, recorded trajectories and ``report.md``; :func:`plan_sweep` validates a spec
  and lays out its scenarios without running anything; :func:`load` opens a finished study as
  a pandas DataFrame (one row per scenario) or, with ``as_="xarray"``, a labelled
  ``xarray.Dataset`` (grid axes as dimensions, Monte-Carlo draws as ``draw``).
- :class:`~fpjax.studies.tune.TuneSpec` / :func:`~fpjax.studies.tune.run_tune`
  (:mod:`fpjax.studies.tune`): gradient-based tuning through the delayed closed loop, with the
  held-out evaluation, the tuned values' config and the figures of ``fpjax-tune``.

- :class:`~fpjax.studies.experiment.ExperimentSpec` / :func:`~fpjax.studies.experiment.run_experiment`
  (:mod:`fpjax.studies.experiment`): a few runs side by side (schemes × variants), with the
  ``metrics.json``, ``trajectory.npz``, ``summary.md`` and figures of ``fpjax-sim``.

``fpjax-sim``, ``fpjax-sweep`` and ``fpjax-tune`` compose their config, build a spec from it and
call these:
a study run either way gives the same rows, under the same fingerprint. Names are resolved on
first use (importing :mod:`fpjax.studies` imports no study module).
"""
from __future__ import annotations

from fpjax.lazy import exports

_EXPORTS = {"SweepSpec": "sweep", "plan_sweep": "sweep", "run_sweep": "sweep", "load": "sweep",
            "MAX_SCENARIOS": "sweep", "ExperimentSpec": "experiment",
            "run_experiment": "experiment"}
__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = exports(__name__, _EXPORTS)
