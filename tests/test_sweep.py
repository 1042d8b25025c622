"""fpjax.sweep and fpjax-sweep: axis specs and their errors, the scenario design (grid product,
Monte-Carlo keys independent of chunking), knob mapping, the chunked runner, and end to end:
a sweep killed mid-way (SIGKILL of a real process) and rerun equals an uninterrupted run with
another chunk size and device count, row for row; a finished rerun is a no-op; bad input writes nothing."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fpjax import store
from fpjax.studies.sweep import axes as sw
from fpjax.studies.sweep import tables
from fpjax.families.scalar import KNOBS
from fpjax.validate import FpjaxInputError

def run_chunks(out, fn, columns, chunk, *, fingerprint=None, progress=False, **kw):
    """The store's run-then-load (what a study does with its chunks)."""
    S = len(next(iter(columns.values())))
    with store.Store(out) as s:
        s.run(fn, columns, chunk, fingerprint, progress=progress, **kw)
        return s.load(S, chunk, fingerprint)


ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
VEC = {"reference.levels": 3, "reference.times": 2}


def axes(tree):
    return sw.parse_axes(tree, KNOBS, VEC)


# ------------------------------------------------------------------------------------------
# Specs
# ------------------------------------------------------------------------------------------


def test_grid_specs_values():
    a = axes({"plant": {"h": ["linspace", 0.2, 2.0, 10]},
              "controller": {"kp": {"logspace": [1e-4, 1e-2, 3]}},
              "disturbance.d": {"values": [0, 5]}})
    assert [x.name for x in a] == ["plant.h", "controller.kp", "disturbance.d"]
    np.testing.assert_allclose(a[0].values, np.linspace(0.2, 2.0, 10))
    np.testing.assert_allclose(a[1].values, [1e-4, 1e-3, 1e-2], rtol=1e-12)
    np.testing.assert_array_equal(a[2].values, [0.0, 5.0])


@pytest.mark.parametrize("tree, words", [
    ({"plant": {"hh": {"values": [1.0]}}}, ["plant.hh", "plant.h"]),
    ({"controler": {"p0": {"values": [1.0]}}}, ["controler.p0", "controller.p0"]),
    ({"reference": {"levels": {"5": {"values": [1.0]}}}}, ["reference.levels", "0..2"]),
    ({"plant": {"h": {"values": []}}}, ["empty"]),
    ({"plant": {"h": {"linspace": [0.2, 1.0, 0]}}}, ["empty grid"]),
    ({"plant": {"h": {"linspace": [0.2, 1.0, 2.5]}}}, ["whole number of points", "got 2.5"]),
    ({"plant": {"h": {"linspace": [0.5, 0.5, 4]}}}, ["4 copies of 0.5", "lo != hi"]),
    ({"plant": {"h": {"values": [0.5, 0.7, 0.5]}}}, ["repeats [0.5]", "each value once"]),
    ({"plant": {"da_rel": {"truncnormal": [0.0, 0.1, 5.0, 6.0]}}},
     ["50 standard deviations from the mean", "within 6 std"]),
    ({"plant": {"da_rel": {"truncnormal": [0.0, 1.0, -11.0, -10.0]}}}, ["10 standard dev"]),
    ({"plant": {"h": {"linspace": [0.2, 1.0]}}}, ["[lo, hi, n]"]),
    ({"controller": {"kp": {"logspace": [0.0, 1.0, 3]}}}, ["lo, hi > 0"]),
    ({"plant": {"h": {"uniform": [1.0, 0.5]}}}, ["lo < hi"]),
    ({"plant": {"h": {"normal": [1.0, -0.1]}}}, ["std > 0"]),
    ({"plant": {"h": {"truncnormal": [1.0, 0.1, 2.0, 1.0]}}}, ["lo < hi"]),
    ({"plant": {"h": {"loguniform": [0.0, 1.0]}}}, ["0 < lo < hi"]),
    ({"plant": {"h": {"uniform": [0.5, 1.0], "values": [1.0]}}}, ["exactly one"]),
    ({"plant": {"h": {"values": ["x"]}}}, ["numbers"]),
    ({"plant": {"h": 1.0}}, ["expected a spec"]),
    ({"plant": {"h": ["lin", 0.2, 1.0, 3]}}, ["unknown spec kind"]),
    ({"plant": {"h": ["values"]}}, ["empty"]),
    ({"controller": {"h": {"values": [1.0]}, "h_ratio": {"values": [1.0]}}}, ["both set"]),
])
def test_bad_specs_name_the_axis(tree, words):
    with pytest.raises(FpjaxInputError) as err:
        axes(tree)
    for w in words:
        assert w in str(err.value)


def test_truncnormal_draws_within_the_window_of_six_std_keep_their_distribution():
    """The exact median of a standard normal truncated to [a, a + 1] is a + ln 2 / a to
    O(1/a^3): the draws at the edge of what is allowed still follow it (far beyond they
    collapsed onto one bound)."""
    from fpjax.studies.sweep.axes import sample_axis

    (ax,) = axes({"plant": {"da_rel": {"truncnormal": [0.0, 1.0, 6.0, 7.0]}}})
    v = np.asarray(sample_axis(ax, 0, np.arange(4000)))
    assert np.unique(v).size == 4000 and 6.0 <= v.min() and v.max() <= 7.0
    assert abs(np.median(v) - (6.0 + np.log(2) / 6.0)) < 0.01


def test_mc_requires_samples():
    with pytest.raises(FpjaxInputError, match="sweep.samples"):
        sw.design(axes({"plant": {"h": {"uniform": [0.5, 1.5]}}}), samples=0)


# ------------------------------------------------------------------------------------------
# Design
# ------------------------------------------------------------------------------------------


def test_grid_product_then_draws():
    a = axes({"plant": {"h": {"values": [1.0, 2.0]}, "db_rel": {"values": [-0.1, 0.0, 0.1]},
                        "da_rel": {"uniform": [-0.3, 0.3]}}})
    d = sw.design(a, samples=4, seed=3)
    assert d.n == 2 * 3 * 4 and d.grid_shape == (2, 3)
    np.testing.assert_array_equal(d.columns["plant.h"], np.repeat([1.0, 2.0], 12))
    np.testing.assert_array_equal(d.columns["plant.db_rel"][:12], np.repeat([-0.1, 0, 0.1], 4))
    # common random numbers: draw j is the same at every grid point
    da = d.columns["plant.da_rel"].reshape(6, 4)
    assert np.all(da == da[0]) and np.unique(da[0]).size == 4
    assert np.all(np.abs(da) <= 0.3)


def test_mc_draws_depend_on_seed_index_and_axis_only():
    spec = {"plant": {"h": {"uniform": [0.5, 1.5]}, "db_rel": {"normal": [0.0, 0.1]}},
            "disturbance": {"d": {"truncnormal": [5.0, 5.0, 0.0, 10.0]}},
            "controller": {"kp": {"loguniform": [1e-4, 1e-2]}}}
    d1 = sw.design(axes(spec), samples=50, seed=7)
    d2 = sw.design(axes(spec), samples=200, seed=7)
    # a longer run extends the same stream; dropping an axis leaves the others unchanged
    spec_less = {"plant": {"h": {"uniform": [0.5, 1.5]}}}
    d3 = sw.design(axes(spec_less), samples=50, seed=7)
    for k in ("plant.h", "plant.db_rel", "disturbance.d", "controller.kp"):
        np.testing.assert_array_equal(d1.columns[k], d2.columns[k][:50])
    np.testing.assert_array_equal(d1.columns["plant.h"], d3.columns["plant.h"])
    other = sw.design(axes(spec), samples=50, seed=8)
    assert not np.any(other.columns["plant.h"] == d1.columns["plant.h"])
    h, d, kp = d2.columns["plant.h"], d2.columns["disturbance.d"], d2.columns["controller.kp"]
    assert 0.5 <= h.min() and h.max() <= 1.5 and abs(h.mean() - 1.0) < 0.06
    assert 0.0 <= d.min() and d.max() <= 10.0
    assert 1e-4 <= kp.min() and kp.max() <= 1e-2
    assert abs(np.median(np.log10(kp)) + 3.0) < 0.2  # log-uniform: median exponent in the middle


def test_knob_columns_ratio_follow_vector_and_jitter():
    base = {"plant.h": 1.0, "controller.h": 1.0, "reference.levels": [700.0, 300.0, 500.0],
            "plant.delay.seed": 0, "plant.delay.amp": 0.0}
    a = axes({"plant": {"h": {"values": [0.5, 2.0]}},
              "controller": {"h_ratio": {"values": [0.5, 1.5]}},
              "reference": {"levels": {"1": {"values": [100.0]}}}})
    d = sw.design(a)
    c = sw.knob_columns(d, base, follow={"controller.h": "plant.h"},
                        vector_knobs=("reference.levels",), jitter_seed=True)
    np.testing.assert_allclose(c["controller.h"], [0.25, 0.75, 1.0, 3.0])
    np.testing.assert_array_equal(c["reference.levels"][:, 1], 100.0)
    np.testing.assert_array_equal(c["reference.levels"][:, 0], 700.0)
    assert c["plant.delay.seed"].dtype == np.uint32 and np.unique(c["plant.delay.seed"]).size == 1
    # ĥ follows an axis on h when the config says controller.h = ${plant.h}
    d2 = sw.design(axes({"plant": {"h": {"values": [0.5, 2.0]}}}), samples=3)
    c2 = sw.knob_columns(d2, base, follow={"controller.h": "plant.h"}, jitter_seed=True)
    np.testing.assert_array_equal(c2["controller.h"], c2["plant.h"])
    assert np.unique(c2["plant.delay.seed"]).size == 3  # one jitter stream per draw


def test_delays_beyond_buffer_are_refused_naming_the_axis():
    base = {"plant.h": 1.0, "controller.h": 1.0}
    d = sw.design(axes({"controller": {"h_ratio": {"linspace": [0.5, 1.5, 3]}},
                        "plant": {"h": {"values": [2.0]}}}))
    cols = sw.knob_columns(d, base)
    with pytest.raises(FpjaxInputError) as err:
        sw.check_delays(d, cols, dt=1e-3, capacity=2002)
    msg = str(err.value)
    assert "controller.h_ratio" in msg and "h_max" in msg and "3" in msg
    dv = sw.design(axes({"plant": {"delay": {"jitter": {"values": [0.6]}}}}))
    cv = sw.knob_columns(dv, {"plant.h": 1.5, "controller.h": 1.5, "plant.delay.amp": 0.0,
                              "plant.delay.jitter": 0.0, "plant.delay.period": 1.0})
    with pytest.raises(FpjaxInputError, match="time-varying delay"):
        sw.check_delays(dv, cv, dt=1e-3, capacity=2002)


# ------------------------------------------------------------------------------------------
# Runner and statistics (pure: a NumPy function stands in for the simulator)
# ------------------------------------------------------------------------------------------


def _fake(cols):
    fake = _fake
    fake.calls = getattr(fake, "calls", 0) + 1
    x = cols["a"]
    return {"rms_e_tail": x ** 2, "diverged": x > 8.5, "t_diverge": np.where(x > 8.5, x, np.inf)}


def test_run_chunks_padding_resume_and_chunk_independence(tmp_path):
    cols = {"a": np.arange(10.0)}
    full = {}
    for ch in (1, 3, 10, 64):
        out = tmp_path / f"c{ch}"
        (out / "chunks").mkdir(parents=True)
        full[ch] = run_chunks(out, _fake, cols, ch, progress=False)
    for ch in (3, 10, 64):
        for k in full[1]:
            np.testing.assert_array_equal(full[ch][k], full[1][k])
    # resume: delete two chunk files of the chunk-3 run; only those are recomputed
    out = tmp_path / "c3"
    for i in (1, 3):
        store.chunk_path(out, i).unlink()
    (out / "chunks" / ".chunk_00001.npz.123.tmp").write_bytes(b"partial")
    _fake.calls = 0
    again = run_chunks(out, _fake, cols, 3, progress=False)
    assert _fake.calls == 2
    assert not list((out / "chunks").glob(".*.tmp"))
    for k in again:
        np.testing.assert_array_equal(again[k], full[1][k])
    s = tables.summarize(again, ["rms_e_tail", "diverged", "t_diverge"])
    assert s["failures"] == 1 and s["failure_rate"] == pytest.approx(0.1)
    assert s["metrics"]["rms_e_tail"]["max"] == 64.0  # over the 9 that did not diverge
    assert s["metrics"]["t_diverge"]["p50"] == 9.0
    np.testing.assert_array_equal(tables.worst_indices(again, "rms_e_tail", 3), [9, 8, 7])


def test_manifest_refuses_another_sweep(tmp_path):
    cols = {"a": np.arange(8.0)}
    with store.Store(tmp_path) as s:
        s.open({"fingerprint": "aaa", "chunk": 4, "n_scenarios": 8})
        s.run(_fake, cols, 4, "aaa", progress=False)
    with store.Store(tmp_path) as s:
        # a resume keeps the first run's chunk size (chunk files are indexed by it)
        assert s.open({"fingerprint": "aaa", "chunk": 8, "n_scenarios": 8})["chunk"] == 4
        with pytest.raises(FpjaxInputError, match="different sweep"):
            s.open({"fingerprint": "bbb", "chunk": 4, "n_scenarios": 8})


# ------------------------------------------------------------------------------------------
# The ready studies compose and validate (no compile)
# ------------------------------------------------------------------------------------------


def _compose(name, overrides=()):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from fpjax.cli.paths import config_dir, sweeps_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=sweeps_dir(), version_base=None):
        return compose(config_name=name, overrides=[f"hydra.searchpath=[file://{config_dir()}]",
                                                    *overrides])


@pytest.mark.parametrize("study, n", [("mismatch", 21 * 19), ("mc_table2", 10000),
                                      ("dp_map", 13 * 25), ("pi_map", 40 * 25)])
def test_ready_studies_plan(study, n):
    from fpjax.cli.sweep import plan

    p = plan(_compose(study))
    assert p["design"].n == n
    if study == "mismatch":
        c = p["columns"]
        np.testing.assert_allclose(c["controller.h"],
                                   p["design"].columns["controller.h_ratio"] * c["plant.h"])
        assert c["controller.h"].max() == pytest.approx(3.0)
    if study == "mc_table2":
        c = p["columns"]
        np.testing.assert_array_equal(c["controller.h"], c["plant.h"])  # ĥ = h
        assert abs(c["plant.db_rel"]).max() <= 0.3


def test_delay_profile_axis_switches_varying_delay_on():
    from fpjax.cli.sweep import plan

    cfg = _compose("mismatch", ["+sweep.axes.plant.delay.jitter=[values,0.0,0.05]",
                                "sweep.axes.plant.h=[linspace,0.5,1.0,2]", "h_max=3.5"])
    p = plan(cfg)
    assert cfg.plant.delay.varying
    assert p["design"].n == 21 * 2 * 2
    assert "plant.delay.jitter" in p["columns"]


# ------------------------------------------------------------------------------------------
# End to end: real process killed mid-sweep, resumed; chunking does not change the table
# ------------------------------------------------------------------------------------------

ARGS = ["T=10", "dt=0.001", "h_max=1.5", "sweep.samples=20", "sweep.seed=5",
        "sweep.axes={plant: {h: {uniform: [0.5, 1.5]}, db_rel: {values: [0.0, 0.2]}}}",
        "report.enabled=false", "report.trajectories=0", "sweep.progress=false"]


def _sweep(outdir, *extra, wait=True, devices=2):
    cmd = [sys.executable, "-m", "fpjax.cli.sweep", *ARGS, f"hydra.run.dir={outdir}", *extra]
    env = {**ENV, "FPJAX_CPU_DEVICES": str(devices)}  # XLA host devices the chunk is split over
    if not wait:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                cwd=outdir.parent)
    return subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=outdir.parent,
                          timeout=300)


def _execute(outdir, *extra, base=ARGS):
    """fpjax-sweep's execute in this process (one XLA device); its log."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from fpjax.cli.paths import config_dir
    from fpjax.cli.sweep import execute

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        cfg = compose("sweep", overrides=[*base, *extra])
    logs = []
    execute(cfg, Path(outdir), log=logs.append)
    return "\n".join(logs)


def _table(d):
    return tables.read_table(d)


@pytest.mark.slow
def test_killed_sweep_resumes_to_the_uninterrupted_table(tmp_path):
    killed = tmp_path / "killed"
    proc = _sweep(killed, "sweep.chunk=2", wait=False)  # 20 chunks of 2 scenarios
    first = store.chunk_path(killed, 0)
    t0 = time.time()
    while not first.exists():
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        assert time.time() - t0 < 240, "no chunk written"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted((killed / "chunks").glob("chunk_*.npz"))
    assert 1 <= len(done) < 20, f"kill landed after {len(done)} chunks"
    assert not (killed / "results.npz").exists()
    stamps = {p.name: p.stat().st_mtime_ns for p in done}

    rerun = _sweep(killed, "sweep.chunk=2")
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert f"resuming: {len(done)}/20 chunks already done" in rerun.stderr
    # JAX's backend probing ("Unable to initialize backend 'tpu'", an INFO record under Hydra's
    # INFO root logger) is not a user's concern: the CLIs lower it to WARNING
    assert "Unable to initialize backend" not in rerun.stdout + rerun.stderr
    for p in done:  # finished chunks are read back, not recomputed
        assert p.stat().st_mtime_ns == stamps[p.name]

    straight = tmp_path / "straight"
    # another chunk size (padded last chunk) and one device instead of two (in this process)
    log = _execute(straight, "sweep.chunk=7")
    assert "on 1 device(s)" in log and "on 2 device(s)" in rerun.stderr
    a, b = _table(killed), _table(straight)
    assert list(a) == list(b) and len(a["scenario"]) == 40
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    csv_a = (killed / "results.csv").read_text()
    assert csv_a == (straight / "results.csv").read_text()
    assert csv_a.count("\n") == 41
    summ = json.loads((killed / "summary.json").read_text())
    assert summ["n"] == 40 and "rms_e_tail" in summ["metrics"]
    assert set(summ["metrics"]["rms_e_tail"]) >= {"p5", "p50", "p95", "max"}
    assert (killed / "config.yaml").exists()

    # a finished sweep rerun is a no-op: nothing rewritten
    before = {p: p.stat().st_mtime_ns for p in killed.rglob("*") if p.is_file()}
    noop = _sweep(killed, "sweep.chunk=2")
    assert noop.returncode == 0 and "nothing to do" in noop.stderr
    assert {p: p.stat().st_mtime_ns for p in killed.rglob("*") if p.is_file()} == before


BAD_AXES = [
    ("sweep.axes={plant: {hh: {values: [1.0]}}}", ["plant.hh", "plant.h"]),
    ("sweep.axes={plant: {h: {linspace: [0.5, 2.5, 3]}}}", ["beyond the delay buffer", "h_max"]),
    ("sweep.axes={plant: {h: {values: []}}}", ["empty"]),
    ("sweep.axes={plant: {db_rel: {normal: [0.0, 0.0]}}}", ["std > 0"]),
]


def test_bad_input_the_cli_prints_a_clear_message_and_writes_nothing(tmp_path):
    """fpjax-sweep as a process: exit status 2, the message, no traceback, no directory."""
    override, words = BAD_AXES[0]
    out = tmp_path / "nothing" / "here"
    proc = subprocess.run([sys.executable, "-m", "fpjax.cli.sweep", override,
                           f"hydra.run.dir={out}"], env=ENV, capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "fpjax: error:" in proc.stderr
    for w in words:
        assert w in proc.stderr
    assert not (tmp_path / "nothing").exists()
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("override, words", BAD_AXES)
def test_bad_input_clear_message_nothing_written(tmp_path, override, words):
    """fpjax-sweep's execute in this process (what the CLI prints is the message checked
    above): refused before anything is written."""
    out = tmp_path / "nothing" / "here"
    with pytest.raises(FpjaxInputError) as err:
        _execute(out, override, base=())
    for w in words:
        assert w in str(err.value)
    assert not (tmp_path / "nothing").exists()
