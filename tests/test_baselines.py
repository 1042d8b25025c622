"""The speed baselines in benchmarks/ against the clear NumPy oracle (numpy_baseline.py).

benchmarks/numpy_fast.py (the NumPy loop written for speed), benchmarks/numba_baseline.py
(one scenario per thread iteration) and benchmarks/fused_step.py (the loop as one scalar JAX
step per scenario; both skipped without numba) must give the oracle's metrics to 1e-9 on
batches where the true and model delays differ per scenario, the true delay is fractional, and
some scenarios diverge. The slow test runs benchmarks/gpu_bench.py --smoke on the CPU."""
import functools
import importlib.util
import pathlib
import sys

import numpy as np
import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


@functools.lru_cache(maxsize=None)
def _load(name):
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(BENCH))


nb = _load("numpy_baseline")
A, B = -1 / 1.1, 894 / 1.1
DT, T = 1e-2, 12.0
H = np.array([0.7, 0.334, 1.234, 0.5, 0.12, 0.9])       # true delays, fractional in dt
HM = np.round(H / DT) * DT                                # model delays on the grid
P0 = np.array([2.0, 10.0, 30.0, 2.0, 2.0, 1.0])          # 10 and 30 diverge for du/proposed
METRICS = ("rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae", "ise", "t_diverge")


def _steps(t):
    return np.where(np.asarray(t) >= 6.0, 300.0, 700.0), 0.0 * np.asarray(t)


def _agree(got, want, tag):
    np.testing.assert_array_equal(got["diverged"], want["diverged"], err_msg=tag)
    for k in METRICS:
        np.testing.assert_allclose(np.asarray(got[k], float), np.asarray(want[k], float),
                                   rtol=1e-9, atol=0, equal_nan=True, err_msg=f"{tag}/{k}")


@pytest.mark.parametrize("scheme", nb.CONTROLLERS)
@pytest.mark.parametrize("ref", ["sine", "steps"])
def test_fast_numpy_loop_matches_the_oracle(scheme, ref):
    fast = _load("numpy_fast")
    reference = "sine" if ref == "sine" else _steps
    for hm, p0 in ((HM, P0), (0.7, 2.0)):
        kw = dict(a=A, b=B, da=-0.2 * A, db=0.2 * B, d=5.0, h=H, hm=hm, r=1, p0=p0)
        want = nb.simulate_numpy(scheme, T, DT, reference=reference, **kw)
        if np.ndim(p0):
            assert want["diverged"].any() or scheme in ("pi", "fsa", "lechappe")
        for block in (16, 64):   # 64: limited by the shortest delay (12 steps)
            got = fast.simulate_fast(scheme, T, DT, reference=reference, block=block, **kw)
            _agree(got, want, f"{scheme}/{ref}/block={block}")
    got = fast.simulate_fast_chunked(scheme, T, DT, chunk=4, reference=reference, **kw)
    _agree(got, want, f"{scheme}/{ref}/chunked")


def test_fast_numpy_loop_refuses_a_delay_below_one_step():
    fast = _load("numpy_fast")
    with pytest.raises(ValueError, match="delay >= dt"):
        fast.simulate_fast("proposed", 1.0, DT, a=A, b=B, da=0.0, db=0.0, d=0.0, h=0.005,
                           hm=0.0)


@pytest.mark.parametrize("threads", [1, 2])
def test_numba_loop_matches_the_oracle(threads):
    pytest.importorskip("numba")
    nbl = _load("numba_baseline")
    h = np.concatenate([H, H + 0.003])                 # 12 scenarios over the threads
    hm = np.round(h / DT) * DT
    p0 = np.concatenate([P0, P0[::-1]])
    kw = dict(a=A, b=B, da=-0.2 * A, db=0.2 * B, d=5.0, h=h, hm=hm, r=1, p0=p0)
    want = nb.simulate_numpy("proposed", T, DT, reference="sine", **kw)
    assert want["diverged"].any() and not want["diverged"].all()
    got = nbl.simulate_numba(T, DT, threads=threads, **kw)
    _agree(got, want, f"numba/threads={threads}")
    kw2 = dict(kw, r=2, p0=1.0, hm=0.7, lam=1.3)       # another observer order, one hm
    _agree(nbl.simulate_numba(T, DT, threads=threads, **kw2),
           nb.simulate_numpy("proposed", T, DT, reference="sine", **kw2), "numba/r=2")


@pytest.mark.slow
def test_gpu_bench_smoke_runs_on_cpu_and_writes_its_files(tmp_path):
    """benchmarks/gpu_bench.py --smoke: the GPU script's code path at tiny sizes on the CPU."""
    gb = _load("gpu_bench")
    res = gb.main(["--smoke", "--sizes", "64", "--steps", "128", "--dtypes", "float32",
                   "--no-cpu", "--out", str(tmp_path)])
    row = res["runs"]["float32"]["rows"][0]
    assert row["S"] == 64 and row["rate"] > 0 and row["diverged"] == 0
    md = (tmp_path / "gpu.md").read_text()
    assert md.startswith("## GPU") and "| float32 | 64 |" in md
    assert (tmp_path / "gpu_results.json").exists()


def test_fused_jax_loop_matches_the_oracle():
    """benchmarks/fused_step.py needs only JAX; its discretisation is numba_baseline's setup,
    which imports numba."""
    pytest.importorskip("numba")
    nbl = _load("numba_baseline")
    fs = _load("fused_step")
    kw = dict(a=A, b=B, da=-0.2 * A, db=0.2 * B, d=5.0, h=H, hm=HM, r=1, p0=P0)
    want = nb.simulate_numpy("proposed", T, DT, reference="sine", **kw)
    for packed in (False, True):
        got = fs.run(nbl.prepare(T, DT, **kw), chunk=4, packed=packed)
        _agree(got, want, f"fused/packed={packed}")


def test_bench_rewrites_one_section_and_keeps_the_others_verbatim(tmp_path):
    """bench.py --baselines (and --render --section) replace one ``## `` section of RESULTS.md;
    the hand-measured sections around it stay byte for byte."""
    bench = _load("bench")
    path = tmp_path / "RESULTS.md"
    head = "# fpjax benchmarks\n\nintro line\n"
    keep1 = "## Machine\n\n- CPU: x\n"
    keep2 = "## Compile time\n\nhand-measured | 1.2 s\n\n| a | b |\n|---|---|\n"
    path.write_text(head + "\n" + keep1 + "\n## Baselines\n\nold table\n\n" + keep2)
    bench.write_section("## Baselines\n\nnew table\n", path)
    text = path.read_text()
    assert "new table" in text and "old table" not in text
    assert text.startswith(head) and keep1 in text and keep2 in text
    assert text.index("## Machine") < text.index("## Baselines") < text.index("## Compile")
    bench.write_section("## Sweeps\n\nappended\n", path)  # a section it lacks goes at the end
    assert path.read_text().rstrip().endswith("appended") and keep2 in path.read_text()
    real = tmp_path / "real.md"  # the repository's RESULTS.md, its own section written back
    real.write_text((BENCH / "RESULTS.md").read_text())
    own = [body for t, body in bench._sections(real.read_text()) if t.startswith("Baselines")]
    bench.write_section(own[0], real)
    assert real.read_text() == (BENCH / "RESULTS.md").read_text()
    res = __import__("json").loads((BENCH / "results.json").read_text())
    base = bench.rendered_section(res, tmp_path / "none.md", "Baselines")
    assert base.startswith("## Baselines") and "## " not in base[3:]
    with pytest.raises(ValueError, match="no such section"):
        bench.rendered_section(res, tmp_path / "none.md", "Nonexistent")
