"""fpjax.report and fpjax-report: the analytic overlays against independent numbers (the README's
inner-loop peak gains; the closed-form delay margin of a P loop, confirmed by simulation through
fpjax-sweep, run in this process), and the reports of a 2-D multirun (controllers side by side)
and a Monte-Carlo sweep (CDFs, e(t) bands, worst cases)."""
import math
import shutil
from pathlib import Path

import numpy as np

import pytest

from fpjax import report
from fpjax.studies.sweep import tables

A, B = -1.0 / 1.1, 894.0 / 1.1


@pytest.mark.parametrize("r, p0, peak", [(0, 1.0, 1.0), (0, 10.0, 1.0), (1, 1.0, 1.6),
                                         (1, 10.0, 6.0), (2, 1.0, 2.6), (2, 2.0, 4.3),
                                         (2, 5.0, 11.8), (2, 10.0, 32.0)])
def test_small_gain_bound_matches_methods_peaks(r, p0, peak):
    # the README's analysis of the seed setting's inner loop: peak |G(jω)| for h = 1, binomial gains (two significant digits)
    got = 1.0 / report.small_gain_bound([p0], r, 1.0)[0]
    assert got == pytest.approx(peak, rel=0.05, abs=0.05)


def test_pi_delay_margin_closed_form():
    # P control of x' = a x + b u(t-h): |L| = 1 at w = sqrt((kb)^2 - a^2),
    # h* = (pi - atan(w/|a|))/w; no crossover (kb < |a|) means stable for every delay
    for kp in (2e-3, 5e-3, 2e-2):
        w = math.sqrt((kp * B) ** 2 - A ** 2)
        h_star = (math.pi - math.atan(w / abs(A))) / w
        assert report.pi_delay_margin([kp], 0.0, A, B)[0] == pytest.approx(h_star, rel=1e-3)
    assert np.isinf(report.pi_delay_margin([1e-3], 0.0, A, B)[0])


def _report_cli(capsys, *argv):
    from fpjax.cli import report as report_cli

    capsys.readouterr()
    rc = report_cli.main(list(argv))
    return rc, capsys.readouterr().err


@pytest.mark.slow
def test_delay_margin_sweep_agrees_with_analysis(tmp_path, capsys, sweep_cli):
    """fpjax-sweep on the pi scheme (P only, exact model, no disturbance): stable below the
    analytic delay margin, divergent above it; the report overlays the same curve."""
    kp = 5e-3
    h_star = float(report.pi_delay_margin([kp], 0.0, A, B)[0])
    hs = [round(0.8 * h_star, 3), round(1.2 * h_star, 3)]
    out = tmp_path / "pi"
    sweep_cli(tmp_path, "study=pi_map", "plant=dcmotor_nominal", "disturbance=none", "T=60",
           "dt=0.005", "controller.ki=0.0", "reference.levels=[100.0]", "reference.amp=0.0",
           "sim.bound=1000.0",
           f"sweep.axes.plant.h=[values,{hs[0]},{hs[1]}]",
           f"sweep.axes.controller.kp=[values,{kp},{2 * kp}]", "report.trajectories=0",
           f"hydra.run.dir={out}")
    t = tables.read_table(out)
    div = dict(zip(zip(t["plant.h"], t["controller.kp"]), t["diverged"]))
    assert not div[(hs[0], kp)] and div[(hs[1], kp)]
    assert div[(hs[1], 2 * kp)]  # a larger gain has a smaller margin
    text = (out / "report.md").read_text()
    assert "delay margin of the continuous PI loop" in text
    assert (out / "heatmap.png").stat().st_size > 10_000
    # an overlay this study's axes cannot carry is said where the command runs, too
    said = []
    report.build_report([out], tmp_path / "sg", overlay="small_gain", log=said.append)
    assert said == ["pi: overlay small_gain not drawn: it needs axes controller.p0 and "
                    "plant.db_rel; this study's axes are plant.h, controller.kp"]
    with pytest.raises(KeyError, match="metric=verdict is a category"):  # not a quantity
        report.build_report([out], tmp_path / "v", metric="verdict")
    rc, err = _report_cli(capsys, str(out), "--metric", "verdict", "--out", str(tmp_path / "v"))
    assert rc == 2 and "error: --metric verdict is a category" in err  # the option, named


def test_a_job_without_the_first_jobs_grid_axis_is_left_out_of_the_lines_and_said(
        tmp_path, sweep_cli):
    """fpjax-report over a 1-D grid beside a Monte-Carlo study (no grid): the lines figure
    draws the grid job alone and the report says which job it leaves out (an IndexError)."""
    for name, axes, extra in (("a", "{plant: {h: [values, 0.5, 1.0]}}", []),
                              ("b", "{plant: {da_rel: [uniform, -0.1, 0.1]}}",
                               ["sweep.samples=3"])):
        sweep_cli(tmp_path, "T=0.5", "dt=0.01", f"sweep.axes={axes}", *extra,
                  "report.enabled=false", f"hydra.run.dir={tmp_path / 'H' / name}")
    path = report.build_report(report.find_jobs(tmp_path / "H"), tmp_path / "H")
    text = path.read_text()
    assert (tmp_path / "H" / "lines.png").stat().st_size > 10_000
    assert "Not in this figure (not swept along plant.h): lechappe (b)." in text
    said = []  # marks on a grid of one axis: said (they were dropped without a word)
    report.build_report([tmp_path / "H" / "a"], tmp_path / "mk", marks=[{"x": 1.0, "y": 0.1}],
                        log=said.append)
    assert said == ["marks 1 not drawn: they are drawn on the maps of a grid of two axes; this "
                    "study's grid has 1"]
    # what is not a result to map or rank: a swept setting, one that follows it, a metric no
    # scenario has (no σ measured at T = 0.5 s), a name that is none
    for metric, words in (("plant.h", "is a swept setting"), ("controller.h", "is a swept"),
                          ("growth_rate", "has no value in any scenario"),
                          ("nope", "is not in the results")):
        with pytest.raises(KeyError, match=rf"metric={metric} {words}"):
            report.build_report([tmp_path / "H" / "a"], tmp_path / "r", metric=metric)


@pytest.mark.slow
def test_multirun_report_side_by_side(tmp_path, capsys, sweep_cli):
    sweep_cli(tmp_path, "controller=lechappe,fsa", "T=3", "dt=0.01",
           "sweep.axes={controller: {h_ratio: [values, 0.5, 1.0, 1.5]}, "
           "plant: {h: {values: [0.5, 1.0]}}}", "report.trajectories=0",
           f"hydra.sweep.dir={tmp_path / 'mr'}", multirun=True)
    # the multirun callback already wrote the side-by-side report; fpjax-report rewrites it
    auto = (tmp_path / "mr" / "report.md").read_text()
    assert "| fsa | 6 |" in auto and "| lechappe | 6 |" in auto
    (tmp_path / "mr" / "report.md").unlink()
    jobs = report.find_jobs(tmp_path / "mr")
    assert len(jobs) == 2
    assert ["controller=lechappe" in j.name for j in jobs] == [True, False]  # job order kept
    assert "controller=fsa" in jobs[1].name
    # fpjax-report in this process (its entry point with argv): what it prints is what is tested
    rc, err = _report_cli(capsys, str(tmp_path / "mr"))
    assert rc == 0, err[-3000:]
    text = (tmp_path / "mr" / "report.md").read_text()
    assert "| fsa | 6 |" in text and "| lechappe | 6 |" in text
    assert "Range of ĥ / h" in text and (tmp_path / "mr" / "heatmap.png").exists()
    # html output and a bad directory
    html = report.build_report(jobs, tmp_path / "html", fmt="html")
    assert html.name == "report.html" and "<table>" in html.read_text()
    rc, _ = _report_cli(capsys, str(tmp_path))
    assert rc == 0  # tmp_path holds the multirun below it: found recursively
    # a second multirun into the same directory: the directory's report then has every job;
    # a job the listed settings do not tell apart is labelled by what differs, and a header
    # fact that differs between jobs moves to each job's line
    capsys.readouterr()
    sweep_cli(tmp_path, "controller=fsa", "T=3", "dt=0.01", "plant.db_rel=0.1",
              "sweep.axes={controller: {h_ratio: [values, 0.5, 1.0]}, "
              "plant: {h: {values: [0.5, 1.0]}}}", "report.trajectories=0",
              f"hydra.sweep.dir={tmp_path / 'mr'}", multirun=True)
    assert "3 job(s) side by side (2 of them from earlier runs" in capsys.readouterr().err
    text = (tmp_path / "mr" / "report.md").read_text()
    assert "3 job(s)" in text and "per job (see *Jobs*): axes, scenarios" in text
    assert "fsa · plant.db_rel=0.1" in text and "fsa · plant.db_rel=0.2" in text
    # the first study again with a default written out: another directory name, the same
    # study (fingerprint): not computed again, and reported once
    sweep_cli(tmp_path, "controller=lechappe,fsa", "T=3", "dt=0.01", "plant.db_rel=0.2",
              "sweep.axes={controller: {h_ratio: [values, 0.5, 1.0, 1.5]}, "
              "plant: {h: {values: [0.5, 1.0]}}}", "report.trajectories=0",
              f"hydra.sweep.dir={tmp_path / 'mr'}", multirun=True)
    err = capsys.readouterr().err
    assert err.count("is already finished in") == 2 and "compiled in" not in err
    assert "3 job(s) side by side" in err
    assert len(report.find_jobs(tmp_path / "mr")) == 3
    assert all(any(d.iterdir()) for d in (tmp_path / "mr").iterdir() if d.is_dir())  # no
    # empty directory left for the jobs that found their study done
    # a finished study copied to another directory: found, reported once
    shutil.copytree(jobs[1], tmp_path / "mr" / "copy")
    rc, err = _report_cli(capsys, str(tmp_path / "mr"))
    assert rc == 0, err[-3000:]
    again = (tmp_path / "mr" / "report.md").read_text()
    assert "3 job(s)" in again and "copy`: the same study as fsa · plant.db_rel=0.2" in again
    assert "\n- lechappe: " in text and "4 scenarios per job" in text
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, err = _report_cli(capsys, str(empty))
    assert rc == 2 and "no finished sweep" in err


@pytest.mark.slow
def test_monte_carlo_report_with_time_varying_delay(tmp_path, sweep_cli):
    """Table II Monte-Carlo plus a periodic (amp 0.1 s, period 2 s) and jittered (±0.05 s) true
    delay: the recorded h(t) stays in its band, differs between draws, and the report has its
    CDFs, e(t) bands and worst cases."""
    out = tmp_path / "mc"
    sweep_cli(tmp_path, "study=mc_table2", "sweep.samples=48", "T=4", "dt=0.01", "sweep.chunk=16",
           "report.trajectories=12", "report.worst=3", "controller=proposed", "h_max=1.7",
           "+sweep.axes.plant.delay.jitter=[values,0.05]",
           "+sweep.axes.plant.delay.amp=[values,0.1]", "plant.delay.period=2.0",
           f"hydra.run.dir={out}")
    t = tables.read_table(out)
    assert len(t["scenario"]) == 48 and np.unique(t["plant.delay.seed"]).size == 48
    with np.load(out / "traj.npz") as z:
        h = z["h"]
        h0 = t["plant.h"][z["idx"]][:, None]
        tt = z["t"][None, :]
        periodic = h0 + 0.1 * np.sin(2 * np.pi * tt / 2.0)
        assert np.all(np.abs(h - periodic) <= 0.05 + 1e-9)
        assert np.std(h - periodic) > 0.01  # the jitter is there
        assert not np.allclose(h[0] - periodic[0], h[1] - periodic[1])  # its own stream
    with np.load(out / "traj.npz") as z:
        assert z["x"].shape[0] == 12 and z["worst"].sum() == 3
        assert set(tables.worst_indices(t, "rms_e_tail", 3)) <= set(z["idx"].tolist())
    said = []  # an overlay on a study without a grid of two axes
    report.build_report([out], tmp_path / "dm", overlay="delay_margin", log=said.append)
    assert said and "overlay delay_margin not drawn" in said[0]
    text = (out / "report.md").read_text()
    for f in ("cdf.png", "error_bands.png", "worst.png"):
        assert (out / f).stat().st_size > 5_000 and f in text
    assert text.count("| no |") + text.count("| yes |") >= 3  # the worst-case rows
    summ = report.Job(out).summary
    assert 0.0 <= summ["failure_rate"] <= 1.0
    assert summ["metrics"]["rms_e_tail"]["p5"] <= summ["metrics"]["rms_e_tail"]["p95"]


def test_report_defaults_are_declared_once():
    """configs/sweep.yaml's report section spells out REPORT_DEFAULTS (the one declaration the
    study spec, fpjax-report and the multirun callback fall back to), key for key."""
    from omegaconf import OmegaConf

    from fpjax.cli.paths import config_dir
    from fpjax.studies.sweep.plan import REPORT_DEFAULTS

    yaml = OmegaConf.to_container(OmegaConf.load(Path(config_dir()) / "sweep.yaml").report)
    assert yaml == REPORT_DEFAULTS
