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
    assert carried_presets(fam, ["controller=pi", "study=classics"]) == ("controller.p0",)
    assert carried_presets(fam, ["controller=pi", "controller.p0=3"]) == ()
    assert carried_presets(fam, ["controller=pi", "++controller.p0=3"]) == ()
    assert carried_presets(fam, ["controller=pi"], swept=["controller.p0"]) == ()


def test_a_study_file_pole_passes_for_every_controller_of_its_multirun(monkeypatch):
    """study=classics sets p0 = 1 for its observer-based schemes; its job for pi plans."""
    from fpjax.cli import sweep

    over = ["study=classics", "controller=pi", "T=2"]
    monkeypatch.setattr(sweep, "_overrides", lambda: over)
    cfg = _compose("classics", "controller=pi", "T=2", sweeps=True)
    spec, _ = sweep.build_spec(cfg)
    assert spec.values["controller.p0"] == 1.0 and spec.carried == ("controller.p0",)
    from fpjax.studies.sweep.plan import plan_sweep

    assert plan_sweep(spec, names=sweep.CONFIG_NAMES, log=lambda m: None)["design"].n > 0
    # the same job with the pole on its command line is refused
    monkeypatch.setattr(sweep, "_overrides", lambda: over + ["controller.p0=3"])
    cfg = _compose("classics", "controller=pi", "T=2", "controller.p0=3", sweeps=True)
    with pytest.raises(FpjaxInputError, match="controller.p0=.* has no effect: controller pi"):
        plan_sweep(sweep.build_spec(cfg)[0], names=sweep.CONFIG_NAMES, log=lambda m: None)
