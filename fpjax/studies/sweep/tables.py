"""A study's tables: ``results.csv`` / ``results.npz`` (one row per scenario), the statistics
of ``summary.json``, the worst and subsampled scenarios, and :func:`load` (a finished study as
a pandas DataFrame or a labelled xarray Dataset)."""
from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from fpjax.simulate import METRIC_LABELS, METRIC_NAMES
from fpjax.store import atomic_savez, atomic_write_text


def write_table(out: Path, table: Mapping[str, np.ndarray]) -> None:
    """``results.npz`` and ``results.csv`` (one row per scenario), both atomically."""
    out = Path(out)
    atomic_savez(out / "results.npz", **{k: np.asarray(v) for k, v in table.items()})
    names = list(table)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    cols = [np.asarray(table[k]) for k in names]

    def fmt(v):
        if isinstance(v, (bool, np.bool_)):
            return "1" if v else "0"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        return repr(float(v))

    for row in zip(*cols):
        w.writerow([fmt(v) for v in row])
    atomic_write_text(out / "results.csv", buf.getvalue())


def read_table(out: Path) -> dict:
    with np.load(Path(out) / "results.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def resolve_metric(name: str, columns: Sequence[str]) -> str | None:
    """A metric column by name: exact, or the first component (``rms_e_tail`` →
    ``rms_e_tail.x`` for a plant with several outputs); None if absent."""
    if name in columns:
        return name
    for c in columns:
        if c.startswith(name + "."):
            return c
    return None


# metrics that are codes, not quantities: no map, percentile or ranking of them means anything
CATEGORICAL = ("verdict", "growth_note", "diverged")


def categorical_message(name: str, key: str = "metric") -> str:
    return (f"{key}={name} is a category, not a quantity to map or rank: the σ map "
            "(growth.png) marks every cell's verdict and the report counts them; choose a "
            "numeric metric, e.g. rms_e_tail or growth_rate")


PCTS = (5, 50, 95)


def _stats(v: np.ndarray):
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    p = np.percentile(v, PCTS)
    return {"p5": float(p[0]), "p50": float(p[1]), "p95": float(p[2]), "max": float(v.max()),
            "mean": float(v.mean()), "n": int(v.size)}


def summarize(table: Mapping[str, np.ndarray], metric_names: Sequence[str]) -> dict:
    """Failure rate and percentiles 5/50/95/max of each metric (over the scenarios that did not
    diverge; ``t_diverge`` over those that did)."""
    div = np.asarray(table["diverged"], bool)
    out = {"n": int(div.size), "failures": int(div.sum()),
           "failure_rate": float(div.mean()) if div.size else 0.0, "metrics": {}}
    for m in metric_names:
        if m == "diverged":
            continue
        v = np.asarray(table[m], float)
        out["metrics"][m] = _stats(v[div] if m == "t_diverge" else v[~div])
    return out


def worst_indices(table: Mapping[str, np.ndarray], metric: str, k: int) -> np.ndarray:
    """The ``k`` worst scenarios: diverged ones first (earliest divergence first), then the
    largest ``metric``."""
    div = np.asarray(table["diverged"], bool)
    td = np.asarray(table["t_diverge"], float)
    m = np.asarray(table[metric], float)
    key_div = np.where(div, td, np.inf)  # earlier divergence = worse
    key_m = np.where(div | ~np.isfinite(m), np.inf, -m)
    order = np.lexsort((key_m, key_div))  # primary: divergence time, then -metric
    return order[: min(k, len(order))]


def subsample_indices(table: Mapping[str, np.ndarray], metric: str, n: int, n_worst: int,
                      seed: int) -> np.ndarray:
    """Scenarios whose trajectories are recorded: the worst ``n_worst`` plus an evenly spread,
    seeded random subset, ``n`` in all (sorted)."""
    S = len(table["diverged"])
    n = min(int(n), S)
    if n <= 0:
        return np.zeros((0,), int)
    worst = list(worst_indices(table, metric, min(n_worst, n)))
    rest = np.setdiff1d(np.arange(S), worst)
    rng = np.random.default_rng(int(seed))
    pick = rng.choice(rest, size=min(n - len(worst), rest.size), replace=False) if rest.size \
        else np.zeros((0,), int)
    return np.sort(np.concatenate([np.asarray(worst, int), pick.astype(int)]))


def metric_table(family, out: dict) -> dict:
    """Flatten per-component metrics: ``name`` for one output, ``name.<output>`` for several."""
    names = tuple(family.output_names)
    table = {}
    order = list(METRIC_NAMES) + ["effort"]
    for k in sorted(out, key=lambda k: order.index(k) if k in order else len(order)):
        v = np.asarray(out[k])
        if v.ndim == 2 and v.shape[1] == 1:
            table[k] = v[:, 0]
        elif v.ndim == 2:
            for i in range(v.shape[1]):
                sub = names[i] if k != "effort" and i < len(names) else str(i)
                table[f"{k}.{sub}"] = v[:, i]
        else:
            table[k] = v
    return table


# ------------------------------------------------------------------------------------------
# A finished study as data
# ------------------------------------------------------------------------------------------

_LABEL = re.compile(r"^(.*?)\s*\[([^\[\]]*)\]$")


def _label_unit(text: str) -> tuple[str, str]:
    """``"true delay h [s]"`` → ``("true delay h", "s")``; a label without a unit → (it, "")."""
    m = _LABEL.match(str(text))
    return (m.group(1), m.group(2)) if m else (str(text), "")


def load(out, as_: str = "pandas"):
    """A finished study in ``out`` as data: ``as_="pandas"`` (default) a ``pandas.DataFrame``
    with one row per scenario (the columns of ``results.csv``; ``df.attrs`` holds the study's
    name, scheme, family, fingerprint and the label and unit of each axis); ``as_="xarray"`` an
    ``xarray.Dataset`` with the grid axes as dimensions (their values as coordinates, first
    axis slowest, as laid out), a ``draw`` dimension where the study has Monte-Carlo draws, one
    data variable per column, and ``long_name`` / ``units`` attributes from the family's knob
    table as recorded in the manifest. ``as_="dict"``: the columns as NumPy arrays.

    Only a complete, verified study is opened (:func:`fpjax.store.status`). pandas and xarray
    are optional: ``pip install 'fpjax[data]'``."""
    from fpjax.store import read_manifest, status
    from fpjax.studies.sweep.axes import parse_axis
    from fpjax.validate import FpjaxInputError

    out = Path(out)
    if as_ not in ("pandas", "xarray", "dict"):
        raise FpjaxInputError(f"as_={as_!r}: choose pandas, xarray or dict")
    if not out.exists():
        raise FpjaxInputError(f"load({str(out)!r}): no such directory: give a finished "
                              "study's directory (the one holding manifest.json)")
    if not out.is_dir():
        raise FpjaxInputError(f"load({str(out)!r}): a file, not a study's directory: give the "
                              f"directory that holds it ({str(out.parent)!r})")
    state, why = status(out)
    if state == "none":  # a multirun's directory: its jobs' studies lie below it
        below = sorted(str(m.parent.relative_to(out)) for m in out.rglob("manifest.json"))
        if below:
            why += (f"; it holds {len(below)} stud{'y' if len(below) == 1 else 'ies'} below it "
                    f"({', '.join(below[:3])}{', ...' if len(below) > 3 else ''}): load each "
                    "one's own directory")
    if state != "complete":
        raise FpjaxInputError(f"load({str(out)!r}): {why}")
    table = read_table(out)
    man = read_manifest(out)
    study = man.get("study", {}) or {}
    labels = dict(study.get("labels", {}) or {})
    meta = {"name": study.get("name", ""), "scheme": man.get("controller", ""),
            "family": man.get("plant_kind", ""), "fingerprint": man.get("fingerprint", ""),
            "T": man.get("T"), "dt": man.get("dt"), "samples": int(man.get("samples", 0)),
            "seed": int(man.get("seed", 0))}
    if as_ == "dict":
        return table
    if as_ == "pandas":
        try:
            import pandas as pd
        except ImportError:
            raise FpjaxInputError("load(..., as_='pandas') needs pandas: pip install "
                                  "'fpjax[data]' (or pandas), or use as_='dict'") from None
        df = pd.DataFrame({k: np.asarray(v) for k, v in table.items()})
        df.attrs.update(meta)
        df.attrs["labels"] = {k: _label_unit(v)[0] for k, v in labels.items()}
        df.attrs["units"] = {k: _label_unit(v)[1] for k, v in labels.items()}
        return df
    try:
        import xarray as xr
    except ImportError:
        raise FpjaxInputError("load(..., as_='xarray') needs xarray: pip install 'fpjax[data]' "
                              "(or xarray), or use as_='pandas'") from None
    axes = [parse_axis(a["name"], {a["kind"]: list(a["args"])}) for a in man.get("axes", [])]
    grid = [a for a in axes if a.is_grid]
    reps = max(meta["samples"], 1)
    shape = tuple(len(a.values) for a in grid)
    dims = tuple(a.name for a in grid) + (("draw",) if meta["samples"] > 0 else ())
    full = shape + ((reps,) if meta["samples"] > 0 else ())
    coords = {a.name: (a.name, np.asarray(a.values)) for a in grid}
    if meta["samples"] > 0:
        coords["draw"] = ("draw", np.arange(reps))
    data = {}
    for k, v in table.items():
        v = np.asarray(v)
        if k in coords or v.ndim != 1:  # (results columns are one value per scenario)
            continue
        data[k] = (dims, v.reshape(full))
    ds = xr.Dataset(data, coords=coords, attrs=meta)
    for k in list(ds.variables):
        base = k.split(".")[0]  # a metric per output: rms_e_tail.x
        if k in labels:
            name, unit = _label_unit(labels[k])
            ds[k].attrs.update(long_name=name, units=unit)
        elif base in METRIC_LABELS:
            name, unit = METRIC_LABELS[base]
            ds[k].attrs.update(long_name=name + (f" ({k[len(base) + 1:]})" if k != base else ""),
                               units=unit)
    return ds
