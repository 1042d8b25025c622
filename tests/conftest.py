"""Test setup: float64 on (fpjax does it at import), numpy-style rank promotion raises inside
fpjax code paths (each test runs under ``jax.numpy_rank_promotion("raise")``).

The persistent compilation cache points at one temporary directory for the whole run, shared by
the in-process tests, the CLIs the tests start as subprocesses and pytest-xdist's workers (they
inherit the environment of the process that created it), and removed at the end; a user's own
cache is never read or written by the tests."""
import atexit
import logging
import os
import shutil
import sys
import tempfile

if not os.environ.get("FPJAX_TEST_CACHE_DIR"):
    _cache_root = tempfile.mkdtemp(prefix="fpjax-test-cache-")
    os.environ["FPJAX_TEST_CACHE_DIR"] = _cache_root
    atexit.register(shutil.rmtree, _cache_root, True)
os.environ["FPJAX_CACHE_DIR"] = os.environ["FPJAX_TEST_CACHE_DIR"]
os.environ.pop("FPJAX_CACHE", None)
# small loops recur across tests and subprocesses: keep every program that took 0.02 s or more
# (the suite's build below compiles a small loop in a few hundredths of a second)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.02")

os.environ.setdefault("FPJAX_X64", "1")
if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ.get("XLA_FLAGS", ""):
    # see fpjax/__init__.py: an intermittent XLA CPU deadlock on large batches
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_concurrency_optimized_scheduler=false").strip()

if "xla_cpu_parallel_codegen_split_count" not in os.environ.get("XLA_FLAGS", ""):
    # the suite keeps every core busy with its own workers: XLA's parallel code generation
    # (splitting each program's LLVM module across threads) then only adds work; one part per
    # program gives the same machine code's results bit for bit, with less CPU time in all
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_parallel_codegen_split_count=1").strip()

# The suite's build: XLA compiles every program without LLVM's optimisation passes (unless
# XLA_FLAGS already chooses a level, e.g. ``--xla_backend_optimization_level=3`` for the
# default build). The suite is mostly compiling small loops, and these compile about three
# times faster; the machine code is slower to run and rounds differently in the last bits
# (the whole suite passes in either build).
# What the suite checks are the equations, the oracles and the exactness properties, which hold
# in either build; test_build.py checks the default build against this one to round-off, and
# the tests that are about the user's default build (the compilation cache's threshold) run
# their subprocess with it (the ``default_build_env`` fixture).
SUITE_BUILD_FLAG = "--xla_backend_optimization_level=0"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + SUITE_BUILD_FLAG).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

import fpjax  # noqa: E402,F401  (enables x64 before any array exists)


@pytest.fixture(autouse=True)
def _strict_rank_promotion(request):
    if request.node.get_closest_marker("loose_promotion"):
        yield
        return
    with jax.numpy_rank_promotion("raise"):
        yield


def pytest_configure(config):
    config.addinivalue_line("markers", "loose_promotion: run without rank-promotion errors")
    config.addinivalue_line("markers", "slow: longer end-to-end runs")


@pytest.fixture
def default_build_env():
    """``env(base=None) -> dict``: a copy of ``base`` (default: this process's environment)
    whose ``XLA_FLAGS`` no longer chooses the suite's build (conftest's SUITE_BUILD_FLAG), for
    a subprocess that runs what a user runs."""
    import re

    def env(base=None):
        out = dict(os.environ if base is None else base)
        flags = re.sub(r"--xla_backend_optimization_level=\S*", "", out.get("XLA_FLAGS", ""))
        out["XLA_FLAGS"] = " ".join(flags.split())
        return out

    return env


@pytest.fixture
def sweep_cli(monkeypatch):
    """``fpjax-sweep`` run in the test's process, its entry point with ``sys.argv`` (for sweeps
    that are a test's input, not its subject: the CLI's own process is tested in test_sweep and
    test_store): ``run(cwd, *overrides, multirun=False)``, failing the test unless it exits
    with 0. It runs on this process's devices (its host-device-count setting
    neither starts the backend nor stays in the environment), with Hydra's logging left
    unconfigured (and any handler it adds removed after it)."""
    from hydra.core.global_hydra import GlobalHydra

    from fpjax.cli import sweep as cli

    def run(cwd, *args, multirun=False):
        jax.devices()  # the backend started first: the CLI's host-device count cannot reach it
        monkeypatch.chdir(cwd)
        monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
        # Hydra's logging left unconfigured: configuring it (logging.config.dictConfig) closes
        # every live handler of the process, which took pytest's own output capture with it
        # where an earlier test in this worker had made a handler (every test after failed
        # with "I/O operation on closed file")
        monkeypatch.setattr(sys, "argv", ["fpjax-sweep", *(["-m"] if multirun else []), *args,
                                          "sweep.progress=false", "hydra/job_logging=none",
                                          "hydra/hydra_logging=none"])
        GlobalHydra.instance().clear()
        saved = _logging_state()
        got = 0
        try:
            cli.main()
        except SystemExit as e:
            got = e.code or 0
        finally:
            GlobalHydra.instance().clear()
            # Hydra's job logging binds handlers to this test's captured streams: drop them
            _restore_logging(saved)
        assert got == 0, f"fpjax-sweep exited with {got}"

    return run


def _loggers():
    return [logging.getLogger()] + [v for v in logging.Logger.manager.loggerDict.values()
                                    if isinstance(v, logging.Logger)]


def _logging_state():
    return {lg: (lg.handlers[:], lg.level, lg.propagate, lg.disabled) for lg in _loggers()}


def _restore_logging(saved):
    for lg in _loggers():
        handlers, level, propagate, disabled = saved.get(lg, ([], logging.NOTSET, True, False))
        lg.handlers[:] = handlers
        lg.setLevel(level)
        lg.propagate, lg.disabled = propagate, disabled
