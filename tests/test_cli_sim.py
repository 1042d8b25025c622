"""The Hydra layer of fpjax-sim: every config composes, bad input stops before compiling with a
message naming the setting, and the CLI writes its contract (metrics.json, trajectory.npz)."""
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from fpjax.cli.common import scenario_values
from fpjax.cli.paths import config_dir
from fpjax.cli.sim import execute, plan_runs, prepare
from fpjax.validate import FpjaxInputError

CFG = Path(config_dir())
ROOT = Path(__file__).resolve().parents[1]


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CFG), version_base=None):
        return compose(config_name="sim", overrides=list(overrides))


def _options(group):
    return sorted(p.stem for p in (CFG / group).glob("*.yaml"))


def test_config_dir_ships_the_groups():
    for group in ("plant", "controller", "reference", "disturbance", "experiment"):
        assert _options(group), group
    assert (CFG / "sim.yaml").is_file()


@pytest.mark.parametrize("group", ["controller", "reference", "disturbance"])
def test_every_option_composes(group):
    for opt in _options(group):
        cfg = _compose(f"{group}={opt}")
        vals = scenario_values(cfg)
        assert np.isfinite(vals["plant.h"])


def test_every_scalar_plant_and_experiment_composes():
    for opt in _options("plant"):
        cfg = _compose(f"plant={opt}")
        assert cfg.plant.kind
    for opt in _options("experiment"):
        cfg = _compose(f"experiment={opt}")
        assert plan_runs(cfg)


def test_model_delay_defaults_to_true_delay_and_can_differ():
    cfg = _compose("plant.h=0.7")
    assert scenario_values(cfg)["controller.h"] == 0.7
    cfg = _compose("plant.h=0.7", "controller.h=0.9")
    v = scenario_values(cfg)
    assert (v["plant.h"], v["controller.h"]) == (0.7, 0.9)


def test_paper_experiment_plans_literal_and_stable_settings():
    runs = plan_runs(_compose("experiment=paper_dcmotor_sine"))
    labels = [r["label"] for r in runs]
    assert "lechappe" in labels
    assert any("literal r=2 p0=10" in lb and lb.startswith("proposed") for lb in labels)
    assert any("stable" in lb and lb.startswith("du") for lb in labels)
    lit = next(r for r in runs if r["label"].startswith("proposed [literal r=2"))
    assert (lit["cfg"].controller.r, lit["cfg"].controller.p0) == (2, 10.0)


BAD = [
    (["compare=[lechappe,foo]"], "unknown controller 'foo'"),
    (["plant.h=3.5"], "plant.h = 3.5 s is beyond the delay buffer"),
    (["controller.h=2.5"], "raise h_max"),
    (["dt=0"], "dt must be a finite number > 0"),
    (["dt=-0.1"], "dt must be a finite number > 0"),
    (["plant.a=nan"], "plant.a = nan is not a finite number"),
    (["controller.p0=-1", "controller=proposed"], "controller.p0"),
    (["plant.b=abc"], "plant.b must be a number"),
    (["T=0"], "T must be a finite number > 0"),
]


@pytest.mark.parametrize("overrides,msg", BAD)
def test_bad_input_stops_before_any_compile(overrides, msg, tmp_path, caplog):
    import jax

    cfg = _compose(*overrides)
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING, logger="jax"):
            with pytest.raises(FpjaxInputError, match=msg.replace("[", r"\[").replace("(", r"\(")):
                execute(cfg, tmp_path / "out")
    finally:
        jax.config.update("jax_log_compiles", False)
    assert not any("Compiling" in r.getMessage() or "compilation" in r.getMessage()
                   for r in caplog.records), "something compiled before the error"
    assert not (tmp_path / "out").exists()


def test_execute_writes_metrics_and_trajectory(tmp_path):
    cfg = _compose("T=3", "dt=0.01", "compare=[pi,fsa,lechappe]", "record_every=5")
    entries = execute(cfg, tmp_path, log=lambda *_: None)
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert [r["controller"] for r in data["runs"]] == ["pi", "fsa", "lechappe"]
    for run in data["runs"]:
        assert set(run["metrics"]) == {"rms_e_tail", "rms_e1_tail", "max_abs_e_tail", "iae",
                                       "ise", "diverged", "t_diverge", "growth_rate",
                                       "growth_freq", "growth_tol", "verdict", "growth_note"}
        # T = 3 s is too short for the growth rate with h = 1 s (sim.stability=auto)
        assert run["metrics"]["verdict"] == "undetermined"
        assert run["metrics"]["growth_note"] == "not measured"
    tr = np.load(tmp_path / "trajectory.npz")
    for name in ("t", "x", "u", "x_r", "prediction"):
        assert name in tr
    assert tr["x"].shape == (3, 60, 1) and tr["t"].shape == (60,)
    assert list(tr["labels"]) == ["pi", "fsa", "lechappe"]
    for png in ("tracking.png", "errors.png", "input.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    assert len(entries) == 3


@pytest.mark.slow
def test_cli_entry_point_runs_and_reports_errors(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "fpjax.cli.sim", "T=2", "dt=0.01",
                           "controller=proposed", "controller.r=1", "controller.p0=2",
                           f"hydra.run.dir={out}"], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((out / "metrics.json").read_text())["runs"][0]["controller"] == "proposed"
    proc = subprocess.run([sys.executable, "-m", "fpjax.cli.sim", "plant.h=5",
                           f"hydra.run.dir={tmp_path / 'bad'}"], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 2
    assert "plant.h = 5 s is beyond the delay buffer" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "bad").exists()  # bad input leaves no run directory behind


def test_an_added_group_that_is_not_on_the_search_path_is_refused():
    """``+tuned=tuned`` with a ``--config-dir`` that holds no ``tuned`` group: Hydra adds a
    plain key ``tuned: tuned`` that nothing reads (the untuned controller would run); refused,
    naming the tuning run's directory. A group that was found, or a dotted key, passes."""
    from omegaconf import OmegaConf

    from fpjax.cli.common import check_added_groups
    from fpjax.validate import FpjaxInputError

    with pytest.raises(FpjaxInputError, match=r"\+tuned=tuned: no config group 'tuned'.*"
                                              r"outputs/tune/<date>/<time>"):
        check_added_groups(OmegaConf.create({"T": 2.0, "tuned": "tuned"}), ["+tuned=tuned"])
    with pytest.raises(FpjaxInputError, match=r"\+foo=1: no config group 'foo'"):
        check_added_groups(OmegaConf.create({"foo": 1}), ["+foo=1"])
    check_added_groups(OmegaConf.create({"tuned": {"controller": {"kp": 1e-3}}}),
                       ["+tuned=tuned"])
    check_added_groups(OmegaConf.create({"sweep": {"axes": {"x": [1]}}}),
                       ["+sweep.axes.x=[values,1]", "T=2"])


def test_compare_takes_a_scheme_by_import_path_as_controller_target_does():
    """``compare=[truncated,my_lab.schemes.my_predictor]``: an entry with a module path is
    imported and registered like ``controller._target_``; a name stays a name; a path that does
    not resolve is refused naming ``compare``."""
    from fpjax.cli.sim import _compared
    from fpjax.validate import FpjaxInputError

    assert _compared("fpjax.schemes.classic.smith:SMITH") == "smith"
    assert _compared("truncated") == "truncated"
    with pytest.raises(FpjaxInputError, match=r"compare=fpjax.schemes.classic.smith:NOPE"):
        _compared("fpjax.schemes.classic.smith:NOPE")
