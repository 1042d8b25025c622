"""Test setup: float64 on (fpjax does it at import), numpy-style rank promotion raises inside
fpjax code paths (each test runs under ``jax.numpy_rank_promotion("raise")``)."""
import os

os.environ.setdefault("FPJAX_X64", "1")
if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ.get("XLA_FLAGS", ""):
    # see fpjax/__init__.py: an intermittent XLA CPU deadlock on large batches
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_concurrency_optimized_scheduler=false").strip()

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
