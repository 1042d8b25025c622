"""The batch layer: one scenario's program over many scenarios.

Everything that turns "simulate one scenario" into "simulate S scenarios" lives here, once:

- :func:`vmapped` / :func:`simulator`: ``jit(vmap(simulate))`` over stacked params (every leaf
  with a leading batch axis); numeric values never recompile;
- :func:`pad_rows` / :func:`take_rows`: fixed shapes by repeating the last scenario (the padding
  rows are cut from the result by the caller, or by :class:`Batched`), so a chunked run compiles
  once;
- :func:`local_mesh` / :func:`shard`: the batch axis split over a one-axis device mesh (axis
  ``"batch"``) under :func:`jax.shard_map`. No collective is needed and each device executes the
  single-device per-scenario arithmetic, so results are bitwise equal to one device;
- :class:`Batched`: a batched function called on row-padded, sharded inputs (a multiple of the
  device count, at least ``min_rows`` rows per device), with the padding cut off;
- :func:`run_in_chunks`: the host loop over fixed-size chunks (the result store's loop,
  :meth:`fpjax.store.Store.run`, uses :func:`take_rows` for its chunks too);
- :func:`compile_ahead`: a lowered program's XLA compile on a background thread (XLA compiles
  without holding Python's lock), so the caller traces the next program, or runs one already
  compiled, meanwhile; the executable is the one ``.compile()`` gives.

XLA specialises a batch of one (a squeezed dimension, other kernels, other round-off): a sweep
calls :class:`Batched` with ``min_rows=2`` so its rows never depend on the chunk size or the
device count. Multi-host: call ``jax.distributed.initialize()`` first; :func:`global_mesh` spans
every process's devices.
"""
from __future__ import annotations

import contextlib
import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from fpjax.cache import lookups
from fpjax.simulate import simulate_batch
from fpjax.validate import check_horizon_steps, check_record_every, check_run, whole_number

AXIS = "batch"


# ------------------------------------------------------------------------------------------
# Rows: size, padding, slicing
# ------------------------------------------------------------------------------------------


def batch_size(tree) -> int:
    """The leading (batch) axis length of a pytree's first leaf."""
    return int(np.shape(jax.tree_util.tree_leaves(tree)[0])[0])


def _take(x, idx):
    return (x if hasattr(x, "shape") else np.asarray(x))[idx]


def take_rows(tree, lo: int, hi: int, size: int | None = None):
    """Rows ``lo..hi`` of every leaf, padded to ``size`` rows by repeating row ``hi - 1``."""
    size = hi - lo if size is None else int(size)
    idx = np.minimum(np.arange(lo, lo + size), hi - 1)
    return jax.tree_util.tree_map(lambda x: _take(x, idx), tree)


def pad_rows(tree, multiple: int = 1, min_rows: int = 1):
    """Pad the leading axis to a multiple of ``multiple`` (and at least ``min_rows``) by
    repeating the last scenario. Returns ``(padded, S)``; the caller cuts the padding rows'
    results (``cut_rows(out, S)``). Unchanged (no copy) when no padding is needed."""
    S = batch_size(tree)
    n = max(int(min_rows), S + (-S % int(multiple)))
    if n == S:
        return tree, S
    return take_rows(tree, 0, S, n), S


def cut_rows(tree, S: int):
    """The first ``S`` rows of every leaf."""
    return jax.tree_util.tree_map(lambda a: a[:S], tree)


# ------------------------------------------------------------------------------------------
# Devices
# ------------------------------------------------------------------------------------------


def local_mesh(devices=None) -> Mesh:
    """A one-axis mesh (``"batch"``) over ``devices`` (default: all of this process's devices)."""
    devs = list(jax.local_devices() if devices is None else devices)
    return Mesh(np.asarray(devs), (AXIS,))


def global_mesh() -> Mesh:
    """A one-axis mesh over every device of every process (after ``jax.distributed.initialize``)."""
    return Mesh(np.asarray(jax.devices()), (AXIS,))


def shard(tree, mesh: Mesh):
    """Place every leaf's leading (batch) axis across ``mesh``; the batch must split evenly
    (:func:`pad_rows` with ``multiple = mesh.devices.size`` first)."""
    n = mesh.devices.size
    S = batch_size(tree)
    if S % n:
        raise ValueError(f"batch of {S} scenarios does not split over {n} devices: pad it with "
                         f"fpjax.batch.pad_rows(tree, {n}) first")
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(AXIS)))


def _mesh_of(devices) -> Mesh | None:
    """``devices``: None or 1 (one device, no mesh), an int k (this process's first k devices),
    a list of devices, or a Mesh."""
    if devices is None:
        return None
    if isinstance(devices, Mesh):
        return devices
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, (bool, np.bool_)):
        have = len(jax.local_devices())
        if not 1 <= int(devices) <= have:
            raise ValueError(
                f"devices={int(devices)}: this process has {have} device(s) "
                f"({jax.local_devices()[0].platform}): give 1 to {have}, a list of devices or a "
                "Mesh (more host CPU devices: XLA_FLAGS=--xla_force_host_platform_device_count=N "
                "before JAX starts)")
        return None if int(devices) == 1 else local_mesh(jax.local_devices()[:int(devices)])
    if isinstance(devices, (str, bytes, bool, np.bool_, float)) or not all(
            isinstance(d, jax.Device) for d in np.ravel(np.asarray(list(devices), object))):
        raise ValueError(f"devices={devices!r} must be a device count, a list of devices "
                         "(jax.devices()) or a Mesh")
    return local_mesh(devices)


# ------------------------------------------------------------------------------------------
# Compiling ahead
# ------------------------------------------------------------------------------------------

_POOL: ThreadPoolExecutor | None = None
_POOL_PID = 0  # the process that made the pool (a forked child has none of its threads)
_POOL_LOCK = threading.Lock()


def compile_ahead(lowered) -> Future:
    """``lowered.compile()`` (a :class:`jax.stages.Lowered`, or anything with ``compile()``)
    on a background thread; returns its :class:`concurrent.futures.Future` (``.result()`` is
    the compiled program, or raises what the compile raised). Tracing and lowering stay on the
    caller's thread, under its JAX settings; only XLA's compile, which runs without holding
    Python's lock, moves (a compile-time setting made for the caller's thread alone, such as a
    ``with jax.log_compiles():`` block, does not reach it: set those with
    ``jax.config.update``). At most as many compiles run at once as this process may use CPU
    cores. ``.info["from_cache"]`` of the future, once it is done: True when the program was
    loaded from the persistent compilation cache (:mod:`fpjax.cache`) instead of compiled."""
    global _POOL, _POOL_PID
    with _POOL_LOCK:
        if _POOL is None or _POOL_PID != os.getpid():
            cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                     else os.cpu_count() or 1)
            _POOL = ThreadPoolExecutor(max_workers=max(1, cores),
                                       thread_name_prefix="fpjax-compile")
            _POOL_PID = os.getpid()
    info: dict = {}

    def job():
        asked, found = lookups()
        out = lowered.compile()
        asked, found = lookups()[0] - asked, lookups()[1] - found
        info["from_cache"] = asked > 0 and found == asked
        return out

    future = _POOL.submit(job)
    future.info = info
    return future


@contextlib.contextmanager
def cancel_on_error(futures):
    """On an exception (or Ctrl-C) in the block, cancel the compiles in ``futures`` that have
    not started, so that leaving does not wait for them (one already running finishes)."""
    try:
        yield
    except BaseException:
        for f in futures:
            if isinstance(f, Future):
                f.cancel()
        raise


class Batched:
    """``many(batch) -> outputs`` (both with a leading batch axis) jitted and, over a mesh of
    several devices, split with ``shard_map`` (no collectives). Inputs are padded to a multiple
    of the device count with at least ``min_rows`` rows per device, repeating the last scenario;
    the padding rows are cut from the outputs. ``lower(example).compile()`` mirrors a jitted
    function's ahead-of-time path (the result is a :class:`Batched` again)."""

    def __init__(self, many: Callable, devices=None, *, min_rows: int = 1, _run=None):
        self.mesh = _mesh_of(devices)
        self.n_dev = 1 if self.mesh is None else int(self.mesh.devices.size)
        self.min_rows = int(min_rows)
        self.many = many
        if _run is not None:
            self.run = _run
        elif self.mesh is None:
            self.run = jax.jit(many)
        else:
            spec = PartitionSpec(AXIS)
            # check_vma=False: the per-device body is a plain batch with no collectives
            self.run = jax.jit(jax.shard_map(many, mesh=self.mesh, in_specs=spec,
                                             out_specs=spec, check_vma=False))
        self.jitted = self.run  # for cache inspection (``jitted._cache_size()``)

    def pad(self, batch):
        padded, S = pad_rows(batch, self.n_dev, self.min_rows * self.n_dev)
        if self.mesh is not None:
            padded = shard(padded, self.mesh)
        return padded, S

    def __call__(self, batch):
        padded, S = self.pad(batch)
        out = self.run(padded)
        return out if batch_size(padded) == S else cut_rows(out, S)

    def lower(self, example):
        """Trace and lower for ``example``'s shapes (now, on this thread); the result's
        ``compile()`` gives a :class:`Batched` running the compiled program, its
        ``compile_ahead()`` a Future of one (:func:`compile_ahead`)."""
        outer = self
        lowered = self.run.lower(self.pad(example)[0])

        def wrap(compiled):
            b = Batched.__new__(Batched)
            b.__dict__.update(outer.__dict__)
            b.run = compiled
            return b

        class _Lowered:
            def compile(self):
                return wrap(lowered.compile())

            def compile_ahead(self) -> Future:
                return compile_ahead(self)  # the module's function: self.compile() there

        return _Lowered()


def vmapped(one: Callable, devices=None, *, min_rows: int = 1) -> Batched:
    """:class:`Batched` of ``vmap(one)``."""
    return Batched(jax.vmap(one), devices, min_rows=min_rows)


def simulator(system, T: float, *, record_every: int = 0, checkpoint_every: int = 0,
              stability: bool | str = "auto", devices=None):
    """``jit(vmap(simulate))`` over stacked params, returning ``(metrics, acc, trace)`` with the
    batch leading; with ``devices`` (an int, a device list or a Mesh) split over them (any batch
    size: padded to a multiple of the device count, cut back after). Compiles once per batch
    shape; numeric values (delays, gains, references, ...) never recompile. A ``record_every``
    that records nothing (more than the run's steps) or does not fit the loop's delay block is
    refused here (:func:`fpjax.validate.check_record_every`)."""
    check_horizon_steps(T, system.dt)
    record_every = check_record_every(record_every, T, system.dt,
                                      block=getattr(system, "block", 0))

    def many(P):
        res = simulate_batch(system, P, T, record_every=record_every,
                             checkpoint_every=checkpoint_every, stability=stability)
        return res.metrics, res.acc, res.trace

    return Checked(jax.jit(many) if devices is None else Batched(many, devices), system)


class Checked:
    """A batched simulation ``fn`` whose calls (and ``lower``) first check concrete params on
    the host with the loop's own ``check`` (:func:`fpjax.validate.check_run`: delays inside the
    loop's buffer, finite values, ...), before anything runs; under a trace (inside a user's
    ``jit``) values are unknown and nothing is checked. Everything else is ``fn``'s."""

    def __init__(self, fn, system):
        self.fn, self.system = fn, system

    def __call__(self, params):
        check_run(self.system, params, batched=True)
        return self.fn(params)

    def lower(self, params, *args, **kwargs):
        check_run(self.system, params, batched=True)
        return self.fn.lower(params, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.fn, name)


# ------------------------------------------------------------------------------------------
# The chunk loop
# ------------------------------------------------------------------------------------------


def stack(params_list):
    """Stack a list of Params (same structure) along a new leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                                  *params_list)


def broadcast(params, batch: int):
    """Repeat one scenario's Params ``batch`` times (then vary some leaves)."""
    return jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(jnp.asarray(x), (batch,) + jnp.shape(x)), params)


def to_numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def run_in_chunks(fn, batch, chunk: int, on_chunk=None, start_chunk: int = 0):
    """Apply a batched function to ``batch`` (a pytree, leading axis S) in chunks of ``chunk``.

    Every call sees the same shapes (the last chunk is padded by repeating its last scenario
    and the padding is cut from the result), so ``fn`` compiles once. ``on_chunk(i, lo, hi,
    out)`` is called after each chunk with host (NumPy) results. Returns the list of per-chunk
    host results (``None`` for chunks below ``start_chunk``, which are skipped).
    """
    c = whole_number(chunk)
    if c is None or c < 1:
        raise ValueError(f"chunk={chunk!r} must be a whole number >= 1 (scenarios per call)")
    S = batch_size(batch)
    paths = jax.tree_util.tree_flatten_with_path(batch)[0]
    odd = [(jax.tree_util.keystr(k), np.shape(v)[:1]) for k, v in paths
           if np.ndim(v) == 0 or np.shape(v)[0] != S]
    if odd:  # a chunk's rows would be taken past its end (repeated: silently wrong)
        raise ValueError(f"batch: every leaf needs the batch's {S} rows on its leading axis; "
                         + ", ".join(f"{k} has {'none' if not n else n[0]}" for k, n in odd[:4])
                         + ": give every leaf one row per scenario")
    chunk = min(c, S)
    results = []
    for i, lo in enumerate(range(0, S, chunk)):
        if i < start_chunk:
            results.append(None)
            continue
        hi = min(lo + chunk, S)
        out = cut_rows(to_numpy(fn(take_rows(batch, lo, hi, chunk))), hi - lo)
        if on_chunk is not None:
            on_chunk(i, lo, hi, out)
        results.append(out)
    return results


def concat(results):
    """Concatenate per-chunk host results (the list :func:`run_in_chunks` returns)."""
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *results)


__all__ = ["AXIS", "Batched", "Checked", "batch_size", "cancel_on_error", "compile_ahead", "concat",
           "cut_rows", "global_mesh", "local_mesh", "pad_rows", "run_in_chunks", "shard", "simulator", "take_rows", "to_numpy",
           "vmapped"]
