"""The batch sharded over 4 host devices gives bitwise the single-device results (σ by the
loop's spectrum included, which must return with every device running at once).

The check runs in a subprocess: the device count is fixed by ``XLA_FLAGS`` before JAX starts.
"""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json, importlib
    import numpy as np, jax, jax.numpy as jnp
    import fpjax
    from fpjax.families import scalar as scenarios
    from fpjax import batch
    assert len(jax.devices()) == 4, jax.devices()
    dt, cap = 1e-2, 66  # model delays up to 1.05 * 0.6 = 0.63 s: (66 - 2) * dt = 0.64 s
    loop = fpjax.closed_loop("proposed", n=1, m=1, dt=dt, capacity=cap, r=1)
    S = 10  # not a multiple of 4: exercises the padding
    vals = scenarios.complete({"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.da_rel": -0.2,
                               "plant.db_rel": 0.2, "disturbance.d": 5.0, "plant.h": 1.0,
                               "reference.levels": [700.0], "reference.amp": 100.0,
                               "reference.omega": 0.3, "controller.p0": 1.0})
    cols = dict(vals)
    cols["plant.h"] = np.round(np.linspace(0.2, 0.6, S) / dt) * dt
    cols["controller.h"] = cols["plant.h"] * 1.05
    cols["plant.db_rel"] = np.linspace(0.0, 0.4, S)
    cols["controller.p0"] = np.linspace(0.5, 2.0, S)
    P = scenarios.make_batch(cols)
    T = 3.0
    one = fpjax.batch.simulator(loop, T, record_every=25)
    P0 = jax.device_put(P, jax.devices()[0])
    ref = jax.tree_util.tree_map(np.asarray, one(P0))
    run = batch.simulator(loop, T, record_every=25, devices=batch.local_mesh())
    Pm = dict(cols); Pm["controller.p0"] = np.linspace(0.6, 2.5, S)
    out = run(P)
    shard_devs = len(out[1].se_tail.sharding.device_set) if hasattr(out[1].se_tail, "sharding") else 0
    out = jax.tree_util.tree_map(np.asarray, out)
    run(scenarios.make_batch(Pm))  # other numbers, same shapes: no recompilation
    la, lb = jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out)
    same = [bool(np.array_equal(a, b, equal_nan=True)) for a, b in zip(la, lb)]
    # σ by the loop's spectrum on every device at once, 20 scenarios per device: its Ritz
    # values must not come from a batched eigensolver call (jaxlib splits a batch over the
    # thread pool the host devices execute on: with more devices than pool threads every
    # thread waited for the others and the program never returned)
    S2 = 80
    c2 = dict(vals)
    c2["plant.h"] = np.round(np.linspace(0.2, 0.6, S2) / dt) * dt
    c2["controller.h"] = c2["plant.h"] * 1.05
    c2["controller.p0"] = np.linspace(0.5, 2.0, S2)
    P2 = scenarios.make_batch(c2)
    g_one = fpjax.batch.simulator(loop, T, stability="spectrum")
    g_ref = np.asarray(g_one(jax.device_put(P2, jax.devices()[0]))[0].growth_rate)
    g_run = batch.simulator(loop, T, stability="spectrum", devices=batch.local_mesh())
    g_out = np.asarray(g_run(P2)[0].growth_rate)
    print(json.dumps({"n_leaves": len(la), "same": same, "shapes_ok":
                      [a.shape == b.shape for a, b in zip(la, lb)],
                      "cache": run.jitted._cache_size(), "devices": shard_devs,
                      "rms": ref[0].rms_e_tail[:, 0].tolist(),
                      "sigma_same": bool(np.array_equal(g_ref, g_out)),
                      "sigma_finite": int(np.isfinite(g_out).sum())}))
""")


@pytest.mark.slow
def test_sharded_equals_single_device_bitwise():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
                        " --xla_cpu_enable_concurrency_optimized_scheduler=false").strip()
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                          text=True, timeout=150)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["n_leaves"] >= 14  # metrics, accumulators and the decimated trace
    assert all(res["shapes_ok"])
    assert all(res["same"]), res["same"]
    assert res["devices"] == 4  # the output really lives on 4 devices
    assert res["cache"] == 1  # new numeric values did not recompile
    rms = res["rms"]
    assert len(rms) == 10 and sum(r == r for r in rms) >= 5  # mostly finite: not a NaN-only match
    # the spectrum's σ on 4 devices at once (it returned: no hang) equals one device's
    assert res["sigma_same"] and res["sigma_finite"] == 80
