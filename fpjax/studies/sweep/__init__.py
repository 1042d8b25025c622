"""The sweep, in one place: a study of plain values from its spec to its tables.

Layers, each importing only the ones above it in this list (and never :mod:`fpjax.cli`):

- :mod:`~fpjax.studies.sweep.axes`: axis specs, the scenario design (grid × Monte-Carlo
  draws), the per-scenario knob columns, the delay checks and the study fingerprint;
- :mod:`~fpjax.studies.sweep.tables`: ``results.csv`` / ``results.npz``, the statistics of
  ``summary.json``, the worst and subsampled scenarios, and :func:`load` (a finished study as
  a pandas DataFrame or a labelled xarray Dataset);
- :mod:`~fpjax.studies.sweep.plan`: :class:`SweepSpec` and :func:`plan_sweep` (every check on
  concrete values, before anything compiles);
- :mod:`~fpjax.studies.sweep.run`: :func:`run_sweep` (chunks into the result store
  :mod:`fpjax.store`, assembly, recorded trajectories, the report).

The store (:mod:`fpjax.store`) sits below all of them and imports none of them. Names are
resolved on first use, so importing one layer does not import the others.
"""
from __future__ import annotations

from fpjax.lazy import exports

_EXPORTS = {
    "SweepSpec": "plan", "plan_sweep": "plan", "check_settings": "plan", "parse_part": "plan",
    "MAX_SCENARIOS": "plan", "REPORT_DEFAULTS": "plan", "METRICS": "plan", "NAMES": "plan",
    "auto_chunk": "plan", "varying_delay_knobs": "plan",
    "run_sweep": "run", "batch_fn": "run",
    "load": "tables", "read_table": "tables", "write_table": "tables", "summarize": "tables",
    "metric_table": "tables", "resolve_metric": "tables", "worst_indices": "tables",
    "subsample_indices": "tables",
    "Axis": "axes", "Design": "axes", "parse_axis": "axes", "parse_axes": "axes",
    "flatten_specs": "axes", "design": "axes", "knob_columns": "axes", "check_delays": "axes",
    "fingerprint": "axes", "DERIVED": "axes", "SPEC_KINDS": "axes",
}
__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = exports(__name__, _EXPORTS)
