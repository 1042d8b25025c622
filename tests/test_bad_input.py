"""Bad input, as a new user types it, gets a clear message naming the setting and the fix,
before anything compiles (and nothing is written). One row per kind of mistake."""
import logging
import re
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

from fpjax.cli.paths import config_dir
from fpjax.validate import FpjaxInputError

FIX = re.compile(r"\b(set|raise|lower|use|choose|remove|give|shorten|must|needs?|is not|"
                 r"is unknown|supports)\b")

SIM = [
    (['dt=0'], 'dt'),
    (['dt=-1'], 'dt'),
    (['dt=abc'], 'dt'),
    (['dt=nan'], 'dt'),
    (['dt=inf'], 'dt'),
    (['T=0'], 'T'),
    (['T=-1'], 'T'),
    (['T=abc'], 'T'),
    (['T=1e-5'], 'shorter than one step'),
    (['T=1e12'], 'more than a run can count'),
    (['h_max=0'], 'h_max'),
    (['h_max=-1'], 'h_max'),
    (['h_max=abc'], 'h_max'),
    (['h_max=1e7'], 'h_max=1e+07 at dt=0.001 needs a delay buffer'),
    (['record_every=-1'], 'record_every'),
    (['record_every=2.5'], 'record_every'),
    (['record_every=abc'], 'record_every'),
    (['T=0.05', 'record_every=100'], 'record_every=100 is more than the run\'s 50 step(s)'),
    (['plant=uav', 'controller=proposed', 'T=0.05', 'record_every=100'],
     'record_every=100 is more than the run\'s'),
    (['dtype=float16'], 'dtype'),
    (['plots=maybe'], 'plots'),
    (['compare=[lechappe,foo]'], "unknown controller 'foo'"),
    (['compare=[lechappe,lechappe]'], "the compared schemes ['lechappe', 'lechappe'] name ['lechappe'] twice"),
    (['experiment=paper_dcmotor_sine', 'variants=[{label: a, controller: {p0: 1}}, {label: a, controller: {p0: 2}}]'], "label(s) ['a'] used twice"),
    (['compare=[]'], 'compare'),
    (['compare=lechappe'], 'compare'),
    (['variants=[{foo:1}]'], 'variants entries need a label'),
    (['variants=5'], 'variants=5 must be a list'),
    (['controller.r=abc'], 'controller.r'),
    (['controller.r=1.5'], 'controller.r'),
    (['controller.r=-1'], 'controller.r'),
    (['controller.r=99'], 'controller.r'),
    (['controller.gain_rule=foo'], 'controller.gain_rule'),
    (['controller=proposed', 'controller.disturbance=levant'], 'controller.disturbance'),
    (['controller=proposed', 'controller.p0=0'], 'controller.p0'),
    (['controller=proposed', 'controller.p0=-1'], 'controller.p0'),
    (['controller=proposed', 'controller.p0=abc'], 'controller.p0'),
    (['controller.kp=abc'], 'controller.kp'),
    (['controller.lam=abc'], 'controller.lam'),
    (['controller.h=-1'], 'controller.h'),
    (['controller.h=5'], 'controller.h'),
    (['controller.h=nan'], 'controller.h'),
    (['plant.h=-1'], 'plant.h'),
    (['plant.h=5'], 'plant.h'),
    (['plant.h=abc'], 'plant.h'),
    (['plant.h=nan'], 'plant.h'),
    (['plant.h=true'], 'plant.h'),
    (['plant.a=abc'], 'plant.a'),
    (['plant.a=nan'], 'plant.a'),
    (['plant.b=0'], 'plant.b'),
    (['plant.b=abc'], 'plant.b'),
    (['plant.da_rel=abc'], 'plant.da_rel'),
    (['disturbance.d=abc'], 'disturbance.d'),
    (['disturbance.d=inf'], 'disturbance.d'),
    (['plant.x0=[1,2]'], 'plant.x0'),
    (['reference.levels=[]'], 'reference.levels is empty'),
    (['reference.levels=abc'], 'reference.levels'),
    (['reference.levels=[1,abc]'], 'reference.levels'),
    (['reference=steps', 'reference.times=[2]'], 'reference.times has 1 entries for 3 level(s)'),
    (['reference=steps', 'reference.times=[40,20]'], 'reference.times=[40,20] must be increasing'),
    (['reference.times=abc'], 'reference.times'),
    (['reference.amp=abc'], 'reference.amp'),
    (['reference.omega=nan'], 'reference.omega'),
    (['sim.bound=0'], 'sim.bound'),
    (['sim.bound=-1'], 'sim.bound'),
    (['sim.tail_fraction=0'], 'sim.tail_fraction'),
    (['sim.tail_fraction=2'], 'sim.tail_fraction'),
    (['sim.stability=maybe'], 'sim.stability'),
    (['sim.stability=true', 'T=5'], 'T=5 is too short to measure the growth rate'),
    (['estimator=gradient', 'estimator.gamma=-1'], 'estimator.gamma'),
    (['estimator=gradient', 'estimator.l=1e6'], 'estimator.l'),
    (['estimator=timestamp', 'estimator.lag=-1'], 'estimator.lag=-1 must be >= 0'),  # a number
    (['estimator=gradient', 'estimator.h_min=3'], 'estimator.h_max (2) must be > estimator.h_min (3)'),
    (['plant.delay.varying=maybe'], 'plant.delay.varying'),
    (['plant.delay.varying=true', 'plant.delay.period=0'], 'plant.delay.period'),
    (['plant.delay.varying=true', 'plant.delay.seed=-1'], 'plant.delay.seed'),
    (['plant.delay.varying=true', 'plant.delay.seed=1.5'], 'plant.delay.seed'),
    (['plant.delay.varying=true', 'plant.delay.levels=[1,1.5]', 'plant.delay.times=[20,10]'], 'plant.delay.times'),
    (['plant.delay.varying=true', 'plant.delay.levels=[1]', 'plant.delay.times=[]'], 'need one time per level'),
    (['plant.delay.varying=true', 'plant.delay.walk=-1'], 'plant.delay.walk and plant.delay.walk_bound must be >= 0'),
    (['plant.delay.varying=true', 'plant.delay.amp=5'], 'the time-varying delay can reach 6 s'),
    (['plant.delay.varying=true', 'plant.delay.jitter=-0.1'], 'plant.delay.jitter'),
    # settings that were ignored without a word
    (['plant.delay.amp=0.1'], 'plant.delay.amp=0.1 has no effect without a time-varying true delay: set plant.delay.varying=true'),
    (['plant.delay.levels=[1.5]', 'plant.delay.times=[5]'], 'plant.delay.levels=[1.5] has no effect without a time-varying'),
    (['plant.delay.walk=0.1', 'plant.delay.walk_bound=0.2'], 'plant.delay.walk=0.1 has no effect without'),
    (['plant.delay.varying=true', 'plant.delay.rate=0.01', 'plant.delay.ramp_start=5', 'plant.delay.ramp_end=2'], 'plant.delay.ramp_end=2 is before plant.delay.ramp_start=5'),
    (['plant.delay.varying=true', 'plant.delay.rate=0.1'], 'plant.delay.rate=0.1 with plant.delay.ramp_start = plant.delay.ramp_end = 0 never ramps'),
    (['plant.delay.varying=true', 'plant.delay.walk=0.1'], 'plant.delay.walk=0.1 with plant.delay.walk_bound=0 holds the random walk at 0'),
    (['controller=pi', 'controller.ft.L=5'], 'controller.ft.L=5 has no effect: controller pi has no disturbance predictor'),
    (['controller=proposed', 'controller.ft.L=5'], 'controller.ft.L=5 has no effect: it is a gain of the finite-time disturbance predictor, unused with controller.disturbance=sanz'),
    (['compare=[pi,lechappe]', 'controller.disturbance=finite_time', 'controller.ft.eps=0.01'], 'controller.ft.eps=0.01 has no effect: controller pi has no disturbance predictor'),
    (['plant=uav', 'controller=proposed', 'controller.ft.L=5'], 'unused with controller.disturbance=sanz'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'controller.ft.L=0'], 'controller.ft.L'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'controller.ft.eps=-1'], 'controller.ft.eps'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'controller.ft.lam=[0.9,1.5,2,3,5,8]'], 'controller.ft.lam'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'controller.ft.lam=[1.1,1.5]'], 'controller.ft.lam'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'controller.r=5'], 'controller.r=5: controller.disturbance=finite_time supports r <= 4'),
    (['estimator=timestamp', '+estimator.gamma=7'], 'estimator.gamma=7 has no effect: estimator timestamp does not read it (it reads estimator.lag, estimator.quantum'),
    (['+estimator.gamma=7'], 'estimator.gamma=7 has no effect without an online delay estimator: set estimator=<kind>'),
    (['controller=fsa', 'controller.gain_rule=factorial'], 'controller.gain_rule=factorial has no effect: controller fsa has no disturbance observer'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'controller.gain_rule=factorial'], 'controller.gain_rule=factorial has no effect: it sets the gains of the linear disturbance observer, unused with controller.disturbance=finite_time'),
    (['controller=lechappe', 'controller.kp=0.001', 'controller.ki=0.001', 'controller.lam=5'], 'controller.lam=5 has no effect: it only sets the PI gains by the double-pole rule, and controller.kp and controller.ki are given'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'estimator=gradient'], 'controller.disturbance=finite_time with an online delay estimator'),
    (['plant=uav', 'controller=proposed', 'plant.substeps=0'], 'plant.substeps'),
    (['plant=uav', 'controller=proposed', 'plant.substeps=1.5'], 'plant.substeps'),
    (['plant=uav', 'controller=proposed', 'plant.mass_rel=-2'], 'plant.mass_rel'),
    (['plant=uav', 'controller=proposed', 'plant.mass_rel=-1'], 'plant.mass_rel must be > -1'),
    (['plant=uav', 'controller=proposed', 'plant.inertia_rel=-1'], 'plant.inertia_rel must be > -1'),
    (['plant=uav', 'controller=proposed', 'plant.Ixx=0'], 'plant.Ixx/Iyy/Izz must be > 0'),
    (['plant=uav', 'controller=proposed', 'controller.p0=0'], 'controller.p0'),
    (['plant=uav', 'compare=[proposed,lechappe]'],
     "controller 'lechappe' does not run on plant family uav (its families: "),
    (['plant=uav', 'controller=proposed', 'estimator=gradient'], 'estimator is not available for plant family uav'),
    (['plant=uav', 'controller=proposed', 'plant.h=5'], 'plant.h'),
    (['plant=uav', 'controller=proposed', 'plant.h=abc'], 'plant.h'),
    (['plant=uav', 'controller=proposed', 'plant.control.k1p=abc'], 'plant.control.k1p'),
    (['plant=uav', 'controller=proposed', 'controller.r=1.5'], 'controller.r'),
    (['plant=uav', 'controller=proposed', 'dt=0'], 'dt'),
    (['+plant.hh=1'], 'plant.hh is not a setting of plant family scalar (did you mean plant.h'),
    (['+controller.foo=2'], 'controller.foo is not a setting of plant family scalar'),
    (['controller=smith', '+controller.fsp.tf=0.3'],
     'controller.fsp.tf is a setting of scheme filtered_smith, not of the configured controller '
     'smith: choose controller=filtered_smith'),
    (['plant=uav', 'controller=proposed', '+plant.hh=1'], 'plant.hh is not a setting of plant family uav'),
    (['controller=proposed', 'controller.disturbance=finite_time', 'estimator=gradient'], 'controller.disturbance=finite_time with an online delay estimator'),
    (['controller=pi', 'estimator=timestamp', 'plant.delay.varying=true'], 'controller pi takes no online delay estimate'),
    (['controller=proposed', 'estimator=timestamp', 'estimator.h_min=1.2'], "controller.h = 1 s (the estimator's initial value) must lie in [estimator.h_min, estimator.h_max] = [1.2, 2]"),
]


@pytest.mark.parametrize("overrides, words", [
    (['controller=lechappe', 'controller.disturbance=finite_time'],
     "controller.disturbance=finite_time has no effect: controller lechappe has no disturbance "
     "predictor"),
    (['experiment=delay_estimation', 'estimator=timestamp', 'estimator.lag=0.5'],
     "estimator=timestamp: the experiment's variant(s) ['timestamp', 'supertwisting', "
     "'gradient', 'bank'] set estimator themselves"),
    (['experiment=paper_dcmotor_sine', 'controller.p0=2'],
     "variant(s) ['literal r=2 p0=10', 'stable r=1 p0=1', 'literal, Δb=0'] set controller.p0"),
])
def test_fpjax_sim_refuses_what_its_command_line_would_not_reach(overrides, words, no_compiles):
    """Set on the command line (so not a preset carried for a study's schemes): a disturbance
    predictor no compared scheme has, and a setting an experiment's variants set themselves
    (it reached only the other variants' runs, under their labels)."""
    from fpjax.cli.sim import spec_from_cfg
    from fpjax.studies import experiment

    cfg = _compose("sim", ["T=20", *overrides])
    with pytest.raises(FpjaxInputError) as err:
        experiment.prepare(spec_from_cfg(cfg, overrides, log=lambda *a, **k: None),
                           log=lambda *a, **k: None)
    assert words in str(err.value), str(err.value)
    assert FIX.search(str(err.value))
    # without the experiment's variants, the same command-line value is the runs' own
    if overrides[0].startswith("experiment="):
        cfg = _compose("sim", ["T=20", *overrides, "variants=null"])
        spec_from_cfg(cfg, [*overrides, "variants=null"], log=lambda *a, **k: None)


def _compose(name, overrides):
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose(name, overrides=overrides)


def _validate_sim(cfg):
    from fpjax.cli.sim import prepare

    return prepare(cfg, lambda *a, **k: None)


@pytest.fixture
def no_compiles(caplog):
    import jax

    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            yield
    finally:
        jax.config.update("jax_log_compiles", False)
    assert not any("Compiling" in r.getMessage() for r in caplog.records), \
        "something compiled before the error"


@pytest.mark.parametrize("overrides, words", SIM, ids=[" ".join(o) for o, _ in SIM])
def test_fpjax_sim_refuses_with_the_setting_and_the_fix(overrides, words, no_compiles):
    cfg = _compose("sim", ["T=20", *overrides])
    with pytest.raises(FpjaxInputError) as err:
        _validate_sim(cfg)
    msg = str(err.value)
    assert words in msg, msg
    assert FIX.search(msg), f"no fix named: {msg}"


def test_an_order_set_on_the_command_line_for_a_scheme_without_a_predictor_is_refused(
        no_compiles):
    """controller.r is carried for every scheme where a config file sets it (tune.yaml, a
    study's multirun over controllers), refused where the command line sets it for a scheme
    that never reads it (it was ignored)."""
    from fpjax.studies.experiment import prepare

    from fpjax.cli.sim import spec_from_cfg

    over = ["controller=lechappe", "controller.r=1"]
    with pytest.raises(FpjaxInputError, match="controller.r=1 has no effect: controller "
                       "lechappe has no disturbance predictor, so its order is never read"):
        prepare(spec_from_cfg(_compose("sim", ["T=20", *over]), over), log=lambda *a: None)
    over = ["controller=proposed", "controller.r=1"]  # read there
    prepare(spec_from_cfg(_compose("sim", ["T=20", *over]), over), log=lambda *a: None)


def test_the_cli_prints_the_message_without_a_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fpjax.cli.sim", "controller.r=1.5",
                          f"hydra.run.dir={tmp_path}"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "fpjax: error: controller.r must be a whole number, got '1.5'" in out.stderr
    assert "Traceback" not in out.stderr


def _scalar_loop(block=0):
    from fpjax import families

    return families.get("scalar").make(
        "pi", {"plant.a": -0.9, "plant.b": 812.7, "plant.h": 0.5, "reference.levels": [700.0]},
        block=block, dt=0.01, h_max=1.0)


@pytest.mark.parametrize("T, record_every, block, words", [
    (0.2, 30, 0, "record_every=30 is more than the run's 20 step(s) (T=0.2 at dt=0.01)"),
    (0.2, -1, 0, "record_every=-1 must be a whole number >= 0"),
    (0.2, 6, 4, "record_every=6 must be a multiple of the loop's delay block (4 steps"),
])
def test_library_refuses_a_record_every_that_records_nothing(T, record_every, block, words):
    """Family.simulate / simulate_batch and fpjax.batch.simulator refuse, before tracing, a
    record_every longer than the run (it used to end in a traceback from the CLI's writer)
    or off the loop's delay block."""
    from fpjax import families
    from fpjax.batch import simulator

    loop, params = _scalar_loop(block)
    fam = families.get("scalar")
    for run in (lambda: fam.simulate(loop, params, T, record_every=record_every),
                lambda: fam.simulate_batch(loop, params, T, record_every=record_every),
                lambda: simulator(loop, T, record_every=record_every)):
        with pytest.raises(FpjaxInputError) as err:
            run()
        assert words in str(err.value), str(err.value)
        assert FIX.search(str(err.value))


def test_the_batch_layer_checks_concrete_values_before_it_runs():
    """The README's first snippet's path (closed_loop, make_batch, simulator, run_in_chunks)
    refuses what the families refuse: a delay beyond the loop's buffer (it used to wrap round
    the ring buffer and return numbers), a negative delay, a horizon without a step, a chunk
    or device count that is none; fpjax.simulate alike. Under a user's jit nothing is known,
    nothing is checked."""
    import jax
    import numpy as np

    import fpjax
    from fpjax.batch import run_in_chunks, simulator
    from fpjax.families.scalar import complete, make_batch

    loop = fpjax.closed_loop("pi", n=1, m=1, dt=0.01, capacity=52)     # delays up to 0.5 s
    cols = complete({"plant.a": -0.9, "plant.b": 812.7, "plant.h": np.array([0.3, 0.5]),
                     "controller.h": 0.3, "reference.levels": [700.0]})
    run = simulator(loop, 0.2, stability=False)
    assert np.isfinite(run(make_batch(cols))[0].rms_e_tail).all()
    for key, bad, words in (("plant.h", [0.3, 0.51], "plant.h = 0.51 s is beyond the delay "
                             "buffer.*capacity >= 53"), ("controller.h", -0.1, "must be >= 0")):
        P = make_batch({**cols, key: np.asarray(bad)})
        for call in (lambda: run(P), lambda: run.lower(P),
                     lambda: run_in_chunks(run, P, chunk=1),
                     lambda: fpjax.simulate(loop, jax.tree.map(lambda x: x[-1], P), 0.2,
                                            stability=False)):
            with pytest.raises(FpjaxInputError, match=words):
                call()
    P = make_batch(cols)
    jax.jit(lambda p: run(p)[0].rms_e_tail)(P)                        # traced: not checked
    for T in (0.0, -1.0, 0.001, float("nan")):
        with pytest.raises(FpjaxInputError, match=r"T=.* at least one step \(dt = 0.01 s\)"):
            simulator(loop, T)
    for chunk in (0, -1, 2.5):
        with pytest.raises(ValueError, match=r"chunk=.* must be a whole number >= 1"):
            run_in_chunks(run, P, chunk=chunk)
    lp, p1 = fpjax.families.get("scalar").make(
        "lechappe", {"plant.a": -0.9, "plant.b": 812.7, "plant.h": 0.5,
                     "reference.levels": [700.0]}, dt=0.01)
    with pytest.raises(FpjaxInputError, match=r"T=2 is too short to measure the growth rate.*"
                                              r"at least 4 s"):  # a fit needs the horizon
        fpjax.simulate(lp, p1, 2.0, stability="trajectory")
    short = P._replace(model=P.model._replace(h=P.model.h[:1]))  # one row of two
    with pytest.raises(ValueError, match=r"every leaf needs the batch's 2 rows.*\.model\.h has 1"):
        run_in_chunks(run, short, chunk=1)  # (its chunks would repeat the last row)
    for dev, words in ((len(jax.devices()) + 1, r"this process has \d+ device"),
                       (0, "give 1 to"), ("x", "must be a device count")):
        with pytest.raises(ValueError, match=words):
            simulator(loop, 0.2, devices=dev)


@pytest.mark.parametrize("overrides", [
    ['compare=[pi,proposed]', 'controller.disturbance=finite_time', 'controller.ft.L=5'],
    ['controller=proposed', 'controller.disturbance=finite_time', 'controller.ft.L=5'],
    ['plant.delay.period=3', 'plant.delay.seed=4'],  # inert without their amplitude / jitter
], ids=["compare: one run reads it", "the predictor reads it", "profile shape only"])
def test_settings_some_run_reads_are_not_refused(overrides, no_compiles):
    _validate_sim(_compose("sim", ["T=20", *overrides]))


SWEEP_VALUES = {"plant.a": -0.9, "plant.b": 812.7, "plant.h": 1.0, "reference.levels": [700.0]}


@pytest.mark.parametrize("scheme, values, axes, words", [
    ("pi", {}, {"controller.ft.L": ["values", 5.0, 20.0]},
     "controller.ft.L=[ 5. 20.] (in axes or the base values) has no effect: controller pi has "
     "no disturbance predictor"),
    ("lechappe", {"plant.delay.walk": 0.1}, {"plant.delay.walk_bound": ["values", 0.0, 0.1]},
     "plant.delay.walk=0.1 with plant.delay.walk_bound=0 holds the random walk at 0"),
    ("lechappe", {"plant.delay.rate": 0.01, "plant.delay.ramp_start": 2.0,
                  "plant.delay.ramp_end": 4.0},
     {"plant.delay.ramp_end": ["values", 1.0, 3.0]},
     "plant.delay.ramp_end=1 is before plant.delay.ramp_start=2"),
], ids=["ft.L axis on pi", "walk bound axis through 0", "ramp end axis before start"])
def test_swept_values_get_the_new_checks(scheme, values, axes, words, no_compiles):
    """A swept value goes through the checks a set value gets (a delay axis switches the
    time-varying delay on: the profile's own settings are then read)."""
    from fpjax.studies import SweepSpec, plan_sweep

    spec = SweepSpec(family="scalar", scheme=scheme, T=2.0, values={**SWEEP_VALUES, **values},
                     structure={"dt": 0.01, "h_max": 1.5}, axes=axes, stability=False)
    with pytest.raises(FpjaxInputError) as err:
        plan_sweep(spec, log=None)
    assert words in str(err.value), str(err.value)


def test_library_refuses_ignored_settings():
    """Family.make: a delay-profile setting without the time-varying delay, and the
    finite-time gains without that predictor, are refused, not dropped."""
    from fpjax import families

    fam = families.get("scalar")
    with pytest.raises(FpjaxInputError, match="plant.delay.jitter=0.1 has no effect without a "
                                              "time-varying true delay"):
        fam.make("pi", {**SWEEP_VALUES, "plant.delay.jitter": 0.1}, dt=0.01, h_max=1.5)
    with pytest.raises(FpjaxInputError, match="controller.ft.L=5 has no effect"):
        fam.make("du", {**SWEEP_VALUES, "controller.ft.L": 5.0}, dt=0.01, h_max=1.5)
    fam.make("du", {**SWEEP_VALUES, "controller.ft.L": 5.0}, dt=0.01, h_max=1.5,
             controller__disturbance="finite_time")
