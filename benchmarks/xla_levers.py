"""XLA CPU compiler settings against the fast NumPy loop, per core, on the proposed loop.

    PYTHONPATH=. python benchmarks/xla_levers.py                # ~4 min on 2 cores
    PYTHONPATH=. python benchmarks/xla_levers.py --rounds 1 --scenarios 512 --steps 256

Each configuration (a set of XLA flags, or a what-if change of the loop) runs in a fresh process pinned to one
core (``os.sched_setaffinity``), in interleaved rounds: the proposed loop of ``bench.py`` (DC
motor, Table II, dt = 1 ms, delays 0.2-1.5 s, sine reference, r = 1, p0 = 1, block-mode lines)
through ``run_in_chunks`` in chunks of 256, and ``numpy_fast.py`` in passes of 4096 on the
same scenarios, each timed over two horizons (the difference is the steps alone) and over the
longer one (every fixed cost counted). It also counts the kernels of the compiled step (the
instructions of the block's while body) and the element operations inside its fusions.
Writes ``benchmarks/out/xla_levers.json``; the analysis is in ``benchmarks/limits.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

BASE = ("--xla_cpu_enable_concurrency_optimized_scheduler=false "
        "--xla_cpu_experimental_ynn_fusion_type=")
CONFIGS = {  # name: (extra XLA flags on top of fpjax's own, what-if change of the loop)
    "fpjax's flags": ("", ""),
    "new fusion emitters": ("--xla_cpu_use_fusion_emitters=true", ""),
    # what-if, not a result: the divergence freeze removed (a diverged scenario would go on)
    "no freeze (what-if)": ("", "nofreeze"),
    # what-if, not a result: no metric accumulated in the step (only the divergence flag and
    # time stay), the most that moving the metrics out of the step could save
    "no metrics (what-if)": ("", "nometrics"),
}

# the step's metric update in fpjax/simulate.py, and what the "nometrics" what-if puts there
_ACC_UPDATE = "                a = Acc(a.se_tail + wt * e * e,"
_NO_METRICS = ("                a = a._replace(diverged=a.diverged | bad, t_diverge=jnp.where("
               "now_bad, t + dt, a.t_diverge))\n                _unused = Acc(a.se_tail,")


def without_metrics() -> None:
    """Re-define ``fpjax.simulate`` from its source with the step's metric update replaced (in
    this process only): a what-if for the profile, never a result."""
    import fpjax.simulate  # noqa: F401  (the package exports a function of the same name)

    sim = sys.modules["fpjax.simulate"]
    src = Path(sim.__file__).read_text()
    if src.count(_ACC_UPDATE) != 1:
        raise SystemExit("xla_levers: the metric update of fpjax/simulate.py moved; update "
                         "_ACC_UPDATE")
    exec(compile(src.replace(_ACC_UPDATE, _NO_METRICS), sim.__file__, "exec"), sim.__dict__)


_INSTR = re.compile(r"\s*(ROOT )?%[\w.\-]+ = (.*?) ([a-z\-]+)\(")  # name = shape opcode(
TRIVIAL = ("get-tuple-element", "constant", "parameter", "tuple", "bitcast")
MOVEMENT = ("slice", "dynamic-slice", "dynamic-update-slice", "concatenate", "broadcast",
            "reshape", "transpose", "copy", "iota", "pad", "gather", "scatter")


def step_profile(txt: str, trip: int) -> dict:
    """The while body with known trip count ``trip`` in compiled HLO text: every instruction by
    opcode (``ops``), its kernels (the non-trivial ones: ``kernels``, ``by_opcode``, their
    ``shapes``) and the element operations inside its fusions (``element_ops``, data movement
    left out, and ``element_by_opcode``). Empty where no such loop is found."""
    m = re.search(r"while\([^\n]*?body=(%[\w.\-]+)[^\n]*?\"known_trip_count\":\{\"n\":\""
                  + str(trip) + r"\"\}", txt)
    if not m:
        return {}
    comps = {}
    for block in re.split(r"\n(?=\S)", txt):
        head = re.match(r"(?:ENTRY )?(%[\w.\-]+) ", block)
        if head:
            comps[head.group(1)] = block

    def instructions(name):
        for ln in comps.get(name, "").splitlines()[1:]:
            mm = _INSTR.match(ln)
            if mm:
                yield ln, mm.group(2), mm.group(3)

    def element_ops(name):
        ops = {}
        for ln, _, op in instructions(name):
            if op in TRIVIAL:
                continue
            inner = (element_ops(re.search(r"calls=(%[\w.\-]+)", ln).group(1))
                     if op == "fusion" else {op: 1})
            for k, v in inner.items():
                ops[k] = ops.get(k, 0) + v
        return ops

    ops, kernels, shapes = {}, {}, []
    for _, shape, op in instructions(m.group(1)):
        ops[op] = ops.get(op, 0) + 1
        if op not in TRIVIAL:
            kernels[op] = kernels.get(op, 0) + 1
            shapes.append(shape)
    elem = element_ops(m.group(1))
    return dict(ops=ops, kernels=sum(kernels.values()), by_opcode=kernels, shapes=shapes,
                element_ops=sum(v for k, v in elem.items() if k not in MOVEMENT),
                element_by_opcode=elem)


def child_result(cmd, env, what: str) -> dict:
    """Run a benchmark's child process and return the JSON of its ``RESULT`` line (its stderr's
    end and an exit naming ``what`` if it printed none)."""
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if not line:
        print(p.stderr[-3000:], file=sys.stderr)
        raise SystemExit(f"{what} failed")
    return json.loads(line[0][7:])


def child(args) -> None:
    os.sched_setaffinity(0, {args.core})
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE.parent))
    import bench  # noqa: E402  (its flags: only added when absent)
    import jax
    import numpy as np

    import fpjax

    S, steps, chunk = args.scenarios, args.steps, 256
    out = dict(flags=os.environ.get("XLA_FLAGS", ""), S=S, steps=steps, chunk=chunk)
    P = fpjax.batch.to_numpy(bench.jax_params(S))
    fs = {}
    for n in (steps, steps // 2):
        loop = bench.loop(args.scheme)
        if args.whatif == "nofreeze":
            loop = loop._replace(freeze=lambda old, new, stop: new)
        elif args.whatif == "nometrics" and n == steps:
            without_metrics()
        f = fpjax.batch.simulator(loop, n * bench.DT, stability=False)
        t0 = time.perf_counter()
        jax.block_until_ready(f(bench.jax_params(chunk)))
        out.setdefault("compile_s", time.perf_counter() - t0)
        fs[n] = f
    out["profile"] = step_profile(
        fs[steps].lower(bench.jax_params(chunk)).compile().as_text(), bench.BLOCK)

    def t_fpjax(n):
        t0 = time.perf_counter()
        got = fpjax.batch.run_in_chunks(fs[n], P, chunk)
        el = time.perf_counter() - t0
        return el, np.concatenate([np.asarray(g[0].iae)[:, 0] for g in got])

    def t_numpy(n):
        kw = dict(bench.TABLE2, h=bench.delays(S), r=bench.R, p0=bench.P0,
                  capacity=bench.CAP, reference="sine")
        t0 = time.perf_counter()
        res = bench.simulate_fast_chunked(args.scheme, n * bench.DT, bench.DT,
                                          chunk=bench.NP_CHUNK, **kw)
        return time.perf_counter() - t0, np.asarray(res["iae"])

    t_numpy(steps // 8)  # warm-up
    rec = {}
    for name, fn in (("fpjax", t_fpjax), ("numpy", t_numpy)):
        long_, m1 = fn(steps)
        short, _ = fn(steps // 2)
        rec[name] = dict(long_s=long_, short_s=short, rate=S * steps / long_,
                         steps_rate=S * (steps - steps // 2) / max(long_ - short, 1e-9))
        rec[name + "_iae"] = m1
    out["iae_rel_diff"] = float(np.max(np.abs(rec["fpjax_iae"] - rec["numpy_iae"])
                                       / np.abs(rec["numpy_iae"])))
    out["fpjax"], out["numpy"] = rec["fpjax"], rec["numpy"]
    out["loadavg"] = os.getloadavg()[0]
    print("RESULT " + json.dumps(out))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=2048)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--schemes", default="proposed")
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--core", type=int, default=1)
    ap.add_argument("--child", action="store_true")
    ap.add_argument("--whatif", default="")
    ap.add_argument("--scheme", default="proposed")
    ap.add_argument("--out", default=str(HERE / "out" / "xla_levers.json"))
    a = ap.parse_args(argv)
    if a.child:
        return child(a)
    runs = {}
    names = [c for c in a.configs.split(",") if c]
    for rnd in range(a.rounds):
        for scheme in a.schemes.split(","):
            for name in names:
                flags, whatif = CONFIGS[name]
                env = dict(os.environ, XLA_FLAGS=(BASE + " " + flags).strip(),
                           PYTHONPATH=str(HERE.parent), OPENBLAS_NUM_THREADS="1",
                           OMP_NUM_THREADS="1")
                cmd = [sys.executable, __file__, "--child", "--scheme", scheme,
                       "--scenarios", str(a.scenarios), "--steps", str(a.steps),
                       "--core", str(a.core), "--whatif", whatif]
                r = child_result(cmd, env, f"{name}/{scheme}")
                runs.setdefault(f"{scheme} | {name}", []).append(r)
                print(f"[xla_levers] round {rnd + 1} {scheme:>8} | {name:<22} fpjax "
                      f"{r['fpjax']['rate']:.3g}/s (steps {r['fpjax']['steps_rate']:.3g}), "
                      f"numpy {r['numpy']['rate']:.3g}/s (steps "
                      f"{r['numpy']['steps_rate']:.3g}), ratio "
                      f"{r['fpjax']['rate'] / r['numpy']['rate']:.2f}, kernels "
                      f"{r['profile'].get('kernels')}, element ops "
                      f"{r['profile'].get('element_ops')}, compile {r['compile_s']:.1f} s, "
                      f"load {r['loadavg']:.1f}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(args=vars(a), runs=runs), indent=1))


if __name__ == "__main__":
    main()
