"""The classic schemes of fpjax.schemes.classic: written on the public API only, and their
oracles (Smith: the delay-free loop delayed by h; filtered Smith with T_f = 0: the Smith
predictor; truncated predictor: the full predictor where the input's history is zero)."""
import ast
from pathlib import Path

import jax
import numpy as np
import pytest

from fpjax import families, schemes
from fpjax.simulate import simulate

CLASSIC = Path(schemes.__file__).parent / "classic"
MOTOR = {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "reference.levels": [700.0, 500.0],
         "reference.times": [1.5]}
PENDULUM = {"plant.A": [[0.0, 1.0], [9.81, 0.0]], "plant.B": [[0.0], [1.0]],
            "plant.C": [[1.0, 0.0]], "plant.h": 0.1, "controller.lam": 5.0,
            "reference.levels": [0.0, 0.2], "reference.times": [1.0]}


def _trace(scheme, values, T, **structure):
    fam = families.get(structure.pop("family", "scalar"))
    loop, p = fam.make(scheme, values, **structure)
    res = jax.jit(lambda q: simulate(loop, q, T, record_every=1,
                                     stability=False))(p)
    return res


def test_classic_modules_use_only_the_public_api():
    """Every fpjax import of the classic modules is a module of schemes.PUBLIC_API (or a
    sibling classic module) and no name starting with an underscore."""
    allowed = set(schemes.PUBLIC_API)
    files = sorted(CLASSIC.glob("*.py"))
    assert len(files) >= 4
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(
                    "fpjax"):
                ok = node.module in allowed or node.module.startswith("fpjax.schemes.classic")
                assert ok, f"{f.name} imports {node.module}"
                assert not any(a.name.startswith("_") for a in node.names), f.name
            elif isinstance(node, ast.Import):
                for a in node.names:
                    assert not a.name.startswith("fpjax") or a.name in allowed, f.name
            elif isinstance(node, ast.Attribute) and node.attr.startswith("_") \
                    and not node.attr.startswith("__"):
                assert node.attr in ("_replace", "_fields", "_asdict"), (f.name, node.attr)


def test_the_import_checker_fails_on_a_private_import(tmp_path):
    src = "from fpjax.loops.lti import _SchemeView\n"
    bad = [n for n in ast.walk(ast.parse(src)) if isinstance(n, ast.ImportFrom)
           and (n.module not in schemes.PUBLIC_API or any(a.name.startswith("_")
                                                          for a in n.names))]
    assert bad


def test_smith_nominal_equals_the_delay_free_loop_delayed_by_h():
    """Exact model, h = 50 steps: the Smith predictor's command is the delay-free PI loop's,
    and its response is that loop's response delayed by h, to round-off."""
    dt, N = 0.01, 50
    smith = _trace("smith", {**MOTOR, "plant.h": N * dt}, 4.0, dt=dt, h_max=1.0).trace
    free = _trace("pi", {**MOTOR, "plant.h": 0.0}, 4.0, dt=dt, h_max=1.0).trace
    xs, xf = np.asarray(smith.x)[:, 0], np.asarray(free.x)[:, 0]
    np.testing.assert_allclose(np.asarray(smith.u), np.asarray(free.u), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(xs[N:], xf[:-N], rtol=1e-12, atol=1e-9)
    assert np.all(xs[:N] == 0.0) and np.max(np.abs(xf)) > 600
    # and the same plant under the plain PI with the delay is far from it
    pi = np.asarray(_trace("pi", {**MOTOR, "plant.h": N * dt}, 4.0, dt=dt, h_max=1.0).trace.x)
    assert np.max(np.abs(pi[N:, 0] - xf[:-N])) > 10.0


def test_smith_is_internally_unstable_on_the_unstable_plant():
    """unstable2 (the pendulum, poles ±3.13 1/s) with the exact model: the response follows
    the reference, but σ > 0 (the correction runs the open-loop mode); fsa: σ < 0."""
    out = {}
    for s in ("smith", "fsa"):
        fam = families.get("statespace")
        loop, p = fam.make(s, PENDULUM, h_max=0.3, dt=0.002)
        out[s] = jax.jit(lambda q: simulate(loop, q, 6.0, stability=True).metrics)(p)
    assert float(out["smith"].growth_rate) > 1.0, out["smith"].growth_rate
    assert float(out["fsa"].growth_rate) < 0.0


def test_filtered_smith_with_unit_filter_is_the_smith_predictor():
    vals = {**MOTOR, "plant.h": 0.3, "controller.h": 0.25, "plant.da_rel": -0.2,
            "disturbance.d": 5.0}
    a = _trace("smith", vals, 3.0, dt=0.01, h_max=1.0)
    b = _trace("filtered_smith", {**vals, "controller.fsp.tf": 0.0}, 3.0, dt=0.01, h_max=1.0)
    c = _trace("filtered_smith", {**vals, "controller.fsp.tf": 0.5}, 3.0, dt=0.01, h_max=1.0)
    for f in ("x", "u", "X"):
        np.testing.assert_array_equal(getattr(a.trace, f), getattr(b.trace, f))
    assert np.max(np.abs(np.asarray(c.trace.u) - np.asarray(a.trace.u))) > 1e-3


def test_truncated_equals_the_full_predictor_without_input_history():
    """u ≡ 0 (zero gains and reference, zero input history, x0 ≠ 0): the truncated prediction
    e^{Aĥ} x is the full prediction (fsa) at every step; with the PI on it is not."""
    quiet = {**MOTOR, "plant.h": 0.4, "reference.levels": [0.0], "reference.times": [],
             "plant.x0": 3.0, "controller.kp": 0.0, "controller.ki": 0.0}
    t = _trace("truncated", quiet, 2.0, dt=0.01, h_max=1.0).trace
    f = _trace("fsa", quiet, 2.0, dt=0.01, h_max=1.0).trace
    assert np.all(np.asarray(t.u) == 0.0)
    np.testing.assert_allclose(np.asarray(t.X), np.asarray(f.X), rtol=1e-13, atol=0)
    live = {**MOTOR, "plant.h": 0.4}
    t = _trace("truncated", live, 2.0, dt=0.01, h_max=1.0).trace
    f = _trace("fsa", live, 2.0, dt=0.01, h_max=1.0).trace
    assert np.max(np.abs(np.asarray(t.X) - np.asarray(f.X))) > 1.0


def test_classic_knob_is_checked_before_compiling():
    from fpjax.validate import FpjaxInputError

    with pytest.raises(FpjaxInputError, match="controller.fsp.tf"):
        families.get("scalar").make("filtered_smith", {**MOTOR, "plant.h": 0.3,
                                                       "controller.fsp.tf": -1.0})
    with pytest.raises(KeyError, match="controller.fsp.tf"):  # not a knob of smith
        families.get("scalar").make("smith", {**MOTOR, "plant.h": 0.3,
                                              "controller.fsp.tf": 0.1})
