"""Time a full fpjax-sweep study through the real CLI (a subprocess, as a user runs it).

    python benchmarks/bench_sweep.py                      # mc_table2: 10^4 × 100 s, dt = 1 ms
    python benchmarks/bench_sweep.py --out /tmp/mc T=20   # extra args go to fpjax-sweep

Prints wall time (process start to report written), compile time, simulation-only
scenario-steps/s, and a Markdown row for benchmarks/RESULTS.md. A rerun on the same --out is a
no-op (the sweep is complete), so pass a fresh directory to measure again.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--study", default="mc_table2")
    ap.add_argument("--out", default="/tmp/fpjax_bench_sweep")
    ap.add_argument("extra", nargs="*")
    a = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "fpjax.cli.sweep", f"study={a.study}",
           f"hydra.run.dir={a.out}", *a.extra]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True)
    wall = time.perf_counter() - t0
    s = json.loads((Path(a.out) / "summary.json").read_text())
    steps = s["scenario_steps"]
    sim_s = s["wall_s_this_run"] - s["compile_s"]
    print(json.dumps({"study": a.study, "args": a.extra, "scenarios": s["n"],
                      "scenario_steps": steps, "wall_s": round(wall, 1),
                      "sweep_s": s["wall_s_this_run"], "compile_s": s["compile_s"],
                      "scenario_steps_per_s_end_to_end": float(f"{steps / wall:.3g}"),
                      "scenario_steps_per_s_sim": s.get("scenario_steps_per_s_this_run"),
                      "failure_rate": s["failure_rate"], "loadavg_before": load0,
                      "loadavg_after": os.getloadavg()}, indent=2))
    print(f"| {a.study} {' '.join(a.extra)} | {s['controller']} | {s['n']} | {steps:.3g} | "
          f"{wall:.0f} s | {s['compile_s']:.0f} s | {steps / wall:.3g} | "
          f"{s.get('scenario_steps_per_s_this_run', float('nan')):.3g} |")


if __name__ == "__main__":
    main()
