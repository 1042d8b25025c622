"""Figures of single simulations (the seed's Figs. 2-5 equivalents). Matplotlib, no Hydra."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _until(run, t):
    """Samples before divergence (a frozen scenario's tail is not physics)."""
    td = run.get("t_diverge")
    if td is None or not np.isfinite(td):
        return slice(None)
    return slice(0, int(np.searchsorted(t, td)))


def _save(fig, axes, path):
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _grid(n):
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.6 * n), sharex=True, squeeze=False)
    return fig, axes[:, 0]


def tracking_figure(t, runs, path, unit="r/min"):
    """Per run: the prediction against the reference it is compared with, and the state.
    (Figs. 2(a), 3(a), 4(a): W_p vs ω_r for [4]; X_p2 vs ω_r(t+h) for the proposed scheme.)"""
    fig, axes = _grid(len(runs))
    for ax, run in zip(axes, runs):
        s = _until(run, t)
        ax.plot(t[s], run["x_r"][s], "k--", lw=1.2, label="x_r(t)")
        if run["preview"]:
            ax.plot(t[s], run["x_r_ahead"][s], ":", color="0.4", lw=1.2, label="x_r(t+ĥ)")
        ax.plot(t[s], run["prediction"][s], color="tab:orange", lw=1.0,
                label=f"prediction {run['pred_name']}")
        ax.plot(t[s], run["x"][s], color="tab:blue", lw=1.2, label="x(t)")
        ax.set_ylabel(unit)
        ax.set_title(run["title"], fontsize=10)
        ax.legend(loc="best", fontsize=8, ncol=4)
        ax.grid(alpha=0.3)
    _save(fig, axes, path)


def error_figure(t, runs, path, unit="r/min"):
    """e = x - x_r(t) and e1 = x - x_r(t-h) per run (Fig. 3(b), 4(b)): Prop. 1 shows as e1
    small / e large for [4] on a moving reference; Prop. 2 as e small for the proposed one."""
    fig, axes = _grid(len(runs))
    for ax, run in zip(axes, runs):
        s = _until(run, t)
        ax.plot(t[s], run["e"][s], color="tab:red", lw=1.0, label="e = x - x_r(t)")
        ax.plot(t[s], run["e1"][s], color="tab:green", lw=1.0, label="e1 = x - x_r(t-h)")
        ax.axhline(0, color="k", lw=0.5)
        # scale to the settled part (after the first third): the start-up transient is clipped
        late = np.zeros(len(t), bool)
        late[s] = True
        late &= t >= t[-1] / 3
        if late.any():
            lim = np.max(np.abs(np.concatenate([run["e"][late], run["e1"][late]])))
            if np.isfinite(lim) and lim > 0:
                ax.set_ylim(-1.6 * lim, 1.6 * lim)
        ax.set_ylabel(unit)
        ax.set_title(run["title"], fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    _save(fig, axes, path)


def disturbance_figure(t, runs, path, h_of_run, unit="r/min"):
    """d1(t) against the prediction d̂1(t+ĥ) made ĥ earlier (Fig. 5, top), for the runs that
    predict the disturbance. The prediction is drawn at the time it is meant for (d1 acts on
    x', so its unit is the state's per second)."""
    runs = [r for r in runs if r["uses_observer"]]
    if not runs:
        return False
    fig, axes = _grid(len(runs))
    for ax, run in zip(axes, runs):
        s = _until(run, t)
        ax.plot(t[s], run["d1"][s], "k", lw=1.2, label="d1(t)")
        ax.plot(t[s] + h_of_run(run), run["dhat"][s], color="tab:purple", lw=1.0,
                label="d̂1 predicted for t (made at t-ĥ)")
        lim = np.nanpercentile(np.abs(run["d1"][s]), 99) if len(t[s]) else 1.0
        if np.isfinite(lim) and lim > 0:
            ax.set_ylim(-2.5 * lim, 2.5 * lim)
        ax.set_ylabel(f"d1 [{unit}/s]")
        ax.set_title(run["title"], fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    _save(fig, axes, path)
    return True


def input_figure(t, runs, path):
    """The control input u(t) per run (Fig. 5, bottom)."""
    fig, axes = _grid(len(runs))
    for ax, run in zip(axes, runs):
        s = _until(run, t)
        ax.plot(t[s], run["u"][s], color="tab:brown", lw=1.0)
        ax.set_ylabel("u")
        ax.set_title(run["title"], fontsize=10)
        ax.grid(alpha=0.3)
    _save(fig, axes, path)


def delay_figure(t, runs, path, unit="r/min"):
    """One column per controller: the true delay h(t) and each run's model delay ĥ(t) (top),
    and each run's tracking error e = x - x_r(t) (bottom, cut where a run diverged)."""
    groups = []
    for run in runs:
        g = run.get("group", run["label"].split(" ")[0])
        if g not in groups:
            groups.append(g)
    fig, axes = plt.subplots(2, len(groups), figsize=(5.2 * len(groups), 6.5), sharex=True,
                             squeeze=False)
    for j, g in enumerate(groups):
        mine = [r for r in runs if r.get("group", r["label"].split(" ")[0]) == g]
        top, bot = axes[0, j], axes[1, j]
        top.plot(t, mine[0]["h"], "k", lw=2.5, alpha=0.5, label="h(t) (true)")
        lims = []
        for run in mine:
            s = _until(run, t)
            name = run["label"][len(g):].strip(" []") or run["label"]
            top.plot(t[s], run["h_hat"][s], lw=1.0, label=f"ĥ(t): {name}")
            bot.plot(t[s], run["e"][s], lw=0.8, label=name + (
                "  (diverged)" if run.get("t_diverge") is not None else ""))
            if run.get("t_diverge") is None:
                lims.append(np.nanpercentile(np.abs(run["e"][len(t) // 5:]), 99.5))
        top.set_title(g)
        top.set_ylabel("delay [s]")
        bot.set_ylabel(f"e = x - x_r(t) [{unit}]")
        if lims and np.isfinite(max(lims)) and max(lims) > 0:
            bot.set_ylim(-1.3 * max(lims), 1.3 * max(lims))
        for ax in (top, bot):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        bot.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# The multirotor UAV (seed Fig. 6): runs are dicts of arrays, one per controller
# ---------------------------------------------------------------------------------------------
UAV_AXES = ("x", "y", "z")


def uav_title(run) -> str:
    """``label`` with the tail RMS per axis, or the divergence time of a diverged run."""
    td = run.get("t_diverge")
    if td is not None and np.isfinite(td):
        return f"{run['label']} — DIVERGED at {td:.2f} s"
    rms = run.get("rms_e_tail")
    if rms is None:
        return str(run["label"])
    return f"{run['label']}  (RMS x/y/z " + "/".join(f"{v:.3g}" for v in rms) + " m)"


def uav_path_figure(runs, path):
    """Fig. 6 (a): the 3-D path ``x[:, :3]`` against the reference ``x_r`` (figure eight), one
    panel per run. ``runs``: dicts with ``label``, ``x`` (T, >= 3), ``x_r`` (T, 3) and
    optionally ``t`` (T,) with ``t_diverge`` (samples after it are cut) and ``rms_e_tail``."""
    n = len(runs)
    fig = plt.figure(figsize=(5.2 * n, 4.6))
    for i, run in enumerate(runs):
        s = _until(run, run["t"]) if "t" in run else slice(None)
        x, xr = np.asarray(run["x"])[s], np.asarray(run["x_r"])[s]
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        ax.plot(xr[:, 0], xr[:, 1], xr[:, 2], "k--", lw=1.0, label="reference p_d(t)")
        ax.plot(x[:, 0], x[:, 1], x[:, 2], color="tab:blue", lw=1.2, label="UAV p(t)")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(uav_title(run), fontsize=9)
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _uav_axes_figure(t, runs, path, draw):
    n = len(runs)
    fig, axes = plt.subplots(3, n, figsize=(5.6 * n, 7.0), sharex=True, squeeze=False)
    t = np.asarray(t)
    for j, run in enumerate(runs):
        s = _until(run, t)
        for i, name in enumerate(UAV_AXES):
            ax = axes[i, j]
            draw(ax, t[s], run, s, i, name)
            ax.set_ylabel(f"{name} [m]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
        axes[0, j].set_title(uav_title(run), fontsize=9)
        axes[-1, j].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def uav_tracking_figure(t, runs, path):
    """Fig. 6 (b): x, y, z against their references, one column per run (``runs`` as in
    :func:`uav_path_figure`, on the sample times ``t``)."""

    def draw(ax, ts, run, s, i, name):
        ax.plot(ts, np.asarray(run["x_r"])[s, i], "k--", lw=1.1, label=f"{name}_d(t)")
        ax.plot(ts, np.asarray(run["x"])[s, i], color="tab:blue", lw=1.1, label=f"{name}(t)")

    _uav_axes_figure(t, runs, path, draw)


def uav_error_figure(t, runs, path):
    """Fig. 6 (c): the errors ``e = p - p_d(t)`` and ``e1 = p - p_d(t - h)`` per axis (each run
    also needs ``x_r_delayed`` (T, 3))."""

    def draw(ax, ts, run, s, i, name):
        x = np.asarray(run["x"])[s, i]
        ax.plot(ts, x - np.asarray(run["x_r"])[s, i], color="tab:red", lw=1.0,
                label=f"e = {name} - {name}_d(t)")
        ax.plot(ts, x - np.asarray(run["x_r_delayed"])[s, i], color="tab:green", lw=1.0,
                label=f"e1 = {name} - {name}_d(t-h)")
        ax.axhline(0, color="k", lw=0.5)

    _uav_axes_figure(t, runs, path, draw)
