"""UAV study timings (issue 5): one Fig. 6 run per controller, and 10^3 delays as one program.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_uav.py [--batch 1000] [--T 80] [--chunk 0]

Prints a Markdown block for benchmarks/RESULTS.md ("## UAV"), with a row pair for block-mode
delay lines against per-step ones on delays that allow them.
"""
from __future__ import annotations

import os

# Same setting as benchmarks/bench.py: XLA CPU's concurrency-optimised scheduler can deadlock on
# big batched observer loops (seen here too: a 10^3-delay UAV batch sleeping in futex waits).
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from fpjax.families import uav as uav_family
from fpjax.loops import uav as uav_model  # noqa: E402
from fpjax.families.uav import make_batch as uav_make_batch  # noqa: E402
from fpjax.batch import simulator as batch_simulator, run_in_chunks  # noqa: E402
from fpjax.simulate import simulate  # noqa: E402
from fpjax.validate import block_for, capacity_for  # noqa: E402


def timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--T", type=float, default=80.0)
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--chunk", type=int, default=0, help="0: the whole batch in one call")
    a = ap.parse_args()
    dt, T = a.dt, a.T
    cap = capacity_for(2.0, dt)
    steps = int(round(T / dt))
    lines = [f"dt = {dt} s, T = {T} s ({steps} steps), h_max = 2 s, float64, "
             f"{os.cpu_count()} CPU cores, jax {jax.__version__}, XLA_FLAGS="
             f"`{os.environ.get('XLA_FLAGS', '')}`, load average at start "
             f"{os.getloadavg()[0]:.1f}", "",
             "| run | compile + first run [s] | run [s] | scenario-steps/s | RMS x / y / z [m] |",
             "|---|---|---|---|---|"]
    p = uav_family.uav_params()
    for scheme in ("proposed", "sanz2017"):
        loop = uav_model.uav_loop(scheme, dt=dt, capacity=cap)
        fn = jax.jit(lambda p, loop=loop: simulate(loop, p, T))
        res, first = timed(fn, p)
        res, run = timed(fn, p)
        rms = "/".join(f"{v:.3g}" for v in np.asarray(res.metrics.rms_e_tail))
        lines.append(f"| {scheme}, 1 scenario | {first:.2f} | {run:.3f} | {steps / run:.3g} | "
                     f"{rms} |")
    hs = np.linspace(0.0, 1.5, a.batch)
    batch = uav_make_batch({**uav_family.DEFAULTS, "plant.h": hs})
    for scheme in ("proposed", "sanz2017"):
        loop = uav_model.uav_loop(scheme, dt=dt, capacity=cap)
        fn = batch_simulator(loop, T)
        if a.chunk:
            call = lambda b, fn=fn: run_in_chunks(fn, b, a.chunk)  # noqa: E731
        else:
            call = fn
        out, first = timed(call, batch)
        out, run = timed(call, batch)
        m = out[0] if not a.chunk else None
        if m is not None:
            div = int(np.sum(np.asarray(m.diverged)))
            worst = float(np.nanmax(np.asarray(m.rms_e_tail)[:, 0]))
        else:
            div, worst = -1, float("nan")
        cache = fn._cache_size()
        lines.append(f"| {scheme}, {a.batch} delays h ∈ [0, 1.5] s (one program, cache "
                     f"{cache}) | {first:.2f} | {run:.2f} | {a.batch * steps / run:.3g} | "
                     f"max x RMS {worst:.3g}, diverged {div} |")
    # block-mode delay lines (plant and controller) where every delay allows them
    hs2 = np.linspace(0.5, 1.5, a.batch)
    D = block_for(0.5, dt)
    batch2 = uav_make_batch({**uav_family.DEFAULTS, "plant.h": hs2})
    for blk in (0, D):
        try:
            loop = uav_model.uav_loop("proposed", dt=dt, capacity=cap, block=blk)
        except TypeError:  # a version without block-mode UAV lines
            continue
        fn = batch_simulator(loop, T)
        out, first = timed(fn, batch2)
        out, run = timed(fn, batch2)
        worst = float(np.nanmax(np.asarray(out[0].rms_e_tail)[:, 0]))
        lines.append(f"| proposed, {a.batch} delays h ∈ [0.5, 1.5] s, "
                     f"{'block D = ' + str(blk) if blk else 'per-step lines'} | {first:.2f} | "
                     f"{run:.2f} | {a.batch * steps / run:.3g} | max x RMS {worst:.3g} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
