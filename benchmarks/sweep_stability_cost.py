"""Cost of the default stability measurement on a whole sweep: the README's main-job sweep
(``fpjax-sweep study=mismatch -m controller=pi,fsa,lechappe,du,proposed``: 5 jobs × 399
scenarios × 60 000 steps) with ``sweep.stability`` at its default (σ from the spectrum for
these LTI loops) and with ``sweep.stability=false``, each first with an empty compilation
cache and then again with the cache that first run filled (a rerun: new result directories,
nothing resumed). Every run is a fresh process tree with its own sweep directory.

    python benchmarks/sweep_stability_cost.py [--jobs pi,fsa,lechappe,du,proposed]

Prints a markdown table (wall time of the whole command, and per job the seconds the sweep
reports as compiling and as the job's whole run) and writes
``benchmarks/out/sweep_stability_cost.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out" / "sweep_stability_cost.json"


def sweep(jobs: str, stability: bool, cache: str, where: str) -> dict:
    exe = Path(sys.executable).with_name("fpjax-sweep")
    cmd = [str(exe), "study=mismatch", "-m", f"controller={jobs}",
           f"hydra.sweep.dir={where}"] + ([] if stability else ["sweep.stability=false"])
    env = dict(os.environ, FPJAX_CACHE_DIR=cache)
    t0 = time.time()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.time() - t0
    if p.returncode:
        sys.exit(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
    comp = [float(x) for x in re.findall(r"compiled in ([0-9.]+) s", p.stderr)]
    runs = [float(x) for x in re.findall(r", ([0-9.]+) s this run", p.stderr)]
    return {"wall_s": wall, "compile_s": comp, "job_s": runs}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", default="pi,fsa,lechappe,du,proposed")
    a = ap.parse_args(argv)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for stability in (True, False):
            cache = tempfile.mkdtemp(dir=tmp)
            for run in ("first", "second"):
                where = tempfile.mkdtemp(dir=tmp)
                rows[f"{'default' if stability else 'off'} {run}"] = sweep(
                    a.jobs, stability, cache, where)
                shutil.rmtree(where, ignore_errors=True)
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}")
    print("| σ | run | wall [s] | per job: compiled in [s] | per job: whole run [s] |")
    print("|---|---|---|---|---|")
    for k, r in rows.items():
        st, run = k.split()
        print(f"| {st} | {run} | {r['wall_s']:.1f} | "
              f"{' / '.join(f'{x:.1f}' for x in r['compile_s'])} | "
              f"{' / '.join(f'{x:.1f}' for x in r['job_s'])} |")
    for run in ("first", "second"):
        print(f"ratio default / off, {run} run: "
              f"{rows['default ' + run]['wall_s'] / rows['off ' + run]['wall_s']:.2f}")
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(json.dumps({"jobs": a.jobs, "load_average": load, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
