"""Reports of finished sweeps: ``report.md`` (or ``.html``) with PNG figures. Matplotlib, no Hydra.

:func:`build_report` takes one or more sweep directories (the jobs of a multirun: controllers,
observer orders, references...) and puts them side by side:

- 2-D grids: a heat-map of the chosen metric per job, divergent cells hatched, with optional
  analytic overlays (``small_gain``: the bound ``|Δb/b| max_ω|G(jω)| < 1`` of the disturbance
  predictor's inner loop; ``delay_margin``: the delay margin of the PI loop on the true plant;
  both computed by :mod:`fpjax.analysis`) and marked points; with several jobs also one
  panel overlaying every job's stability boundary;
- the growth rate σ (:mod:`fpjax.stability`) where the sweep measured it: a heat-map of σ per
  job on a diverging colour map centred on 0 with the σ = 0 contour as *the* stability boundary
  (and the same overlays), one panel of every job's σ = 0 boundary, the range of the first axis
  that is stable by σ, and the most unstable scenarios ranked by σ;
- 1-D grids: the metric and the failure rate against the axis;
- Monte-Carlo: the CDF of each metric per job, 5/50/95 % bands of e(t) from the recorded random
  subsample, and the worst scenarios listed with their parameters and plotted.
"""
from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm, Normalize, TwoSlopeNorm  # noqa: E402

# the analytic overlays (also importable from here, as before)
from fpjax.analysis import pi_delay_margin, small_gain_bound  # noqa: E402,F401
from fpjax.studies.sweep.axes import DERIVED_LABELS  # noqa: E402

METRICS = ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "effort")
GRID_KINDS = ("values", "linspace", "logspace")
LABEL_KEYS = ("controller.name", "controller.disturbance", "controller.r", "controller.p0",
              "controller.ft.L", "controller.gain_rule",
              "controller.lam", "reference.name", "plant.name", "disturbance.name", "dt", "T",
              "dtype")
COLORS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


# ------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------


def _nest(flat: dict) -> dict:
    """``{"controller.r": 1}`` → ``{"controller": {"r": 1}}``."""
    out: dict = {}
    for key, val in flat.items():
        d = out
        *parents, leaf = key.split(".")
        for part in parents:
            nxt = d.get(part)
            if not isinstance(nxt, dict):
                nxt = d[part] = {}
            d = nxt
        d[leaf] = val
    return out


def study_settings(manifest: dict, path: Path | None = None) -> dict:
    """The settings of a sweep as a nested dict (``controller.r``, ``plant.a``, ``report``,
    ``sweep.name``...), from the ``study`` section of its manifest (the runner records the
    family, scheme, structural settings, base knob values and report options there). A
    directory written before the manifest had it: from the ``config.yaml`` next to it."""
    study = manifest.get("study")
    if study is None:
        if path is not None and (Path(path) / "config.yaml").exists():
            import yaml

            return yaml.safe_load((Path(path) / "config.yaml").read_text()) or {}
        return {"controller": {"name": manifest.get("controller", "job")}}
    flat = {**study.get("structure", {}), **study.get("base", {}),
            **study.get("describe", {})}
    flat.update({"controller.name": study.get("scheme", manifest.get("controller")),
                 "plant.kind": study.get("family"), "dt": manifest.get("dt"),
                 "T": manifest.get("T"), "dtype": study.get("dtype"),
                 "sweep.name": study.get("name"), "sweep.notes": study.get("notes")})
    cfg = _nest(flat)
    cfg["report"] = dict(study.get("report", {}) or {})
    return cfg


def _get(d: dict, dotted: str, default=None):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return default
        d = d[part]
    return d


class Job:
    """One finished sweep directory."""

    def __init__(self, path: Path):
        from fpjax.store import NotReady, status

        self.path = Path(path)
        state, why = status(self.path)  # finished, and its results match their checksums
        if state != "complete":
            raise NotReady(why)
        self.manifest = json.loads((self.path / "manifest.json").read_text())
        self.summary = json.loads((self.path / "summary.json").read_text())
        self.cfg = study_settings(self.manifest, self.path)  # no config file needed
        self.labels = dict((self.manifest.get("study") or {}).get("labels", {}))
        with np.load(self.path / "results.npz") as z:
            self.table = {k: z[k] for k in z.files}
        tp = self.path / "traj.npz"
        self.traj = None
        if tp.exists():
            with np.load(tp) as z:
                self.traj = {k: z[k] for k in z.files}
        self.label = str(_get(self.cfg, "controller.name", "job"))

    @property
    def grid_axes(self):
        return [a for a in self.manifest["axes"] if a["kind"] in GRID_KINDS]

    @property
    def mc_axes(self):
        return [a for a in self.manifest["axes"] if a["kind"] not in GRID_KINDS]


def find_jobs(root: Path, problems: list | None = None) -> list[Path]:
    """Finished sweep directories under ``root`` (itself, or the jobs of a multirun), whose
    results match the checksums recorded when they finished. Sweep directories that are not
    (unfinished, damaged) are left out; with ``problems`` (a list) each is appended to it as
    ``(path, message)``, the message saying what to do."""
    from fpjax.store import status

    root = Path(root)
    cands = [root] if (root / "manifest.json").exists() else sorted(
        p.parent for p in root.rglob("manifest.json"))
    found = []
    for d in cands:
        state, why = status(d)
        if state == "complete":
            found.append(d)
        elif problems is not None:
            problems.append((d, why))

    def order(d):  # the order the jobs were started in (a multirun's job order)
        try:
            return (float(json.loads((d / "manifest.json").read_text()).get("created", 0)),
                    str(d))
        except (OSError, ValueError):
            return (0.0, str(d))

    return sorted(found, key=order)


def _labels(jobs: Sequence[Job]) -> None:
    """Label jobs by the settings that differ between them (controller first)."""
    if len(jobs) < 2:
        return
    keys = []
    for k in LABEL_KEYS:
        vals = {json.dumps(_get(j.cfg, k), default=str) for j in jobs}
        if len(vals) > 1:
            keys.append(k)
    for j in jobs:
        parts = []
        for k in keys:
            v = _get(j.cfg, k)
            parts.append(str(v) if k.endswith(".name") else f"{k.split('.')[-1]}={_num(v)}")
        j.label = " · ".join(parts) or j.label
    groups: dict = {}
    for j in jobs:
        groups.setdefault(j.label, []).append(j)
    for same in (g for g in groups.values() if len(g) > 1):
        # jobs the listed settings do not tell apart: every one of them labelled by the other
        # settings that differ among them (or, if none does, by its directory)
        flats = [_flat_settings(j.cfg) for j in same]
        names = sorted({k for f in flats for k in f})
        diff = [k for k in names if not k.startswith(("report.", "sweep."))
                and len({json.dumps(f.get(k), default=str) for f in flats}) > 1]
        for j, f in zip(same, flats):
            extra = [f"{k.removesuffix('.name')}={_num(f.get(k))}" for k in diff[:3]]
            j.label = " · ".join([j.label] + extra) if extra else f"{j.label} ({j.path.name})"


def _flat_settings(cfg: dict, prefix: str = "") -> dict:
    """A nested settings dict as ``{dotted key: value}``."""
    out = {}
    for k, v in cfg.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_settings(v, key + "."))
        else:
            out[key] = v
    return out


# ------------------------------------------------------------------------------------------
# Figures
# ------------------------------------------------------------------------------------------


def _is_log(axis: dict) -> bool:
    """Log-scaled plot axis: logspace grids, and value lists spanning a decade or more."""
    if axis["kind"] == "logspace":
        return True
    v = np.asarray(axis["args"], float)
    return axis["kind"] == "values" and v.size > 2 and v.min() > 0 and v.max() / v.min() >= 10


def _edges(v: np.ndarray, log: bool) -> np.ndarray:
    v = np.asarray(v, float)
    if v.size == 1:
        return np.array([v[0] * 0.9, v[0] * 1.1]) if log else np.array([v[0] - 0.5, v[0] + 0.5])
    w = np.log(v) if log else v
    mid = (w[1:] + w[:-1]) / 2
    e = np.concatenate([[w[0] - (mid[0] - w[0])], mid, [w[-1] + (w[-1] - mid[-1])]])
    return np.exp(e) if log else e


def _grid_values(job: Job, metric: str):
    """Per grid cell: the median metric of the non-diverged draws and the failure fraction."""
    ga = job.grid_axes
    shape = tuple(job.manifest["grid_shape"])
    g = job.table["grid"]
    div = job.table["diverged"].astype(bool)
    m = np.asarray(job.table[metric], float)
    n_cells = int(np.prod(shape))
    med = np.full(n_cells, np.nan)
    fail = np.zeros(n_cells)
    for c in range(n_cells):
        sel = g == c
        fail[c] = div[sel].mean()
        ok = m[sel & ~div]
        ok = ok[np.isfinite(ok)]
        if ok.size:
            med[c] = np.median(ok)
    from fpjax.studies.sweep.axes import parse_axis

    vals = [parse_axis(a["name"], {a["kind"]: a["args"]}).values for a in ga]
    return vals, med.reshape(shape), fail.reshape(shape)


def has_growth(job: "Job") -> bool:
    """Whether the sweep measured growth rates (``sweep.stability``)."""
    return "growth_rate" in job.table and np.isfinite(
        np.asarray(job.table["growth_rate"], float)).any()


def _grid_growth(job: Job):
    """Per grid cell: the largest σ over the draws (the worst case) and the fraction of draws
    whose verdict is not ``stable`` (unstable, marginal or undetermined)."""
    from fpjax.stability import STABLE, UNSTABLE

    shape = tuple(job.manifest["grid_shape"])
    g = job.table["grid"]
    sig = np.asarray(job.table["growth_rate"], float)
    ver = np.asarray(job.table["verdict"]).astype(int)
    n_cells = int(np.prod(shape))
    worst = np.full(n_cells, np.nan)
    notst = np.zeros(n_cells)
    for c in range(n_cells):
        sel = g == c
        v = sig[sel]
        if np.isfinite(v).any():
            worst[c] = np.nanmax(v)
        if np.any(ver[sel] == UNSTABLE) and not np.nanmax(np.append(v, -np.inf)) > 0:
            worst[c] = np.inf  # unstable without a finite σ (diverged nonlinear, overflow)
        notst[c] = np.mean(ver[sel] != STABLE)
    from fpjax.studies.sweep.axes import parse_axis

    vals = [parse_axis(a["name"], {a["kind"]: a["args"]}).values for a in job.grid_axes]
    return vals, worst.reshape(shape), notst.reshape(shape)


def _grid_verdicts(job: Job):
    """Per grid cell: the fraction of draws whose verdict is ``marginal`` (the rightmost root
    within its tolerance of the axis) and ``undetermined`` (the estimate failed or was not
    resolved: its note says why), each (grid shape)."""
    from fpjax.stability import MARGINAL, UNDETERMINED

    shape = tuple(job.manifest["grid_shape"])
    g = np.asarray(job.table["grid"])
    ver = np.asarray(job.table["verdict"]).astype(int)
    n_cells = int(np.prod(shape))
    marg, und = np.zeros(n_cells), np.zeros(n_cells)
    for c in range(n_cells):
        sel = g == c
        if sel.any():
            marg[c] = np.mean(ver[sel] == MARGINAL)
            und[c] = np.mean(ver[sel] == UNDETERMINED)
    return marg.reshape(shape), und.reshape(shape)


def _verdict_counts(job: Job) -> str:
    """``stable S %, marginal m, undetermined u`` (cells of the grid, by the worst draw)."""
    _, _, notst = _grid_growth(job)
    marg, und = _grid_verdicts(job)
    return (f"stable {100 * (1 - notst.mean()):.0f} %, marginal {int(np.sum(marg > 0))}, "
            f"undetermined {int(np.sum(und > 0))}")


def _panels(ncol: int):
    """A figure of ``ncol`` map panels, at most 3 a row."""
    ncols = min(ncol, 3)
    nrows = math.ceil(ncol / ncols)
    fig, axs = plt.subplots(nrows, ncols, figsize=(4.8 * ncols + 1.0, 4.0 * nrows),
                            squeeze=False, layout="constrained")
    return fig, axs.ravel()


def _map_axes(ax, ga, xs_log: bool, ys_log: bool) -> None:
    ax.set_xscale("log" if xs_log else "linear")
    ax.set_yscale("log" if ys_log else "linear")
    ax.set_xlabel(_axis_label(ga[0]["name"]))
    ax.set_ylabel(_axis_label(ga[1]["name"]))


def _finish(fig, axs, ncol: int, mesh, label: str, path: Path) -> None:
    for ax in axs[ncol:]:
        ax.axis("off")
    if mesh is not None:
        fig.colorbar(mesh, ax=list(axs), shrink=0.8, location="right", label=label)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def growth_maps(jobs: Sequence[Job], path: Path, *, overlay=None) -> list[str]:
    """Heat-maps of σ (the worst over a cell's draws) per job, on a diverging colour map
    centred on 0, the σ = 0 contour drawn as the stability boundary, analytic overlays; with
    several jobs one more panel with every job's σ = 0 contour. Returns notes."""
    notes = []
    data = [_grid_growth(j) for j in jobs]
    ga = jobs[0].grid_axes
    xs_log, ys_log = _is_log(ga[0]), _is_log(ga[1])
    fin = np.concatenate([d[1][np.isfinite(d[1])].ravel() for d in data] + [np.zeros(1)])
    data = [(v, np.where(np.isposinf(w), np.nan, w), n, np.isposinf(w)) for v, w, n in data]
    lim = max(float(np.percentile(np.abs(fin), 98)), 1e-6)
    norm = TwoSlopeNorm(vcenter=0.0, vmin=-lim, vmax=lim)
    extra = len(jobs) > 1
    ncol = len(jobs) + (1 if extra else 0)
    fig, axs = _panels(ncol)
    mesh = None

    def boundary(ax, vals, worst, color, label, undetermined):
        # no boundary through cells whose σ is not resolved (masked: contoured around)
        known = np.where(undetermined, np.nan, worst)
        if (np.any(np.isfinite(known)) and np.nanmin(known) < 0 < np.nanmax(known)
                and min(worst.shape) > 1):
            ax.contour(vals[0], vals[1],
                       np.ma.masked_array(np.nan_to_num(worst.T, nan=lim),
                                          mask=np.asarray(undetermined).T),
                       levels=[0.0], colors=[color], linewidths=1.8)
            ax.plot([], [], color=color, lw=1.8, label=label)

    for ax, job, (vals, worst, notst, inf) in zip(axs, jobs, data):
        xe, ye = _edges(vals[0], xs_log), _edges(vals[1], ys_log)
        shown = np.where(inf, lim, np.clip(worst, -lim, lim))
        mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(shown.T), norm=norm, cmap="RdBu_r",
                             shading="flat")
        if inf.any():
            X, Y = np.meshgrid(vals[0], vals[1], indexing="ij")
            ax.scatter(X[inf], Y[inf], marker="x", s=14, color="k", lw=0.8,
                       label="unstable, σ undefined (diverged) or beyond range")
        marg, und = _grid_verdicts(job)
        X, Y = np.meshgrid(vals[0], vals[1], indexing="ij")
        if (marg > 0).any():
            ax.scatter(X[marg > 0], Y[marg > 0], marker="o", s=16, facecolors="none",
                       edgecolors="k", lw=0.8, label="marginal (root within tolerance of 0)")
        if (und > 0).any():
            ax.scatter(X[und > 0], Y[und > 0], marker="s", s=16, color="0.5", lw=0,
                       label="undetermined (σ not resolved)")
        worst = np.where(inf, lim, worst)
        _overlay(ax, job, ga, vals, overlay, notes)
        boundary(ax, vals, worst, "k", "σ = 0 (stability boundary)", und > 0)  # over overlay
        _map_axes(ax, ga, xs_log, ys_log)
        ax.set_xlim(xe[0], xe[-1])
        ax.set_ylim(ye[0], ye[-1])
        ax.set_title(f"{job.label}  ({_verdict_counts(job)})", fontsize=9)
        h, lab = ax.get_legend_handles_labels()
        if h:
            uniq = dict(zip(lab, h))
            ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="best", framealpha=0.8)
    if extra:
        ax = axs[len(jobs)]
        for i, (job, (vals, worst, notst, inf)) in enumerate(zip(jobs, data)):
            boundary(ax, vals, np.where(inf, lim, worst), COLORS[i % 10], job.label,
                     _grid_verdicts(job)[1] > 0)
            ax.plot([], [], color=COLORS[i % 10], lw=0, marker="s",
                    label=f"{job.label}: {100 * (1 - notst.mean()):.0f} % stable")
        _map_axes(ax, ga, xs_log, ys_log)
        ax.set_xlim(_edges(data[0][0][0], xs_log)[[0, -1]])
        ax.set_ylim(_edges(data[0][0][1], ys_log)[[0, -1]])
        ax.set_title("stability boundaries σ = 0 of all jobs\n(stable: every draw's verdict "
                     "is stable)", fontsize=9)
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    _finish(fig, axs, ncol, mesh, "growth rate σ [1/s] (worst over draws)", path)
    return notes


# Axis labels of the jobs being reported (from their manifests: the family's knob table);
# derived axes, and directories written before manifests carried labels, use these.
_LABELS: dict = {}
_DERIVED_LABELS = DERIVED_LABELS  # a derived axis's label (declared with the axis)


def _axis_label(name: str) -> str:
    return _LABELS.get(name) or _DERIVED_LABELS.get(name) or _table_label(name)


def _table_label(name: str, family: str = "scalar") -> str:
    try:
        from fpjax import families

        return families.get(family).table.label(name)
    except Exception:  # noqa: BLE001 - an unknown family: the name itself
        return name


def heatmaps(jobs: Sequence[Job], metric: str, path: Path, *, overlay=None, marks=(),
             log_color=True) -> list[str]:
    """Side-by-side heat-maps of ``metric`` over the two grid axes, divergent cells hatched.
    Returns notes for the report (what the overlay says)."""
    notes = []
    data = [_grid_values(j, metric) for j in jobs]
    ga = jobs[0].grid_axes
    xs_log, ys_log = _is_log(ga[0]), _is_log(ga[1])
    finite = np.concatenate([d[1][np.isfinite(d[1])].ravel() for d in data] + [np.zeros(0)])
    pos = finite[finite > 0]
    if log_color and pos.size and pos.max() / max(pos.min(), 1e-300) > 20:
        norm = LogNorm(vmin=max(pos.min(), pos.max() * 1e-6), vmax=pos.max())
    else:
        norm = Normalize(vmin=finite.min() if finite.size else 0,
                         vmax=finite.max() if finite.size else 1)
    # with growth rates, the boundaries are σ = 0 (growth_maps), not the divergence
    extra = len(jobs) > 1 and not all(has_growth(j) for j in jobs)
    ncol = len(jobs) + (1 if extra else 0)
    fig, axs = _panels(ncol)
    mesh = None
    for ax, job, (vals, med, fail) in zip(axs, jobs, data):
        xe, ye = _edges(vals[0], xs_log), _edges(vals[1], ys_log)
        # arrays are (n_x, n_y) with the first axis along x: transpose for pcolormesh
        mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(med.T), norm=norm, cmap="viridis",
                             shading="flat")
        bad = np.ma.masked_where(fail.T <= 0, fail.T)
        ax.pcolormesh(xe, ye, bad, cmap="Greys", vmin=0, vmax=1.5, shading="flat", alpha=0.9)
        X, Y = np.meshgrid(vals[0], vals[1], indexing="ij")
        sel = fail > 0
        if sel.any():
            ax.scatter(X[sel], Y[sel], marker="x", s=14, color="crimson", lw=0.8,
                       label="diverged")
        _overlay(ax, job, ga, vals, overlay, notes)
        for mk in marks or ():
            ax.plot([mk["x"]], [mk["y"]], marker="*", ms=13, color="gold", mec="k",
                    ls="none", label=mk.get("label", "mark"))
        _map_axes(ax, ga, xs_log, ys_log)
        ax.set_xlim(xe[0], xe[-1])
        ax.set_ylim(ye[0], ye[-1])
        fr = job.summary["failure_rate"]
        ax.set_title(f"{job.label}  (diverged {100 * fr:.0f} %)", fontsize=10)
        h, lab = ax.get_legend_handles_labels()
        if h:
            uniq = dict(zip(lab, h))
            ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="best", framealpha=0.8)
    if extra:
        ax = axs[len(jobs)]
        for i, (job, (vals, _, fail)) in enumerate(zip(jobs, data)):
            ok = (fail.T < 0.5).astype(float)
            if 0 < ok.mean() < 1 and min(ok.shape) > 1:
                cs = ax.contour(vals[0], vals[1], ok, levels=[0.5], colors=[COLORS[i % 10]],
                                linewidths=1.8)
                cs.collections[0].set_label(job.label) if hasattr(cs, "collections") else None
            ax.plot([], [], color=COLORS[i % 10], lw=1.8,
                    label=f"{job.label}: {100 * (1 - fail.mean()):.0f} % not diverged")
        _map_axes(ax, ga, xs_log, ys_log)
        why = ("no growth rates measured" if not any(has_growth(j) for j in jobs)
               else "σ = 0 boundaries: the growth-rate figure")
        ax.set_title(f"divergence boundaries of all jobs ({why})\n"
                     "(< 50 % of draws crossed the bound before T)", fontsize=9)
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    _finish(fig, axs, ncol, mesh, f"{metric} (median over draws)"
            if jobs[0].manifest["samples"] > 1 else metric, path)
    return notes


def _overlay(ax, job: Job, ga, vals, overlay, notes):
    names = [a["name"] for a in ga]
    if overlay == "small_gain" and {"controller.p0", "plant.db_rel"} <= set(names):
        r = int(_get(job.cfg, "controller.r", 2))
        h = float(_get(job.cfg, "controller.h", _get(job.cfg, "plant.h", 1.0)))
        rule = str(_get(job.cfg, "controller.gain_rule", "binomial"))
        ip = names.index("controller.p0")
        pv = vals[ip]
        p_fine = np.geomspace(pv.min(), pv.max(), 60) if pv.min() > 0 else np.linspace(
            pv.min(), pv.max(), 60)
        bnd = small_gain_bound(p_fine, r, h, rule)
        shown = np.isfinite(bnd) & (np.abs(bnd) <= np.nanmax(np.abs(vals[1 - ip])))
        for sgn in (1, -1) if shown.any() else ():  # (none inside the map: no line, no label)
            xy = (p_fine, sgn * bnd) if ip == 0 else (sgn * bnd, p_fine)
            ax.plot(*xy, color="w", lw=2.2)
            ax.plot(*xy, color="k", lw=1.0, ls="--",
                    label="small-gain bound |Δb/b|·max|G| = 1")
        seed_bound = small_gain_bound([10.0], r, h, rule)[0]
        notes.append(f"{job.label}: small-gain bound at p0 = 10 is |Δb/b| < {seed_bound:.3g} "
                     f"(max|G| = {1 / seed_bound:.3g}, r = {r}, ĥ = {h:g} s); the seed's "
                     f"Δb/b = 0.2 is {'inside' if 0.2 < seed_bound else 'outside'} it. (The "
                     "bound is sufficient for the observer's inner loop alone; the outer PI "
                     "loop and Δa can shrink the stable region further.)")
        return
    if overlay == "delay_margin" and "plant.h" in names and (
            "controller.kp" in names or "controller.lam" in names):
        a = float(_get(job.cfg, "plant.a")) * (1 + float(_get(job.cfg, "plant.da_rel", 0)))
        b = float(_get(job.cfg, "plant.b")) * (1 + float(_get(job.cfg, "plant.db_rel", 0)))
        ig = 1 - names.index("plant.h")
        gv = vals[ig]
        g_fine = np.geomspace(gv.min(), gv.max(), 80) if gv.min() > 0 else np.linspace(
            gv.min(), gv.max(), 80)
        ki = _get(job.cfg, "controller.ki")
        if names[ig] == "controller.kp":
            lam = float(_get(job.cfg, "controller.lam", 1.0))
            ki_v = float(ki) if ki is not None else lam ** 2 / float(_get(job.cfg, "plant.b"))
            hm = pi_delay_margin(g_fine, ki_v, a, b)
        else:
            bn, an = float(_get(job.cfg, "plant.b")), float(_get(job.cfg, "plant.a"))
            hm = pi_delay_margin((2 * g_fine + an) / bn, g_fine ** 2 / bn, a, b)
        fin = np.isfinite(hm)
        xy = (hm[fin], g_fine[fin]) if ig == 1 else (g_fine[fin], hm[fin])
        ax.plot(*xy, color="w", lw=2.2)
        ax.plot(*xy, color="k", lw=1.0, ls="--", label="analytic delay margin")
        notes.append(f"{job.label}: dashed line = delay margin of the continuous PI loop on "
                     f"the true plant (a = {a:.4g}, b = {b:.4g}); above/right of it the loop "
                     "is unstable.")
        return
    if overlay in ("small_gain", "delay_margin"):  # asked for, but it does not apply here
        need = {"small_gain": "axes controller.p0 and plant.db_rel",
                "delay_margin": "axes plant.h and controller.kp (or controller.lam)"}[overlay]
        msg = (f"{job.label}: overlay {overlay} not drawn: it needs {need}; this study's axes "
               f"are {', '.join(names) or 'none'}")
        if msg not in notes:
            notes.append(msg)


def line_plots(jobs: Sequence[Job], metric: str, path: Path) -> None:
    """1-D grid: median metric (5-95 % band over draws) and failure rate against the axis."""
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6), sharex=True)
    ax0 = jobs[0].grid_axes[0]
    for i, job in enumerate(jobs):
        if [a["name"] for a in job.grid_axes] != [ax0["name"]]:
            continue  # a job beside it with another grid (or none): not on this axis
        vals, med, fail = _grid_values(job, metric)
        x = vals[0]
        c = COLORS[i % 10]
        a1.plot(x, med, "o-", color=c, ms=3, label=job.label)
        if job.manifest["samples"] > 1:
            g = job.table["grid"]
            m = np.where(job.table["diverged"], np.nan, job.table[metric].astype(float))
            lo = [np.nanpercentile(m[g == k], 5) if np.any(np.isfinite(m[g == k])) else np.nan
                  for k in range(x.size)]
            hi = [np.nanpercentile(m[g == k], 95) if np.any(np.isfinite(m[g == k])) else np.nan
                  for k in range(x.size)]
            a1.fill_between(x, lo, hi, color=c, alpha=0.2)
        a2.plot(x, 100 * fail, "o-", color=c, ms=3, label=job.label)
    a1.set_ylabel(metric)
    a1.set_yscale("log")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.set_ylabel("diverged [%]")
    a2.set_ylim(-3, 103)  # a share: the whole range, also where nothing diverged
    a2.set_xlabel(_axis_label(ax0["name"]))
    a2.grid(alpha=0.3)
    if _is_log(ax0):
        a2.set_xscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cdfs(jobs: Sequence[Job], path: Path) -> list[str]:
    """Empirical CDF of each metric per job (over the scenarios that did not diverge)."""
    names = [c for c in jobs[0].table if c.split(".")[0] in METRICS]
    ncols = min(3, len(names))
    nrows = math.ceil(len(names) / ncols)
    fig, axs = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.4 * nrows), squeeze=False)
    axs = axs.ravel()
    for ax, m in zip(axs, names):
        for i, job in enumerate(jobs):
            v = np.asarray(job.table[m], float)[~job.table["diverged"].astype(bool)]
            v = np.sort(v[np.isfinite(v)])
            if v.size == 0:
                continue
            y = np.arange(1, v.size + 1) / job.table["diverged"].size  # failures never reach 1
            ax.step(v, y, where="post", color=COLORS[i % 10],
                    label=f"{job.label} ({100 * job.summary['failure_rate']:.1f} % div.)")
        ax.set_xlabel(m)
        ax.set_ylabel("fraction of scenarios ≤ x")
        vals = np.concatenate([np.asarray(j.table[m], float) for j in jobs])
        vals = vals[np.isfinite(vals) & (vals > 0)]
        if vals.size and vals.max() / vals.min() > 50:
            ax.set_xscale("log")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=7, loc="lower right")
    for ax in axs[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return names


def _masked_error(job: Job):
    """e(t) = x - x_r of the recorded trajectories (first component), NaN after divergence."""
    tr = job.traj
    t = np.asarray(tr["t"], float)
    x, xr = np.asarray(tr["x"]), np.asarray(tr["x_r"])
    # first component of each (x position for the UAV, whose x_r has fewer entries than x)
    e = (x[..., 0] if x.ndim == 3 else x) - (xr[..., 0] if xr.ndim == 3 else xr)
    td = np.asarray(job.table["t_diverge"], float)[tr["idx"]]
    e = np.where(t[None, :] >= td[:, None] - 1e-12, np.nan, e)
    return t, e


def _diverged_rows(job: Job) -> np.ndarray:
    """Which recorded trajectories diverged (a finite ``t_diverge``)."""
    return np.isfinite(np.asarray(job.table["t_diverge"], float)[job.traj["idx"]])


def error_bands(jobs: Sequence[Job], path: Path) -> bool:
    """5/50/95 % bands (and the max |e| envelope) of e(t) per job from the random subsample,
    over the scenarios that did not diverge; each panel is scaled by them, and the diverged ones
    are drawn as thin red lines (clipped at the panel's edge) and counted in the title."""
    jobs = [j for j in jobs if j.traj is not None and "x" in j.traj and "x_r" in j.traj]
    if not jobs:
        return False
    import warnings

    fig, axs = plt.subplots(len(jobs), 1, figsize=(9, 2.6 * len(jobs)), sharex=True,
                            squeeze=False)
    for ax, job in zip(axs[:, 0], jobs):
        t, e = _masked_error(job)
        rand = ~job.traj["worst"].astype(bool) if "worst" in job.traj else np.ones(len(e), bool)
        if rand.sum() < 3:
            rand = np.ones(len(e), bool)
        div = _diverged_rows(job)
        ok, bad = rand & ~div, rand & div
        lim = np.nan
        if ok.any():
            er = e[ok]
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                p5, p50, p95 = np.nanpercentile(er, [5, 50, 95], axis=0)
                emax = np.nanmax(np.abs(er), axis=0)
            ax.fill_between(t, -emax, emax, color="0.85", label="max |e| (subsample)")
            ax.fill_between(t, p5, p95, color="tab:blue", alpha=0.35, label="5-95 %")
            ax.plot(t, p50, color="tab:blue", lw=1.0, label="median")
            lim = np.nanmax(np.abs(emax)) if np.any(np.isfinite(emax)) else np.nan
        for i, row in enumerate(e[bad]):
            ax.plot(t, row, color="tab:red", lw=0.5, alpha=0.5,
                    label="diverged (clipped)" if i == 0 else None)
        ax.axhline(0, color="k", lw=0.5)
        if np.isfinite(lim) and lim > 0:
            ax.set_ylim(-1.15 * lim, 1.15 * lim)
        ax.set_ylabel("e = x - x_r")
        n_ok, n_bad = int(ok.sum()), int(bad.sum())
        what = (f"{n_ok} random scenarios that did not diverge"
                + (f"; {n_bad} diverged (red, cut at divergence)" if n_bad else ""))
        if not n_ok:
            what = f"all {n_bad} random scenarios diverged (cut at divergence)"
        ax.set_title(f"{job.label}: e(t) over {what}", fontsize=10)
        ax.legend(fontsize=7, loc="upper right", ncol=4)
        ax.grid(alpha=0.3)
    axs[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def worst_rows(job: Job, metric: str, k: int) -> np.ndarray:
    from fpjax.studies.sweep.tables import worst_indices

    return worst_indices(job.table, metric, k)


def worst_figure(jobs: Sequence[Job], metric: str, k: int, path: Path) -> bool:
    """x(t) against x_r(t) for the worst recorded scenarios of each job."""
    jobs = [j for j in jobs if j.traj is not None and "x" in j.traj and "x_r" in j.traj]
    if not jobs:
        return False
    fig, axs = plt.subplots(len(jobs), 1, figsize=(9, 2.8 * len(jobs)), sharex=True,
                            squeeze=False)
    for ax, job in zip(axs[:, 0], jobs):
        tr = job.traj
        t = np.asarray(tr["t"], float)
        idx = list(tr["idx"])
        worst = [i for i in worst_rows(job, metric, k) if i in idx]
        for n, sc in enumerate(worst):
            row = idx.index(sc)
            x = np.asarray(tr["x"][row])
            x = x[:, 0] if x.ndim == 2 else x
            td = float(job.table["t_diverge"][sc])
            s = t < td
            ax.plot(t[s], x[s], color=COLORS[n % 10], lw=1.0,
                    label=f"#{sc}" + (f" (div. {td:.1f} s)" if np.isfinite(td) else ""))
        xr = np.asarray(tr["x_r"][0])
        xr = xr[:, 0] if xr.ndim == 2 else xr
        ax.plot(t, xr, "k--", lw=0.8, label="x_r (first)")
        ax.set_title(f"{job.label}: worst scenarios by {metric}", fontsize=10)
        ax.set_ylabel("x (tracked output)")
        ax.legend(fontsize=7, ncol=4, loc="best")
        ax.grid(alpha=0.3)
        fin = np.concatenate([np.asarray(tr["x"][idx.index(s)]).ravel() for s in worst] + [xr])
        fin = fin[np.isfinite(fin)]
        if fin.size:
            lo, hi = np.percentile(fin, [1, 99])
            pad = 0.3 * (hi - lo + 1e-9)
            ax.set_ylim(lo - pad, hi + pad)
    axs[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------
# The report
# ------------------------------------------------------------------------------------------


def _f(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    v = float(v)
    if not math.isfinite(v):
        return "inf" if v > 0 else "nan"
    return f"{v:.4g}"


def _summary_table(jobs: Sequence[Job], metrics: Sequence[str]) -> list[str]:
    lines = ["| job | scenarios | diverged | stable / marginal / unstable / undetermined (σ) | "
             + " | ".join(f"{m} p5 / p50 / p95 / max" for m in metrics) + " |",
             "|---|---|---|---|" + "---|" * len(metrics)]
    for j in jobs:
        s = j.summary
        cells = []
        for m in metrics:
            st = s["metrics"].get(m)
            cells.append("–" if st is None else " / ".join(
                _f(st[q]) for q in ("p5", "p50", "p95", "max")))
        if has_growth(j):
            ver = np.asarray(j.table['verdict']).astype(int)
            uns = " / ".join(f"{100 * np.mean(ver == c):.2f} %" for c in range(4))
        else:
            uns = "–"
        lines.append(f"| {j.label} | {s['n']} | {100 * s['failure_rate']:.2f} % | {uns} | "
                     + " | ".join(cells) + " |")
    return lines


def _worst_table(job: Job, metric: str, k: int) -> list[str]:
    axes = [a["name"] for a in job.manifest["axes"]]
    extra = [c for c in ("controller.h", "plant.delay.seed") if c in job.table and c not in axes]
    cols = axes + extra
    rows = worst_rows(job, metric, k)
    lines = [f"Worst {len(rows)} scenarios of **{job.label}** (diverged first, then largest "
             f"`{metric}`):", "",
             "| scenario | " + " | ".join(cols) + f" | {metric} | diverged | t_diverge |",
             "|---|" + "---|" * (len(cols) + 3)]
    for i in rows:
        lines.append(f"| {int(job.table['scenario'][i])} | " + " | ".join(
            _f(job.table[c][i]) for c in cols) + f" | {_f(job.table[metric][i])} | "
            f"{_f(bool(job.table['diverged'][i]))} | {_f(job.table['t_diverge'][i])} |")
    return lines


def _unstable_table(job: Job, k: int) -> list[str]:
    """The scenarios with the largest positive σ."""
    sig = np.asarray(job.table["growth_rate"], float)
    pos = np.nonzero(np.nan_to_num(sig, nan=-np.inf) > 0)[0]
    if pos.size == 0:
        return [f"No scenario of **{job.label}** has σ > 0."]
    rows = pos[np.argsort(-sig[pos], kind="stable")][:k]
    axes = [a["name"] for a in job.manifest["axes"]]
    extra = [c for c in ("controller.h",) if c in job.table and c not in axes]
    cols = axes + extra
    from fpjax.stability import verdict_names

    lines = [f"Most unstable scenarios of **{job.label}** ({pos.size} with σ > 0; largest σ "
             "first):", "",
             "| scenario | " + " | ".join(cols) + " | σ [1/s] | ω [rad/s] | verdict | diverged |",
             "|---|" + "---|" * (len(cols) + 4)]
    for i in rows:
        lines.append(f"| {int(job.table['scenario'][i])} | " + " | ".join(
            _f(job.table[c][i]) for c in cols) + f" | {_f(sig[i])} | "
            f"{_f(job.table['growth_freq'][i])} | {verdict_names(job.table['verdict'][i])} | "
            f"{_f(bool(job.table['diverged'][i]))} |")
    return lines


def _num(v) -> str:
    """A setting's value as a person writes it (60, 0.001, 21; not 60.0, 21.0)."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return str(v)
    return f"{float(v):g}"


def _axes_text(job: Job) -> str:
    parts = []
    for a in job.manifest["axes"]:
        args = a["args"]
        shown = ("[" + ", ".join(_num(x) for x in args) + "]"
                 if isinstance(args, (list, tuple)) else str(args))
        parts.append(f"`{a['name']}` {a['kind']} {shown}")
    return "; ".join(parts) or "none"


# the config groups whose keys name settings in a results table (a swept or followed input,
# e.g. controller.h beside a plant.h axis), not results
_SETTING_GROUPS = ("plant", "controller", "reference", "disturbance", "estimator", "sim")


def build_report(dirs: Sequence[Path], out: Path, *, fmt: str | None = None,
                 metric: str | None = None, overlay: str | None = None, marks=None,
                 title: str | None = None, log=None) -> Path:
    """Write ``report.md`` (or ``report.html``) and figures into ``out`` for the sweep
    directories ``dirs`` (several: side by side). Report options default to the first job's
    ``report`` config section, then to :data:`fpjax.studies.sweep.plan.REPORT_DEFAULTS`
    (``fmt`` None: that default's format, md). Directories that hold the same study (one
    fingerprint) are reported once, the later ones named in the Jobs list. ``log`` (one line
    each): an ``overlay`` that could not be drawn, and why (the report says it too)."""
    from fpjax.studies.sweep.plan import REPORT_DEFAULTS
    from fpjax.studies.sweep.tables import CATEGORICAL, categorical_message, resolve_metric

    jobs, same = [], []
    for d in dirs:  # one study in two directories (named by different overrides): once
        j = Job(d)
        first = next((k for k in jobs if k.manifest["fingerprint"] == j.manifest["fingerprint"]),
                     None)
        if first is None:
            jobs.append(j)
        else:
            same.append((j, first))
    if not jobs:
        raise FileNotFoundError("no finished sweep (manifest.json + results.npz) found")
    _labels(jobs)
    _LABELS.clear()
    for j in reversed(jobs):  # the first job's labels win
        fam = str(_get(j.cfg, "plant.kind", "scalar") or "scalar")
        _LABELS.update({a["name"]: _table_label(a["name"], fam) for a in j.manifest["axes"]
                        if a["name"] not in _DERIVED_LABELS})
        _LABELS.update({k: v for k, v in j.labels.items() if k not in _DERIVED_LABELS})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep = {**REPORT_DEFAULTS, **(jobs[0].cfg.get("report", {}) or {})}
    fmt = REPORT_DEFAULTS["format"] if fmt is None else fmt
    asked = metric or str(rep["metric"])
    metric = resolve_metric(asked, list(jobs[0].table))
    if metric in CATEGORICAL:
        raise KeyError(categorical_message(metric))
    inputs = {"scenario", "grid", "draw"} | {a["name"] for j in jobs for a in j.manifest["axes"]}
    inputs |= {k for k in jobs[0].table if k.split(".", 1)[0] in _SETTING_GROUPS}  # (ĥ = h)
    def measured(k):  # a value in some scenario of some job
        return any(np.any(np.isfinite(np.asarray(j.table[k], float))) for j in jobs
                   if k in j.table)

    results = [k for k in jobs[0].table if k not in inputs and k not in CATEGORICAL
               and measured(k)]
    if metric is None:
        raise KeyError(f"metric={asked} is not in the results; available: {results}")
    if metric in inputs:  # a setting the study swept, not something it measured
        raise KeyError(f"metric={asked} is a swept setting or an index, not a result to map "
                       f"or rank: choose one of {results}")
    if not measured(metric):
        raise KeyError(f"metric={asked} has no value in any scenario of "
                       f"{'these studies' if len(jobs) > 1 else 'this study'} (e.g. a growth "
                       f"rate where none was measured): choose one of {results}")
    overlay = overlay if overlay is not None else rep.get("overlay")
    marks = marks if marks is not None else (rep.get("marks") or [])
    k_worst = int(rep["worst"])
    j0 = jobs[0]
    name = title or str(_get(j0.cfg, "sweep.name", "sweep"))
    md = [f"# fpjax sweep report: {name}", ""]
    heads = [_header_parts(j) for j in jobs]
    # what every job shares goes in the header; what differs, per job in the Jobs list below
    shared = [k for k in heads[0] if all(h.get(k) == heads[0][k] for h in heads)]
    differ = [k for k in heads[0] if k not in shared]
    md += ["; ".join([f"{len(jobs)} job(s)"] + [heads[0][k] for k in shared])
           + (f"; per job (see *Jobs*): {', '.join(differ)}" if differ else "") + ".", ""]
    notes_cfg = _get(j0.cfg, "sweep.notes")
    if notes_cfg:
        md += [str(notes_cfg).strip(), ""]
    metrics = [c for c in j0.table if c.split(".")[0] in ("rms_e_tail", "rms_e1_tail",
                                                           "max_abs_e_tail", "iae")]
    md += ["## Summary", "", "Percentiles over the scenarios that did not diverge.", ""]
    md += _summary_table(jobs, metrics) + [""]
    figs = []
    n_grid = len(j0.grid_axes)
    if n_grid == 2:
        p = out / "heatmap.png"
        notes = heatmaps(jobs, metric, p, overlay=overlay, marks=marks,
                         log_color=bool(rep["log_color"]))
        figs.append(("Heat-map", p, f"`{metric}` per cell (grey with red × : diverged)"))
        md += ["## Heat-map", "", f"![heat-map]({p.name})", ""]
        md += [f"`{metric}` per grid cell; grey cells with a red × diverged (any draw). "
               + ("The last panel overlays every job's stability boundary." if len(jobs) > 1
                  else ""), ""]
        md += [f"- {n}" for n in notes] + ([""] if notes else [])
        for note in notes:
            if log is not None and "not drawn" in note:
                log(note)
        gjobs = [j for j in jobs if has_growth(j)]
        if gjobs:  # the jobs that measured σ (the others named)
            p = out / "growth.png"
            gnotes = growth_maps(gjobs, p, overlay=overlay)
            gnotes += [f"{j.label}: no growth rate measured (its horizon or its settings): "
                       "not in this figure" for j in jobs if not has_growth(j)]
            figs.append(("Growth rate", p, "σ per cell, σ = 0 contour"))
            md += ["## Stability: growth rate σ", "", f"![growth rate]({p.name})", "",
                   "σ [1/s] is the growth rate of each scenario's free response seen in the "
                   "plant's state (its spectral abscissa for an LTI loop), measured for every "
                   "scenario (fpjax.stability); a cell shows the worst σ over its draws, the "
                   "black contour is σ = 0, *the* stability boundary. Divergence (crossing "
                   "the bound before T) is a separate, horizon-dependent fact.", ""]
            md += [f"- {n}" for n in gnotes if n not in notes] + [""]
        md += _tolerance_table(jobs) + [""]
    elif n_grid == 1:
        p = out / "lines.png"
        line_plots(jobs, metric, p)
        md += ["## Along the axis", "", f"![lines]({p.name})", ""]
        axis = [a["name"] for a in jobs[0].grid_axes]
        off = [j.label for j in jobs if [a["name"] for a in j.grid_axes] != axis]
        if off:
            md += [f"Not in this figure (not swept along {axis[0]}): {', '.join(off)}.", ""]
    elif n_grid > 2:
        md += ["## Maps", "", f"No heat-map and no σ map: the grid has {n_grid} axes, and maps "
               "are drawn over two (every cell is a row of `results.csv`; "
               "`fpjax.studies.load(dir, as_=\"xarray\")` slices it).", ""]
    for what, given in (("overlay", overlay), ("marks", marks)):
        if given and n_grid != 2:  # both draw on a grid's maps of two axes
            why = (f"{what} {given if what == 'overlay' else len(given)} not drawn: "
                   f"{'it is' if what == 'overlay' else 'they are'} drawn on the maps of a "
                   f"grid of two axes; this study's grid has {n_grid}")
            md += [f"- {why}", ""]
            if log is not None:
                log(why)
    if j0.manifest["samples"] > 1 or n_grid == 0:
        p = out / "cdf.png"
        cdfs(jobs, p)
        md += ["## Distributions", "", f"![cdf]({p.name})", "",
               "Empirical CDF per metric; the curves stop short of 1 by the failure rate.", ""]
    if error_bands(jobs, out / "error_bands.png"):
        md += ["## Tracking error over time", "", "![bands](error_bands.png)", ""]
    md += ["## Worst cases", ""]
    for j in jobs:
        md += _worst_table(j, metric, k_worst) + [""]
        if has_growth(j):
            md += _unstable_table(j, k_worst) + [""]
    if worst_figure(jobs, metric, k_worst, out / "worst.png"):
        md += ["![worst](worst.png)", ""]
    md += ["## Jobs", ""] + [f"- {j.label}: `{j.path}` (fingerprint "
                             f"{j.manifest['fingerprint']}"
                             + "".join(f"; {h[k]}" for k in differ) + ")"
                             for j, h in zip(jobs, heads)] + [""]
    md += [f"- `{j.path}`: the same study as {first.label} (fingerprint "
           f"{j.manifest['fingerprint']}), reported once" for j, first in same]
    md += [""] if same else []
    text = "\n".join(md)
    if not (out / "manifest.json").exists():  # a multirun's top: one summary of all jobs
        (out / "summary.json").write_text(json.dumps(
            {"jobs": [{"label": j.label, "path": str(j.path), **j.summary} for j in jobs]},
            indent=2))
    if fmt == "html":
        path = out / "report.html"
        path.write_text(_to_html(text, name))
    else:
        path = out / "report.md"
        path.write_text(text)
    return path


def _header_parts(j: Job) -> dict:
    """The report header's facts about one job, by name (the header prints those every job
    shares; the Jobs list those that differ)."""
    m = j.manifest
    return {
        "axes": f"axes: {_axes_text(j)}",
        "scenarios": f"{m['n_scenarios']} scenarios per job"
        + (f" ({m['samples']} Monte-Carlo draws per grid point, seed {m['seed']})"
           if m["samples"] else ""),
        "horizon": f"T = {m['T']:g} s, dt = {m['dt']:g} s",
        "plant": f"plant `{_get(j.cfg, 'plant.name')}`",
        "reference": f"reference `{_get(j.cfg, 'reference.name')}`",
    }


def _tolerance_table(jobs: Sequence[Job]) -> list[str]:
    """Per job and value of the second axis: the range of the first axis that is stable (every
    draw's verdict from σ is ``stable``; without σ: no draw diverged)."""
    ga = jobs[0].grid_axes
    by_sigma = all(has_growth(j) for j in jobs)
    what = "that is stable by σ (every draw's verdict stable)" if by_sigma else \
        "without divergence"
    lines = [f"Range of {_axis_label(ga[0]['name'])} {what}, per "
             f"{_axis_label(ga[1]['name'])}:", "",
             "| " + ga[1]["name"] + " | " + " | ".join(j.label for j in jobs) + " |",
             "|---|" + "---|" * len(jobs)]
    if by_sigma:
        data = [_grid_growth(j) for j in jobs]
    else:
        data = [_grid_values(j, "diverged" if "diverged" in j.table else "rms_e_tail")
                for j in jobs]
    yv = data[0][0][1]
    unds = [_grid_verdicts(j)[1] if by_sigma else None for j in jobs]
    for iy, y in enumerate(yv):
        cells = []
        for (vals, _, fail), und in zip(data, unds):
            ok = vals[0][fail[:, iy] == 0]
            # undetermined cells are no evidence of instability: counted apart
            n_und = 0 if und is None else int(np.sum(und[:, iy] > 0))
            cells.append(("none" if ok.size == 0 else f"{ok.min():.3g} – {ok.max():.3g}"
                          + ("" if ok.size == fail.shape[0] or _contiguous(fail[:, iy] == 0)
                             else " (gaps)"))
                         + (f" ({n_und} undetermined)" if n_und else ""))
        lines.append(f"| {y:.3g} | " + " | ".join(cells) + " |")
    return lines


def _contiguous(mask: np.ndarray) -> bool:
    idx = np.nonzero(mask)[0]
    return idx.size == 0 or idx[-1] - idx[0] + 1 == idx.size


def _to_html(md: str, title: str) -> str:
    """A plain HTML rendering of the report's markdown subset (headings, images, tables)."""
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
           "</title><style>body{font-family:sans-serif;max-width:1100px;margin:auto}"
           "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
           "</style></head><body>"]
    in_table = False
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if all(set(c) <= {"-"} for c in cells):
                continue
            if not in_table:
                out.append("<table>")
                in_table = True
            out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            out.append("</table>")
            in_table = False
        if line.startswith("#"):
            lvl = len(line) - len(line.lstrip("#"))
            out.append(f"<h{lvl}>{html.escape(line.lstrip('#').strip())}</h{lvl}>")
        elif line.startswith("!["):
            src = line[line.index("(") + 1: line.rindex(")")]
            out.append(f"<p><img src='{html.escape(src)}' style='max-width:100%'></p>")
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    if in_table:
        out.append("</table>")
    out.append("</body></html>")
    return "\n".join(out)
