"""What moves fpjax's CPU step against the Numba loop: dtype, chunk size, block length.

    PYTHONPATH=. python benchmarks/levers.py                 # ~5 min on 2 cores
    PYTHONPATH=. python benchmarks/levers.py --steps 256 --rounds 1   # a check

The proposed loop of the benchmarks (``bench.py``: DC motor, Table II, dt = 1 ms, delays
0.2-1.5 s, sine reference, r = 1, p0 = 1) at ``--scenarios`` scenarios (default 10^4) through
``run_in_chunks``, in every configuration below, against the Numba loop on one thread on the
same scenarios; configurations interleaved over ``--rounds`` rounds (median). Each rate is
given per wall second and per CPU second of this process (``time.process_time``: on a shared
machine the second is the closer estimate of what one core does). It also states float32's
accuracy against float64 over a full 100 s horizon (64 scenarios), and the number of kernels
(fusions and other top-level instructions) in the compiled step. Writes
``benchmarks/out/levers.json``; the analysis is in ``benchmarks/limits.md``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import bench  # noqa: E402  (first: XLA and BLAS flags)
import xla_levers  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fpjax  # noqa: E402

sm = bench.sm


def params(S, dtype):
    p = bench.jax_params(S)
    return fpjax.cast(p, dtype) if dtype != jnp.float64 else p


def kernels(f, P, trip=None, args=()):
    """Instructions of the compiled step: the body of the while loop over a block's steps
    (known trip count ``trip``, the block length), counted by opcode
    (:func:`xla_levers.step_profile`)."""
    prof = xla_levers.step_profile(f.lower(P, *args).compile().as_text(), trip or bench.BLOCK)
    return {k: prof[k] for k in ("ops", "kernels")} if prof else {}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=str(HERE / "out" / "levers.json"))
    a = ap.parse_args(argv)
    S, steps = a.scenarios, a.steps
    T = steps * bench.DT
    configs = [  # (name, dtype, chunk, block)
        ("float64, chunk 256", jnp.float64, 256, None),
        ("float32, chunk 256", jnp.float32, 256, None),
        ("float64, chunk 64", jnp.float64, 64, None),
        ("float64, chunk 128", jnp.float64, 128, None),
        ("float64, chunk 1024", jnp.float64, 1024, None),
        ("float32, chunk 1024", jnp.float32, 1024, None),
        ("float64, chunk 256, D = 32", jnp.float64, 256, 32),
    ]
    info = bench.machine()
    out = dict(machine=info, S=S, steps=steps, rounds=a.rounds, configs={})
    fns = {}
    for name, dt_, chunk, blk in configs:
        f = fpjax.batch.simulator(bench.loop("proposed", blk), T, stability=False)
        P = params(chunk, dt_)
        t0 = time.perf_counter()
        jax.block_until_ready(f(P))
        comp = time.perf_counter() - t0
        fns[name] = (f, fpjax.batch.to_numpy(params(S, dt_)), chunk)
        out["configs"][name] = dict(compile_s=comp, chunk=chunk, block=blk or bench.BLOCK,
                                    dtype=str(jnp.dtype(dt_)), wall=[], cpu=[])
        if name == "float64, chunk 256":
            out["configs"][name]["kernels"] = kernels(f, P)
        print(f"[levers] compiled {name} ({comp:.1f} s)", flush=True)
    have_numba = bench.numba_available()
    fused = {}
    if have_numba:
        import fused_step
        import numba_baseline as nbl

        nbl.compile_numba()
        nb_args = nbl.prepare(T, bench.DT, **dict(bench.TABLE2, h=bench.delays(S)), r=bench.R,
                              p0=bench.P0, capacity=bench.CAP)
        out["numba"] = dict(wall=[], cpu=[])
        # the same loop as one scalar JAX step per scenario (fused_step.py), chunked
        cfg, coef, series = fused_step.fused_args(nb_args)
        for packed, chunk in ((False, 256), (False, 1024), (True, 256), (True, 1024)):
            ff = fused_step.fused_loop(**cfg, packed=packed)
            name = f"fused JAX step{', packed state' if packed else ''}, float64, chunk {chunk}"
            part = {k: v[:chunk] for k, v in coef.items()}
            t0 = time.perf_counter()
            jax.block_until_ready(ff(part, series))
            comp = time.perf_counter() - t0
            fused[name] = (ff, chunk, [{k: v[lo:lo + chunk] for k, v in coef.items()}
                                       for lo in range(0, S - chunk + 1, chunk)])
            out["configs"][name] = dict(compile_s=comp, chunk=chunk, dtype="float64", wall=[],
                                        cpu=[], S_run=len(fused[name][2]) * chunk)
            if chunk == 256:
                out["configs"][name]["kernels"] = kernels(ff, part, trip=steps,
                                                          args=(series,))
            print(f"[levers] compiled {name} ({comp:.1f} s)", flush=True)
    for rd in range(a.rounds):
        for name, (f, P, chunk) in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fpjax.batch.run_in_chunks(f, P, chunk)
            w, c = time.perf_counter() - w0, time.process_time() - c0
            out["configs"][name]["wall"].append(S * steps / w)
            out["configs"][name]["cpu"].append(S * steps / c)
        for name, (ff, chunk, parts) in fused.items():
            n_run = len(parts) * chunk
            w0, c0 = time.perf_counter(), time.process_time()
            for part in parts:
                np.asarray(ff(part, series))
            w, c = time.perf_counter() - w0, time.process_time() - c0
            out["configs"][name]["wall"].append(n_run * steps / w)
            out["configs"][name]["cpu"].append(n_run * steps / c)
        if have_numba:
            w0, c0 = time.perf_counter(), time.process_time()
            nbl.run(nb_args, 1)
            w, c = time.perf_counter() - w0, time.process_time() - c0
            out["numba"]["wall"].append(S * steps / w)
            out["numba"]["cpu"].append(S * steps / c)
        print(f"[levers] round {rd + 1}: " + ", ".join(
            f"{n}: {v['cpu'][-1]:.3g}" for n, v in out["configs"].items()) +
            (f", numba 1 thread: {out['numba']['cpu'][-1]:.3g}" if have_numba else "") +
            " (per CPU second)", flush=True)
    for v in list(out["configs"].values()) + ([out["numba"]] if have_numba else []):
        v["wall_median"] = float(np.median(v["wall"]))
        v["cpu_median"] = float(np.median(v["cpu"]))
    # float32 against float64 over the full 100 s horizon
    n, T_full = 64, 100.0
    f = fpjax.batch.simulator(bench.loop("proposed"), T_full, stability=False)
    acc = {}
    for dt_ in (jnp.float64, jnp.float32):
        m = f(params(n, dt_))[0]
        acc[str(jnp.dtype(dt_))] = {k: np.asarray(getattr(m, k), np.float64)[:, 0]
                                    for k in ("rms_e_tail", "iae", "max_abs_e_tail")}
    out["float32_accuracy"] = {"S": n, "T": T_full, **{
        k: dict(max_rel=float(np.max(np.abs(acc["float32"][k] - acc["float64"][k]) /
                                     np.abs(acc["float64"][k]))),
                median_rel=float(np.median(np.abs(acc["float32"][k] - acc["float64"][k]) /
                                           np.abs(acc["float64"][k]))))
        for k in acc["float64"]}}
    info["loadavg_end"] = bench.os.getloadavg()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps({k: (v["cpu_median"], v["wall_median"]) for k, v in out["configs"].items()},
                     indent=1))
    if have_numba:
        print("numba", out["numba"]["cpu_median"], out["numba"]["wall_median"])
    print(json.dumps(out["float32_accuracy"], indent=1))
    return out


if __name__ == "__main__":
    main()
