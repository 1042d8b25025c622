"""Sweeps beyond one process run on Hydra's own launchers (joblib, submitit), with one JAX
process per job and per-job memory settings; ``fpjax-report`` aggregates a multirun."""
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

import fpjax.cli.sweep  # noqa: F401  (registers the resolvers the sweep config uses)

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
CONTROLLERS = ("lechappe", "du", "proposed")


def _hydra_cfg(launcher):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = compose("sweep", overrides=[f"hydra/launcher={launcher}"],
                      return_hydra_config=True)
    GlobalHydra.instance().clear()
    return cfg.hydra


@pytest.mark.parametrize("launcher,target", [
    ("fpjax_joblib", "JoblibLauncher"), ("fpjax_submitit_local", "LocalLauncher"),
    ("fpjax_slurm", "SlurmLauncher")])
def test_launcher_configs_extend_the_plugins_and_set_per_job_memory(launcher, target):
    h = _hydra_cfg(launcher)
    assert h.launcher._target_.endswith(target)
    env = h.job.env_set
    assert env.XLA_PYTHON_CLIENT_PREALLOCATE == "false"
    assert 0 < float(env.XLA_PYTHON_CLIENT_MEM_FRACTION) <= 1
    if launcher == "fpjax_joblib":
        assert h.launcher.backend == "loky"  # fork+exec workers: fresh interpreters
        assert h.launcher.prefer == "processes"
    else:
        assert h.launcher.tasks_per_node == 1  # one JAX process per job
    if launcher == "fpjax_slurm":
        assert any("XLA_PYTHON_CLIENT_PREALLOCATE=false" in s for s in h.launcher.setup)
    else:  # local jobs run at once share the host devices out (the last flag given wins)
        share = (fpjax.cli.sweep.cores_per_job(h.launcher.n_jobs) if launcher == "fpjax_joblib"
                 else h.launcher.cpus_per_task)
        count = env.XLA_FLAGS.split("--xla_force_host_platform_device_count=")[-1].split()[0]
        assert int(count) == share


def test_local_jobs_share_the_host_devices_out(monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    monkeypatch.delenv("FPJAX_CPU_DEVICES", raising=False)
    share = fpjax.cli.sweep.cores_per_job
    assert (share(2), share(3), share(16), share(-1), share(-2), share(-9)) == (4, 2, 1, 1, 1, 8)
    monkeypatch.setenv("FPJAX_CPU_DEVICES", "4")
    assert share(2) == 2


def test_slurm_launchers_without_slurm_are_refused_with_the_fix(monkeypatch, capsys):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        cfg = compose("sweep", overrides=["hydra/launcher=fpjax_slurm_parts"],
                      return_hydra_config=True)
    GlobalHydra.instance().clear()
    monkeypatch.setattr("shutil.which", lambda name: None)
    with pytest.raises(SystemExit):
        fpjax.cli.sweep.MultirunReport().on_multirun_start(config=cfg)
    err = capsys.readouterr().err
    assert "hydra/launcher=fpjax_slurm_parts submits the jobs to SLURM" in err
    assert "fpjax_submitit_local" in err
    monkeypatch.setattr("shutil.which", lambda name: "/usr/bin/srun")   # on a cluster: goes on
    fpjax.cli.sweep.MultirunReport().on_multirun_start(config=cfg)


def test_an_interpolation_that_does_not_resolve_names_its_setting(monkeypatch):
    from omegaconf import OmegaConf

    from fpjax.cli.common import check_interpolations
    from fpjax.validate import FpjaxInputError

    monkeypatch.delenv("SLURM_ARRAY_TASK_ID", raising=False)
    cfg = OmegaConf.create({"sweep": {"part": "${oc.env:SLURM_ARRAY_TASK_ID}/4"}})
    with pytest.raises(FpjaxInputError, match=r"sweep.part: .*Environment variable "
                                              r"'SLURM_ARRAY_TASK_ID' not found.*sweep.part=0/4"):
        check_interpolations(cfg)
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "3")
    check_interpolations(cfg)
    # on fpjax-sweep's command line it would fail inside Hydra (the directory's name reads the
    # overrides): refused before Hydra starts
    line = ["study=mc_table2", "sweep.part=${oc.env:SLURM_ARRAY_TASK_ID}/${oc.env:NOPE_COUNT}"]
    with pytest.raises(SystemExit):
        fpjax.cli.sweep.check_env_overrides(line)
    monkeypatch.setenv("NOPE_COUNT", "4")
    fpjax.cli.sweep.check_env_overrides(line)
    fpjax.cli.sweep.check_env_overrides(["sweep.part=${oc.env:UNSET_X,0}/4"])  # a default


@pytest.mark.slow
def test_submitit_local_multirun_of_three_controllers_aggregated(tmp_path, capsys):
    sweep_dir = tmp_path / "mr"
    cmd = [sys.executable, "-m", "fpjax.cli.sweep", "-m", "hydra/launcher=fpjax_submitit_local",
           "T=2", "dt=0.01", "h_max=1.5", "sweep.axes={plant: {h: {values: [0.5, 1.0]}}}",
           "controller.r=1", "controller.p0=1", "report.enabled=false",
           "report.trajectories=0", "sweep.progress=false", f"hydra.sweep.dir={sweep_dir}",
           "controller=" + ",".join(CONTROLLERS)]
    proc = subprocess.run(cmd, env=ENV, capture_output=True, text=True, cwd=tmp_path,
                          timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted(p for p in sweep_dir.iterdir() if (p / "results.csv").exists())
    assert len(jobs) == 3
    seen = set()
    for j in jobs:
        summ = json.loads((j / "summary.json").read_text())
        assert "controller=" in j.name
        seen.add(j.name.split("controller=")[1].split(",")[0])
        assert summ  # every job wrote its own table and summary
    assert seen == set(CONTROLLERS)
    # each job ran as its own submitit process, with the per-job environment requested
    results = list((sweep_dir / ".submitit").glob("*/*_result.pkl"))
    assert len(results) == 3
    for r in results:
        status, ret = pickle.loads(r.read_bytes())
        assert status == "success"
        assert ret.hydra_cfg.hydra.job.env_set.XLA_PYTHON_CLIENT_PREALLOCATE == "false"
    # one report over every job
    out = tmp_path / "report"
    from fpjax.cli import report as report_cli  # fpjax-report's entry point, in this process

    capsys.readouterr()
    rc = report_cli.main([str(sweep_dir), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err[-3000:]
    text = (out / "report.md").read_text()
    assert "3 job(s)" in text
    for c in CONTROLLERS:
        assert f"| {c} | 2 |" in text  # a summary row per controller, 2 scenarios each
