"""Block-mode delay lines (fpjax.delay, the block-delay scheme): same numbers as the per-step
lines, checked before compiling, and wired into fpjax-sweep's ``sim.block``."""
import jax
import numpy as np
import pytest
from omegaconf import OmegaConf

import fpjax
from fpjax.cli.common import resolve_block
from fpjax.delay import delay_line
from fpjax.presets import dcmotor_params
from fpjax.reference import steps_reference
from fpjax.batch import simulator as batch_simulator, stack
from fpjax.simulate import simulate
from fpjax.validate import FpjaxInputError, block_for, capacity_for, check_params

DT, T, D = 1e-2, 4.0, 8
CAP = capacity_for(0.6, DT)


def test_block_line_taps_equal_the_per_step_line():
    cap, width, lag_max = 23, 2, 9  # the block ring rounds up to 25 slots: same rows
    plain, blk = delay_line(cap, width), delay_line(cap, width, block=5, extra=2)
    rng = np.random.default_rng(0)
    rows, fill = rng.normal(size=(61, width)), rng.normal(size=width)
    a, b = plain.init(fill), blk.init(fill)
    for k in range(61):
        if k % 5 == 0:
            b = blk.start(b, k, lag_max)
        a, b = plain.push(a, k, rows[k]), blk.push(b, k, rows[k])
        for c in range(3):
            want = np.asarray(plain.tap(a, k, lag_max - c))
            np.testing.assert_array_equal(want, np.asarray(blk.tap_at(b, k, lag_max, c)))
            np.testing.assert_array_equal(want, np.asarray(blk.tap(b, k, lag_max - c)))


def _pair(h, hm):
    """Two scenarios with the same shapes: the steps reference, and steps plus a sinusoid."""
    ref = steps_reference()
    sine = ref._replace(amp=ref.amp + 100.0, omega=ref.omega + 0.3, phase=ref.phase + 0.2)
    return stack([dcmotor_params(h=h, h_model=hm, p0=1.0, reference=ref),
                  dcmotor_params(h=h + 0.07, h_model=hm + 0.0037, p0=1.0, reference=sine)])


@pytest.mark.parametrize("scheme", sorted(fpjax.SCHEMES))
def test_block_loop_equals_per_step_loop(scheme):
    kw = dict(n=1, m=1, dt=DT, capacity=CAP, r=1)
    P = _pair(0.305, 0.3)  # fractional true delays; whole-step, then fractional model delay
    # (σ of block lines: tests/test_spectrum.py::test_block_lines_have_the_same_spectrum)
    ref, _, _ = batch_simulator(fpjax.closed_loop(scheme, **kw), T, stability=False)(P)
    got, _, _ = batch_simulator(fpjax.closed_loop(scheme, block=D, **kw), T, stability=False)(P)
    for name in ("iae", "ise", "rms_e_tail", "max_abs_e_tail"):
        a, b = np.asarray(getattr(ref, name)), np.asarray(getattr(got, name))
        # steps only: the same operations in the same order, bit for bit
        np.testing.assert_array_equal(a[0], b[0], err_msg=name)
        # with a sinusoid the block loop rotates the reference's phase (re-set exactly at
        # every block) instead of evaluating sin/cos each step: equal to round-off
        np.testing.assert_allclose(a[1], b[1], rtol=1e-11, err_msg=name)


def test_block_trace_no_recompile_and_record_multiple():
    kw = dict(n=1, m=1, dt=DT, capacity=CAP, r=1)
    step_sys = fpjax.closed_loop("proposed", **kw)
    blk_sys = fpjax.closed_loop("proposed", block=D, **kw)
    f = jax.jit(lambda p: simulate(blk_sys, p, T, record_every=2 * D, stability=False))
    want = jax.jit(lambda p: simulate(step_sys, p, T, record_every=2 * D, stability=False))(
        dcmotor_params(h=0.4, p0=1.0))
    got = f(dcmotor_params(h=0.4, p0=1.0))
    np.testing.assert_allclose(np.asarray(got.trace.x), np.asarray(want.trace.x), rtol=1e-11)
    f(dcmotor_params(h=0.55, h_model=0.5, p0=2.0, lam=1.3))  # other numbers, same program
    assert f._cache_size() == 1
    with pytest.raises(ValueError, match="multiple of the loop's delay block"):
        simulate(blk_sys, dcmotor_params(h=0.4), T, record_every=D + 1)


def test_block_needs_long_enough_delays_named_before_compiling():
    assert block_for(1.0, 1e-3) == 64 and block_for(0.05, 1e-2) == 4 and block_for(0.02, 1e-2) == 0
    P = dcmotor_params(h=0.05, p0=1.0)
    with pytest.raises(FpjaxInputError, match=r"sim.block=8 needs every delay .*sim.block=4"):
        check_params(P, dt=DT, capacity=CAP, block=8)
    check_params(P, dt=DT, capacity=CAP, block=4)
    cfg = OmegaConf.create({"dt": DT, "sim": {"block": "auto"}, "plant": {}})
    cols = {"plant.h": np.array([0.3, 1.2]), "controller.h": np.array([0.25, 1.0])}
    assert resolve_block(cfg, cols) == 24
    cfg.sim.block = 40
    with pytest.raises(FpjaxInputError, match=r"controller.h = 0.25 s: set sim.block=24"):
        resolve_block(cfg, cols)
    cfg.sim.block = 0
    assert resolve_block(cfg, cols) == 0


def test_block_mode_never_copies_the_ring():
    """The block start writes the pending rows into the ring in place: no copy of a (batch,
    capacity, ...) buffer in the compiled loop (a copy per block would cost as much as ~64
    per-step pushes)."""
    import re

    S, K = 16, 64
    sys_ = fpjax.closed_loop("proposed", n=1, m=1, dt=DT, capacity=K, r=1, block=D)
    hlo = batch_simulator(sys_, 1.0).lower(stack([dcmotor_params(h=0.3)] * S)).compile().as_text()
    copies = [ln for ln in hlo.splitlines()
              if re.search(rf"\[{S},{K}(,\d+)?\]\{{[^}}]*\}} copy\(", ln)]
    assert not copies, "\n".join(copies[:5])
