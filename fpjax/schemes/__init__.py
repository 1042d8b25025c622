"""Schemes: the controllers a closed loop runs, as plug-ins, and their registry.

A **scheme** is a :class:`Scheme`: a structure-only factory (``build``) plus the facts the rest of
fpjax asks for. The loop (:func:`fpjax.loops.lti.closed_loop`) owns the plant, its delay line,
the reference, an online delay estimator and the metrics; the scheme owns everything between
the measurement and the command. Like an optax ``GradientTransformation``, ``build(spec)``
returns a :class:`Parts` of pure functions over a params pytree:

- ``discretise(params) -> coeffs``: once per scenario (matrix exponentials, gains). ``params``
  is the loop's :class:`fpjax.loops.lti.Params`: ``params.model`` (the controller's model
  ``A``, ``B`` and delay ``h`` = ĥ), ``params.gains`` (``kp``, ``ki``, each ``(m, n)``),
  ``params.observer`` (the disturbance predictor's gains) and ``params.scheme``, the scheme's
  own pytree, built by ``Scheme.params(values, dtype)`` from its declared knobs (``()`` for a
  scheme without knobs of its own). Every number is a leaf: new values never recompile.
  :func:`fpjax.simulate.simulate` runs the loop's whole discretisation through
  :func:`fpjax.types.pooled_expm`: the exponentials asked of ``expm_phi``, ``expm_phis`` and
  ``expm_foh`` become one batched exponential (the same numbers to round-off), so
  ``discretise`` must be pure (it is traced up to three times).
- ``init(coeffs, x0, u_hist) -> state``: any pytree (NamedTuples for readable σ diagnostics).
- ``step(coeffs, state, inputs: SchemeInputs) -> (state, SchemeOut)``. ``inputs`` carries the
  step index ``k``, the time ``t``, the measured state ``x = x(t_k)``, the previous command
  ``u_prev = u_{k-1}``, ``h_in`` (the online estimate ĥ_k with an estimator, ``()`` without)
  and ``reference(ahead=None) -> Refs``: ``x_r(t)``, ``x_r'(t)``, ``x_r(t + ahead)``,
  ``x_r'(t + ahead)`` (``ahead=None``: the model delay ĥ). :class:`SchemeOut` returns the
  command ``u`` (``(m,)``), the prediction ``X`` the command was formed on (``(n,)``), and
  optionally the uncorrected prediction ``P``, the disturbance prediction ``dhat`` and, with an
  estimator, the ĥ used (``h_hat``, which the loop's recorded preview reference follows).
- ``start(coeffs, state, k0) -> state`` (or ``None``): opens a block of a block-mode delay
  line (:mod:`fpjax.delay`); only schemes with ``block_lines=True`` get ``spec.block > 1``
  (the others keep their own lines per step, whatever the loop's plant line does).

A scheme declares: ``name``; ``description``; ``predicts`` (the symbol of the state its ``X``
is, ``"x"`` for none); ``uses_disturbance_predictor`` (the disturbance predictor's gains and
structural settings matter); ``affine`` (its step is affine in its state and inputs: the loop's
``linear`` flag); ``families`` (the plant families it runs on); ``knobs`` (its own numeric
settings, :class:`~fpjax.knobs.Knob` s named ``controller.*``, declared once); and
``tunable`` (the knobs ``fpjax-tune`` may vary). **σ**: a loop whose scheme is affine (and that
has no nonlinear part elsewhere: the finite-time disturbance predictor, an online estimator)
gets its growth rate from the free response (:func:`fpjax.loops.lti.homogeneous`, every
exogenous signal removed) or the spectrum of its step; any other loop from the tangent of its
step (:mod:`fpjax.stability`). State leaves named ``buf``/``ubuf`` are ring buffers (never
frozen when a scenario diverges).

The registry (:func:`get`, :func:`register`, :func:`names`) is the only place that knows the
names: ``get`` takes a registered name, a :class:`Scheme`, or an import path
(``"my_lab.schemes.my_predictor"``, the object a module defines; ``"pkg.mod:attr"`` works too),
which it imports, checks and registers. The public API a scheme in a user's file may build on
is :data:`PUBLIC_API` (the classic schemes of :mod:`fpjax.schemes.classic` use nothing else).
"""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple

from fpjax.validate import FpjaxInputError

# modules a scheme written outside fpjax may import (with their names that do not start with _)
PUBLIC_API = ("fpjax.schemes", "fpjax.controller", "fpjax.predictor", "fpjax.plant",
              "fpjax.delay", "fpjax.types", "fpjax.knobs")


class LoopSpec(NamedTuple):
    """The structure a scheme is built for (no numbers that a sweep varies)."""

    n: int  # states
    m: int  # inputs
    dt: float  # controller step
    capacity: int  # delay-buffer length in steps (delays up to (capacity - 2) dt)
    r: int = 2  # disturbance-predictor order
    gain_rule: str = "binomial"
    resync_every: int | None = None
    block: int = 0  # > 1: block-mode delay lines (block_lines schemes only)
    disturbance: str = "sanz"  # disturbance predictor kind
    estimator: bool = False  # ĥ is an input of each step (SchemeInputs.h_in)


class Refs(NamedTuple):
    r_now: Any  # x_r(t)
    dr_now: Any  # x_r'(t)
    r_ahead: Any  # x_r(t + ahead)
    dr_ahead: Any  # x_r'(t + ahead)


class SchemeInputs(NamedTuple):
    k: Any
    t: Any
    x: Any  # x(t_k), measured
    u_prev: Any  # u_{k-1}
    h_in: Any  # ĥ_k of an online estimator, () without one
    reference: Callable  # reference(ahead=None) -> Refs


class SchemeOut(NamedTuple):
    u: Any  # (m,) the command u_k
    X: Any  # (n,) the prediction it was formed on
    P: Any = ()  # the uncorrected prediction (default X)
    dhat: Any = ()  # the disturbance prediction (default 0)
    h_hat: Any = ()  # with an estimator: the ĥ used


class Parts(NamedTuple):
    """What ``Scheme.build(spec)`` returns (see the module docstring)."""

    discretise: Callable
    init: Callable
    step: Callable
    start: Callable | None = None


def no_params(values, dtype):
    return ()


@dataclass(frozen=True, eq=False)
class Scheme:
    """A controller as a plug-in (module docstring). ``notes``: a description per family,
    where one family's version differs; ``observer_order``: a fixed disturbance-predictor
    order (``None``: the configured ``controller.r``); ``preview``: the error's reference is
    ``x_r(t + ĥ)`` (reports draw it); ``block_lines``/``estimators``: it takes block-mode delay
    lines / an online delay estimate."""

    name: str
    build: Callable | None
    description: str = ""
    predicts: str = "x"
    uses_disturbance_predictor: bool = False
    affine: bool = True
    families: tuple = ("scalar", "statespace")
    knobs: tuple = ()
    tunable: tuple = ("controller.kp", "controller.ki", "controller.lam")
    params: Callable = no_params
    preview: bool = False
    observer_order: int | None = None
    block_lines: bool = False
    estimators: bool = False
    notes: Mapping = field(default_factory=dict)

    def describe(self, family: str = "") -> str:
        return self.notes.get(family, self.description)

    def __repr__(self):
        return f"<scheme {self.name}>"


REQUIRED_ATTRS = ("name", "build", "description", "predicts", "uses_disturbance_predictor",
                  "affine", "families", "knobs", "tunable", "params")

BUILTIN = {n: "fpjax.schemes.seed:" + n.upper() for n in ("pi", "fsa", "lechappe", "du",
                                                          "proposed", "sanz2017")}
BUILTIN.update({"smith": "fpjax.schemes.classic.smith:SMITH",
                "filtered_smith": "fpjax.schemes.classic.filtered_smith:FILTERED_SMITH",
                "truncated": "fpjax.schemes.classic.truncated:TRUNCATED"})
_REGISTRY: dict = {}


def check_scheme(obj, where: str = "") -> Scheme:
    """``obj`` if it follows the protocol; else an error naming what is missing."""
    miss = [a for a in REQUIRED_ATTRS if not hasattr(obj, a)]
    if miss:
        raise FpjaxInputError(f"{obj!r}{where} is not a scheme: it lacks {miss} (build one with "
                              "fpjax.schemes.Scheme(name=..., build=..., ...))")
    if not isinstance(obj.name, str) or not obj.name or "/" in obj.name:
        raise FpjaxInputError(f"{obj!r}{where}: a scheme's name must be a non-empty string "
                              f"without '/', got {obj.name!r}")
    if obj.build is not None and not callable(obj.build):
        raise FpjaxInputError(f"scheme {obj.name}{where}: build must be callable "
                              "(build(spec) -> Parts(discretise, init, step))")
    from fpjax.knobs import Knob

    for k in obj.knobs:
        if not isinstance(k, Knob) or not k.name.startswith("controller."):
            raise FpjaxInputError(f"scheme {obj.name}{where}: its knobs must be Knob s named "
                                  f"controller.*, got {k!r}")
    return obj


def register(scheme, *, replace: bool = False) -> Scheme:
    """Make ``scheme`` available under ``scheme.name`` (checked against the protocol)."""
    check_scheme(scheme)
    if scheme.name in BUILTIN and scheme.name not in _REGISTRY:
        _load_builtin(scheme.name)
    old = _REGISTRY.get(scheme.name)
    if old is not None and old is not scheme and not replace:
        raise FpjaxInputError(f"a scheme named {scheme.name!r} is registered already: give "
                              "yours another name, or register(..., replace=True)")
    _REGISTRY[scheme.name] = scheme
    return scheme


def _load_builtin(name: str) -> Scheme:
    mod, attr = BUILTIN[name].split(":")
    obj = getattr(importlib.import_module(mod), attr)
    _REGISTRY.setdefault(name, obj)
    return _REGISTRY[name]


def names(family: str | None = None) -> list:
    """Registered scheme names (those that run on ``family``, if given)."""
    out = sorted(set(BUILTIN) | set(_REGISTRY))
    if family is None:
        return out
    return [n for n in out if family in get(n).families]


def owners(knob: str, family: str | None = None) -> list:
    """The registered schemes (on ``family``, if given) that declare ``knob`` as their own."""
    return [n for n in names(family) if knob in {k.name for k in get(n).knobs}]


def resolve(path: str, where: str = "controller._target_") -> Scheme:
    """Import the scheme at ``path`` (``pkg.mod.obj`` or ``pkg.mod:obj``), check it, register it."""
    path = str(path)
    mod, sep, attr = path.partition(":")
    if not sep:
        mod, _, attr = path.rpartition(".")
    if not mod or not attr:
        raise FpjaxInputError(f"{where}={path} is not an import path: write module.object, e.g. "
                              f"{where}=my_lab.schemes.my_predictor")
    try:
        module = importlib.import_module(mod)
    except ImportError as e:
        raise FpjaxInputError(f"{where}={path}: module {mod!r} cannot be imported ({e}): put "
                              "it on PYTHONPATH or fix the path") from None
    if not hasattr(module, attr):
        raise FpjaxInputError(f"{where}={path}: module {mod!r} defines no {attr!r}")
    obj = getattr(module, attr)
    if not hasattr(obj, "build") and inspect.isfunction(obj):
        obj = obj()  # a function that returns the scheme
    check_scheme(obj, f" ({where}={path})")
    if _REGISTRY.get(obj.name) is not obj:
        register(obj, replace=obj.name not in BUILTIN)
    _IMPORTED[obj.name] = path
    return obj


_IMPORTED: dict = {}  # scheme name -> the import path it was resolved from (resolve)


def import_path(name: str) -> str | None:
    """The import path the scheme ``name`` was resolved from (:func:`resolve`, the CLI's
    ``controller._target_``), or None (a built-in, or one registered from Python)."""
    return _IMPORTED.get(str(name))


def get(name, where: str = "controller") -> Scheme:
    """The scheme registered as ``name``; a scheme object passes through (checked, and
    registered under its name); an import path is resolved (:func:`resolve`)."""
    if not isinstance(name, str):
        check_scheme(name, f" ({where})")
        if _REGISTRY.get(name.name) is not name:
            register(name, replace=name.name not in BUILTIN)
        return name
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in BUILTIN:
        return _load_builtin(name)
    if "." in name or ":" in name:
        return resolve(name, where + "._target_" if where == "controller" else where)
    raise FpjaxInputError(f"{where}={name} is not a known scheme; known: {names()} (or give "
                          "the import path of your own: controller._target_=module.object)")


__all__ = ["Scheme", "Parts", "SchemeInputs", "SchemeOut", "Refs", "LoopSpec", "PUBLIC_API",
           "get", "register", "names", "resolve", "check_scheme"]
