"""Schemes as plug-ins (fpjax.schemes): the registry, the README's scheme of a user's own file
(from Python and from the CLI by `_target_`, the same rows), bad input before compiling."""
import re
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from fpjax import families, schemes
from fpjax.studies.sweep import tables as sw
from fpjax.simulate import simulate
from fpjax.studies import SweepSpec, run_sweep
from fpjax.validate import FpjaxInputError

ROOT = Path(__file__).resolve().parents[1]
MOTOR = {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.h": 0.4,
         "reference.levels": [700.0]}
# the default sweep config's scenario (dcmotor, sine, constant disturbance), as in test_studies
VALUES = {"plant.a": -0.9090909090909091, "plant.b": 812.7272727272727, "plant.da_rel": -0.2,
          "plant.db_rel": 0.2, "plant.h": 1.0, "disturbance.d": 5.0, "reference.levels": [700.0],
          "reference.amp": 100.0, "reference.omega": 0.3, "controller.mine.alpha": 0.5}
AXES = {"plant": {"h": {"values": [0.5, 0.9]}}, "controller": {"h_ratio": {"values": [0.8, 1.0]}}}
CLI = ["T=2", "dt=0.01", "h_max=1.5", "sweep.progress=false", "report.enabled=false",
       "report.trajectories=0", "sweep.axes={plant: {h: {values: [0.5, 0.9]}}, controller: "
       "{h_ratio: {values: [0.8, 1.0]}}}", "sweep.chunk=3"]


def readme_scheme(tmp_path) -> Path:
    """The fenced python block of README.md's "Your own scheme", as my_lab/schemes.py."""
    text = (ROOT / "README.md").read_text()
    part = text.split("## Your own scheme", 1)[1]
    code = re.search(r"```python\n(.*?)```", part, re.S).group(1)
    assert len(code.splitlines()) < 55
    pkg = tmp_path / "my_lab"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "schemes.py").write_text(code)
    return tmp_path


@pytest.fixture
def my_lab(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(readme_scheme(tmp_path)))
    for m in [m for m in sys.modules if m.startswith("my_lab")]:
        del sys.modules[m]
    import my_lab.schemes

    yield my_lab.schemes
    schemes._REGISTRY.pop("my_predictor", None)


def test_registry_knows_the_seed_and_the_classics():
    assert {"pi", "fsa", "lechappe", "du", "proposed", "smith", "filtered_smith",
            "truncated"} <= set(schemes.names("scalar"))
    assert schemes.names("uav") == ["proposed", "sanz2017"]
    assert schemes.get("du").uses_disturbance_predictor
    assert not schemes.get("lechappe").uses_disturbance_predictor
    with pytest.raises(FpjaxInputError, match="controller=nope is not a known scheme"):
        schemes.get("nope")
    with pytest.raises(FpjaxInputError, match="registered already"):
        schemes.register(schemes.Scheme("pi", schemes.get("pi").build))


def test_no_scheme_name_lists_outside_the_registry():
    names = "pi|fsa|lechappe|du|proposed|sanz2017|smith|filtered_smith|truncated"
    pat = re.compile(rf"""["']({names})["']\s*,\s*["']({names})["']""")
    for f in (ROOT / "fpjax").rglob("*.py"):
        src = f.read_text()
        assert not re.search(r"""["']sanz["'],\s*["']du["']""", src), f
        assert "UAV_SCHEMES" not in src and "OBSERVER_SCHEMES" not in src, f
        if "schemes" not in f.parts:  # the registry is the one place that knows the names
            assert not pat.search(src), f


def test_loop_facts_come_from_the_scheme():
    from fpjax.loops.lti import closed_loop

    kw = dict(n=1, m=1, dt=1e-2, capacity=60, r=1)
    assert closed_loop("du", **kw).linear and closed_loop("truncated", **kw).linear
    assert not closed_loop("du", disturbance="finite_time", **kw).linear
    assert closed_loop("fsa", **kw).linear
    with pytest.raises(ValueError, match="fsa has no disturbance predictor"):  # nothing reads it
        closed_loop("fsa", disturbance="finite_time", **kw)
    assert closed_loop("smith", block=4, **kw).block == 4  # its own lines stay per step


def test_readme_scheme_runs_from_python(my_lab):
    """Registered or passed as the object: alpha = 1 is the truncated predictor, bit for bit;
    alpha is a leaf (0.5 differs, same program)."""
    fam = families.get("scalar")
    obj = my_lab.my_predictor
    loop, p = fam.make(obj, {**MOTOR, "controller.mine.alpha": 1.0}, dt=0.01, h_max=1.0)
    assert schemes.get("my_predictor") is obj and loop.linear
    run = jax.jit(lambda q: simulate(loop, q, 2.0, record_every=1))
    a = run(p).trace
    tl, tp = fam.make("truncated", MOTOR, dt=0.01, h_max=1.0)
    b = jax.jit(lambda q: simulate(tl, q, 2.0, record_every=1))(tp).trace
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.u, b.u)
    _, p2 = fam.make("my_predictor", {**MOTOR, "controller.mine.alpha": 0.5}, dt=0.01,
                     h_max=1.0)
    c = run(p2).trace
    assert np.max(np.abs(np.asarray(c.X) - np.asarray(a.X))) > 1.0
    with pytest.raises(FpjaxInputError, match="controller.mine.alpha"):
        fam.make("my_predictor", {**MOTOR, "controller.mine.alpha": -1.0})
    with pytest.raises(KeyError, match="controller.mine.beta"):
        fam.make("my_predictor", {**MOTOR, "controller.mine.beta": 1.0})
    with pytest.raises(FpjaxInputError, match="not available for plant family uav"):
        families.get("uav").make("my_predictor", {})


def _cli_cfg(*extra):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import fpjax.cli.sweep  # noqa: F401  (resolvers)
    from fpjax.cli.paths import config_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose("sweep", overrides=[*CLI, *extra])


def test_readme_scheme_from_the_sweep_cli_gives_the_python_rows(my_lab, tmp_path):
    from fpjax.cli.sweep import execute

    cfg = _cli_cfg("controller._target_=my_lab.schemes.my_predictor",
                   "+controller.mine.alpha=0.5")
    execute(cfg, tmp_path / "cli", log=lambda m: None)
    spec = SweepSpec(family="scalar", scheme=my_lab.my_predictor, values=VALUES, T=2.0,
                     structure={"dt": 0.01, "h_max": 1.5}, axes=AXES, chunk=4,
                     report={"enabled": False, "trajectories": 0})
    run_sweep(spec, tmp_path / "py", progress=False, log=None)
    a, b = sw.read_table(tmp_path / "cli"), sw.read_table(tmp_path / "py")
    assert list(a) == list(b) and len(a["scenario"]) == 4
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert np.isfinite(a["rms_e_tail"]).all()


def test_bad_schemes_are_refused_naming_the_setting(my_lab, tmp_path):
    from fpjax.cli.sweep import plan

    with pytest.raises(FpjaxInputError, match="controller._target_=my_lab.nothing.here: "
                                              "module 'my_lab.nothing' cannot be imported"):
        plan(_cli_cfg("controller._target_=my_lab.nothing.here"))
    with pytest.raises(FpjaxInputError, match="defines no 'nope'"):
        plan(_cli_cfg("controller._target_=my_lab.schemes.nope"))
    with pytest.raises(FpjaxInputError, match="is not a scheme: it lacks"):
        plan(_cli_cfg("controller._target_=my_lab.schemes.State"))
    with pytest.raises(FpjaxInputError, match="controller.mine.alpha"):
        plan(_cli_cfg("controller._target_=my_lab.schemes.my_predictor",
                      "+controller.mine.alpha=-2"))
    with pytest.raises(FpjaxInputError, match="controller.mine.beta is not a setting"):
        plan(_cli_cfg("controller._target_=my_lab.schemes.my_predictor",
                      "+controller.mine.beta=1"))
    with pytest.raises(FpjaxInputError,
                       match="controller 'my_predictor' does not run on plant family uav"):
        plan(_cli_cfg("controller._target_=my_lab.schemes.my_predictor", "plant=uav"))


@pytest.mark.slow
def test_readme_scheme_is_tuned_from_the_cli_on_its_own_knob(my_lab, tmp_path):
    """fpjax-tune on the README's scheme by `_target_`, its declared knob among the tuned ones:
    the knob moves, the tuned file holds it, the loss history is finite."""
    import json

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from fpjax.cli.paths import config_dir
    from fpjax.cli.tune import run_cfg

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        cfg = compose("tune", overrides=[
            "controller._target_=my_lab.schemes.my_predictor", "+controller.mine.alpha=0.5",
            "+tune.params.controller.mine.alpha={}", "T=2", "tune.steps=2", "tune.batch=2",
            "eval.n=2", "tune.log_every=0", "tune.uncertainty.ranges.plant.h=[0.8,1.2]",
            "plots=false", "sim.block=0"])
    obj = run_cfg(cfg, tmp_path)
    hist = json.loads((tmp_path / "history.json").read_text())
    assert len(hist["loss"]) == 2 and np.isfinite(hist["loss"]).all() and np.isfinite(obj)
    tuned = (tmp_path / "tuned" / "tuned.yaml").read_text()
    assert "alpha" in tuned
    alpha = float(re.search(r"alpha:\s*([-+0-9.eE]+)", tuned).group(1))
    assert np.isfinite(alpha) and alpha != 0.5
