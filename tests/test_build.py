"""The suite's build against the user's default build.

``tests/conftest.py`` compiles the suite's programs without LLVM's optimisation passes
(``--xla_backend_optimization_level=0``), which compile about three times faster. This test runs
the same batch (every scheme on the seed's DC motor, delays that are stable and unstable, and
the loop's spectrum for the proposed one) here and in a fresh process with the default build
and checks that the two builds agree to round-off: the metrics of a 4-s run to 1e-12 relative
(measured: 1e-15 to 2e-14), σ and its frequency to 1e-9 1/s, the verdicts exactly."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

SCHEMES = ("pi", "fsa", "lechappe", "du", "proposed")
SPECTRUM = ("proposed",)  # the spectrum's programs are the long compiles
# run in either build (in this process, and as a script in a fresh one): every scheme's
# metrics (and σ) as a dict of arrays
COMPUTE = f"SCHEMES = {SCHEMES!r}\nSPECTRUM = {SPECTRUM!r}\n" + r"""
import os
import numpy as np
import fpjax
from fpjax.batch import simulator, stack, to_numpy
from fpjax.presets import dcmotor_params

out = {"flags": np.asarray(os.environ.get("XLA_FLAGS", ""))}
cells = [(h, r) for h in (0.4, 1.0, 1.4) for r in (1.0, 1.3)]
P = stack([dcmotor_params(h=h, h_model=r * h, p0=2.0) for h, r in cells])
for scheme in SCHEMES:
    loop = fpjax.closed_loop(scheme, n=1, m=1, dt=0.01, capacity=2 + 200, r=1)
    spec = scheme in SPECTRUM
    met = to_numpy(simulator(loop, 4.0, stability="spectrum" if spec else False)(P)[0])
    for name in ("rms_e_tail", "max_abs_e_tail", "iae", "ise") + (
            ("growth_rate", "growth_freq", "verdict") if spec else ()):
        out[f"{scheme}/{name}"] = np.asarray(getattr(met, name))
"""

METRICS = ("rms_e_tail", "max_abs_e_tail", "iae", "ise")


def _fresh_process(path, env):
    script = COMPUTE + "\nimport sys\nnp.savez(sys.argv[1], **out)\n"
    r = subprocess.run([sys.executable, "-c", script, str(path)], env=env, cwd=path.parent,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return np.load(path)


def test_default_build_gives_the_suites_numbers_to_round_off(tmp_path, default_build_env):
    if "xla_backend_optimization_level=0" not in os.environ.get("XLA_FLAGS", ""):
        pytest.skip("XLA_FLAGS chose another build for the suite: no second build to compare")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    ns = {}
    exec(COMPUTE, ns)  # the suite's build, in this process
    suite = ns["out"]
    user = _fresh_process(tmp_path / "user.npz", default_build_env(env))
    assert "xla_backend_optimization_level=0" in str(suite["flags"])
    assert "xla_backend_optimization_level" not in str(user["flags"])
    verdicts = set()
    for scheme in SCHEMES:
        for name in METRICS:
            a, b = suite[f"{scheme}/{name}"], user[f"{scheme}/{name}"]
            assert np.all(np.isfinite(a)), (scheme, name)
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=0, err_msg=f"{scheme}/{name}")
        if scheme not in SPECTRUM:
            continue
        for name in ("growth_rate", "growth_freq"):
            np.testing.assert_allclose(suite[f"{scheme}/{name}"], user[f"{scheme}/{name}"],
                                       rtol=0, atol=1e-9, err_msg=f"{scheme}/{name}")
        np.testing.assert_array_equal(suite[f"{scheme}/verdict"], user[f"{scheme}/verdict"])
        verdicts |= set(np.asarray(suite[f"{scheme}/verdict"]).tolist())
    assert len(verdicts) >= 2  # stable and unstable cells both compared
