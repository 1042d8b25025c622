"""Benchmarks of fpjax-tune (issue 4). Results go to benchmarks/out/tune_*.json (+ PNG).

    python benchmarks/bench_tune.py cost      # gradient step cost as a multiple of a forward pass
    python benchmarks/bench_tune.py memory    # remat: compiled temp memory, and a 10^3 x 10^5 step
    python benchmarks/bench_tune.py optuna    # gradient tuning vs Hydra's Optuna sweeper
    python benchmarks/bench_tune.py optuna 200 150 0.1 _long_rev reverse   # RESULTS' rows
    python benchmarks/bench_tune.py lechappe  # [4] on the sine over a wide (kp, ki) grid
    python benchmarks/bench_tune.py all

Every number is measured on the machine it runs on (wall clock after compilation unless said).
The problem is the proposed controller (r = 1) on the Monte-Carlo uncertainty of Table II
(configs/tune/uncertainty/table2.yaml), tuning kp, ki and p0.
"""
from __future__ import annotations

import glob
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import fpjax  # noqa: E402
from fpjax import tune as tu  # noqa: E402
from fpjax.simulate import simulate  # noqa: E402
from fpjax.validate import capacity_for  # noqa: E402

OUT = ROOT / "benchmarks" / "out"
A, B = -1.0 / 1.1, 894.0 / 1.1
RANGES = {"plant.da_rel": (-0.3, 0.3), "plant.db_rel": (-0.3, 0.3), "disturbance.d": (0.0, 10.0),
          "plant.h": (0.5, 1.5)}


def base_values(bound=1e100):
    v = {"plant.a": A, "plant.b": B, "plant.da_rel": -0.2, "plant.db_rel": 0.2,
         "disturbance.d": 5.0, "plant.h": 1.0, "controller.h": 1.0, "reference.levels": [700.0],
         "reference.times": [], "reference.amp": 100.0, "reference.omega": 0.3,
         "controller.p0": 2.0, "sim.bound": bound}
    return tu.base_arrays(tu.complete_values(v))


def problem(S, T, dt, checkpoint_every=0, chunk=0, h_max=1.6, risk="cvar", cost="tail_rms"):
    system = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=capacity_for(h_max, dt), r=1)
    specs = (tu.ParamSpec("controller.kp", (2 + A) / B), tu.ParamSpec("controller.ki", 1 / B),
             tu.ParamSpec("controller.p0", 2.0))
    sampler, lo, hi = tu.sampler_of(RANGES)
    prob = tu.Problem(system, specs, sampler, T, S, cost, risk, checkpoint_every, chunk)
    data = tu.Data(base_values(), tu.objective_nums(alpha=0.9, tau=3.0, cap=3000.0), lo, hi)
    return prob, data


def timeit(fn, *args, reps=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def bench_cost(S=128, T=60.0, dt=1e-2):
    """Wall time of one tuning step (value + grad + adam) vs one forward simulation of the same
    batch: (a) the plain batched simulator (metrics only, no remat), (b) the objective alone."""
    prob, data = problem(S, T, dt)
    key = jax.random.PRNGKey(0)
    tn = tu.tuner(prob, tu.make_optimizer("adam", 0.05))
    st = tn.init()
    vals = tu.values_of(prob.specs, st.z)
    cols = tu.sample_columns(prob.sampler, key, S, data.lo, data.hi)
    params = tu.build_batch(data.base, cols, vals)
    fwd = jax.jit(jax.vmap(lambda p: simulate(prob.system, p, T, stability=False).acc))
    c_fwd, t_fwd = timeit(fwd, params)
    c_obj, t_obj = timeit(tn.loss, st.z, key, data)
    steps = int(round(T / dt))
    rec = {"what": "gradient step cost vs forward", "scheme": "proposed r=1",
           "knobs": ["kp", "ki", "p0"], "S": S, "T": T, "dt": dt, "steps": steps,
           "checkpoint_every": tu._checkpoint_every(prob),
           "forward_s": t_fwd, "objective_s": t_obj,
           "compile_s": {"forward": c_fwd - t_fwd, "objective": c_obj - t_obj},
           "forward_scenario_steps_per_s": S * steps / t_fwd,
           "device": str(jax.devices()[0])}
    for mode in ("forward", "reverse"):
        tm = tu.tuner(prob._replace(grad_mode=mode), tu.make_optimizer("adam", 0.05))
        c_step, t_step = timeit(lambda: tm.step(st, key, data))
        rec[mode] = {"grad_step_s": t_step, "ratio_step_over_forward": t_step / t_fwd,
                     "ratio_step_over_objective": t_step / t_obj, "compile_s": c_step - t_step}
    print(json.dumps(rec, indent=1))
    return rec


def _temp_bytes(prob, data):
    tn = tu.tuner(prob, tu.make_optimizer("adam", 0.05))
    st = tn.init()
    comp = tn.step.lower(st, jax.random.PRNGKey(0), data).compile()
    ma = comp.memory_analysis()
    return None if ma is None else int(ma.temp_size_in_bytes)


def bench_memory(run_big=True, big_mode="reverse"):
    """XLA's planned temp memory of the tuning step with and without remat, and one real step
    of 10^3 scenarios x 10^5 steps (dt = 1e-3, T = 100 s) with chunked remat."""
    rec = {"what": "memory of the tuning step", "compiled_temp_bytes": []}
    for S, T, dt, ce, ch in ((64, 20.0, 1e-3, 20000, 0), (64, 20.0, 1e-3, 141, 0),
                             (64, 20.0, 1e-3, 0, 0), (64, 20.0, 1e-3, 0, 16)):
        prob, data = problem(S, T, dt, ce, ch, h_max=1.6)
        prob = prob._replace(grad_mode="reverse")
        t0 = time.perf_counter()
        b = _temp_bytes(prob, data)
        label = ("reverse, one block (no remat)" if ce == 20000 else
                 f"reverse, checkpoint_every={tu._checkpoint_every(prob)}") + \
            (f", scenario_chunk={ch}" if ch else "")
        rec["compiled_temp_bytes"].append({"S": S, "steps": int(round(T / dt)), "config": label,
                                           "temp_GiB": None if b is None else b / 2 ** 30,
                                           "compile_s": time.perf_counter() - t0})
        print(rec["compiled_temp_bytes"][-1], flush=True)
    if run_big:
        # The planned memory of one step of 10^3 scenarios x 10^5 steps (dt = 1e-3, T = 100 s),
        # from XLA's compiled memory analysis (compiling only; running it takes tens of minutes
        # on 2 CPU cores), then a real step of 10^3 scenarios x 10^4 steps.
        rec["big_plan"] = []
        for ce, ch in ((100000, 0), (1000, 0), (0, 0), (0, 50)):
            prob, data = problem(1000, 100.0, 1e-3, checkpoint_every=ce, chunk=ch, h_max=1.6)
            prob = prob._replace(grad_mode="reverse")
            t0 = time.perf_counter()
            b = _temp_bytes(prob, data)
            rec["big_plan"].append({"S": 1000, "steps": 100000,
                                    "checkpoint_every": tu._checkpoint_every(prob),
                                    "scenario_chunk": ch, "temp_GiB": b / 2 ** 30,
                                    "compile_s": time.perf_counter() - t0})
            print(rec["big_plan"][-1], flush=True)
        S, T, dt = 1000, 100.0, 1e-2
        prob, data = problem(S, T, dt, checkpoint_every=0, chunk=50, h_max=1.6)
        prob = prob._replace(grad_mode=big_mode)
        tn = tu.tuner(prob, tu.make_optimizer("adam", 0.05))
        st = tn.init()
        b = _temp_bytes(prob, data)
        t0 = time.perf_counter()
        st2, info = tn.step(st, jax.random.PRNGKey(0), data)
        jax.block_until_ready(info.loss)
        wall = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20  # KiB -> GiB
        rec["big_run"] = {"S": S, "steps": int(round(T / dt)),
                          "checkpoint_every": tu._checkpoint_every(prob),
                          "scenario_chunk": 50, "grad_mode": big_mode,
                          "temp_GiB": None if b is None else b / 2 ** 30,
                          "first_step_wall_s_incl_compile": wall, "peak_rss_GiB": rss,
                          "loss": float(info.loss),
                          "grad_finite": bool(all(np.isfinite(float(v))
                                                  for v in info.grad.values()))}
        print(rec["big_run"], flush=True)
    return rec


def bench_memory_auto():
    """Planned temp memory with the automatic remat block (and with scenario chunks)."""
    rows = []
    for S, T, ch in ((64, 20.0, 0), (64, 20.0, 16), (1000, 100.0, 0), (1000, 100.0, 50)):
        prob, data = problem(S, T, 1e-3, 0, ch, h_max=1.6)
        prob = prob._replace(grad_mode="reverse")
        t0 = time.perf_counter()
        b = _temp_bytes(prob, data)
        rows.append({"S": S, "steps": int(round(T / 1e-3)),
                     "checkpoint_every": tu._checkpoint_every(prob), "scenario_chunk": ch,
                     "temp_GiB": b / 2 ** 30, "compile_s": time.perf_counter() - t0})
        print(rows[-1], flush=True)
    return {"what": "planned temp memory, automatic remat block (reverse mode)", "rows": rows}


def bench_optuna(n_trials=60, grad_steps=60, S=64, T=60.0, dt=1e-2, lr=0.05, grad_mode=None):
    """Best training objective reached vs wall time: fpjax-tune (adam, fixed batch) against
    Hydra's Optuna sweeper (TPE, mode=evaluate) on the same objective and scenarios."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    common = [f"tune.batch={S}", f"T={T}", f"dt={dt}", "tune.cap=3000", "tune.tau=3.0",
              "tune.seed=0"]
    res = {"what": "gradient tuning vs Optuna sweeper", "S": S, "T": T, "dt": dt,
           "grad_steps": grad_steps, "lr": lr, "n_trials": n_trials,
           "grad_mode": grad_mode or "default"}
    gdir = ROOT / "outputs" / "bench_tune" / "grad_run"  # run dirs stay out of git
    t0 = time.time()
    cmd = [sys.executable, "-m", "fpjax.cli.tune", "controller.r=1", "controller.p0=2",
           "tune/params=gains_observer", f"tune.steps={grad_steps}", "tune.fresh=false",
           f"tune.optimizer.learning_rate={lr}",
           "tune.log_every=10", "eval.n=64", "plots=false", f"hydra.run.dir={gdir}"] + common \
        + ([f"tune.grad_mode={grad_mode}"] if grad_mode else [])
    subprocess.run(cmd, check=True, env=env, cwd=ROOT)
    grad_total = time.time() - t0
    h = json.loads((gdir / "history.json").read_text())
    # history wall is from the first (compiling) loss evaluation on; startup ~ total - tuning
    startup = grad_total - h["wall_total"]
    best = np.minimum.accumulate(np.asarray(h["loss"]))
    res["grad"] = {"wall_s": [startup + w for w in h["wall"]], "best": best.tolist(),
                   "total_s": grad_total, "final": h["final"],
                   "objective_end": h["objective_first_batch_end"]}
    odir = ROOT / "outputs" / "bench_tune" / "optuna_run"
    t0 = time.time()
    cmd = [sys.executable, "-m", "fpjax.cli.tune", "--config-name", "tune_optuna", "-m",
           f"hydra.sweeper.n_trials={n_trials}", f"hydra.sweep.dir={odir}"] + common
    subprocess.run(cmd, check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
    opt_total = time.time() - t0
    recs = sorted((json.loads(Path(f).read_text()) for f in
                   glob.glob(str(odir / "*" / "objective.json"))), key=lambda r: r["time"])
    obj = np.asarray([r["objective"] for r in recs])
    res["optuna"] = {"wall_s": [r["time"] - t0 for r in recs],
                     "best": np.minimum.accumulate(obj).tolist(), "total_s": opt_total,
                     "best_values": recs[int(np.argmin(obj))]["values"], "n_trials": len(recs)}
    g, o = res["grad"], res["optuna"]
    # When does each first reach the other's final best?
    def reach(d, level):
        for w, b in zip(d["wall_s"], d["best"]):
            if b <= level:
                return w
        return None
    res["summary"] = {"grad_best": g["best"][-1], "optuna_best": o["best"][-1],
                      "grad_wall_to_optuna_best_s": reach(g, o["best"][-1]),
                      "optuna_wall_to_grad_best_s": reach(o, g["best"][-1]),
                      "grad_total_s": g["total_s"], "optuna_total_s": o["total_s"]}
    print(json.dumps(res["summary"], indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    ax.step(g["wall_s"], g["best"], where="post",
            label=f"fpjax-tune (adam lr={lr:g}, {grad_steps} steps)")
    ax.step(o["wall_s"], o["best"], where="post", label=f"Optuna TPE ({n_trials} trials)")
    ax.set_xlabel("wall time since launch [s] (incl. start-up and compilation)")
    ax.set_ylabel("best CVaR0.9 tail RMS so far [r/min]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(OUT / "tune_vs_optuna.png", dpi=120)
    return res


def _grid_eval(scheme, base, cols, T, dt, chunk=512):
    from fpjax.batch import run_in_chunks

    system = fpjax.closed_loop(scheme, n=1, m=1, dt=dt, capacity=capacity_for(1.6, dt), r=1)
    fn = jax.jit(jax.vmap(lambda p: simulate(system, p, T).metrics))
    m = run_in_chunks(fn, tu.build_batch(base, cols, {}), chunk)
    e = np.concatenate([np.asarray(x.rms_e_tail)[:, 0] for x in m])
    e1 = np.concatenate([np.asarray(x.rms_e1_tail)[:, 0] for x in m])
    return e, e1


def bench_lechappe_grid(n=25, n_mc_grid=15, mc=64, T=60.0, tuned_json=None):
    """[4] on the sine over a wide log grid of (kp, ki): (a) nominal Table II at dt = 1e-3;
    (b) the Monte-Carlo uncertainty of Table II (``mc`` draws per gain pair, dt = 1e-2, CVaR0.9
    of the tail RMS of e). Compared with the proposed controller (r = 1) at its default and at
    its tuned gains (from fpjax-tune's metrics_before_after.json). Prop. 1: [4] makes x track
    x_r(t - h); the grid's best e stays far above the proposed controller's."""
    tuned_json = tuned_json or ROOT / "outputs/tune/must_show_proposed/metrics_before_after.json"
    tuned = json.loads(Path(tuned_json).read_text())["tuned_values"] if Path(tuned_json).is_file() \
        else None
    base = dict(base_values(bound=1e4), **{"controller.p0": jnp.asarray(2.0)})
    d_kp, d_ki = (2 + A) / B, 1 / B
    out = {"what": "lechappe (kp, ki) grid on the sine vs proposed", "T": T}
    kp = np.geomspace(1e-6, 3e-2, n)
    ki = np.geomspace(1e-5, 3e-2, n)
    KP, KI = [g.ravel() for g in np.meshgrid(kp, ki, indexing="ij")]
    e, e1 = _grid_eval("lechappe", base, {"controller.kp": jnp.asarray(KP),
                                          "controller.ki": jnp.asarray(KI)}, T, 1e-3)
    i = int(np.nanargmin(e))
    out["nominal_dt1e-3"] = {
        "grid": {"kp": [1e-6, 3e-2], "ki": [1e-5, 3e-2], "n": n * n},
        "lechappe_n_stable": int(np.isfinite(e).sum()),
        "lechappe_best": {"rms_e_tail": float(e[i]), "rms_e1_tail": float(e1[i]),
                          "kp": float(KP[i]), "ki": float(KI[i])},
        "lechappe_default": dict(zip(("rms_e_tail", "rms_e1_tail"), (float(x[0]) for x in _grid_eval(
            "lechappe", base, {"controller.kp": jnp.asarray([d_kp]),
                               "controller.ki": jnp.asarray([d_ki])}, T, 1e-3)))),
    }
    for label, g in (("proposed_default", (d_kp, d_ki, 2.0)),
                     ("proposed_tuned", None if tuned is None else (
                         tuned["controller.kp"], tuned["controller.ki"], tuned["controller.p0"]))):
        if g is None:
            continue
        pe, pe1 = _grid_eval("proposed", base, {"controller.kp": jnp.asarray([g[0]]),
                                                "controller.ki": jnp.asarray([g[1]]),
                                                "controller.p0": jnp.asarray([g[2]])}, T, 1e-3)
        out["nominal_dt1e-3"][label] = {"rms_e_tail": float(pe[0]), "rms_e1_tail": float(pe1[0])}
    # (b) Monte-Carlo: every gain pair on the same mc draws (common random numbers)
    sampler, lo, hi = tu.sampler_of(RANGES)
    draws = tu.sample_columns(sampler, jax.random.PRNGKey(1000003), mc, lo, hi)
    kp = np.geomspace(1e-6, 3e-2, n_mc_grid)
    ki = np.geomspace(1e-5, 3e-2, n_mc_grid)
    KP, KI = [g.ravel() for g in np.meshgrid(kp, ki, indexing="ij")]
    G = KP.size
    rep = lambda v: jnp.repeat(jnp.asarray(v), mc)  # noqa: E731
    tile = {k: jnp.tile(v, G) for k, v in draws.items()}
    e, e1 = _grid_eval("lechappe", base, dict(tile, **{"controller.kp": rep(KP),
                                                       "controller.ki": rep(KI)}), T, 1e-2)
    e = np.where(np.isfinite(e), e, np.inf).reshape(G, mc)
    cv = np.asarray([tu.cvar_np(r, 0.9) for r in e])
    j = int(np.argmin(cv))
    out["montecarlo_dt1e-2"] = {"grid": {"kp": [1e-6, 3e-2], "ki": [1e-5, 3e-2], "n": G},
                                "draws": mc,
                                "lechappe_best_cvar0.9": float(cv[j]),
                                "lechappe_best_mean": float(np.mean(e[j])),
                                "lechappe_best_gains": {"kp": float(KP[j]), "ki": float(KI[j])}}
    for label, g in (("proposed_default", (d_kp, d_ki, 2.0)),
                     ("proposed_tuned", None if tuned is None else (
                         tuned["controller.kp"], tuned["controller.ki"], tuned["controller.p0"]))):
        if g is None:
            continue
        pe, _ = _grid_eval("proposed", base, dict(draws, **{
            "controller.kp": jnp.full((mc,), g[0]), "controller.ki": jnp.full((mc,), g[1]),
            "controller.p0": jnp.full((mc,), g[2])}), T, 1e-2)
        pe = np.where(np.isfinite(pe), pe, np.inf)
        out["montecarlo_dt1e-2"][label] = {"cvar0.9": tu.cvar_np(pe, 0.9),
                                           "mean": float(np.mean(pe))}
    print(json.dumps(out, indent=1))
    return out


def bench_heldout(n=2048, T=60.0, dt=1e-3, seed=7, run_dir=None):
    """A larger held-out check of a finished fpjax-tune run: before/after on ``n`` fresh
    scenarios (another seed than the run's own held-out set) at ``dt``."""
    run_dir = Path(run_dir or ROOT / "outputs/tune/must_show_proposed")
    mb = json.loads((run_dir / "metrics_before_after.json").read_text())
    system = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=capacity_for(1.6, dt), r=1)
    sampler, lo, hi = tu.sampler_of(RANGES)
    cols = tu.sample_columns(sampler, jax.random.PRNGKey(seed), n, lo, hi)
    base = base_values(bound=1e4)
    cache: dict = {}
    out = {"what": "held-out before/after, larger set", "run": str(run_dir.relative_to(ROOT)),
           "n": n, "T": T, "dt": dt, "seed": seed}
    for label, vals in (("before", mb["initial_values"]), ("after", mb["tuned_values"])):
        ev = tu.evaluate(system, T, base, cols, vals, chunk=512, cost="tail_rms", fn_cache=cache)
        out[label] = tu.summarise(ev, 0.9)
        out[label].update({f"cost_cvar{a:g}": tu.cvar_np(ev["cost"], a) for a in (0.5, 0.95, 0.99)})
        out[label]["cost_p99"] = float(np.quantile(ev["cost"], 0.99))
    print(json.dumps(out, indent=1))
    return out


def main(argv):
    what = argv[1] if len(argv) > 1 else "all"
    OUT.mkdir(parents=True, exist_ok=True)
    if what in ("cost", "all"):
        (OUT / "tune_cost.json").write_text(json.dumps(bench_cost(), indent=1))
    if what in ("memory", "all"):
        (OUT / "tune_memory.json").write_text(json.dumps(bench_memory(), indent=1))
    if what in ("memory_auto",):
        (OUT / "tune_memory_auto.json").write_text(json.dumps(bench_memory_auto(), indent=1))
    if what in ("memory_small",):
        (OUT / "tune_memory.json").write_text(json.dumps(bench_memory(False), indent=1))
    if what in ("memory_big_forward",):
        (OUT / "tune_memory_big_forward.json").write_text(json.dumps(
            bench_memory(True, "forward"), indent=1))
    if what in ("lechappe", "all"):
        (OUT / "tune_lechappe_grid.json").write_text(json.dumps(bench_lechappe_grid(), indent=1))
    if what in ("heldout", "all"):
        (OUT / "tune_heldout_2048.json").write_text(json.dumps(bench_heldout(), indent=1))
    if what in ("optuna", "all"):
        n = int(argv[2]) if len(argv) > 2 else 60
        gs = int(argv[3]) if len(argv) > 3 else 60
        lr = float(argv[4]) if len(argv) > 4 else 0.05
        tag = argv[5] if len(argv) > 5 else ""
        mode = argv[6] if len(argv) > 6 else None  # reverse | forward (default: fpjax-tune's)
        res = bench_optuna(n_trials=n, grad_steps=gs, lr=lr, grad_mode=mode)
        (OUT / f"tune_optuna{tag}.json").write_text(json.dumps(res, indent=1))
        if tag:
            os.replace(OUT / "tune_vs_optuna.png", OUT / f"tune_vs_optuna{tag}.png")


if __name__ == "__main__":
    main(sys.argv)
