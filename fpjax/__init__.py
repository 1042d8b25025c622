"""fpjax: batched simulation of predictor-based controllers for LTI plants with input delay.

float64 is switched on here, before any array exists (set ``FPJAX_X64=0`` in the environment to
leave JAX's float32 default alone). float32 runs stay possible with x64 on: pass float32 leaves
(``fpjax.cast(params, jnp.float32)``) and every derived array follows their dtype.

Compiled programs are kept in JAX's persistent compilation cache (``fpjax.cache``), so a later
process running the same loop loads it instead of compiling it: ``FPJAX_CACHE=0`` turns this
off, ``FPJAX_CACHE_DIR`` chooses the directory.
"""
import os as _os

# XLA CPU's concurrency-optimised scheduler was seen to deadlock intermittently on large batched
# programs here (all threads asleep); with it off, no hang in repeated stress runs. XLA reads
# the flag when its backend starts, i.e. at the first computation, after this import.
_NO_DEADLOCK = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if "xla_cpu_enable_concurrency_optimized_scheduler" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _NO_DEADLOCK).strip()

# YNNPACK (XLA CPU's library for dots and reductions, in jaxlib 0.10) takes over the batched
# small matrix-vector products of the loops (a reduce over 2-6 elements per scenario) from
# about 1000 scenarios per call, and runs them slower than XLA's own loops (the project's
# benchmarks measure it). Off unless XLA_FLAGS already chooses
# (``--xla_cpu_experimental_ynn_fusion_type=...``).
try:
    from jaxlib.version import __version__ as _jaxlib_version

    _HAS_YNN = tuple(int(p) for p in _jaxlib_version.split(".")[:2]) >= (0, 10)
except Exception:  # noqa: BLE001 - an unknown jaxlib: leave its flags alone
    _HAS_YNN = False
if _HAS_YNN and "xla_cpu_experimental_ynn_fusion_type" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "")
                                + " --xla_cpu_experimental_ynn_fusion_type=").strip()

# XLA CPU's newer MLIR fusion emitters take about twice as long to compile fpjax's programs (the
# discretisation's small matrix kernels, the loop's step) as its classic elemental emitters, and
# run them no faster (the project's benchmarks measure it); the classic ones are used unless
# XLA_FLAGS already chooses (``--xla_cpu_use_fusion_emitters=true``). The two may round a
# multiply-add differently (results agree to the last bits, not always bit for bit).
if "xla_cpu_use_fusion_emitters" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "")
                                + " --xla_cpu_use_fusion_emitters=false").strip()

import jax as _jax  # noqa: E402

if _os.environ.get("FPJAX_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

# The persistent compilation cache (fpjax.cache): on by default in a per-user directory keyed by
# the fpjax/JAX/jaxlib versions; FPJAX_CACHE=0 turns it off, FPJAX_CACHE_DIR moves it.
from fpjax import cache  # noqa: E402

cache.configure()

from fpjax.types import cast  # noqa: E402
from fpjax.delay import delay_line, split_delay  # noqa: E402
from fpjax.reference import RefParams, reference, steps_reference, sine_reference  # noqa: E402
from fpjax.plant import PlantParams, lti_plant  # noqa: E402
from fpjax.observer import ObserverParams, disturbance_predictor, observer_gains  # noqa: E402
from fpjax.predictor import ModelParams, predictor  # noqa: E402
from fpjax.controller import PIParams, pi_controller, double_pole_gains  # noqa: E402
from fpjax.loops.lti import SCHEMES, Params, closed_loop  # noqa: E402
from fpjax.batch import simulator as batch_simulator  # noqa: E402
from fpjax.simulate import Metrics, METRIC_NAMES, simulate  # noqa: E402
from fpjax.validate import FpjaxInputError, check_params  # noqa: E402
from fpjax import nonlinear, presets  # noqa: E402

__all__ = [
    "cast", "delay_line", "split_delay", "RefParams", "reference", "steps_reference",
    "sine_reference", "PlantParams", "lti_plant", "ObserverParams", "disturbance_predictor",
    "observer_gains", "ModelParams", "predictor", "PIParams", "pi_controller",
    "double_pole_gains", "SCHEMES", "Params", "closed_loop", "Metrics", "METRIC_NAMES",
    "simulate", "batch_simulator", "FpjaxInputError", "check_params", "presets", "nonlinear",
    "cache",
]
