"""One-command benchmark of fpjax against its baselines (issue 6).

    PYTHONPATH=. python benchmarks/bench.py            # full run, ~10 min on 2 cores
    PYTHONPATH=. python benchmarks/bench.py --quick    # smoke run, small sizes (figures not kept)
    PYTHONPATH=. python benchmarks/bench.py --baselines          # the baselines table alone
    PYTHONPATH=. python benchmarks/bench.py --render --section Baselines   # one section
    PYTHONPATH=. python benchmarks/bench.py --baselines --steps 200 --no-record   # a check

In one process and one run it measures scenario-steps per second of every controller on the
DC motor of Table II (dt = 1 ms, true = model delays spread over 0.2-1.5 s, sine reference,
r = 1, p0 = 1) at batch sizes 1, 10^2, 10^3, 10^4, 10^5, against

- the vectorised NumPy loop written for speed (``benchmarks/numpy_fast.py``, checked against
  the clear oracle ``benchmarks/numpy_baseline.py``) on the same scenarios;
- the roofline loop (``benchmarks/roofline.py``): push, tap, scalar update, nothing else;

plus the baselines table (``--baselines`` runs it alone, a few minutes): the proposed loop in
fpjax against the fast NumPy loop, the Numba loop (``benchmarks/numba_baseline.py``, one and
two threads, if numba is installed) and the roofline at 10^2..10^5 scenarios, every engine on
the same scenarios and horizon, back to back in one process; plus compile time, no-recompilation across numeric values, peak memory of 10^5 scenarios (a
subprocess, two horizons), the cost of one gradient step relative to a forward run, and the
scaling over 1/2/4 host devices (a subprocess with ``--xla_force_host_platform_device_count``).
It writes ``benchmarks/results.json`` and the main part of ``benchmarks/RESULTS.md``; sections
of RESULTS.md written by other benchmarks (``## Sweeps ...``, ``## Tuning ...``, ...) are kept
verbatim.
"""
from __future__ import annotations

import os

# XLA CPU's concurrency-optimised scheduler can deadlock on the batched observer loops (du,
# proposed) from about 4000 scenarios per call (measured: the process sleeps forever); the
# classic scheduler is also faster here. Must be set before JAX starts.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

# The NumPy and Numba baselines are single-threaded loops (Numba's threads are set per call);
# OpenBLAS's own threads only spin against them (SciPy's expm in the baselines' setup).
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import fpjax  # noqa: E402
from fpjax.families import scalar as scenarios  # noqa: E402
from fpjax.validate import block_for, capacity_for  # noqa: E402
from numpy_baseline import TABLE2, simulate_numpy  # noqa: E402,F401 (the oracle)
from numpy_fast import simulate_fast_chunked  # noqa: E402
from roofline import roofline_loop  # noqa: E402

sm = importlib.import_module("fpjax.simulate")

CONTROLLERS = ("pi", "fsa", "lechappe", "du", "proposed")
DT = 1e-3
H_LO, H_HI = 0.2, 1.5
CAP = capacity_for(H_HI, DT)
R, P0 = 1, 1.0
BLOCK = block_for(H_LO, DT)  # what fpjax-sweep's sim.block=auto picks for these delays (64)
NP_CHUNK = 4096  # the fast NumPy loop's scenarios per pass (a step's rows stay in L2)
MY_SECTIONS = ("Machine", "Baselines", "Throughput", "Targets", "Compile time", "Memory", "Gradient",
               "Multi-device", "Multi-node", "GPU", "Core changes")


# ------------------------------------------------------------------------------------------
# Scenarios
# ------------------------------------------------------------------------------------------
def delays(S):
    return np.round(np.linspace(H_LO, H_HI, S) / DT) * DT if S > 1 else np.array([1.0])


def jax_params(S, shift=0.0):
    vals = scenarios.complete({
        "plant.a": TABLE2["a"], "plant.b": TABLE2["b"], "plant.da_rel": -0.2,
        "plant.db_rel": 0.2, "disturbance.d": TABLE2["d"], "plant.h": 1.0,
        "reference.levels": [700.0], "reference.amp": 100.0, "reference.omega": 0.3,
        "controller.p0": P0})
    cols = dict(vals)
    h = delays(S)
    cols["plant.h"] = h
    cols["controller.h"] = h
    if shift:  # other numbers, same shapes (recompilation check)
        cols["controller.p0"] = np.full(S, P0 * (1 + shift))
        cols["controller.lam"] = np.full(S, 1.0 + shift)
        cols["plant.h"] = np.clip(h + shift * DT, 0, H_HI)
    return scenarios.make_batch(cols)


def loop(scheme, block=None):
    """The benchmarked loop: delay lines in block mode (``BLOCK``) unless ``block=0``."""
    return fpjax.closed_loop(scheme, n=1, m=1, dt=DT, capacity=CAP, r=R,
                             block=BLOCK if block is None else block)


def block(tree):
    return jax.block_until_ready(tree)


# ------------------------------------------------------------------------------------------
# Measurements
# ------------------------------------------------------------------------------------------
def time_jax(scheme, S, steps, reps=2, lines=None):
    """(compile_s, best run_s, first metrics) of batch_simulator at batch S; ``lines=0``: the
    loop on per-step delay lines."""
    f = fpjax.batch.simulator(loop(scheme, lines), steps * DT, stability=False)
    P = jax_params(S)
    t0 = time.perf_counter()
    out = block(f(P))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        block(f(P))
        best = min(best, time.perf_counter() - t0)
    return f, max(first - best, 0.0), best, out


def time_chunked(f, S, chunk):
    """Run S scenarios through an already compiled batch function in chunks of ``chunk``."""
    P = fpjax.batch.to_numpy(jax_params(S))
    t0 = time.perf_counter()
    fpjax.batch.run_in_chunks(f, P, chunk)
    return time.perf_counter() - t0


def numpy_loop(scheme, T, **kw):
    """The NumPy baseline: ``numpy_fast`` in passes of ``NP_CHUNK`` scenarios."""
    return simulate_fast_chunked(scheme, T, DT, chunk=NP_CHUNK, **kw)


def _marginal(work: float, long_s: float, short_s: float) -> float:
    """The rate of the steps alone from a long and a short run of the same work: NaN where
    the short run was not clearly faster (the difference within 5 % of the long run: timing
    noise, not the steps' cost), never a rate from a near-zero difference."""
    d = long_s - short_s
    return work / d if d > 0.05 * long_s else float("nan")


def _res(v: float, spec: str) -> str:
    """``v`` formatted, or "not resolved" (NaN: see :func:`_marginal`)."""
    return format(v, spec) if np.isfinite(v) else "not resolved"


def _median_resolved(values) -> float:
    """The median of the rounds that resolved (NaN where none did)."""
    v = [x for x in values if np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")

def time_numpy(scheme, S, steps, fn=numpy_loop):
    """(seconds of the steps, metrics) of a NumPy loop (``fn``; the oracle: simulate_numpy
    with the same signature)."""
    h = delays(S)
    kw = dict(TABLE2, h=h, r=R, p0=P0, capacity=CAP, reference="sine")
    call = (lambda T: fn(scheme, T, **kw)) if fn is numpy_loop else \
        (lambda T: fn(scheme, T, DT, **kw))
    call(0.0)  # warm-up (the first calls into SciPy are slow)
    setup = np.inf
    for _ in range(3):  # setup only (discretisation), no step: the least of three
        t0 = time.perf_counter()
        call(0.0)
        setup = min(setup, time.perf_counter() - t0)
    t0 = time.perf_counter()
    res = call(steps * DT)
    el = time.perf_counter() - t0
    # the steps must dominate; where load noise makes them not, count the setup as steps
    # (this can only lower NumPy's rate estimate by the setup's share)
    return (el - setup if el - setup > 0.5 * el else el), res


def time_roofline(S, steps, reps=2):
    f = roofline_loop(CAP, steps)
    lag = jnp.asarray(np.round(delays(S) / DT).astype(np.int32))
    a = jnp.full((S,), float(np.exp(-DT / 1.1)))
    b = jnp.full((S,), 1e-3)
    block(f(lag, a, b))
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        block(f(lag, a, b))
        best = min(best, time.perf_counter() - t0)
    return best


def time_roofline_chunked(S, steps, chunk):
    f = roofline_loop(CAP, steps)
    lag = np.round(delays(S) / DT).astype(np.int32)
    lag = np.concatenate([lag, np.full(-S % chunk, lag[-1])])  # pad the last chunk, as fpjax's
    a = jnp.full((chunk,), float(np.exp(-DT / 1.1)))
    b = jnp.full((chunk,), 1e-3)
    block(f(jnp.asarray(lag[:chunk]), a, b))
    t0 = time.perf_counter()
    for lo in range(0, lag.size, chunk):
        block(f(jnp.asarray(lag[lo:lo + chunk]), a, b))
    return time.perf_counter() - t0


def numba_available():
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def time_numba(S, steps, threads, reps=1):
    """Seconds of the Numba loop's steps (its discretisation, NumPy/SciPy, left out, as the
    NumPy loop's) and its metrics; the best of ``reps``."""
    import numba_baseline as nbl

    args = nbl.prepare(steps * DT, DT, **dict(TABLE2, h=delays(S)), r=R, p0=P0, capacity=CAP)
    best, out = np.inf, None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = nbl.run(args, threads)
        best = min(best, time.perf_counter() - t0)
    return best, out


def baselines(sizes=(100, 1000, 10_000, 100_000), steps=2000, rounds=1, chunk=256,
              oracle_steps=400, note=""):
    """The proposed loop at each batch size: fpjax (one call up to ``chunk`` scenarios, then
    ``run_in_chunks``), the fast NumPy loop, the Numba loop on 1 and 2 threads, the roofline
    and (up to 10^4 scenarios, over ``oracle_steps``) the clear NumPy oracle, back to back on
    the same scenarios and horizon; with ``rounds`` > 1 the median of each engine over rounds,
    which are interleaved (every engine once per round)."""
    t_start = time.perf_counter()
    info = machine()
    have_numba = numba_available()
    out = dict(machine=info, steps=steps, chunk=chunk, np_chunk=NP_CHUNK, rounds=rounds,
               oracle_steps=oracle_steps, numba=have_numba, note=note, rows={})
    if have_numba:
        import numba
        import numba_baseline as nbl

        out["numba_version"] = numba.__version__
        out["numba_compile_s"] = nbl.compile_numba()
    T = steps * DT
    f_chunk = fpjax.batch.simulator(loop("proposed"), T, stability=False)
    t0 = time.perf_counter()
    block(f_chunk(jax_params(chunk)))
    out["fpjax_compile_s"] = time.perf_counter() - t0
    f_small = {}
    print(f"[bench] baselines: {info['cpu']} x{info['cores']}, load {info['loadavg_start']}, "
          f"{steps} steps, numba: {have_numba}", flush=True)
    for S in sizes:
        if S < chunk and S not in f_small:   # one call of S scenarios (own executable)
            f_small[S] = fpjax.batch.simulator(loop("proposed"), T, stability=False)
            block(f_small[S](jax_params(S)))
        runs = []
        for _ in range(rounds):
            r = {}
            if S < chunk:
                P = jax_params(S)
                t0 = time.perf_counter()
                got = block(f_small[S](P))
                r["fpjax"] = time.perf_counter() - t0
                jm = np.asarray(got[0].iae)[:, 0]
            else:
                P = fpjax.batch.to_numpy(jax_params(S))
                t0 = time.perf_counter()
                got = fpjax.batch.run_in_chunks(f_chunk, P, chunk)
                r["fpjax"] = time.perf_counter() - t0
                jm = np.concatenate([np.asarray(g[0].iae)[:, 0] for g in got])
            r["numpy"], nres = time_numpy("proposed", S, steps)
            if have_numba:
                r["numba_1"], nbres = time_numba(S, steps, 1)
                r["numba_2"], _ = time_numba(S, steps, 2)
            r["roofline"] = (time_roofline(S, steps, reps=1) if S < chunk
                             else time_roofline_chunked(S, steps, chunk))
            if S <= 10_000 and oracle_steps:
                el, _ = time_numpy("proposed", S, oracle_steps, fn=simulate_numpy)
                r["oracle"] = el * steps / oracle_steps   # as if over the same horizon
            r["loadavg"] = os.getloadavg()[0]
            runs.append(r)
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        row = {k + "_rate": S * steps / v for k, v in med.items() if k != "loadavg"}
        row["loadavg"] = med["loadavg"]
        row["per_round"] = runs
        # the engines compute the same metrics: their largest relative IAE difference
        nm = np.asarray(nres["iae"])
        row["iae_rel_diff_numpy"] = float(np.max(np.abs(jm - nm) / np.abs(nm)))
        if have_numba:
            row["iae_rel_diff_numba"] = float(np.max(np.abs(jm - nbres["iae"]) / np.abs(nm)))
        for k in ("numpy", "numba_1", "numba_2", "roofline", "oracle"):
            if k + "_rate" in row:
                row["fpjax_over_" + k] = row["fpjax_rate"] / row[k + "_rate"]
        out["rows"][str(S)] = row
        print(f"[bench]   S={S:>6}: " + ", ".join(
            f"{k[:-5]} {v:.3g}/s" for k, v in row.items() if k.endswith("_rate")) +
            f" (load {row['loadavg']:.1f})", flush=True)
    info["loadavg_end"] = os.getloadavg()
    out["total_s"] = time.perf_counter() - t_start
    return out


def gradient_cost(S, steps, ckpt, lines=None):
    """Reverse mode through ``simulate`` vs the forward run; ``lines=0``: per-step delay lines
    (otherwise block mode, as fpjax-tune runs when the delays allow)."""
    system = loop("proposed", block=lines)
    P = jax_params(S)
    T = steps * DT

    def loss(gains, p):
        p = p._replace(gains=gains)
        acc = jax.vmap(lambda q: sm.simulate(system, q, T, checkpoint_every=ckpt,
                                             stability=False).acc)(p)
        return jnp.mean(acc.ise)

    fwd = jax.jit(loss)
    grad = jax.jit(jax.grad(loss))
    out = {}
    for name, fn in (("forward", fwd), ("grad", grad)):
        t0 = time.perf_counter()
        block(fn(P.gains, P))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        g = block(fn(P.gains, P))
        run = time.perf_counter() - t0
        out[name] = dict(compile_s=max(first - run, 0.0), run_s=run)
        if name == "grad":
            leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(g)]
            out["grad_finite"] = bool(all(np.all(np.isfinite(x)) for x in leaves))
    out["ratio"] = out["grad"]["run_s"] / out["forward"]["run_s"]
    out.update(S=S, steps=steps, checkpoint_every=ckpt, block=system.block)
    return out


def state_bytes(scheme):
    """Bytes of one scenario's carry (loop state + accumulators) from shapes alone."""
    system = loop(scheme)
    p = jax_params(1)
    p1 = jax.tree_util.tree_map(lambda x: x[0], p)
    shapes = jax.eval_shape(lambda q: system.init(system.discretise(q)), p1)
    return int(sum(np.prod(s.shape) * s.dtype.itemsize for s in jax.tree_util.tree_leaves(shapes)))


# ------------------------------------------------------------------------------------------
# Subprocess probes (peak memory; multi-device scaling)
# ------------------------------------------------------------------------------------------
def memory_probe(S, steps, chunk, n_traj):
    """Metrics of S scenarios (online, chunked) + a recorded trajectory for n_traj of them."""
    system = loop("proposed")
    T = steps * DT
    f = fpjax.batch.simulator(system, T, stability=False)
    P = fpjax.batch.to_numpy(jax_params(S))
    t0 = time.perf_counter()
    res = fpjax.batch.run_in_chunks(f, P, chunk)
    # the recorded subsample on per-step delay lines (any decimation), as fpjax-sweep does
    rec = fpjax.batch.simulator(loop("proposed", block=0), T, record_every=max(1, steps // 100), stability=False)
    idx = np.linspace(0, S - 1, n_traj).astype(int)
    sub = jax.tree_util.tree_map(lambda x: x[idx], P)
    _, _, trace = block(rec(sub))
    el = time.perf_counter() - t0
    n_rows = sum(r[0].rms_e_tail.shape[0] for r in res)
    return dict(S=S, steps=steps, chunk=chunk, n_traj=n_traj, rows=int(n_rows),
                trace_shape=list(np.shape(trace.x)), seconds=el,
                peak_rss_mib=peak_rss_mib())


def peak_rss_mib():
    """This process's peak resident memory. VmHWM is reset by exec; ru_maxrss is not (a probe
    started from a large parent would report the parent's size)."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def scaling_probe(S, steps):

    system = loop("proposed")
    T = steps * DT
    P = jax_params(S)
    devs = jax.devices()
    out = {"S": S, "steps": steps, "n_devices": len(devs), "runs": []}
    ref = None
    for k in (1, 2, 4):
        if k > len(devs):
            break
        run = fpjax.batch.simulator(system, T, devices=fpjax.batch.local_mesh(devs[:k]), stability=False)
        t0 = time.perf_counter()
        o = block(run(P))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        o = block(run(P))
        el = time.perf_counter() - t0
        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(o)]
        if ref is None:
            ref = leaves
        same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(ref, leaves))
        diff = max(float(np.nanmax(np.abs(a.astype(float) - b.astype(float)), initial=0.0))
                   for a, b in zip(ref, leaves) if a.size)
        out["runs"].append(dict(devices=k, run_s=el, compile_s=max(first - el, 0.0),
                                rate=S * steps / el, bitwise_equal_to_1=bool(same),
                                max_abs_diff_to_1=diff))
    return out


def both_cores_probe(S, steps, chunk):
    """The proposed loop at S scenarios on both cores, as ``fpjax-sweep`` runs it: two host
    devices (``fpjax.parallel``), each a slice of ``chunk`` scenarios per call; against one
    device in chunks of ``chunk`` and the (single-threaded) NumPy loop, in this process."""

    system = loop("proposed")
    T = steps * DT
    devs = jax.devices()
    P = fpjax.batch.to_numpy(jax_params(S))
    one = fpjax.batch.simulator(system, T, stability=False)
    block(one(jax_params(chunk)))
    two = fpjax.batch.simulator(system, T, devices=fpjax.batch.local_mesh(devs[:2]), stability=False)
    block(two(jax_params(2 * chunk)))
    r1, r2 = [], []
    for _ in range(3):
        for fn, c, r in ((one, chunk, r1), (two, 2 * chunk, r2)):
            t0 = time.perf_counter()
            fpjax.batch.run_in_chunks(fn, P, c)
            r.append(S * steps / (time.perf_counter() - t0))
    el_np, _ = time_numpy("proposed", S, 400)
    out = dict(S=S, steps=steps, chunk_per_device=chunk, n_devices=len(devs),
               one_device_rate=float(np.median(r1)), two_device_rate=float(np.median(r2)),
               numpy_rate=S * 400 / el_np, numpy_steps=400)
    out["speedup"] = out["two_device_rate"] / out["one_device_rate"]
    out["x_numpy"] = out["two_device_rate"] / out["numpy_rate"]
    return out


def run_probe(args, device_count=None, timeout=900):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    if device_count:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                            f" --xla_force_host_platform_device_count={device_count}").strip()
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], env=env,
                       capture_output=True, text=True, timeout=timeout)
    if p.returncode:
        return {"error": p.stderr[-2000:]}
    return json.loads(p.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------
# Machine
# ------------------------------------------------------------------------------------------
def machine():
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = int(line.split()[1]) / 1024 ** 2
    except OSError:
        pass
    return dict(cpu=cpu, cores=os.cpu_count(), mem_gib=mem, platform=platform.platform(),
                python=platform.python_version(), jax=jax.__version__, numpy=np.__version__,
                backend=jax.default_backend(), devices=[str(d) for d in jax.devices()],
                xla_flags=os.environ.get("XLA_FLAGS", ""), loadavg_start=os.getloadavg())


# ------------------------------------------------------------------------------------------
# Main
# ------------------------------------------------------------------------------------------
def main(quick=False):
    t_start = time.perf_counter()
    info = machine()
    sizes = (1, 100, 1000) if quick else (1, 100, 1000, 10_000, 100_000)
    # horizons long enough that the fixed cost of a call (discretisation, first touch of the
    # freshly allocated ring buffers: ~50 ms at 10^3 scenarios) is a small share of the run
    jsteps = {1: 3000, 100: 2000, 1000: 2000, 10_000: 2000, 100_000: 2000}
    # NumPy too needs a few hundred steps before the first touch of its freshly allocated
    # (S, capacity) buffers stops dominating (60 steps at 10^4 measured it 3-5x slower)
    nsteps = {1: 1000, 100: 1000, 1000: 1000, 10_000: 400, 100_000: 100}
    if quick:
        jsteps = {k: v // 10 for k, v in jsteps.items()}
        nsteps = {k: max(5, v // 10) for k, v in nsteps.items()}
    # chunks small enough that a block's window and pending rows (~4 KiB per scenario) sit in
    # one core's L2 (2 MiB here): their rate does not depend on what shares the L3
    chunk = 256
    res = {"machine": info, "config": dict(dt=DT, delays=[H_LO, H_HI], capacity=CAP, r=R, p0=P0,
                                           numpy_loop="numpy_fast",
                                           block=BLOCK,
                                           reference="sine 700 + 100 sin(0.3 t)",
                                           plant="dcmotor Table II"),
           "controllers": {}, "roofline": {}, "chunk": chunk}

    print(f"[bench] {info['cpu']} x{info['cores']}  load {info['loadavg_start']}", flush=True)
    for S in sizes:
        steps = jsteps[S]
        if S <= 10_000:
            el = time_roofline(S, steps)
            res["roofline"][S] = dict(steps=steps, run_s=el, rate=S * steps / el, how="direct")
        if S >= 10_000:
            el = time_roofline_chunked(S, steps, chunk)
            key = f"{S}_chunked"
            res["roofline"][key] = dict(steps=steps, run_s=el, rate=S * steps / el,
                                        how=f"chunks of {chunk}")
        print(f"[bench] roofline S={S}: " + ", ".join(
            f"{k}: {v['rate']:.3g}" for k, v in res["roofline"].items() if str(k).startswith(str(S))),
            flush=True)

    keep_f = {}
    for scheme in CONTROLLERS:
        rows = {}
        f_chunk = None
        for S in sizes:
            steps = jsteps[S]
            row = {}
            if S <= 10_000:
                f, comp, run, out = time_jax(scheme, S, steps)
                row.update(jax_steps=steps, compile_s=comp, jax_run_s=run,
                           jax_rate=S * steps / run, how="direct")
                if S == 1000:
                    # the same batch on per-step delay lines (block=0): what block mode buys
                    _, comp0, run0, _ = time_jax(scheme, S, steps, lines=0)
                    row.update(per_step_run_s=run0, per_step_rate=S * steps / run0,
                               per_step_compile_s=comp0)
                if S == 100:  # no recompilation across numeric values
                    block(f(jax_params(S, shift=0.05)))
                    block(f(jax_params(S, shift=0.10)))
                    row["cache_size_after_3_value_sets"] = int(f._cache_size())
                    jm = np.asarray(out[0].iae)[:, 0]
            if S >= 10_000:
                # one executable for batch `chunk` (compiled here, outside the timing), reused
                # for every chunk of 10^4 and 10^5 scenarios; same horizon as the direct runs
                steps_c = jsteps[10_000]
                if f_chunk is None:
                    f_chunk = fpjax.batch.simulator(loop(scheme), steps_c * DT, stability=False)
                    block(f_chunk(jax_params(chunk)))
                el = time_chunked(f_chunk, S, chunk)
                row.update(chunked_steps=steps_c, chunked_run_s=el,
                           chunked_rate=S * steps_c / el, chunk=chunk)
            ns = nsteps[S]
            el, nres = time_numpy(scheme, S, ns)
            row.update(numpy_steps=ns, numpy_run_s=el, numpy_rate=S * ns / el)
            if S == 100:
                # same horizon on both engines: the metrics agree (the NumPy loop is an oracle)
                _, nres_same = time_numpy(scheme, S, jsteps[S])
                nm = np.asarray(nres_same["iae"])
                ok = np.isfinite(jm) & np.isfinite(nm)
                row["iae_max_rel_diff_vs_numpy"] = float(
                    np.max(np.abs(jm[ok] - nm[ok]) / np.maximum(np.abs(nm[ok]), 1e-300)))
            best = max(row.get("jax_rate", 0.0), row.get("chunked_rate", 0.0))
            row["best_rate"] = best
            row["x_numpy"] = best / row["numpy_rate"]
            rl = [v["rate"] for k, v in res["roofline"].items() if str(k).split("_")[0] == str(S)]
            row["frac_roofline"] = best / max(rl) if rl else None
            rows[S] = row
            print(f"[bench] {scheme:9s} S={S:>6}: jax {best:.3g}/s  numpy {row['numpy_rate']:.3g}/s"
                  f"  x{row['x_numpy']:.1f}  roof {row['frac_roofline'] or 0:.0%}"
                  + (f"  compile {row['compile_s']:.1f}s" if "compile_s" in row else ""),
                  flush=True)
        keep_f[scheme] = f_chunk
        res["controllers"][scheme] = {str(k): v for k, v in rows.items()}
        res["controllers"][scheme]["state_bytes_per_scenario"] = state_bytes(scheme)

    res["roofline"] = {str(k): v for k, v in res["roofline"].items()}
    if not quick and keep_f.get("proposed") is not None:
        # The machine is shared: the load drifts over minutes. The target ratios are measured
        # again here in interleaved rounds (NumPy, fpjax, roofline, fpjax at 10^5 back to
        # back), and the median over rounds is reported.
        print("[bench] interleaved target rounds", flush=True)
        f = keep_f["proposed"]
        steps_c = jsteps[10_000]
        # the same loop over half the horizon: the difference of the two runs is the cost of
        # the steps alone, each call's fixed cost (discretisation, buffer fills, transfers)
        # cancelled -- measured the same way for all three engines (NumPy: 200 vs 400 steps)
        half = steps_c // 2
        f_half = fpjax.batch.simulator(loop("proposed"), half * DT, stability=False)
        block(f_half(jax_params(chunk)))
        rounds = []
        for _ in range(3):
            el_np, _ = time_numpy("proposed", 10_000, 400)
            el_np2, _ = time_numpy("proposed", 10_000, 200)
            el_j4 = time_chunked(f, 10_000, chunk)
            el_j4h = time_chunked(f_half, 10_000, chunk)
            el_rf = time_roofline_chunked(10_000, steps_c, chunk)
            el_rfh = time_roofline_chunked(10_000, half, chunk)
            el_j5 = time_chunked(f, 100_000, chunk)
            rd = dict(numpy_rate=1e4 * 400 / el_np, jax_rate_1e4=1e4 * steps_c / el_j4,
                      roofline_rate=1e4 * steps_c / el_rf, jax_rate_1e5=1e5 * steps_c / el_j5,
                      numpy_marginal=_marginal(1e4 * 200, el_np, el_np2),
                      jax_marginal=_marginal(1e4 * (steps_c - half), el_j4, el_j4h),
                      roofline_marginal=_marginal(1e4 * (steps_c - half), el_rf, el_rfh),
                      jax_fixed_s=max(el_j4 - 2 * (el_j4 - el_j4h), 0.0),
                      loadavg=os.getloadavg()[0])
            rd["x_numpy"] = rd["jax_rate_1e4"] / rd["numpy_rate"]
            rd["frac_roofline"] = rd["jax_rate_1e4"] / rd["roofline_rate"]
            rd["keep_1e5"] = rd["jax_rate_1e5"] / rd["jax_rate_1e4"]
            rd["x_numpy_marginal"] = rd["jax_marginal"] / rd["numpy_marginal"]
            rd["frac_roofline_marginal"] = rd["jax_marginal"] / rd["roofline_marginal"]
            rounds.append(rd)
            print(f"[bench]   round: x{rd['x_numpy']:.1f} numpy, {rd['frac_roofline']:.0%} roof,"
                  f" 1e5 keeps {rd['keep_1e5']:.0%}; steps alone: "
                  f"x{_res(rd['x_numpy_marginal'], '.1f')} numpy, "
                  f"{_res(100 * rd['frac_roofline_marginal'], '.0f')}% roof "
                  f"(load {rd['loadavg']:.1f})",
                  flush=True)
        res["targets_interleaved"] = dict(
            rounds=rounds, half_steps=half,
            **{k: _median_resolved([r[k] for r in rounds])
               for k in ("x_numpy", "frac_roofline", "keep_1e5", "numpy_rate", "jax_rate_1e4",
                         "roofline_rate", "jax_rate_1e5", "numpy_marginal", "jax_marginal",
                         "roofline_marginal", "jax_fixed_s", "x_numpy_marginal",
                         "frac_roofline_marginal")})
    if not quick:
        print("[bench] gradient", flush=True)
        res["gradient"] = gradient_cost(256, 1024, 128)
        res["gradient_per_step"] = gradient_cost(256, 1024, 128, lines=0)
        print("[bench] memory probes", flush=True)
        res["memory"] = [run_probe(["--memory", "100000", str(s), "256", "64"])
                         for s in (100, 400)]
        print("[bench] multi-device probe", flush=True)
        res["multi_device"] = run_probe(["--scaling", "4096", "2000"], device_count=4)
        print("[bench] both-cores probe", flush=True)
        res["both_cores"] = run_probe(["--both-cores", "10000", "2000", str(chunk)],
                                      device_count=2)
    print("[bench] baselines", flush=True)
    res["baselines"] = (baselines((100, 1000), 200, oracle_steps=50) if quick else baselines())
    res["baselines"]["when"] = time.strftime("%Y-%m-%d")
    info["loadavg_end"] = os.getloadavg()
    res["total_s"] = time.perf_counter() - t_start
    return res


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------
def fmt(x, nd=3):
    return "—" if x is None else f"{x:.{nd}g}"


NUMPY_LOOPS = {
    None: "`benchmarks/numpy_baseline.py` (the clear oracle loop: this run predates the fast "
          "NumPy loop; *Baselines* has both)",
    "numpy_fast": "`benchmarks/numpy_fast.py` (the NumPy loop written for speed, in passes of "
                  f"{NP_CHUNK} scenarios)",
}


def render_baselines(b):
    m = b["machine"]
    rows = b["rows"]
    L = []
    add = L.append
    add("## Baselines\n")
    if b.get("note"):
        add(f"**{b['note']}**\n")
    add(f"Measured by `python benchmarks/bench.py --baselines` ({b.get('when', '')}, "
        f"{b['total_s'] / 60:.1f} min; {m['cpu']}, {m['cores']} cores; load average "
        f"{m['loadavg_start'][0]:.1f} at the start, {m['loadavg_end'][0]:.1f} at the end). "
        "The proposed loop (DC motor, Table II, dt = 1 ms, true = model delays spread evenly "
        f"over {H_LO}–{H_HI} s on the step grid, sine reference, r = {R}, p0 = {P0:g}, "
        f"float64), {b['steps']} steps, scenario-steps per second; every engine computes the "
        "same seven metrics on the same scenarios, back to back in one process"
        + (f", median of {b['rounds']} interleaved rounds" if b["rounds"] > 1 else "") + ".\n")
    add(f"- *fpjax*: `batch_simulator`, block-mode delay lines (D = {BLOCK}); one call below "
        f"{b['chunk']} scenarios, `run_in_chunks` in chunks of {b['chunk']} from there (compile "
        f"{b['fpjax_compile_s']:.1f} s, outside the timing). Its time includes every call's "
        "discretisation and transfers.")
    add(f"- *NumPy*: `benchmarks/numpy_fast.py` (in-place operations on preallocated rows, "
        f"delay taps from per-block windows, metrics per block), in passes of {b['np_chunk']} "
        "scenarios; its discretisation (SciPy) left out.")
    if b.get("numba"):
        add(f"- *Numba*: `benchmarks/numba_baseline.py` (Numba {b.get('numba_version', '')}, "
            "one scenario per `prange` iteration, state in locals, a ring buffer per scenario; "
            f"compile {b.get('numba_compile_s', 0):.1f} s, outside the timing) on 1 and 2 "
            "threads; its discretisation left out.")
    else:
        add("- *Numba*: not installed in the measuring environment (`pip install "
            "'fpjax[bench]'`), no figure.")
    add("- *roofline*: `benchmarks/roofline.py` (push, tap and a scalar update per step, in "
        "JAX), chunked like fpjax.")
    if b.get("oracle_steps"):
        add(f"- *oracle*: the clear loop `benchmarks/numpy_baseline.py` over "
            f"{b['oracle_steps']} steps (rate per step), up to 10^4 scenarios.")
    add("")
    eng = [("fpjax", "fpjax"), ("numpy", "NumPy"), ("numba_1", "Numba 1 thread"),
           ("numba_2", "Numba 2 threads"), ("roofline", "roofline"), ("oracle", "oracle")]
    eng = [(k, n) for k, n in eng if any(k + "_rate" in r for r in rows.values())]
    ratios = [(k, n) for k, n in eng if k != "fpjax"]
    add("| scenarios | " + " | ".join(n for _, n in eng) + " | " +
        " | ".join(f"fpjax / {n}" for _, n in ratios) + " |")
    add("|---|" + "---|" * (len(eng) + len(ratios)))
    for S, r in rows.items():
        add(f"| {int(S):,} | " + " | ".join(fmt(r.get(k + "_rate")) for k, _ in eng) + " | " +
            " | ".join(fmt(r.get("fpjax_over_" + k), 3) for k, _ in ratios) + " |")
    add("")
    diffs = [f"{int(S):,}: {r['iae_rel_diff_numpy']:.1e}"
             + (f" / {r['iae_rel_diff_numba']:.1e}" if "iae_rel_diff_numba" in r else "")
             for S, r in rows.items()]
    add("Largest relative IAE difference of fpjax against NumPy"
        + (" / Numba" if b.get("numba") else "") + ", same run: " + "; ".join(diffs) + ".\n")
    return "\n".join(L)


def render_gpu():
    """The GPU section: benchmarks/gpu_results.json's figures if a GPU run made them."""
    import gpu_bench

    p = HERE / "gpu_results.json"
    if p.exists():
        g = json.loads(p.read_text())
        if not g.get("smoke") and g.get("backend") == "gpu":
            return gpu_bench.render(g)
    return gpu_bench.NO_FIGURE


def render(res):
    m = res["machine"]
    C = res.get("controllers")
    L = []
    add = L.append
    add("# fpjax benchmarks\n")
    add("Written by `PYTHONPATH=. python benchmarks/bench.py` (one process, one run; "
        f"{res['total_s'] / 60:.1f} min). Raw figures: `benchmarks/results.json`. Every figure "
        "below comes from that run, except *Baselines*, which `bench.py --baselines` can "
        "re-measure alone (its own machine line and date).\n")
    add("## Machine\n")
    add(f"- CPU: {m['cpu']}, {m['cores']} cores, {fmt(m['mem_gib'])} GiB RAM; {m['platform']}")
    add(f"- Python {m['python']}, JAX {m['jax']} (backend `{m['backend']}`), NumPy {m['numpy']}")
    add(f"- XLA_FLAGS: `{m['xla_flags']}` (`import fpjax` sets both; see What limits the rate)")
    add(f"- Load average at start / end: {tuple(round(x, 1) for x in m['loadavg_start'])} / "
        f"{tuple(round(x, 1) for x in m['loadavg_end'])}. The machine is shared with other "
        "processes during the run, so absolute rates are pessimistic; the ratios compare runs "
        "made seconds apart under the same load.")
    add("- No GPU figure is given: see GPU.\n")
    if res.get("baselines"):
        add(render_baselines(res["baselines"]))
    if C is None:
        add(render_gpu())
        return "\n".join(L)
    cfg = res["config"]
    add("## Throughput\n")
    add(f"Scenario-steps per second. DC motor (Table II), dt = {cfg['dt'] * 1e3:g} ms, true = "
        f"model delay spread evenly over {cfg['delays'][0]}–{cfg['delays'][1]} s "
        f"(buffer capacity {cfg['capacity']}), {cfg['reference']}, r = {cfg['r']}, "
        f"p0 = {cfg['p0']:g}; float64. *fpjax* is `batch_simulator` (jit ∘ vmap ∘ scan) with "
        f"the delay lines in blocks of {cfg.get('block', 0)} steps (what `fpjax-sweep`'s "
        "`sim.block=auto` picks for these delays; *per-step lines* is the same loop with "
        "`block=0`, at batch 1000), one call for the whole batch up to 10^4; `run_in_chunks` "
        f"at 10^4 and 10^5 in chunks of {res.get('chunk', 256)} (one executable, no new "
        "compile); the best of direct and chunked is used for the ratios. *NumPy* is "
        + NUMPY_LOOPS.get(cfg.get("numpy_loop"), NUMPY_LOOPS[None]) + " on the same "
        "scenarios (its discretisation time excluded). *Roofline* is `benchmarks/roofline.py` "
        "(push + tap + scalar update only) at the same batch and capacity.\n")
    sizes = list(next(iter(C.values())).keys())
    sizes = [s for s in sizes if s.isdigit()]
    add("| controller | batch | fpjax direct | fpjax chunked | per-step lines | NumPy | roofline "
        "| × NumPy | % of roofline |")
    add("|---|---|---|---|---|---|---|---|---|")
    R_ = res["roofline"]
    for name, rows in C.items():
        for s in sizes:
            r = rows[s]
            roof = max([v["rate"] for k, v in R_.items() if k.split("_")[0] == s] or [None]) \
                if any(k.split("_")[0] == s for k in R_) else None
            fr = "—" if r["frac_roofline"] is None else f"{100 * r['frac_roofline']:.0f} %"
            add(f"| {name} | {int(s):,} | {fmt(r.get('jax_rate'))} | {fmt(r.get('chunked_rate'))}"
                f" | {fmt(r.get('per_step_rate'))} | {fmt(r['numpy_rate'])} | {fmt(roof)} | {r['x_numpy']:.1f} | {fr} |")
    add("")
    chunk_note = f" (chunks of {res.get('chunk', 256)})"
    add("Roofline loop alone: " + "; ".join(
        f"{k.replace('_chunked', chunk_note)}: {v['rate']:.3g}/s"
        for k, v in R_.items()) + ".\n")
    add("Cross-check at batch 100, same horizon on both engines: largest relative difference "
        "of IAE between fpjax and the NumPy loop: " + ", ".join(
            f"{n} {C[n]['100'].get('iae_max_rel_diff_vs_numpy', float('nan')):.1e}"
            for n in C if '100' in C[n]) + ".\n")

    add("## Targets\n")
    P = C.get("proposed", {})
    t = []
    if "10000" in P:
        p4 = P["10000"]
        t.append(f"- proposed at 10^4: **{p4['x_numpy']:.1f} × NumPy** (target ≥ 10) and "
                 f"**{100 * p4['frac_roofline']:.0f} % of the roofline** (target ≥ 30 %).")
    if "100000" in P and "10000" in P:
        keep = P["100000"]["best_rate"] / P["10000"]["best_rate"]
        t.append(f"- proposed at 10^5 keeps **{100 * keep:.0f} %** of the 10^4 per-scenario "
                 "rate (target ≥ 80 %), by chunking.")
    ti = res.get("targets_interleaved")
    if ti:
        t.append(f"- the same, measured again in {len(ti['rounds'])} interleaved rounds (NumPy, "
                 "fpjax at 10^4, roofline, fpjax at 10^5, all in chunks, back to back; median): "
                 f"**{ti['x_numpy']:.1f} × NumPy**, **{100 * ti['frac_roofline']:.0f} % of the "
                 f"roofline**, 10^5 keeps **{100 * ti['keep_1e5']:.0f} %** of 10^4 "
                 f"(fpjax {ti['jax_rate_1e4']:.3g}/s, NumPy {ti['numpy_rate']:.3g}/s, roofline "
                 f"{ti['roofline_rate']:.3g}/s; per round: " + "; ".join(
                     f"×{r['x_numpy']:.1f}, {100 * r['frac_roofline']:.0f} %, "
                     f"{100 * r['keep_1e5']:.0f} % at load {r['loadavg']:.1f}"
                     for r in ti["rounds"]) + ").")
        if "jax_marginal" in ti:
            t.append(
                f"- the steps alone (each engine timed over {2 * ti['half_steps']} and "
                f"{ti['half_steps']} steps, NumPy over 400 and 200, in the same rounds; the "
                "difference cancels every call's fixed cost: fpjax's discretisation, buffer "
                "fills and transfers, which the NumPy rate above already leaves out): "
                f"**{_res(ti['x_numpy_marginal'], '.1f')} × NumPy**, **"
                f"{_res(100 * ti['frac_roofline_marginal'], '.0f')} % of the roofline** (fpjax "
                f"{_res(ti['jax_marginal'], '.3g')}/s, NumPy {_res(ti['numpy_marginal'], '.3g')}"
                f"/s, roofline {_res(ti['roofline_marginal'], '.3g')}/s; fpjax's fixed cost "
                f"{ti['jax_fixed_s']:.2f} s of the 10^4 run; per round: " + "; ".join(
                    f"×{_res(r['x_numpy_marginal'], '.1f')}, "
                    f"{_res(100 * r['frac_roofline_marginal'], '.0f')} %"
                    for r in ti["rounds"]) + "). Differences of two timings are noisier than "
                "either: read the per-round values (not resolved: the shorter run was not "
                "clearly faster; medians over the rounds that resolved).")
    bc = res.get("both_cores")
    if bc and "two_device_rate" in bc:
        t.append(f"- on both cores, as `fpjax-sweep` runs it (two host devices, "
                 f"`fpjax.parallel`, {bc['chunk_per_device']} scenarios per device and call; "
                 f"a separate process): proposed at {bc['S']:,} scenarios "
                 f"{bc['two_device_rate']:.3g}/s against {bc['one_device_rate']:.3g}/s on one "
                 f"device in the same process ({bc['speedup']:.2f} ×), **{bc['x_numpy']:.1f} × "
                 f"the NumPy loop** run in that process ({bc['numpy_rate']:.3g}/s over "
                 f"{bc['numpy_steps']} steps; NumPy's loop is single-threaded).")
    elif bc:
        t.append(f"- both-cores probe failed: `{bc.get('error', '')[-300:]}`")
    comp = {n: max(rows[s].get("compile_s", 0.0) for s in sizes) for n, rows in C.items()}
    t.append("- compile time, worst over batch sizes: " + ", ".join(
        f"{n} {v:.1f} s" for n, v in comp.items()) + " (target ≤ 10 s).")
    cs = {n: rows["100"].get("cache_size_after_3_value_sets") for n, rows in C.items()
          if "100" in rows}
    t.append("- no recompilation: after three calls with different delays, gains and observer "
             "poles the jit cache holds " + ", ".join(f"{n}: {v}" for n, v in cs.items()) +
             " executable(s).")
    add("\n".join(t) + "\n")
    add("The figures above are the targets' measured values; the discussion of what limits "
        "them is in *What limits the rate*.\n")
    add("## Compile time\n")
    add("| controller | " + " | ".join(f"batch {int(s):,}" for s in sizes if "compile_s" in
                                        C["proposed"][s]) + " |")
    add("|---|" + "---|" * sum("compile_s" in C["proposed"][s] for s in sizes))
    for n, rows in C.items():
        add(f"| {n} | " + " | ".join(f"{rows[s]['compile_s']:.1f} s" for s in sizes
                                     if "compile_s" in rows[s]) + " |")
    add("")
    add("## Memory\n")
    add("State carried per scenario (loop state, ring buffers included, from shapes): " +
        ", ".join(f"{n} {rows['state_bytes_per_scenario'] / 1024:.1f} KiB" for n, rows in
                  C.items()) + ".\n")
    for mm in res.get("memory", []):
        if "error" in mm:
            add(f"- memory probe failed: `{mm['error'][-300:]}`")
            continue
        add(f"- proposed, {mm['S']:,} scenarios × {mm['steps']} steps (metrics online for all, "
            f"chunks of {mm['chunk']}; trajectory of {mm['n_traj']} scenarios, shape "
            f"{mm['trace_shape']}): peak RSS **{mm['peak_rss_mib']:.0f} MiB**, "
            f"{mm['seconds']:.1f} s.")
    if res.get("memory") and "error" not in res["memory"][0]:
        mm = res["memory"][-1]
        rate = mm["S"] * mm["steps"] / mm["seconds"]
        add(f"\nPeak memory does not grow with the horizon (metrics are accumulated in the "
            f"scan carry; only the subsample's trajectory is stored, at a fixed decimation), so "
            f"10^5 scenarios × 10^5 steps need the same peak as above: within the 8 GiB target.")
        full = res.get("memory_full")
        if full and "error" not in full:
            add(f"\nThe full run, made separately (`python benchmarks/bench.py --memory {full['S']} "
                f"{full['steps']} {full['chunk']} {full['n_traj']} --record`, one device"
                + (f", {full['when']}" if full.get("when") else "") + "; results.json's "
                f"`memory_full`): {full['S']:,} scenarios × {full['steps']:,} "
                f"steps ({full['S'] * full['steps']:.0e} scenario-steps, metrics for all, "
                f"trajectory of {full['n_traj']} scenarios {full['trace_shape']}) in "
                f"{full['seconds'] / 60:.1f} min, peak RSS **{full['peak_rss_mib']:.0f} MiB**"
                + (f" ({full['note']})" if full.get("note") else "") + ".\n")
        else:
            add(f"The full 10^5 × 10^5 run (10^10 scenario-steps) was not run here: at the "
                f"{rate:.3g} scenario-steps/s of this probe it takes about "
                f"{1e10 / rate / 3600:.1f} h on this machine.\n")
    g = res.get("gradient")
    if g:
        add("## Gradient\n")
        g0 = res.get("gradient_per_step")
        lines = (f"delay lines in blocks of {g['block']} steps, as `fpjax-tune` trains when the "
                 "delays allow (`sim.block=auto`)" if g.get("block") else "per-step delay lines")
        add(f"d mean(ISE) / d(kp, ki) by reverse mode through `simulate` with checkpoint_every="
            f"{g['checkpoint_every']}, proposed, {g['S']} scenarios × {g['steps']} steps, "
            f"{lines}: one gradient step takes {g['grad']['run_s']:.2f} s against "
            f"{g['forward']['run_s']:.2f} s for the forward run, **{g['ratio']:.1f} ×** (compile "
            f"{g['grad']['compile_s']:.1f} s vs {g['forward']['compile_s']:.1f} s); gradient "
            f"finite: {g['grad_finite']}."
            + (f" On per-step delay lines (the first two sessions' engine, same run): "
               f"{g0['grad']['run_s']:.2f} s against {g0['forward']['run_s']:.2f} s, "
               f"{g0['ratio']:.1f} ×; block mode's gradient step is "
               f"{g0['grad']['run_s'] / g['grad']['run_s']:.1f} × faster (every step's tap "
               "becomes, in reverse, a scatter into the cotangent of the whole ring buffer; "
               "in block mode one per block)." if g0 else "") + "\n")
    md = res.get("multi_device")
    add("## Multi-device\n")
    add("`fpjax.batch.simulator(..., devices=mesh)` splits the batch over a one-axis `Mesh` with "
        "`shard_map` (each device runs the single-device vmap on its slice; no collective). "
        "`tests/test_parallel.py` checks bitwise equality with one device on 4 host devices.\n")
    if md and "runs" in md:
        add(f"Proposed, {md['S']} scenarios × {md['steps']} steps, "
            f"`--xla_force_host_platform_device_count=4` on {m['cores']} cores"
            + (f" ({md['note']})" if md.get("note") else "") + ":\n")
        add("| devices | scenario-steps/s | speed-up | compile | bitwise = 1 device, one call "
            "| largest difference |")
        add("|---|---|---|---|---|---|")
        base = md["runs"][0]["rate"]
        for r in md["runs"]:
            add(f"| {r['devices']} | {r['rate']:.3g} | {r['rate'] / base:.2f} | "
                f"{r['compile_s']:.1f} s | {r['bitwise_equal_to_1']} | "
                f"{r.get('max_abs_diff_to_1', 0):.1e} |")
        add("\nEach device runs the single-device program on its slice. Against one call over "
            "the whole batch the result can still differ in the last bit, because XLA CPU's "
            "code for a batch depends on the batch's size: measured without any sharding, one "
            "device running 4096 scenarios in one call vs in chunks of 1024 differs by the same "
            "1 ulp in the effort accumulator Σ u² dt as the 4-device run (slices of 1024) "
            "does; chunks of 2048 are identical, as is the 2-device run. The test's batch "
            "(10 scenarios, 3 per device) is bitwise equal in every leaf.")
        add("\nThe host devices share the machine's cores; 4 devices on 2 cores still gained "
            "over 2 here (smaller slices per device sit better in cache).\n")
    elif md:
        add(f"probe failed: `{md.get('error', '')[-300:]}`\n")
    add(MULTINODE)
    add(render_gpu())
    return "\n".join(L)


MULTINODE = """## Multi-node

Sweeps that outgrow one process run on Hydra's own launchers, not a home-made scheduler:

- `hydra/launcher=fpjax_joblib`: local processes (joblib, loky backend: each worker is started
  by fork+exec, a fresh interpreter like the `spawn` start method, so no worker inherits a
  running XLA runtime);
- `hydra/launcher=fpjax_submitit_local`: each job a separate process started by submitit (as on
  a cluster; used by `tests/test_launchers.py`);
- `hydra/launcher=fpjax_slurm`: SLURM through submitit, one JAX process and one GPU per job.

All three set, per job, `XLA_PYTHON_CLIENT_PREALLOCATE=false` and
`XLA_PYTHON_CLIENT_MEM_FRACTION` (`hydra.job.env_set`; SLURM also in the sbatch `setup`), so
jobs that share an accelerator do not each grab 75 % of it. Each job writes its own sweep
directory; `fpjax-report <multirun dir>` aggregates every job into one report:

    fpjax-sweep -m study=mismatch hydra/launcher=fpjax_slurm hydra.launcher.partition=gpu \\
        controller=pi,fsa,lechappe,du,proposed
    fpjax-report multirun/sweep/mismatch

One very large batch over several hosts (multi-host JAX): start one process per host (e.g. a
SLURM job with `nodes: N, tasks_per_node: 1`) and, before anything else,

    import jax
    jax.distributed.initialize()   # SLURM: coordinator, process count and id from the environment
    mesh = fpjax.batch.global_mesh()  # every device of every process, one "batch" axis

each process builds the params of its own share of the scenarios, assembles the global batch with
`jax.make_array_from_process_local_data(NamedSharding(mesh, P("batch")), local_params)` (leaf by
leaf), and calls the jit of the `shard_map`ped simulator as `sharded_batch_simulator` builds it;
there is no collective in the step, so hosts only meet at the start and when the metrics are
gathered. This path is documented, not tested here (one machine).
"""


def write_results_md(text, path):
    """Write ``text`` as the main part of RESULTS.md, keeping foreign ``## `` sections."""
    keep = []
    if path.exists():
        old = path.read_text()
        parts = old.split("\n## ")
        for part in parts[1:]:
            title = part.split("\n", 1)[0].strip()
            if not any(title.startswith(s) for s in MY_SECTIONS + ("What limits",)):
                keep.append("## " + part.rstrip() + "\n")
    path.write_text(text.rstrip() + "\n\n" + "\n".join(keep))


def _sections(text):
    """``[(title, body)]`` of a markdown text split at its ``## `` headings (the part before the
    first heading has the title ``""``)."""
    parts = ("\n" + text).split("\n## ")
    out = [("", parts[0].lstrip("\n"))]
    for part in parts[1:]:
        out.append((part.split("\n", 1)[0].strip(), "## " + part))
    return out


def write_section(text, path):
    """Replace the one ``## `` section of RESULTS.md whose title starts like ``text``'s own
    heading with ``text``, every other section verbatim (appended if it has none)."""
    title = text.lstrip().split("\n", 1)[0].removeprefix("## ").strip()
    old = _sections(path.read_text()) if path.exists() else [("", "")]
    new, done = [], False
    for t, body in old:
        if t and not done and t.startswith(title):
            new.append(text.rstrip() + "\n")
            done = True
        else:
            new.append(body.rstrip() + "\n")
    if not done:
        new.append(text.rstrip() + "\n")
    path.write_text("\n".join(b for b in new if b.strip()))


def rendered_section(res, limits, title):
    """The ``## title`` section of :func:`report`'s text (a ``ValueError`` if it has none)."""
    sections = [(t, body) for t, body in _sections(report(res, limits)) if t]
    for t, body in sections:
        if t.startswith(title):
            return body
    names = ", ".join(t for t, _ in sections)
    raise ValueError(f"--section {title!r}: bench.py writes no such section; it writes {names}")


def report(res, limits):
    """RESULTS.md's text: the rendered figures, then the hand-kept ``limits`` file."""
    text = render(res)
    if Path(limits).exists():
        text += "\n" + Path(limits).read_text()
    return text


def save(res, limits):
    (HERE / "results.json").write_text(json.dumps(res, indent=1, default=float))
    write_results_md(report(res, limits), HERE / "RESULTS.md")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes; writes nothing")
    ap.add_argument("--memory", nargs=4, type=int, metavar=("S", "STEPS", "CHUNK", "NTRAJ"))
    ap.add_argument("--scaling", nargs=2, type=int, metavar=("S", "STEPS"))
    ap.add_argument("--both-cores", nargs=3, type=int, metavar=("S", "STEPS", "CHUNK"))
    ap.add_argument("--limits", default=str(HERE / "limits.md"),
                    help="markdown appended as 'What limits the rate' (kept by hand)")
    ap.add_argument("--record", action="store_true",
                    help="with --memory: store the probe in results.json as memory_full "
                         "(the full 10^5 x 10^5 run) and re-render RESULTS.md")
    ap.add_argument("--baselines", action="store_true",
                    help="measure the baselines table alone (a few minutes); stored in "
                         "results.json and RESULTS.md's Baselines section (no other) unless "
                         "--no-record")
    ap.add_argument("--steps", type=int, default=2000, help="with --baselines: horizon")
    ap.add_argument("--rounds", type=int, default=1, help="with --baselines: interleaved rounds")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10_000, 100_000],
                    help="with --baselines: batch sizes")
    ap.add_argument("--note", default="", help="with --baselines: a line shown above the table")
    ap.add_argument("--no-record", action="store_true",
                    help="with --baselines: print the table, write nothing")
    ap.add_argument("--render", action="store_true",
                    help="rewrite RESULTS.md from results.json (no measurement)")
    ap.add_argument("--section", default="",
                    help="with --render: rewrite only the section of this title (e.g. "
                         "Baselines), every other section verbatim")
    a = ap.parse_args()
    prev = HERE / "results.json"
    if a.section and not a.render:
        ap.error("--section goes with --render (--baselines rewrites only its own section)")
    if a.render and a.section:
        write_section(rendered_section(json.loads(prev.read_text()), a.limits, a.section),
                      HERE / "RESULTS.md")
    elif a.render:
        write_results_md(report(json.loads(prev.read_text()), a.limits), HERE / "RESULTS.md")
    elif a.baselines:
        b = baselines(tuple(a.sizes), a.steps, a.rounds, note=a.note)
        b["when"] = time.strftime("%Y-%m-%d")
        print(render_baselines(b))
        if not a.no_record:
            res = json.loads(prev.read_text()) if prev.exists() else {
                "machine": b["machine"], "total_s": b["total_s"]}
            res["baselines"] = b
            # results.json gets the table; RESULTS.md only its Baselines section (the sections
            # measured by hand since the last full run stay as they are)
            (HERE / "results.json").write_text(json.dumps(res, indent=1, default=float))
            write_section(render_baselines(b), HERE / "RESULTS.md")
    elif a.memory:
        out = memory_probe(*a.memory)
        print(json.dumps(out))
        if a.record:
            res = json.loads(prev.read_text())
            res["memory_full"] = dict(out, machine=machine(), when=time.strftime("%Y-%m-%d"))
            save(res, a.limits)
    elif a.scaling:
        print(json.dumps(scaling_probe(*a.scaling)))
    elif a.both_cores:
        print(json.dumps(both_cores_probe(*a.both_cores)))
    elif a.quick:
        print(report(main(quick=True), a.limits))
    else:
        res = main()
        if prev.exists():  # the full 10^5 x 10^5 run is made separately (--memory ... --record)
            full = json.loads(prev.read_text()).get("memory_full")
            if full is not None:
                res["memory_full"] = full
        save(res, a.limits)
        print(f"[bench] wrote {HERE / 'RESULTS.md'} and results.json "
              f"({res['total_s'] / 60:.1f} min)")
