"""The result store (fpjax.store) and the split sweep (sweep.part=i/n), tried as a reliability
engineer would: chunks that describe and verify themselves (a copy of another chunk, a truncated
one, one of another sweep behind a deleted manifest: recomputed, never reused), completion as a
verified fact (a truncated results.npz is rebuilt, fpjax-report says what to do instead of a
traceback), one sweep per directory (a different one is refused while the first runs or once it
has rows, but not after a crash before its first chunk), processes running at once never compute
a chunk twice, and the split sweep equal to the unsplit one, bitwise, row for row."""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fpjax import store as st
from fpjax import store
from fpjax.studies.sweep import tables
from fpjax.validate import FpjaxInputError

def run_chunks(out, fn, columns, chunk, *, fingerprint=None, progress=False, **kw):
    """The store's run-then-load (what a study does with its chunks)."""
    S = len(next(iter(columns.values())))
    with store.Store(out) as s:
        s.run(fn, columns, chunk, fingerprint, progress=progress, **kw)
        return s.load(S, chunk, fingerprint)


ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


# ------------------------------------------------------------------------------------------
# Store level: a NumPy function stands in for the simulator
# ------------------------------------------------------------------------------------------


def _counted():
    calls = []

    def fn(cols):
        calls.append(int(cols["a"][0]))
        x = cols["a"]
        return {"y": x ** 2, "z": np.stack([x, -x], 1)}

    return fn, calls


COLS = {"a": np.arange(10.0)}


def test_chunk_files_carry_fingerprint_range_and_checksum(tmp_path):
    fn, calls = _counted()
    with st.Store(tmp_path) as s:
        assert s.run(fn, COLS, 3, "fpA", progress=False) == 4
        got = s.load(10, 3, "fpA")
    np.testing.assert_array_equal(got["y"], COLS["a"] ** 2)
    np.testing.assert_array_equal(got["z"][:, 1], -COLS["a"])
    p = store.chunk_path(tmp_path, 3)
    with np.load(p) as z:
        assert json.loads(str(z["__chunk__"])) == {"fingerprint": "fpA", "index": 3, "lo": 9,
                                                   "hi": 10}
    assert (p.parent / (p.name + ".sha256")).read_text().split()[0] == st.sha256_file(p)
    assert st.read_chunk(tmp_path, 3, 9, 10, "fpA")[0] is not None
    assert "another sweep" in st.read_chunk(tmp_path, 3, 9, 10, "fpB")[1]
    assert "holds scenarios 9..9" in st.read_chunk(tmp_path, 3, 6, 9, "fpA")[1]


def test_copied_truncated_and_foreign_chunks_are_recomputed(tmp_path):
    fn, calls = _counted()
    with st.Store(tmp_path) as s:
        s.run(fn, COLS, 3, "fpA", progress=False)
    ch = [store.chunk_path(tmp_path, i) for i in range(4)]
    shutil.copy(ch[3], ch[1])                                   # a copy of another chunk,
    shutil.copy(ch[3].with_name(ch[3].name + ".sha256"), ch[1].with_name(ch[1].name + ".sha256"))
    shutil.copy(ch[0], ch[2])                                   # one without its checksum,
    ch[0].write_bytes(ch[0].read_bytes()[:200])                 # a truncated one
    logs = []
    calls.clear()
    with st.Store(tmp_path, log=logs.append) as s:
        s.run(fn, COLS, 3, "fpA", progress=False)
        got = s.load(10, 3, "fpA")
    assert sorted(calls) == [0, 3, 6]  # exactly the three bad chunks, by their first scenario
    text = "\n".join(logs)
    assert "chunk 1 rejected (it holds scenarios 9..9 (chunk 3), not 3..5)" in text
    assert "chunk 2 rejected (it does not match its checksum" in text
    assert "chunk 0 rejected (it does not match its checksum" in text
    np.testing.assert_array_equal(got["y"], COLS["a"] ** 2)
    # the manifest gone and another sweep run into the directory: no chunk of the first is used
    calls.clear()
    logs.clear()
    with st.Store(tmp_path, log=logs.append) as s:
        s.run(fn, COLS, 3, "fpB", progress=False)
    assert sorted(calls) == [0, 3, 6, 9]
    assert "\n".join(logs).count("belongs to another sweep (fingerprint fpA)") == 4


def test_manifest_open_refuses_another_sweep_replaces_an_abandoned_one(tmp_path):
    def m(fp):
        return {"fingerprint": fp, "chunk": 2, "n_scenarios": 4}

    first = st.Store(tmp_path)
    first.open(m("A"))  # A runs (compiling, say): it holds the directory
    with pytest.raises(FpjaxInputError, match="being written by a different sweep right now"):
        st.Store(tmp_path).open(m("B"))
    with st.Store(tmp_path) as same:  # another part of A joins
        assert same.open(m("A"))["fingerprint"] == "A" and not same.created
    first.close()  # A stops before its first chunk (a crash while compiling)
    logs = []
    with st.Store(tmp_path, log=logs.append) as s:
        assert s.open(m("B"))["fingerprint"] == "B" and s.created
        assert "replacing the manifest of a sweep that stopped before its first chunk" in logs[0]
        s.run(_counted()[0], {"a": np.arange(4.0)}, 2, "B", progress=False)
    with pytest.raises(FpjaxInputError, match="already holds a different sweep"):
        st.Store(tmp_path).open(m("A"))  # B has rows: refused even though nobody runs


def test_completion_is_verified_by_checksums(tmp_path):
    m = {"fingerprint": "A", "chunk": 2, "n_scenarios": 4, "complete": False}
    with st.Store(tmp_path) as s:
        s.open(m)
        s.run(_counted()[0], {"a": np.arange(4.0)}, 2, "A", part=(0, 2), steal=False,
              progress=False)
        assert s.load(4, 2, "A") is None  # part 1's chunk is missing
        state, why = st.status(tmp_path)
        assert state == "unfinished" and "1/2 chunks done" in why and "rerun" in why
        s.run(_counted()[0], {"a": np.arange(4.0)}, 2, "A", part=(1, 2), steal=False,
              progress=False)
        assert "all 2 chunks are done but the study was not assembled" in st.status(tmp_path)[1]
        tables.write_table(tmp_path, {"scenario": np.arange(4), "y": s.load(4, 2, "A")["y"]})
        (tmp_path / "summary.json").write_text("{}")
        with s.manifest_lock():
            sealed = s.seal(st.read_manifest(tmp_path))
    assert sealed["complete"] and set(sealed["results"]) == set(st.RESULT_FILES)
    assert st.status(tmp_path) == ("complete", "")
    data = (tmp_path / "results.npz").read_bytes()
    (tmp_path / "results.npz").write_bytes(data[: len(data) // 2])
    state, why = st.status(tmp_path)
    assert state == "damaged" and "does not match the checksum" in why and "rebuild" in why


WORKER = r"""
import os, sys, time
from pathlib import Path
import numpy as np
from fpjax.store import Store
out, me, n, ready, go = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4]), Path(sys.argv[5])

def fn(cols):
    with open(out / f"calls.{os.getpid()}", "a") as f:
        f.write(f"{int(cols['a'][0])}\n")
    time.sleep(0.2)
    return {"y": cols["a"] ** 2}

ready.touch()
while not go.exists():
    time.sleep(0.005)
steal = len(sys.argv) < 7 or sys.argv[6] == "1"
with Store(out / "d") as s:
    s.run(fn, {"a": np.arange(24.0)}, 2, "fp", part=(me, n), steal=steal, progress=False)
"""

HOLDER = r"""
import sys, time
from pathlib import Path
from fpjax.store import Store
out, ready = Path(sys.argv[1]), Path(sys.argv[2])
s = Store(out / "d")
assert s._claim(7, block=False)
ready.touch()
time.sleep(float(sys.argv[3]))  # then dies holding chunk 7 without writing it
"""


@pytest.mark.slow
def test_processes_at_once_compute_every_chunk_once(tmp_path):
    """Part 0/2, part 1/2 and a second copy of part 0/2 start together (12 chunks, stealing on);
    a fourth process claims chunk 7 and dies without writing it. Every chunk is computed by
    exactly one process, the dead claimant's chunk by a survivor, and the rows are right."""
    go = tmp_path / "go"
    procs = []
    for k, (me, n) in enumerate([(0, 2), (1, 2), (0, 2)]):
        procs.append(subprocess.Popen([sys.executable, "-c", WORKER, str(tmp_path), str(me),
                                       str(n), str(tmp_path / f"ready{k}"), str(go)], env=ENV))
    (tmp_path / "d" / "chunks").mkdir(parents=True)
    procs.append(subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path),
                                   str(tmp_path / "ready3"), "1.5"], env=ENV))
    t0 = time.time()
    while not all((tmp_path / f"ready{k}").exists() for k in range(4)):
        assert time.time() - t0 < 120 and all(p.poll() is None for p in procs)
        time.sleep(0.01)
    go.touch()
    for p in procs:
        assert p.wait(timeout=120) == 0
    per = [[int(x) for x in f.read_text().split()] for f in tmp_path.glob("calls.*")]
    done = sorted(x for calls in per for x in calls)
    assert done == list(range(0, 24, 2))  # every chunk once, none twice
    assert sum(1 for calls in per if calls) >= 2  # the work was shared
    got = run_chunks(tmp_path / "d", lambda c: 1 / 0, {"a": np.arange(24.0)}, 2,
                        fingerprint="fp", progress=False)  # all verified: nothing recomputed
    np.testing.assert_array_equal(got["y"], np.arange(24.0) ** 2)


def test_a_killed_part_rerun_resumes(tmp_path):
    """Part 1/2 (its own chunks only) killed after its first chunk: rerun, it computes only its
    chunks still missing; part 0/2 then completes the sweep. Nothing is computed twice."""
    go = tmp_path / "go"
    go.touch()

    def part(me, steal="0"):
        return subprocess.Popen([sys.executable, "-c", WORKER, str(tmp_path), str(me), "2",
                                 str(tmp_path / f"ready{me}"), str(go), steal], env=ENV)

    proc = part(1)
    _wait_for(store.chunk_path(tmp_path / "d", 1), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = sorted(int(x) for f in tmp_path.glob("calls.*") for x in f.read_text().split())
    have = sorted(int(p.name[6:11]) for p in (tmp_path / "d" / "chunks").glob("chunk_*.npz"))
    assert 1 <= len(have) < 6 and all(c % 2 == 1 for c in have)
    for f in tmp_path.glob("calls.*"):
        f.unlink()
    assert part(1).wait(timeout=120) == 0
    again = sorted(int(x) for f in tmp_path.glob("calls.*") for x in f.read_text().split())
    assert again == [2 * c for c in range(1, 12, 2) if c not in have]  # only the missing ones
    assert set(first) >= {2 * c for c in have}
    # part 0/2 (in this process: the store is what is tested) completes the sweep
    calls = []

    def fn(cols):
        calls.append(int(cols["a"][0]))
        return {"y": cols["a"] ** 2}

    with store.Store(tmp_path / "d") as s:
        s.run(fn, {"a": np.arange(24.0)}, 2, "fp", part=(0, 2), steal=False, progress=False)
    assert sorted(calls) == [2 * c for c in range(0, 12, 2)]  # its own chunks, once each
    got = run_chunks(tmp_path / "d", lambda c: 1 / 0, {"a": np.arange(24.0)}, 2,
                        fingerprint="fp", progress=False)
    np.testing.assert_array_equal(got["y"], np.arange(24.0) ** 2)


# ------------------------------------------------------------------------------------------
# End to end through fpjax-sweep's execute (in-process) and the CLIs (subprocesses)
# ------------------------------------------------------------------------------------------

BASE = ["T=3", "dt=0.01", "h_max=1.5", "controller=pi", "sim.block=0",
        "sweep.axes={plant: {h: {values: [0.5, 0.8]}, db_rel: {values: [0.0, 0.1, 0.2]}}}",
        "sweep.chunk=2", "report.enabled=false", "report.trajectories=0",
        "sweep.progress=false"]


def _cfg(*extra, base=BASE):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import fpjax.cli.sweep  # noqa: F401  (resolvers)
    from fpjax.cli.paths import config_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose("sweep", overrides=[*base, *extra])


def _run(out, *extra, base=BASE):
    """fpjax-sweep's execute in this process (one XLA device)."""
    from fpjax.cli.sweep import execute

    logs = []
    summary = execute(_cfg(*extra, base=base), Path(out), log=logs.append)
    return summary, "\n".join(logs)


def _same_rows(a, b):
    ta, tb = tables.read_table(a), tables.read_table(b)
    assert list(ta) == list(tb)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    assert (Path(a) / "results.csv").read_text() == (Path(b) / "results.csv").read_text()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "lam1"
    _run(out)
    return out


@pytest.fixture(scope="module")
def lam15(tmp_path_factory):
    out = tmp_path_factory.mktemp("fresh") / "lam15"
    _run(out, "controller.lam=1.5")
    return out


def _report(d, capsys):
    from fpjax.cli import report as report_cli

    rc = report_cli.main([str(d)])
    return rc, capsys.readouterr().err


def test_deleted_manifest_and_another_setting_recompute_every_chunk(finished, lam15, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(finished, d)
    (d / "manifest.json").unlink()
    _, log = _run(d, "controller.lam=1.5")
    assert log.count("belongs to another sweep") == 3
    _same_rows(d, lam15)  # the lam = 1.5 rows, not the lam = 1.0 ones relabelled
    assert not np.array_equal(tables.read_table(d)["rms_e_tail"],
                              tables.read_table(finished)["rms_e_tail"])


def test_chunk_overwritten_by_another_is_recomputed(finished, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(finished, d)
    src, dst = store.chunk_path(d, 2), store.chunk_path(d, 0)
    shutil.copy(src, dst)
    shutil.copy(src.with_name(src.name + ".sha256"), dst.with_name(dst.name + ".sha256"))
    (d / "results.npz").unlink()  # so that the rerun rebuilds (the case of a killed sweep)
    summary, log = _run(d)
    assert "chunk 0 rejected (it holds scenarios 4..5 (chunk 2), not 0..1)" in log
    assert summary["scenarios_this_run"] == 2  # that chunk only
    _same_rows(d, finished)


def test_truncated_results_are_detected_and_rebuilt(finished, tmp_path, capsys):
    d = tmp_path / "d"
    shutil.copytree(finished, d)
    data = (d / "results.npz").read_bytes()
    (d / "results.npz").write_bytes(data[: len(data) // 3])
    rc, err = _report(d, capsys)
    assert rc == 2 and "does not match the checksum" in err and "rerun" in err
    summary, log = _run(d)
    assert "rebuilding the study from its chunks" in log
    assert "compiled" not in log and "scenarios_this_run" not in summary  # chunks reused
    _same_rows(d, finished)
    assert st.status(d) == ("complete", "")
    assert _report(d, capsys)[0] == 0


def test_report_of_a_multirun_skips_its_unfinished_job(finished, tmp_path, capsys):
    root = tmp_path / "mr"
    shutil.copytree(finished, root / "a")
    shutil.copytree(finished, root / "b")
    m = json.loads((root / "b" / "manifest.json").read_text())
    (root / "b" / "manifest.json").write_text(json.dumps({**m, "complete": False}))
    store.chunk_path(root / "b", 1).unlink()
    rc, err = _report(root, capsys)
    assert rc == 0 and "skipped:" in err and "b is not finished (2/3 chunks done)" in err
    assert "1 job(s)" in (root / "report.md").read_text()


def _sweep_proc(out, *extra):
    cmd = [sys.executable, "-m", "fpjax.cli.sweep", *BASE, f"hydra.run.dir={out}", *extra]
    return subprocess.Popen(cmd, env={**ENV, "FPJAX_CPU_DEVICES": "1"}, cwd=out.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path, proc, limit=240):
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.time() - t0 < limit
        time.sleep(0.005)


@pytest.mark.slow
def test_two_different_sweeps_into_one_directory(finished, tmp_path):
    """The second is refused with a clear message, the first one's results stay its own."""
    d = tmp_path / "d"
    d.parent.mkdir(exist_ok=True)
    first = _sweep_proc(d, "T=6", "sweep.chunk=1")
    _wait_for(d / "manifest.json", first)
    second = subprocess.run([sys.executable, "-m", "fpjax.cli.sweep", *BASE,
                             f"hydra.run.dir={d}", "controller.lam=1.5"], env=ENV,
                            capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert second.returncode == 2, second.stderr[-2000:]
    assert "fpjax: error:" in second.stderr and "different sweep" in second.stderr
    assert "Traceback" not in second.stderr
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-2000:]
    assert st.status(d) == ("complete", "")
    ours = json.loads((d / "manifest.json").read_text())["fingerprint"]
    assert json.loads((d / "summary.json").read_text())["fingerprint"] == ours


def test_report_on_a_killed_sweep_and_rerun_after_a_crash_while_compiling(lam15, tmp_path,
                                                                          capsys):
    d = tmp_path / "d"
    d.parent.mkdir(exist_ok=True)
    proc = _sweep_proc(d)
    _wait_for(d / "manifest.json", proc)  # written before the loop compiles
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not list((d / "chunks").glob("chunk_*.npz"))
    rc, err = _report(d, capsys)
    assert rc == 2 and "not finished (0/3 chunks done)" in err and "rerun" in err
    assert "Traceback" not in err
    # the corrected rerun (another setting) into the same directory is not refused
    _, log = _run(d, "controller.lam=1.5")
    assert "replacing the manifest of a sweep that stopped before its first chunk" in log
    _same_rows(d, lam15)


def test_parts_in_turn_then_the_last_assembles(finished, tmp_path, capsys):
    d = tmp_path / "d"
    s0, log0 = _run(d, "sweep.part=0/2", "sweep.steal=false")
    assert np.isnan(s0["failure_rate"]) and s0["chunks_done"] == 2 and s0["n_chunks"] == 3
    assert "the part that finishes last assembles the study" in log0
    assert f"chunks of the sweep in {d})" in log0 and "belong to part(s) 1/2" in log0
    rc, err = _report(d, capsys)  # a sweep with a part still to run: not finished
    assert rc == 2 and "not finished (2/3 chunks done)" in err
    s1, log1 = _run(d, "sweep.part=1/2", "sweep.steal=false")
    assert s1["n"] == 6 and s1["scenarios_this_run"] == 2
    assert "assembled from the chunks of all 2 parts" in log1
    # more parts than chunks: a part without a chunk of its own says so and compiles nothing
    _, log3 = _run(tmp_path / "e", "sweep.part=3/4", "sweep.steal=false")
    assert "part 3/4 has no chunk of its own: the sweep has 3 chunk(s)" in log3
    assert "compiled in" not in log3
    _same_rows(d, finished)
    assert json.loads((d / "manifest.json").read_text())["fingerprint"] == \
        json.loads((finished / "manifest.json").read_text())["fingerprint"]
    assert yaml_part(d) is None  # config.yaml is the same for every part


def yaml_part(d):
    from omegaconf import OmegaConf

    return OmegaConf.load(d / "config.yaml").sweep.part


@pytest.mark.parametrize("bad", ["4/4", "1", "a/b", "-1/2", "1/0"])
def test_bad_part_is_refused_before_compiling(bad, tmp_path):
    from fpjax.cli.sweep import execute

    with pytest.raises(FpjaxInputError, match="sweep.part"):
        execute(_cfg(f"sweep.part={bad}"), tmp_path / "d", log=lambda m: None)
    assert not (tmp_path / "d").exists()


def test_part_is_not_in_the_directory_name_nor_the_fingerprint():
    from fpjax.cli.sweep import dirname, plan

    assert dirname(["T=3", "sweep.part=1/4"]) == dirname(["sweep.part=3/4", "T=3"]) == "T=3"
    assert dirname(["sweep.steal=false"]) == "default"
    # a short inline mapping: no braces or colons in a path (hashed, as a long value is)
    short = dirname(["sweep.axes={plant: {h: {values: [1]}}}"])
    assert short.startswith("sweep.axes=h") and not set("{}: ") & set(short)
    assert dirname(["sweep.axes.plant.h=[linspace,0.5,1.5,21]"]) == \
        "sweep.axes.plant.h=[linspace,0.5,1.5,21]"
    fps = {plan(_cfg(f"sweep.part={p}"))["fingerprint"] for p in ("0/4", "3/4")}
    assert fps == {plan(_cfg())["fingerprint"]}


# ------------------------------------------------------------------------------------------
# Hydra launchers
# ------------------------------------------------------------------------------------------


def _hydra(launcher, *overrides):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import fpjax.cli.sweep  # noqa: F401

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = compose("sweep", overrides=[f"hydra/launcher={launcher}", *overrides],
                      return_hydra_config=True)
    GlobalHydra.instance().clear()
    return cfg


def test_slurm_parts_launcher_composes():
    from omegaconf import OmegaConf

    subdirs = set()
    for part in ("0/4", "3/4"):
        cfg = _hydra("fpjax_slurm_parts", f"sweep.part={part}", "T=3")
        h = cfg.hydra
        assert h.launcher._target_.endswith("SlurmLauncher")
        assert h.launcher.array_parallelism >= 1 and h.launcher.tasks_per_node == 1
        env = OmegaConf.to_container(h.job.env_set, resolve=True)
        assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
        assert f"device_count={h.launcher.cpus_per_task}" in env["XLA_FLAGS"]
        assert cfg.sweep.part == part
        subdirs.add(h.sweep.subdir)
    assert subdirs == {"T=3"}  # every part of the array writes the same directory


@pytest.mark.slow
def test_joblib_four_parts_equal_the_unsplit_sweep_bitwise(tmp_path):
    """fpjax-sweep ... hydra/launcher=fpjax_joblib -m sweep.part=0/4,1/4,2/4,3/4: one directory,
    every chunk computed once, the table bitwise equal to the unsplit sweep's, row for row."""
    axes = "sweep.axes={plant: {h: {values: [0.5, 0.6, 0.7, 0.8]}, db_rel: {uniform: [0, 0.3]}}}"
    args = ["T=1", "dt=0.01", "h_max=1.5", "sweep.samples=4", "sweep.seed=3", axes,
            "sweep.chunk=2", "report.trajectories=0", "sweep.progress=false"]
    split = subprocess.run([sys.executable, "-m", "fpjax.cli.sweep", "-m",
                            "hydra/launcher=fpjax_joblib", *args,
                            f"hydra.sweep.dir={tmp_path / 'mr'}",
                            "sweep.part=0/4,1/4,2/4,3/4"], env=ENV, capture_output=True,
                           text=True, cwd=tmp_path, timeout=600)
    assert split.returncode == 0, split.stderr[-3000:]
    jobs = [p for p in (tmp_path / "mr").iterdir() if p.is_dir()]
    assert len(jobs) == 1, jobs  # the four parts wrote one study
    # (the workers share stderr: two messages may land on one line)
    here = [int(x) for x in re.findall(r"\((\d+) chunk\(s\) computed here", split.stderr)]
    assert sum(here) == 8  # 8 chunks, each computed once
    # every part ran: it computed chunks, or found the study complete (stealing: the first two
    # of the launcher's two workers may finish it before the others start)
    assert len(here) + split.stderr.count("nothing to do") == 4
    assert st.status(jobs[0]) == ("complete", "")
    assert (jobs[0] / "report.md").exists() and (tmp_path / "mr" / "report.md").exists()
    # the unsplit sweep in this process (one device, the parts had one per core)
    _run(tmp_path / "whole", *args, "report.enabled=false", base=())
    _same_rows(jobs[0], tmp_path / "whole")
    assert len(tables.read_table(jobs[0])["scenario"]) == 16


@pytest.mark.slow
def test_submitit_local_two_parts_assemble_one_study(tmp_path):
    """The same through Hydra's submitit launcher (local executor: one process per part)."""
    args = [*BASE, "sweep.chunk=1", "report.enabled=false"]
    proc = subprocess.run([sys.executable, "-m", "fpjax.cli.sweep", "-m",
                           "hydra/launcher=fpjax_submitit_local", *args,
                           f"hydra.sweep.dir={tmp_path / 'mr'}", "sweep.part=0/2,1/2"],
                          env=ENV, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = [p for p in (tmp_path / "mr").iterdir() if p.is_dir() and p.name != ".submitit"]
    assert len(jobs) == 1 and st.status(jobs[0]) == ("complete", "")
    assert len(list((tmp_path / "mr" / ".submitit").glob("*/*_result.pkl"))) == 2
    whole = tmp_path / "whole"
    _run(whole, "sweep.chunk=1")
    _same_rows(jobs[0], whole)


FAKE_SBATCH = r"""#!PYTHON
# sbatch of a one-node emulated SLURM: runs every array task of the script at once
import os, re, subprocess, sys
script = open(sys.argv[-1]).read()
open(os.environ["FAKE_SLURM_LOG"], "a").write(script + "\n#----\n")
m = re.search(r"^#SBATCH --array=(\d+)-(\d+)", script, re.M)
lo, hi = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
for i in range(lo, hi + 1):
    env = {**os.environ, "SLURM_JOB_ID": str(4243 + i), "SLURM_ARRAY_JOB_ID": "4242",
           "SLURM_ARRAY_TASK_ID": str(i), "SLURM_PROCID": "0", "SLURM_NTASKS": "1",
           "SLURM_LOCALID": "0", "SLURM_NODEID": "0", "SLURM_JOB_NUM_NODES": "1",
           "SLURM_JOB_NODELIST": "localhost"}
    subprocess.Popen(["bash", sys.argv[-1]], env=env, start_new_session=True,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print("Submitted batch job 4242")
"""

FAKE_SRUN = r"""#!PYTHON
# srun of the emulated SLURM: --output/--error patterns filled in, then the command
import os, sys
args, out, err = sys.argv[1:], None, None
while args and args[0].startswith("--"):
    flag = args.pop(0)
    if flag in ("--output", "--error"):
        path = args.pop(0)
        for k, v in (("%A", os.environ["SLURM_ARRAY_JOB_ID"]),
                     ("%a", os.environ["SLURM_ARRAY_TASK_ID"]), ("%t", "0"),
                     ("%j", os.environ["SLURM_JOB_ID"])):
            path = path.replace(k, v)
        out, err = (path, err) if flag == "--output" else (out, path)
os.makedirs(os.path.dirname(out), exist_ok=True)
os.dup2(os.open(out, os.O_WRONLY | os.O_CREAT | os.O_APPEND), 1)
os.dup2(os.open(err, os.O_WRONLY | os.O_CREAT | os.O_APPEND), 2)
os.execvp(args[0], args)
"""


@pytest.mark.slow
def test_slurm_job_array_of_parts_on_an_emulated_cluster(tmp_path):
    """hydra/launcher=fpjax_slurm_parts -m sweep.part=0/2,1/2 through Hydra's submitit launcher
    against stand-ins for sbatch/srun/sacct (one node, every array task at once): one job
    array of two tasks, one study, equal to the unsplit sweep."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    for name, text in (("sbatch", FAKE_SBATCH), ("srun", FAKE_SRUN),
                       ("sacct", "#!/bin/sh\necho 'JobID|State|NodeList'\n"),
                       ("scancel", "#!/bin/sh\nexit 0\n")):
        (bin_ / name).write_text(text.replace("#!PYTHON", f"#!{sys.executable}"))
        (bin_ / name).chmod(0o755)
    log = tmp_path / "sbatch.log"
    env = {**ENV, "PATH": f"{bin_}{os.pathsep}{os.environ['PATH']}",
           "FAKE_SLURM_LOG": str(log)}
    args = [*BASE, "sweep.chunk=1", "report.enabled=false"]
    proc = subprocess.run([sys.executable, "-m", "fpjax.cli.sweep", "-m",
                           "hydra/launcher=fpjax_slurm_parts", "hydra.launcher.cpus_per_task=2",
                           *args, f"hydra.sweep.dir={tmp_path / 'mr'}", "sweep.part=0/2,1/2"],
                          env=env, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    script = log.read_text()
    assert script.count("#----") == 1 and "#SBATCH --array=0-1%2" in script  # one array
    assert "#SBATCH --cpus-per-task=2" in script
    assert "export XLA_PYTHON_CLIENT_PREALLOCATE=false" in script
    done = sorted(p.parent.name for p in (tmp_path / "mr" / ".submitit").glob("*/*_result.pkl"))
    assert done == ["4242_0", "4242_1"]  # both array tasks ran and returned
    jobs = [p for p in (tmp_path / "mr").iterdir() if p.is_dir() and p.name != ".submitit"]
    assert len(jobs) == 1 and st.status(jobs[0]) == ("complete", "")
    whole = tmp_path / "whole"
    _run(whole, "sweep.chunk=1")
    _same_rows(jobs[0], whole)


def test_overrides_on_both_sides_of_multirun_flag():
    """``fpjax-sweep study=mc_table2 hydra/launcher=fpjax_joblib -m sweep.part=0/4,...``: Hydra's
    parser takes one run of overrides, so the flag is moved first."""
    from fpjax.cli.paths import sweeps_dir
    from fpjax.cli.sweep import _argv

    got = _argv(["study=mc_table2", "hydra/launcher=fpjax_joblib", "-m", "sweep.part=0/2,1/2"])
    assert got == ["--config-dir", sweeps_dir(), "-m", "--config-name", "mc_table2",
                   "hydra/launcher=fpjax_joblib", "sweep.part=0/2,1/2"]


def test_a_study_with_the_users_config_dir_keeps_both_on_the_search_path(tmp_path):
    """``fpjax-sweep study=mc_table2 --config-dir <tuning run> +tuned=tuned`` (the README's use
    of a tuned config): the study is still found in sweeps/, the user's directory joins Hydra's
    search path (it takes one --config-dir); without a study the user's directory is the config
    directory; a directory that does not exist is refused."""
    from fpjax.cli.paths import sweeps_dir
    from fpjax.cli.sweep import _argv

    got = _argv(["study=mc_table2", "--config-dir", str(tmp_path), "+tuned=tuned", "-m",
                 "sweep.seed=1,2"])
    assert got == ["--config-dir", sweeps_dir(), "-m", "--config-name", "mc_table2",
                   "+tuned=tuned", "sweep.seed=1,2", f"hydra.searchpath=[file://{tmp_path}]"]
    # an option after the overrides (--cfg job) stays after the search path's override
    assert _argv(["study=mc_table2", "--config-dir", str(tmp_path), "+tuned=tuned", "--cfg",
                  "job"]) == ["--config-dir", sweeps_dir(), "--config-name", "mc_table2",
                              "+tuned=tuned", f"hydra.searchpath=[file://{tmp_path}]", "--cfg",
                              "job"]
    assert _argv([f"--config-dir={tmp_path}", "+tuned=tuned"]) == [
        "--config-dir", str(tmp_path), "+tuned=tuned"]
    # a group of the user's directory names the output directory with its file's hash: each
    # tuning run's sweep gets its own directory
    import hashlib

    from fpjax.cli.sweep import dirname

    for text in ("controller: {kp: 0.001}\n", "controller: {kp: 0.002}\n"):
        (tmp_path / "tuned").mkdir(exist_ok=True)
        (tmp_path / "tuned" / "tuned.yaml").write_text(text)
        _argv(["study=mc_table2", "--config-dir", str(tmp_path), "+tuned=tuned"])
        tag = hashlib.sha1(text.encode()).hexdigest()[:8]
        assert dirname(["+tuned=tuned", "sweep.samples=8"]) == \
            f"tuned=tuned@{tag},sweep.samples=8"
    _argv(["study=mc_table2"])  # no user directory: plain names again
    assert dirname(["+tuned=tuned"]) == "tuned=tuned"
    with pytest.raises(SystemExit):
        _argv(["study=mc_table2", "--config-dir", str(tmp_path / "nowhere")])
