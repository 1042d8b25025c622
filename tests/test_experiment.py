"""Settings a loop never reads are refused before compiling (the observer pole on a scheme
without the linear disturbance predictor), and the experiment runner behind ``fpjax-sim``."""
import pytest

from fpjax import families
from fpjax.validate import FpjaxInputError

MOTOR = {"plant.a": -0.9090909090909091, "plant.b": 812.7272727272727, "plant.h": 1.0,
         "reference.levels": [700.0]}


def _compose(name, *overrides, sweeps=False):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from fpjax.cli.paths import config_dir, sweeps_dir

    GlobalHydra.instance().clear()
    extra = [f"hydra.searchpath=[file://{config_dir()}]"] if sweeps else []
    with initialize_config_dir(config_dir=sweeps_dir() if sweeps else config_dir(),
                               version_base=None):
        return compose(config_name=name, overrides=[*extra, *overrides])


# -- controller.p0 where no linear disturbance predictor reads it ------------------------------
@pytest.mark.parametrize("scheme, structure, words", [
    ("fsa", {}, "controller.p0=3 has no effect: controller fsa has no disturbance observer"),
    ("pi", {}, "controller pi has no disturbance observer, so its pole is never read: choose "
               "one of ['du', 'proposed']"),
    ("proposed", {"controller__disturbance": "finite_time"},
     "controller.p0=3 has no effect: it is the pole of the linear disturbance predictor, unused "
     "with controller.disturbance=finite_time: set controller.disturbance=sanz"),
])
def test_library_refuses_an_observer_pole_no_loop_reads(scheme, structure, words):
    fam = families.get("scalar")
    with pytest.raises(FpjaxInputError) as err:
        fam.make(scheme, {**MOTOR, "controller.p0": 3.0}, dt=0.01, h_max=1.5, **structure)
    assert words in str(err.value)
    assert "or leave controller.p0 unset" in str(err.value)


def test_the_default_pole_and_a_pole_the_loop_reads_pass():
    fam = families.get("scalar")
    fam.make("fsa", {**MOTOR, "controller.p0": 10.0}, dt=0.01, h_max=1.5)  # the default
    fam.make("proposed", {**MOTOR, "controller.p0": 3.0}, dt=0.01, h_max=1.5)
    fam.make("du", {**MOTOR, "controller.p0": 3.0}, dt=0.01, h_max=1.5)
    # the UAV's baseline [7] has the linear predictor (r = 0): its pole is read
    families.get("uav").make("sanz2017", {"controller.p0": 3.0}, dt=0.01, h_max=1.5)


def _sweep(**kw):
    from fpjax.studies import SweepSpec

    base = dict(family="scalar", scheme="fsa", values=MOTOR, T=2.0, chunk=4,
                structure={"dt": 0.01, "h_max": 1.5}, axes={"plant.h": ["values", 0.8, 1.0]},
                report={"enabled": False})
    base.update(kw)
    return SweepSpec(**base)


def test_a_sweep_refuses_a_swept_or_set_pole_and_keeps_a_carried_one():
    from fpjax.studies.sweep.plan import plan_sweep

    quiet = dict(log=lambda m: None)
    with pytest.raises(FpjaxInputError, match=r"controller.p0=\[1. 2.\] \(in axes or the base "
                                              r"values\) has no effect: controller fsa"):
        plan_sweep(_sweep(axes={"controller.p0": ["values", 1.0, 2.0]}), **quiet)
    with pytest.raises(FpjaxInputError, match="controller.p0=.* has no effect"):
        plan_sweep(_sweep(values={**MOTOR, "controller.p0": 1.0}), **quiet)
    # a preset's value carried for every scheme of a multirun is not refused ...
    p = plan_sweep(_sweep(values={**MOTOR, "controller.p0": 1.0}, carried=("controller.p0",)),
                   **quiet)
    assert p["design"].n == 2
    # ... and does not change the study's fingerprint
    assert p["fingerprint"] == plan_sweep(_sweep(values={**MOTOR, "controller.p0": 1.0},
                                                 carried=("controller.p0",),
                                                 name="other"), **quiet)["fingerprint"]
    # a swept pole is the user's even where a preset carries one
    with pytest.raises(FpjaxInputError, match="has no effect"):
        plan_sweep(_sweep(axes={"controller.p0": ["values", 1.0, 2.0]},
                          carried=("controller.p0",)), **quiet)


def test_cli_carries_the_config_files_pole_not_the_command_lines():
    from fpjax.cli.common import carried_presets

    fam = families.get("scalar")
    dist = "controller.disturbance"  # the disturbance predictor's choice is carried alike,
    r = "controller.r"  # its order, and the sine's frequency and phase
    sine = ("reference.omega", "reference.phase")
    assert carried_presets(fam, ["controller=pi", "study=classics"]) == (
        "controller.p0", dist, r, *sine)
    assert carried_presets(fam, ["controller=pi", "controller.p0=3"]) == (dist, r, *sine)
    assert carried_presets(fam, ["controller=pi", "++controller.p0=3"]) == (dist, r, *sine)
    assert carried_presets(fam, ["controller=pi"], swept=["controller.p0"]) == (dist, r, *sine)
    assert carried_presets(fam, ["controller=pi", f"{dist}=finite_time"]) == (
        "controller.p0", r, *sine)
    assert carried_presets(fam, ["controller=pi", "controller.r=3"]) == (
        "controller.p0", dist, *sine)
    assert carried_presets(fam, ["reference.omega=0.5"]) == ("controller.p0", dist, r,
                                                            "reference.phase")
    # one job of `-m controller=pi,du,proposed controller.p0=1`: the pole is for the whole run
    assert carried_presets(fam, ["controller=pi", "controller.p0=1"],
                           multirun=True) == ("controller.p0", dist, r, *sine)
    assert carried_presets(fam, ["controller=pi", "controller.p0=1"], swept=["controller.p0"],
                           multirun=True) == (dist, r, *sine)
    assert carried_presets(fam, ["controller.p0=1"], multirun=True) == (dist, r, *sine)


def test_a_study_file_pole_passes_for_every_controller_of_its_multirun(monkeypatch):
    """study=classics sets p0 = 1 for its observer-based schemes; its job for pi plans."""
    from fpjax.cli import sweep

    over = ["study=classics", "controller=pi", "T=2"]
    monkeypatch.setattr(sweep, "_overrides", lambda: over)
    cfg = _compose("classics", "controller=pi", "T=2", sweeps=True)
    spec, _ = sweep.build_spec(cfg)
    assert spec.values["controller.p0"] == 1.0 and "controller.p0" in spec.carried
    from fpjax.studies.sweep.plan import plan_sweep

    assert plan_sweep(spec, names=sweep.CONFIG_NAMES, log=lambda m: None)["design"].n > 0
    # the same job with the pole on its command line is refused
    monkeypatch.setattr(sweep, "_overrides", lambda: over + ["controller.p0=3"])
    cfg = _compose("classics", "controller=pi", "T=2", "controller.p0=3", sweeps=True)
    with pytest.raises(FpjaxInputError, match="controller.p0=.* has no effect: controller pi"):
        plan_sweep(sweep.build_spec(cfg)[0], names=sweep.CONFIG_NAMES, log=lambda m: None)


# -- the experiment runner: the same runs from Python and from fpjax-sim -----------------------
DCMOTOR = {"plant.a": -0.9090909090909091, "plant.b": 812.7272727272727, "plant.da_rel": -0.2,
           "plant.db_rel": 0.2, "disturbance.d": 5.0, "plant.h": 1.0,
           "reference.levels": [700.0], "reference.amp": 100.0, "reference.omega": 0.3}


@pytest.mark.slow
def test_python_runner_and_fpjax_sim_write_the_same_results(tmp_path):
    """fpjax-sim's config and an ExperimentSpec written by hand give the same metrics.json
    (but the wall times) and trajectory.npz (the loop of test_cli_sim's compare, reused)."""
    import json

    import numpy as np

    from fpjax.cli.sim import execute
    from fpjax.studies.experiment import ExperimentSpec, run_experiment

    cfg = _compose("sim", "T=3", "dt=0.01", "compare=[lechappe]", "record_every=5",
                   "plots=false")
    cli = execute(cfg, tmp_path / "cli", log=lambda *a: None)
    spec = ExperimentSpec(family="scalar", schemes=["lechappe"], values=DCMOTOR,
                          structure={"dt": 0.01, "h_max": 2.0}, T=3, record_every=5,
                          plots=False, describe={"plant.name": "dcmotor",
                                                 "reference.name": "sine"})
    py = run_experiment(spec, tmp_path / "py", log=lambda *a: None)
    assert [e["metrics"] for e in py] == [e["metrics"] for e in cli]
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("cli", "py"))
    for r in a["runs"] + b["runs"]:
        r.pop("wall_s")
    assert a == b
    assert (tmp_path / "cli" / "summary.md").read_text() == \
        (tmp_path / "py" / "summary.md").read_text()
    with np.load(tmp_path / "cli" / "trajectory.npz") as x, \
            np.load(tmp_path / "py" / "trajectory.npz") as y:
        assert set(x.files) == set(y.files)
        for k in x.files:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    # the same from a plain dict, without writing anything
    again = run_experiment(dict(family="scalar", schemes="lechappe", values=DCMOTOR,
                                structure={"dt": 0.01, "h_max": 2.0}, T=3, record_every=5),
                           log=lambda *a: None)
    assert again[0]["metrics"] == py[0]["metrics"]


@pytest.mark.parametrize("settings, words", [
    (dict(T=0), "T must be a finite number > 0"),
    (dict(record_every=-1), "record_every=-1 must be a whole number >= 0"),
    (dict(stability="maybe"), "stability=maybe must be true, false, auto"),
    (dict(schemes=["lechappe", "foo"]), "foo"),
    (dict(variants=[{"values": {}}]), "variants entries need a label"),
    (dict(variants=[{"label": "x", "controller": {}}]), "unknown key(s) ['controller']"),
    (dict(values={**DCMOTOR, "plant.hh": 1.0}), "plant.hh"),
    (dict(schemes=["fsa", "lechappe"],
          variants=[{"label": "slow", "schemes": ["lechappe"], "values": {"plant.h": 5.0}}]),
     "[in run lechappe [slow]]"),
    (dict(schemes="fsa", values={**DCMOTOR, "controller.p0": 3.0}),
     "controller.p0=3 has no effect: controller fsa has no disturbance observer"),
])
def test_python_runner_refuses_bad_settings_before_compiling(settings, words, tmp_path,
                                                            caplog):
    import logging

    import jax

    from fpjax.studies.experiment import run_experiment

    from fpjax.studies.experiment import prepare

    base = dict(family="scalar", schemes="lechappe", values=DCMOTOR, T=3, record_every=5,
                structure={"dt": 0.01, "h_max": 2.0})
    # building the valid base's params runs (and compiles, in a fresh process) JAX's eager
    # one-operation programs; what must not compile is a simulation
    prepare({**base, "schemes": ["fsa", "lechappe"]}, None, lambda *a: None)
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            with pytest.raises(FpjaxInputError) as err:
                run_experiment({**base, **settings}, tmp_path / "out", log=lambda *a: None,
                               note=lambda *a: None)
    finally:
        jax.config.update("jax_log_compiles", False)
    assert words in str(err.value), str(err.value)
    assert not any("Compiling" in r.getMessage() for r in caplog.records), "compiled first"
    assert not (tmp_path / "out").exists()


def test_variants_are_planned_as_the_family_says():
    from fpjax.studies.experiment import plan_runs

    var = [{"label": "slow", "values": {"controller.p0": 1.0}}]
    lti = plan_runs(dict(family="scalar", schemes=["lechappe", "proposed"], values=DCMOTOR,
                         variants=var))
    assert [r["label"] for r in lti] == ["lechappe", "proposed [slow]"]
    assert lti[1]["values"]["controller.p0"] == 1.0
    uav = plan_runs(dict(family="uav", schemes=["proposed", "sanz2017"], variants=var))
    assert [r["label"] for r in uav] == ["proposed", "proposed [slow]", "sanz2017",
                                         "sanz2017 [slow]"]
    notes = []
    one = plan_runs(dict(family="uav", schemes="lechappe"), log=notes.append)
    assert [r["scheme"] for r in one] == ["proposed"] and "runs 'proposed'" in notes[0]
    # a variant that reaches none of the compared schemes is said, not dropped in silence
    notes = []
    for schemes, v in ((["lechappe"], var[0]), (["proposed"], {**var[0], "schemes": ["du"]})):
        runs = plan_runs(dict(family="scalar", schemes=schemes, values=DCMOTOR, variants=[v]),
                         log=notes.append)
        assert [r["label"] for r in runs] == schemes
    assert len(notes) == 2 and all("variant 'slow' runs none of the compared schemes" in m
                                   and "not run" in m for m in notes)
    assert "['du', 'proposed']" in notes[0] and "['du']" in notes[1]


def test_fpjax_sim_and_fpjax_tune_refuse_a_pole_set_on_their_command_line(monkeypatch):
    """controller=fsa controller.p0=3 is refused before compiling; the same pole carried by a
    config file (tune.yaml's p0 = 2 for every scheme) is not."""
    from fpjax.cli import common, sim
    from fpjax.studies import experiment, tune

    cfg = _compose("sim", "controller=fsa", "controller.p0=3", "T=3", "dt=0.01")
    spec = sim.spec_from_cfg(cfg, overrides=["controller=fsa", "controller.p0=3"])
    with pytest.raises(FpjaxInputError, match="controller.p0=3 has no effect: controller fsa"):
        experiment.prepare(spec, sim.CONFIG_NAMES, log=lambda m: None)
    spec = sim.spec_from_cfg(cfg, overrides=["controller=fsa"])  # a file's value: carried
    experiment.prepare(spec, sim.CONFIG_NAMES, log=lambda m: None)
    # a compare where one scheme reads the pole: not refused
    cmp = _compose("sim", "compare=[fsa,du]", "controller.p0=3", "T=3", "dt=0.01")
    experiment.prepare(sim.spec_from_cfg(cmp, overrides=["controller.p0=3"]), sim.CONFIG_NAMES,
                       log=lambda m: None)

    from fpjax.cli.tune import NAMES, spec_from_cfg

    over = ["controller=pi", "T=2", "tune.steps=2", "tune.batch=2", "eval.n=2", "plots=false"]
    monkeypatch.setattr(common, "command_line_overrides", lambda: over)
    tune.prepare(spec_from_cfg(_compose("tune", *over)), NAMES)  # tune.yaml's p0 = 2
    over = over + ["controller.p0=3"]
    monkeypatch.setattr(common, "command_line_overrides", lambda: over)
    with pytest.raises(FpjaxInputError, match="controller.p0=3 has no effect: controller pi"):
        tune.prepare(spec_from_cfg(_compose("tune", *over)), NAMES)
