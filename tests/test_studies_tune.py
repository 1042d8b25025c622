"""fpjax.studies.tune: tuning from Python without Hydra, the same run as fpjax-tune, the
varying-delay knobs in the tuning batch, the UAV family, and bad tuning input refused before
anything compiles with the setting and the fix named."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from fpjax import families

from fpjax.studies import tune as st
from fpjax.validate import FpjaxInputError

A, B = -0.9090909090909091, 812.7272727272727  # configs/plant/dcmotor.yaml, as written

# The scenario of configs/tune.yaml with plant=dcmotor, reference=sine, disturbance=constant,
# written out by hand (the CLI reads the same from its config).
DCMOTOR = {"plant.a": A, "plant.b": B, "plant.da_rel": -0.2, "plant.db_rel": 0.2, "plant.h": 1.0,
           "disturbance.d": 5.0, "reference.levels": [700.0], "reference.amp": 100.0,
           "reference.omega": 0.3, "controller.p0": 2.0,
           "controller.h": 1.0}  # the config's ĥ: ${plant.h}


def _compose(overrides):
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir

    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose("tune", overrides=overrides)


def _compose_sim(overrides):
    from hydra import compose, initialize_config_dir

    from fpjax.cli.paths import config_dir

    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose("sim", overrides=overrides)


def test_import_does_not_import_hydra():
    code = ("import sys, fpjax.studies.tune; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('hydra', 'omegaconf')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def _small(**over):
    kw = dict(family="scalar", scheme="pi", values=DCMOTOR,
              structure={"dt": 0.01, "h_max": 2.0, "controller.r": 1},
              params={"controller.kp": {}, "controller.ki": {}},
              ranges={"plant.da_rel": (-0.3, 0.3), "plant.db_rel": (-0.3, 0.3),
                      "plant.h": (0.8, 1.2), "disturbance.d": (0.0, 10.0)},
              T=2.0, steps=2, batch=2, log_every=0, plots=False, eval=st.EvalSpec(n=2),
              carried=("controller.p0", "controller.r"))  # tune.yaml's p0 = 2 and r = 1,
    # carried for every scheme
    kw.update(over)
    return st.TuneSpec(**kw)


CLI_SMALL = ["controller=pi", "T=2", "tune.steps=2", "tune.batch=2", "eval.n=2",
             "tune.log_every=0", "tune.uncertainty.ranges.plant.h=[0.8,1.2]", "plots=false"]


def test_cli_config_reads_into_the_same_spec():
    """What the app reads from its config is the run written by hand above: the same checked
    settings, base scenario, tuned knobs (initial values by the double-pole rule), ranges."""
    from fpjax.cli.tune import NAMES, spec_from_cfg

    P = st.prepare(spec_from_cfg(_compose(CLI_SMALL)), NAMES)
    Q = st.prepare(_small())
    assert {**P["settings"], "eval": None} == {**Q["settings"], "eval": None}
    assert P["eval"] == Q["eval"] == {"n": 2, "seed": 1000003, "dt": 0.01, "T": 2.0, "chunk": 256}
    assert P["structure"] == Q["structure"] and P["specs"] == Q["specs"]
    assert P["ranges"] == Q["ranges"] and P["sampler"] == Q["sampler"]
    assert P["block"] == Q["block"] > 0
    assert set(P["base"]) == set(Q["base"])
    for k, v in Q["base"].items():
        assert np.array_equal(np.asarray(P["base"][k], float), np.asarray(v, float)), k
    assert Q["specs"][0].init == pytest.approx((2.0 + A) / B, rel=1e-15)


@pytest.mark.slow
def test_small_tuning_run_same_from_python_and_from_the_cli(tmp_path):
    """A small tuning run both ways: fpjax-tune's config and a TuneSpec written by hand give
    the identical loss history, tuned values, held-out metrics and tuned file."""
    from fpjax.cli.tune import run_cfg

    obj_cli = run_cfg(_compose(CLI_SMALL), tmp_path / "cli")
    res = st.run_tune(_small(), tmp_path / "py")
    hist = [json.loads((tmp_path / d / "history.json").read_text()) for d in ("cli", "py")]
    assert hist[0]["loss"] == hist[1]["loss"] == res["history"]["loss"]
    assert len(hist[0]["loss"]) == 2 and hist[0]["final"] == hist[1]["final"]
    assert obj_cli == res["objective"]
    met = [json.loads((tmp_path / d / "metrics_before_after.json").read_text())
           for d in ("cli", "py")]
    assert met[0]["before"] == met[1]["before"] and met[0]["after"] == met[1]["after"]
    assert ((tmp_path / "cli/tuned/tuned.yaml").read_text()
            == (tmp_path / "py/tuned/tuned.yaml").read_text())
    # evaluate() of the tuned values is the held-out "after" of the run
    summ, per = st.evaluate(_small(), res["tuned"])
    assert summ == met[1]["after"] and per["cost"].shape == (2,)


def test_the_end_objective_is_on_the_first_steps_scenarios(tmp_path):
    """With fresh draws per step, "objective on the first batch A -> B" compares the same
    scenarios: a step too small to move the gains ends where it began (it was another batch:
    20 % apart with nothing changed)."""
    res = st.run_tune(_small(steps=1, optimizer=st.OptimizerSpec(learning_rate=1e-12),
                             ranges={"plant.h": (0.5, 1.5), "plant.db_rel": (-0.3, 0.3)}),
                      tmp_path, log=None)
    h = res["history"]
    np.testing.assert_allclose(h["objective_first_batch_end"], h["loss"][0], rtol=1e-6)


def test_a_training_bound_every_scenario_leaves_is_refused(tmp_path):
    with pytest.raises(FpjaxInputError, match=r"every one of the 2 training scenarios of the "
                                              r"first batch leaves the training bound "
                                              r"\(train_bound=10\).*raise train_bound"):
        st.run_tune(_small(train_bound=10.0), tmp_path, log=None)


def test_objective_same_from_python_and_from_the_cli(tmp_path):
    """mode=evaluate (the Optuna task function) and objective() of the hand-written spec: the
    same number from one compiled objective (cached across calls)."""
    from fpjax.cli.tune import run_cfg

    over = ["mode=evaluate", "tune.cap=1000", "tune.fresh=false"]
    a = run_cfg(_compose(CLI_SMALL + over), tmp_path)
    n = len(st._CACHE)
    b = st.objective(_small(cap=1000.0, fresh=False), log=None)
    assert len(st._CACHE) == n  # the same structure: no second compilation
    assert np.isfinite(a) and a == b
    rec = json.loads((tmp_path / "objective.json").read_text())
    assert rec["objective"] == a
    c = st.objective(_small(cap=1000.0, fresh=False),
                     {"controller.kp": 2 * (2.0 + A) / B}, log=None)
    assert c != a


def test_varying_delay_knobs_reach_the_tuning_batch(tmp_path):
    """plant.delay.varying=true: the delay profile of the config is in every training
    scenario (and the objective runs on the varying-delay loop)."""
    from fpjax import tune as tu
    from fpjax.cli.tune import NAMES, run_cfg, spec_from_cfg

    over = CLI_SMALL + ["plant.delay.varying=true", "plant.delay.amp=0.15",
                        "plant.delay.period=3", "plant.delay.jitter=0.01", "plant.delay.seed=7"]
    P = st.prepare(spec_from_cfg(_compose(over)), NAMES)
    assert P["block"] == 0 and P["structure"]["plant.delay.varying"] is True
    import jax

    cols = tu.sample_columns(P["sampler"], jax.random.PRNGKey(0), 3, P["lo"], P["hi"])
    batch = P["family"].make_batch({**tu.base_arrays(P["train_base"]), **cols},
                                   P["dtype"])
    assert np.allclose(np.asarray(batch.delay_profile.amp), 0.15)
    assert np.allclose(np.asarray(batch.delay_profile.period), 3.0)
    assert np.all(np.asarray(batch.delay_profile.key)[:, 1] == 7)
    f = [run_cfg(_compose(o + ["mode=evaluate", "tune.cap=1000", "tune.fresh=false"]),
                 tmp_path / str(i)) for i, o in enumerate((over, over[:-4] + over[-3:]))]
    assert all(np.isfinite(f)) and f[0] != f[1]  # the amplitude changes the objective


UAV = ["plant=uav", "T=2", "tune.batch=2", "mode=evaluate", "tune.cap=100", "tune.fresh=false"]


def test_uav_preset_tunes_the_uav_gains():
    """fpjax-tune plant=uav reads the UAV's preset (configs/tune/plant/uav.yaml): its gains over
    its uncertainty, the scalar plants' entries removed."""
    from fpjax.cli.tune import spec_from_cfg

    spec = spec_from_cfg(_compose(UAV))
    assert families.get(spec.family).name == "uav" and set(spec.params) == {
        "plant.control.k1p", "plant.control.k1d", "plant.control.k2p", "plant.control.k2d"}
    assert set(spec.ranges) == {"plant.h", "plant.mass_rel", "plant.inertia_rel",
                                "plant.disturbance.scale"}
    spec = spec_from_cfg(_compose(UAV + ["+tune.params.controller.p0={}"]))
    assert "controller.p0" in spec.params
    spec = spec_from_cfg(_compose(UAV + ["+tune.params.controller.kp={}"]))
    with pytest.raises(FpjaxInputError, match="controller.kp is not a setting of plant "
                                              "family uav; choose from .*plant.control.k1p"):
        st.prepare(spec)


@pytest.mark.slow
def test_uav_tuning_runs_through_the_cli(tmp_path):
    """fpjax-tune plant=uav: the UAV's gains through the tuning objective (fpjax.tune builds
    the family's batches)."""
    from fpjax.cli.tune import run_cfg

    obj = run_cfg(_compose(UAV), tmp_path)
    assert np.isfinite(obj) and obj < 1e300


# fpjax-tune on the state-space plants (configs/tune/plant/<plant>.yaml): the pole-placement
# rate over each plant's own uncertainty, the scalar plants' knobs removed
SS_PRESETS = {
    "servo": {"plant.h", "plant.dA_rel.1.1", "plant.dB_rel.1.0"},
    "unstable2": {"plant.h", "plant.dA_rel.1.0", "plant.dB_rel.1.0"},
    "dcmotor_ss": {"plant.da_rel", "plant.db_rel", "plant.h", "disturbance.d"},
}


@pytest.mark.parametrize("plant", sorted(SS_PRESETS))
def test_state_space_presets_tune_the_pole_placement_rate(plant):
    from fpjax.cli.tune import spec_from_cfg

    spec = spec_from_cfg(_compose([f"plant={plant}"]))
    assert families.get(spec.family).name == "statespace"
    assert set(spec.params) == {"controller.lam"} and set(spec.ranges) == SS_PRESETS[plant]
    P = st.prepare(spec)  # every default of the preset is a setting of this plant
    assert [s.knob for s in P["specs"]] == ["controller.lam"]


def test_a_scheme_chosen_by_name_is_named_in_its_tuned_file():
    """fpjax-tune plant=uav controller.name=sanz2017: the scheme has no config of its own, so
    the tuned file selects the composed one and names the scheme (it named a config that does
    not exist)."""
    from fpjax.cli.tune import spec_from_cfg

    spec = spec_from_cfg(_compose(UAV + ["controller.name=sanz2017",
                                         "+tune.params.controller.p0={}"]))
    spec = dataclasses.replace(spec, controller_config="proposed", plant_config="uav")
    P = st.prepare(spec)
    text = st.tuned_yaml(P, {"controller.p0": 11.0}, "note")
    assert "  - override /controller: proposed\n" in text
    assert "controller:\n  name: sanz2017\n  p0: 11.0\n" in text


def test_the_tuned_file_names_the_plant_choice_of_the_hydra_run(monkeypatch):
    from types import SimpleNamespace

    from fpjax.cli import tune as cli_tune

    assert cli_tune._plant_choice() is None  # no Hydra run: the family's own, if any
    run = SimpleNamespace(runtime=SimpleNamespace(choices={"plant": "servo"}))
    monkeypatch.setattr(cli_tune.HydraConfig, "get", staticmethod(lambda: run))
    assert cli_tune._plant_choice() == "servo"


@pytest.mark.slow
def test_state_space_tuned_file_names_its_plant_and_runs_in_fpjax_sim(tmp_path, monkeypatch):
    """fpjax-tune plant=servo (tiny): the tuned file selects the servo (the run's plant
    choice), and fpjax-sim runs it there with the tuning scenario's reference."""
    from fpjax.cli import sim as sim_cli
    from fpjax.cli import tune as cli_tune

    monkeypatch.setattr(cli_tune, "_plant_choice",  # as in a Hydra run
                        lambda group="plant": "servo" if group == "plant" else None)
    small = ["plant=servo", "T=0.6", "tune.steps=1", "tune.batch=2", "eval.n=2",
             "tune.log_every=0", "plots=false"]
    assert np.isfinite(cli_tune.run_cfg(_compose(small), tmp_path))
    text = (tmp_path / "tuned" / "tuned.yaml").read_text()
    assert "  - override /plant: servo\n" in text and "lam:" in text
    scfg = _compose_sim(["+tuned=tuned", f"hydra.searchpath=[file://{tmp_path}]",
                         "disturbance=none", "reference=steps", "reference.levels=[0.0,1.0]",
                         "reference.times=[0.5]", "h_max=0.2", "T=0.6", "record_every=0",
                         "plots=false"])
    assert scfg.plant.name == "servo"
    entries = sim_cli.execute(scfg, tmp_path / "sim")
    assert entries[0]["settings"]["controller.lam"] == pytest.approx(
        float(text.split("lam:")[1].split()[0]))


def _err(overrides, match):
    from fpjax.cli.tune import run_cfg

    with pytest.raises(FpjaxInputError, match=match):
        run_cfg(_compose(overrides), "/nonexistent/never-written")


BAD = [
    (["tune.steps=abc"], r"tune\.steps='abc' must be a whole number >= 1.*tune\.steps=60"),
    (["tune.steps=0"], r"tune\.steps=0 must be a whole number >= 1"),
    (["tune.batch=2.5"], r"tune\.batch=2\.5 must be a whole number"),
    (["tune.optimizer.learning_rate=-0.05"],
     r"tune\.optimizer\.learning_rate=-0\.05 must be a finite number > 0.*climb"),
    (["tune.optimizer.learning_rate=0"], r"tune\.optimizer\.learning_rate=0 must be .*> 0"),
    (["eval.n=0"], r"eval\.n=0 must be a whole number >= 1.*eval\.n=256"),
    (["eval.dt=0"], r"eval\.dt=0 must be a finite number > 0"),
    (["eval.T=-1"], r"eval\.T=-1 must be a finite number > 0"),
    (["eval.chunk=0"], r"eval\.chunk=0 must be a whole number >= 1"),
    (["eval.T=0.001"], r"eval\.T=0\.001 is shorter than one step"),
    (["controller=pi", "tune/params=gains_observer"],
     r"tune\.params\.controller\.p0: controller pi has no disturbance observer.*no effect"),
    (["controller=lechappe", "tune/params=gains_observer"], r"lechappe has no disturbance"),
    (["tune/params=gains_observer", "controller.disturbance=finite_time"],
     r"controller\.p0 .* unused with controller\.disturbance=finite_time"),
    (["tune/params=gains_finite_time"], r"controller\.ft\.L .* unused with controller\."
                                        r"disturbance=sanz"),
    (["tune.alpha=1"], r"tune\.alpha=1 must be .*>= 0 and < 1"),
    (["tune.alpha=-0.1"], r"tune\.alpha=-0\.1 must be"),
    (["+tune.params.controller.kq={}"],
     r"controller\.kq is not a setting of plant family scalar; choose from .*controller\.kp"),
    (["+tune.params.estimator.k1={}"], r"estimator\.k1 exists only with an online delay"),
    (["+tune.uncertainty.ranges.plant.hh=[0,1]"], r"ranges\.plant\.hh: plant\.hh is not"),
    (["tune.optimizer.name=adamm"], r"tune\.optimizer\.name=adamm: optax has no optimiser"),
    (["tune.optimizer.schedule=foo"], r"tune\.optimizer\.schedule=foo"),
    (["tune.risk=worst"], r"tune\.risk=worst is unknown"),
    (["+tune.uncertainty.ranges.controller.h=[0.8,1.2]"],
     r"tune\.uncertainty\.ranges\.controller\.h draws the model delay, while "
     r"tune\.uncertainty\.hhat_follows_h=true"),
    (["+tune.params.sim.bound={}"], r"tune\.params\.sim\.bound: sim\.bound is a run setting .* "
                                    r"gradient in it is zero"),
    (["tune.tau=5"], r"tune\.tau=5 has no effect with tune\.risk=cvar.*set tune\.risk=lse"),
    (["tune.sigma_margin=1"], r"tune\.sigma_margin=1 has no effect with tune\.sigma_weight=0"),
    (["+tune.optimizer.kwargs.foo=1"], r"tune\.optimizer\.kwargs\.foo: optax\.adam takes no "
                                       r"argument 'foo'; its arguments: \[.*'b1'"),
    (["tune/optimizer=sgd", "tune.optimizer.kwargs.momentum=nan"],
     r"tune\.optimizer\.kwargs\.momentum=nan must be finite"),
    (["tune.seed=-1"], r"tune\.seed=-1 must be a whole number >= 0"),
    (["tune.scenario_chunk=3"], r"tune\.scenario_chunk=3 must divide tune\.batch=128"),
    (["sim.block=2.5"], r"sim\.block=2\.5 must be a whole number >= 0 or auto"),
    (["tune.uncertainty.ranges.plant.h=[0.5,3.0]"], r"beyond h_max=2"),
    (["tune.uncertainty.ranges.plant.h=[1.5,0.5]"], r"low <= high"),
    (["tune.sigma_weight=1", "T=4"], r"T=4 is too short to measure the growth rate.*"
                                     r"tune\.sigma_weight=0"),
    (["mode=evaluate"], r"needs an explicit tune\.cap"),
    (["+tune.params.controller.lam={}", "controller.kp=0.001", "controller.ki=0.001"],
     r"controller\.lam only sets the PI gains by the double-pole rule"),
    (["tune.params.controller.kp.transform=exp"], r"tune\.params\.controller\.kp\.transform="),
    (["~tune.params.controller.kp", "+tune.params.controller.kp={transform:identity,low:0.001,"
      "high:0.002}"], r"controller\.kp: low/high bound the value only with transform sigmoid"),
]


@pytest.mark.parametrize("overrides,match", BAD, ids=[" ".join(o) for o, _ in BAD])
def test_bad_tuning_input_is_refused_before_compiling(overrides, match):
    _err(overrides, match)


def test_library_messages_name_the_spec_fields():
    for over, match in (({"steps": 0}, r"^steps=0 must"), ({"batch": 2.5}, r"^batch=2\.5"),
                        ({"eval": st.EvalSpec(chunk=0)}, r"^eval\.chunk=0"),
                        ({"optimizer": {"learning_rate": -1}}, r"^optimizer\.learning_rate"),
                        ({"optimizer": {"lr": 1}}, r"optimizer: unknown setting\(s\) \['lr'\]"),
                        ({"params": {}}, r"nothing to tune.*params\.controller\.kp"),
                        ({"ranges": {"plant.h": (0.5, 3.0)}}, r"^ranges\.plant\.h reaches"),
                        ({"ranges": {"sim.tail_fraction": (0.0, 1.0)}},
                         r"^sim\.tail_fraction=0 \(in ranges\.sim\.tail_fraction\) must be > 0"
                         r".*: change the bounds of ranges\.sim\.tail_fraction$"),
                        ({"params": {"controller.fsp.tf": {}}},
                         r"controller\.fsp\.tf is a setting of scheme filtered_smith"),
                        ({"params": {"controller.kp": {"init": -1.0}}},
                         r"^params\.controller\.kp: transform log .* init must be > 0")):
        with pytest.raises(FpjaxInputError, match=match):
            st.prepare(_small(**over))


def test_family_capabilities_not_names_shape_the_tuning_study():
    """The tuning study asks the family, never its name: the double-pole rule's rate is the
    scalar family's ``rule_knobs`` and the plant a tuned config pins its ``plant_config``
    (both kept by the family with a scheme's own knobs)."""
    scalar, uav = families.get("scalar"), families.get("uav")
    assert st._rule_inert(uav, "controller.lam", {}, []) is None
    assert st._rule_inert(scalar, "controller.lam", {"controller.kp": 1.0}, []) is None
    assert "double-pole rule" in st._rule_inert(scalar, "controller.lam", {"controller.kp": 1.0},
                                                ["controller.ki"])
    for fam, scheme, pinned in ((scalar, "filtered_smith", None), (uav, "proposed", "uav")):
        assert fam.for_scheme(scheme).plant_config == pinned
        P = {"family": fam.for_scheme(scheme), "scheme": scheme,
             "structure": {"controller.r": 2, "controller.gain_rule": "binomial",
                           "controller.disturbance": "sanz"}}
        text = st.tuned_yaml(P, {"controller.p0": 3.0}, "test")
        assert ("override /plant: uav" in text) == (pinned == "uav"), text


def test_tuned_config_pins_the_controller_settings_it_was_tuned_with():
    """tuned.yaml carries the controller's other settings of the tuning run (tune.yaml's
    observer pole p0 = 2, not the scheme config's own), those the loop reads: not p0 for a
    scheme without a disturbance observer, not the finite-time gains with the linear
    predictor, not the model delay, tuned values as tuned."""
    import yaml

    fam = families.get("scalar")
    base = fam.complete({"plant.a": -0.9, "plant.b": 800.0, "plant.h": 1.0,
                         "reference.levels": [700.0], "controller.p0": 2.0,
                         "controller.h": 1.2})
    structure = {"controller.r": 1, "controller.gain_rule": "binomial",
                 "controller.disturbance": "sanz"}
    for scheme, has_p0 in (("proposed", True), ("lechappe", False)):
        P = {"family": fam, "scheme": scheme, "structure": structure, "train_base": base}
        ctl = yaml.safe_load(st.tuned_yaml(P, {"controller.kp": 1e-3, "controller.ki": 2e-3},
                                           "test"))["controller"]
        assert ctl["kp"] == 1e-3 and ctl["ki"] == 2e-3 and ctl["r"] == 1
        assert ("p0" in ctl) == has_p0 and ctl.get("p0", 2.0) == 2.0
        assert "ft" not in ctl and "h" not in ctl and "h_ratio" not in ctl


def test_barrier_scale_comes_from_the_scenarios_that_did_not_diverge():
    """cap and tau scale with the median initial cost of the scenarios that did not diverge:
    a diverged scenario's tracking cost stops at its divergence (near 0 when it diverges
    early), and where most diverge it would make the barrier worth nothing."""
    from fpjax.studies.tune import _scales

    st = {"cap": None, "tau": None, "cap_factor": 10.0}
    J0 = np.array([1e-15] * 9 + [2.0, 4.0, 6.0])
    div = np.array([True] * 9 + [False] * 3)
    cap, tau = _scales(st, J0, div)
    assert cap == pytest.approx(40.0) and tau == pytest.approx(0.4)
    assert _scales(st, J0)[0] == pytest.approx(1e-14)  # (without the flags: every cost)
    assert _scales({**st, "cap": 3000.0, "tau": 3.0}, J0, div) == (3000.0, 3.0)


def test_tuned_config_of_an_imported_scheme_names_it_by_its_import_path(monkeypatch):
    """A scheme the CLI imported (``controller._target_``) has no controller config to
    override: tuned.yaml names it by the same import path (``fpjax-sim --config-dir <run>
    +tuned=tuned`` then finds it); a scheme known by name keeps the override."""
    import yaml

    from fpjax import schemes

    monkeypatch.setattr(schemes, "_IMPORTED", {})
    fam = families.get("scalar")
    P = {"family": fam, "scheme": "smith", "structure": {
        "controller.r": 1, "controller.gain_rule": "binomial", "controller.disturbance": "sanz"}}
    assert "override /controller: smith" in st.tuned_yaml(P, {"controller.kp": 1e-3}, "t")
    schemes.resolve("fpjax.schemes.classic.smith:SMITH")
    text = st.tuned_yaml(P, {"controller.kp": 1e-3}, "t")
    assert "override /controller" not in text
    assert yaml.safe_load(text)["controller"]["_target_"] == "fpjax.schemes.classic.smith:SMITH"
