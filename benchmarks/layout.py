"""Where a batch of delay lines sits in memory: a micro-benchmark of the block-mode taps.

    python benchmarks/layout.py                      # ~2 min on one core
    python benchmarks/layout.py --rounds 1 --scenarios 256

fpjax runs a batch as ``vmap`` of one scenario's ``lax.scan``; JAX's batching rule for
``scan`` puts the batch axis first in everything the scan carries or reads, so a delay line's
ring, its block window and its pending pushes are (S, rows, columns): reading one tap of every
scenario at step k touches S cache lines ``rows * columns`` values apart. This script runs the
same small loop (15 carried values per scenario updated from each other, three taps read from a
block window and three values pushed per step, blocks of D = 64 steps between ring updates,
per-scenario lags: fpjax's block-mode delay-line scheme, `fpjax/delay.py`, with a stand-in for
the scheme's arithmetic) three ways:

- ``batch-major``: ``vmap`` outside the scan (what fpjax does): window (S, D + 2, 3), pending
  (S, D, 3), the tap at step k a dynamic slice of every scenario's row;
- ``taps as scan inputs``: ``vmap`` outside, but each block's taps handed to the inner scan as
  its inputs and the pushes collected as its outputs (JAX moves them to (D, S, 3): one
  transpose each way per block);
- ``batch-minor``: ``scan`` outside, the batch as the last axis of every array (ring
  (rows, 3, S), window (D + 2, 3, S)), the step ``vmap``-ed inside with ``in_axes=-1``: a tap of
  every scenario is one contiguous row.

Each configuration runs in a fresh process pinned to one core, in interleaved rounds; the three
give the same numbers bit for bit (checked). Writes ``benchmarks/out/layout.json``; what it
shows is in ``benchmarks/limits.md``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODES = ("batch-major", "taps as scan inputs", "batch-minor")
N, D, TAPS = 15, 64, 3


def child(mode: str, S: int, blocks: int, core: int) -> dict:
    os.sched_setaffinity(0, {core})
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax import lax

    def update(x, taps):  # the stand-in for a scheme's step: 15 values from each other + taps
        return [jnp.where(jnp.abs(x[i]) < 1e9,
                          0.999 * x[i] + 0.001 * x[(i + 1) % N]
                          - 0.0005 * x[(i + 3) % N] * x[(i + 1) % N] + 1e-3 * taps[i % TAPS],
                          x[i]) for i in range(N)]

    rows = blocks * D + 4 * D  # no wrap-around: every row written once
    lag = np.asarray(D + 2 + (np.arange(S) * 37) % D, np.int64)  # per scenario, D + 2 ... 2 D + 1
    x0 = np.linspace(0.0, 1.0, S)[:, None] + np.arange(N)[None, :]  # (S, N)
    ring0 = np.cos(np.arange(S * rows * TAPS)).reshape(S, rows, TAPS) * 1e-2

    if mode == "batch-minor":
        def block(carry, b):
            x, ring = carry  # (N, S), (rows, 3, S)
            w0 = 3 * D + b * D  # this block's first push row (the same for every scenario)
            idx = (w0 - lag)[None, :] + jnp.arange(D + 2)[:, None]  # (D + 2, S)
            win = jnp.take_along_axis(ring, idx[:, None, :], axis=0)  # (D + 2, 3, S)

            def body(c, k):
                x, pend = c
                taps = lax.dynamic_index_in_dim(win, k + 1, 0, keepdims=False)  # (3, S)
                nx = jax.vmap(lambda xs, ts: jnp.stack(update(list(xs), list(ts))),
                              in_axes=-1, out_axes=-1)(x, taps)
                pend = lax.dynamic_update_index_in_dim(pend, nx[:TAPS], k, 0)
                return (nx, pend), None

            (x, pend), _ = lax.scan(body, (x, jnp.zeros((D, TAPS, S))), jnp.arange(D))
            return (x, lax.dynamic_update_slice_in_dim(ring, pend, w0, 0)), None

        def run(x0, ring0):  # both already batch-minor: (N, S), (rows, 3, S)
            (x, ring), _ = lax.scan(block, (x0, ring0), jnp.arange(blocks))
            return x, ring
    else:
        def one(x, ring, lag):  # one scenario: x (N,), ring (rows, 3)
            def block(carry, b):
                x, ring = carry
                w0 = 3 * D + b * D
                win = lax.dynamic_slice_in_dim(ring, w0 - lag, D + 2, 0)  # (D + 2, 3)
                if mode == "batch-major":
                    def body(c, k):
                        x, pend = c
                        taps = lax.dynamic_index_in_dim(win, k + 1, 0, keepdims=False)
                        nx = jnp.stack(update(list(x), list(taps)))
                        return (nx, lax.dynamic_update_index_in_dim(pend, nx[:TAPS], k, 0)), None

                    (x, pend), _ = lax.scan(body, (x, jnp.zeros((D, TAPS))), jnp.arange(D))
                else:
                    def body(x, taps):
                        nx = jnp.stack(update(list(x), list(taps)))
                        return nx, nx[:TAPS]

                    x, pend = lax.scan(body, x, win[1:D + 1])
                return (x, lax.dynamic_update_slice_in_dim(ring, pend, w0, 0)), None

            (x, ring), _ = lax.scan(block, (x, ring), jnp.arange(blocks))
            return x, ring

        def run(x0, ring0):
            return jax.vmap(one)(x0, ring0, jnp.asarray(lag))

    f = jax.jit(run)
    minor = mode == "batch-minor"  # its arrays are allocated batch-minor, as its engine would
    args = ((jnp.asarray(x0.T.copy()), jnp.asarray(np.transpose(ring0, (1, 2, 0)).copy()))
            if minor else (jnp.asarray(x0), jnp.asarray(ring0)))
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    if minor:  # back to (S, N) and (S, rows, 3) for the comparison
        out = (np.asarray(out[0]).T, np.transpose(np.asarray(out[1]), (2, 0, 1)))
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes()
                                     for a in out)).hexdigest()[:16]
    steps = blocks * D
    return dict(mode=mode, S=S, steps=steps, best_s=best, ns_per_scenario_step=best / steps / S
                * 1e9, compile_s=compile_s, digest=digest, loadavg=os.getloadavg()[0])


def main(argv=None) -> None:
    sys.path.insert(0, str(HERE))
    from xla_levers import child_result

    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="256,1024")
    ap.add_argument("--blocks", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--core", type=int, default=1)
    ap.add_argument("--child", default="")
    ap.add_argument("--out", default=str(HERE / "out" / "layout.json"))
    a = ap.parse_args(argv)
    if a.child:
        print("RESULT " + json.dumps(child(a.child, int(a.scenarios), a.blocks, a.core)))
        return
    runs: dict = {}
    for rnd in range(a.rounds):
        for S in (int(s) for s in a.scenarios.split(",")):
            for mode in MODES:
                env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
                r = child_result([sys.executable, __file__, "--child", mode, "--scenarios",
                                  str(S), "--blocks", str(a.blocks), "--core", str(a.core)],
                                 env, f"layout: {mode} at {S}")
                runs.setdefault(f"{S} | {mode}", []).append(r)
                print(f"[layout] round {rnd + 1} S={S:>5} {mode:<20} "
                      f"{r['ns_per_scenario_step']:6.1f} ns per scenario-step, compile "
                      f"{r['compile_s']:.1f} s, load {r['loadavg']:.1f}, {r['digest']}",
                      flush=True)
    summary = {}
    for key, rs in runs.items():
        summary[key] = dict(median_ns=statistics.median(r["ns_per_scenario_step"] for r in rs),
                            rounds=[round(r["ns_per_scenario_step"], 2) for r in rs],
                            digests=sorted({r["digest"] for r in rs}))
    for S in {k.split(" | ")[0] for k in summary}:
        digests = {d for m in MODES for d in summary[f"{S} | {m}"]["digests"]}
        if len(digests) != 1:
            raise SystemExit(f"layout: the three layouts disagree at S={S}: {digests}")
    for key, s in sorted(summary.items(), key=lambda kv: (int(kv[0].split(" | ")[0]),
                                                          MODES.index(kv[0].split(" | ")[1]))):
        print(f"[layout] {key:<28} median {s['median_ns']:.1f} ns (rounds {s['rounds']})")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(args=vars(a), summary=summary, runs=runs), indent=1))


if __name__ == "__main__":
    main()
