"""fpjax.studies: a sweep from Python gives the CLI's rows bit for bit, resumes like it, reads
no config, imports no Hydra, and refuses bad settings before planning, naming the setting."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fpjax.studies.sweep import tables
from fpjax.studies import SweepSpec, plan_sweep, run_sweep
from fpjax.validate import FpjaxInputError

ROOT = Path(__file__).resolve().parents[1]

# the DC motor of Table II (configs/plant/dcmotor.yaml, reference sine, disturbance constant)
# written out by hand (the YAML literals, not 894 / 1.1: one ulp changes the rows): the CLI
# reads the same numbers from its config files
VALUES = {"plant.a": -0.9090909090909091, "plant.b": 812.7272727272727, "plant.da_rel": -0.2,
          "plant.db_rel": 0.2, "plant.h": 1.0, "disturbance.d": 5.0, "reference.levels": [700.0],
          "reference.amp": 100.0, "reference.omega": 0.3, "controller.p0": 1.0}
AXES = {"plant": {"h": {"uniform": [0.5, 1.5]}, "db_rel": {"values": [0.0, 0.2]}}}
CLI = ["controller=proposed", "controller.r=1", "controller.p0=1.0", "T=3", "dt=0.01",
       "h_max=1.5", "sweep.samples=4", "sweep.seed=3", "sweep.progress=false",
       "sweep.axes={plant: {h: {uniform: [0.5, 1.5]}, db_rel: {values: [0.0, 0.2]}}}",
       "report.enabled=false", "report.trajectories=3", "sweep.chunk=3"]


def spec(**kw):
    base = dict(family="scalar", scheme="proposed", values=VALUES, T=3.0,
                structure={"dt": 0.01, "h_max": 1.5, "controller.r": 1}, axes=AXES,
                samples=4, seed=3, chunk=5, report={"enabled": False, "trajectories": 3})
    base.update(kw)
    return SweepSpec(**base)


def _cli_cfg(*extra):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import fpjax.cli.sweep  # noqa: F401  (resolvers)
    from fpjax.cli.paths import config_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose("sweep", overrides=[*CLI, *extra])


@pytest.mark.slow
def test_python_study_gives_the_cli_rows_bitwise(tmp_path):
    """The CLI in chunks of 3, Python in chunks of 5: the same rows, bit for bit."""
    from fpjax.cli.sweep import execute

    execute(_cli_cfg(), tmp_path / "cli", log=lambda m: None)
    logs = []
    summary = run_sweep(spec(report={"enabled": True, "trajectories": 3}), tmp_path / "py",
                        progress=False, log=logs.append)
    a, b = tables.read_table(tmp_path / "cli"), tables.read_table(tmp_path / "py")
    assert list(a) == list(b) and len(a["scenario"]) == 8
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert np.isfinite(a["rms_e_tail"]).all() and np.unique(a["plant.h"]).size == 4
    with np.load(tmp_path / "cli" / "traj.npz") as za, np.load(tmp_path / "py" / "traj.npz") as zb:
        np.testing.assert_array_equal(za["x"], zb["x"])
        np.testing.assert_array_equal(za["idx"], zb["idx"])
    assert summary["n"] == 8
    # the report was built from the manifest alone: the Python run wrote no config file
    assert (tmp_path / "py" / "report.md").exists()
    assert not (tmp_path / "py" / "config.yaml").exists()
    assert (tmp_path / "cli" / "config.yaml").exists()  # the CLI's, for humans
    m = json.loads((tmp_path / "py" / "manifest.json").read_text())["study"]
    assert m["family"] == "scalar" and m["structure"]["controller.r"] == 1
    assert m["labels"]["plant.h"] == "true delay h [s]"
    text = (tmp_path / "py" / "report.md").read_text()
    assert "8 scenarios per job" in text


def test_recorded_trajectories_compiled_ahead_equal_the_inline_recording(tmp_path,
                                                                           monkeypatch):
    """The report's recording program is compiled on a background thread while the sweep runs;
    the recorded rows are bit for bit those of the program compiled where it is used."""
    from fpjax.studies.sweep import run as runner

    class Taken:  # the Future of the program compiled ahead, counting who takes its result
        def __init__(self, fut):
            self.fut, self.taken = fut, 0

        def result(self):
            self.taken += 1
            return self.fut.result()

        def cancel(self):
            return self.fut.cancel()

    made = []
    real = runner._trajectory_program
    monkeypatch.setattr(runner, "_trajectory_program",
                        lambda *a: made.append(Taken(real(*a))) or made[-1])
    sp = spec(report={"enabled": False, "trajectories": 3})
    run_sweep(sp, tmp_path / "ahead", progress=False, log=None)
    assert len(made) == 1 and made[0].taken == 1  # the recording ran on that program
    p = plan_sweep(sp, log=lambda m: None)
    table = tables.read_table(tmp_path / "ahead")
    (tmp_path / "inline").mkdir()
    runner._trajectories(p, table, tmp_path / "inline",
                         p["family"].system(p["scheme"], p["structure"]), lambda m: None)
    with np.load(tmp_path / "ahead" / "traj.npz") as za, \
            np.load(tmp_path / "inline" / "traj.npz") as zb:
        assert za["x"].shape[0] == 3
        for k in ("idx", "x", "u", "x_r", "t"):
            np.testing.assert_array_equal(za[k], zb[k], err_msg=k)


def test_rerun_does_nothing_and_an_interrupted_study_resumes(tmp_path):
    whole = tmp_path / "whole"
    run_sweep(spec(), whole, progress=False, log=None)
    logs = []
    run_sweep(spec(), whole, progress=False, log=logs.append)
    assert any("nothing to do" in m for m in logs)
    # "interrupted": part 0 of 2 only (its own chunks), then a full call finishes it
    cut = tmp_path / "cut"
    half = run_sweep(spec(), cut, part=(0, 2), steal=False, progress=False, log=None)
    assert np.isnan(half["failure_rate"]) and half["chunks_done"] < half["n_chunks"]
    logs = []
    run_sweep(spec(chunk=7), cut, progress=False, log=logs.append)  # chunk of the first run kept
    assert any("resuming" in m for m in logs)
    a, b = tables.read_table(whole), tables.read_table(cut)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    with pytest.raises(FpjaxInputError, match="different sweep"):
        run_sweep(spec(seed=4), whole, progress=False, log=None)


def test_fingerprint_ignores_chunking_and_devices():
    fp = {plan_sweep(spec(chunk=c, devices=1), log=None)["fingerprint"] for c in (2, 5, "auto")}
    assert len(fp) == 1
    assert plan_sweep(spec(seed=9), log=None)["fingerprint"] not in fp


def test_importing_the_study_api_and_the_report_imports_no_hydra():
    code = ("import sys, fpjax.studies, fpjax.report; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('hydra', 'omegaconf')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize("kw, match", [
    (dict(seed=-1), r"seed=-1 must be a whole number in 0 \.\. 2\^32 - 1"),
    (dict(seed=1.5), r"seed=1.5 must be a whole number"),
    (dict(chunk=2.5), r"chunk=2.5 must be a whole number >= 1"),
    (dict(chunk=0), r"chunk=0 must be a whole number >= 1"),
    (dict(samples=-3), r"samples=-3 must be a whole number >= 0"),
    (dict(samples=2.5), r"samples=2.5 must be a whole number >= 0"),
    (dict(report={"enabled": "maybe"}), r"report.enabled='maybe' must be true or false"),
    (dict(report={"trajectories": -1}), r"report.trajectories=-1 must be a whole number >= 0"),
    (dict(report={"record_every": 2.5}), r"report.record_every=2.5 must be a whole number >= 1"),
    (dict(axes={"plant.h": ["linspace", 0.5, 1.5, 1000], "plant.db_rel":
                ["linspace", 0, 0.2, 1000], "plant.da_rel": ["linspace", 0, 0.2, 1000]},
          samples=1),
     r"the sweep has 1e\+09 scenarios, more than one study may hold \(1e\+08\)"),
    (dict(stability="sometimes"), r"stability='sometimes' must be true, false, auto, full, trajectory or spectrum"),
    (dict(axes={"plant.h": ["values", 0.5, 1.0]}, samples=5),  # five copies of each cell
     r"samples=5 draws nothing: no axis is a distribution .* set samples=0, or make an axis"),
    (dict(T=-1), r"T must be a finite number > 0"),
])
def test_bad_settings_are_refused_naming_the_setting(kw, match):
    with pytest.raises(FpjaxInputError, match=match):
        plan_sweep(spec(**kw), log=None)


def test_bad_run_options_are_refused_before_writing(tmp_path):
    with pytest.raises(FpjaxInputError, match=r"progress='maybe' must be true or false"):
        run_sweep(spec(), tmp_path / "d", progress="maybe", log=None)
    with pytest.raises(FpjaxInputError, match=r"part=2/2 must be i/n"):
        run_sweep(spec(), tmp_path / "d", part="2/2", log=None)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("override, match", [
    ("sweep.seed=-1", r"sweep.seed=-1 must be a whole number"),
    ("sweep.chunk=2.5", r"sweep.chunk=2.5 must be a whole number >= 1"),
    ("sweep.chunk=0", r"sweep.chunk=0 must be a whole number >= 1"),
    ("sweep.samples=-1", r"sweep.samples=-1 must be a whole number >= 0"),
    ("report.enabled=maybe", r"report.enabled='maybe' must be true or false"),
    ("report.record_every=2.5", r"report.record_every=2.5 must be a whole number >= 1"),
])
def test_the_cli_names_config_keys(override, match):
    from fpjax.cli.sweep import plan

    with pytest.raises(FpjaxInputError, match=match):
        plan(_cli_cfg(override))


def test_cli_refuses_progress_maybe(tmp_path):
    from fpjax.cli.sweep import execute

    with pytest.raises(FpjaxInputError, match=r"sweep.progress='maybe' must be true or false"):
        execute(_cli_cfg("sweep.progress=maybe"), tmp_path / "d", log=lambda m: None)
    assert not (tmp_path / "d").exists()


def test_an_override_of_a_swept_knob_is_refused():
    from fpjax.cli.sweep import check_override_conflicts

    with pytest.raises(FpjaxInputError, match=r"plant.h=0.7 sets a knob that this study sweeps "
                                              r"\(sweep.axes.plant.h\)"):
        check_override_conflicts(["plant.h", "plant.db_rel"], ["T=3", "plant.h=0.7"])
    with pytest.raises(FpjaxInputError, match=r"sweep.axes.controller.h_ratio.*remove the axis "
                                              r"\(~sweep.axes.controller.h_ratio\) and sweep "
                                              r"controller.h itself: sweep.axes.controller.h="
                                              r"\[values,0.9\]"):  # 0.9 is no ratio
        check_override_conflicts(["controller.h_ratio"], ["controller.h=0.9"])
    with pytest.raises(FpjaxInputError, match=r"sweep.axes.reference.levels.0"):
        check_override_conflicts(["reference.levels.0"], ["reference.levels=[500]"])
    check_override_conflicts(["controller.h_ratio"], ["plant.h=0.7", "sweep.samples=3"])  # fine


def test_a_drawn_estimator_gain_out_of_range_is_named_by_its_axis():
    st_ = {"dt": 0.01, "h_max": 2.0, "controller.r": 1, "estimator.name": "supertwisting"}
    with pytest.raises(FpjaxInputError, match=r"estimator.k1=-\S+ .*must be >= 0 .*\(from sweep "
                                              r"axis estimator.k1, in axes"):
        plan_sweep(spec(structure=st_, axes={"estimator.k1": ["normal", 3.0, 5.0]}, samples=8),
                   log=None)


def test_a_value_a_ratio_axis_replaces_is_refused_from_python():
    with pytest.raises(FpjaxInputError, match=r"controller.h=0.7 is replaced by the axis "
                                              r"controller.h_ratio of axes"):
        plan_sweep(spec(values={**spec().values, "controller.h": 0.7},
                        axes={"controller.h_ratio": ["values", 0.8, 1.2]}), log=None)


def test_a_new_axis_without_plus_says_to_add_plus():
    proc = subprocess.run([sys.executable, "-m", "fpjax.cli.sweep", "study=mismatch",
                           "sweep.axes.controller.kp=[logspace,1e-4,1e-2,5]"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2
    assert ("sweep.axes.controller.kp is not an axis of study=mismatch (its axes: "
            "controller.h_ratio, plant.h): add a new axis with a leading +: "
            "'+sweep.axes.controller.kp=[logspace,1e-4,1e-2,5]'") in proc.stderr
