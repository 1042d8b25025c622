"""Plant families: the registry the CLIs and the study API look families up in.

A family declares its settings once, in a :class:`~fpjax.knobs.KnobTable`, and turns
plain values into a loop and its params (:class:`~fpjax.families.base.Family`). Built in:

- ``scalar`` (:mod:`fpjax.families.scalar`): first-order plants, the DC motor of Table II;
- ``uav`` (:mod:`fpjax.families.uav`): the multirotor of seed §IV-B;
- ``statespace`` (:mod:`fpjax.families.statespace`): LTI plants of any (n, m), from matrices
  or a python-control ``StateSpace`` (its table is built per plant: ``for_plant(A, B, C)``).

Where a family lives: its module here holds its knob table (``TABLE``, each setting declared
once), the mapping of one scenario's values to the loop's params (``make_params``, jnp only),
the checks on those values, and the :class:`Family` subclass whose ``system`` builds the loop;
the loop itself (structure and arithmetic, no settings) is in :mod:`fpjax.loops`
(:mod:`fpjax.loops.lti` for the scalar and state-space families, :mod:`fpjax.loops.uav`).
The family also says what the front-ends may do with it (``output_names``, ``estimators``,
``varying_delay``, ``block_lines``, and for ``fpjax-sim``'s runner ``experiment_variants``,
``default_scheme``, ``experiment_writer``: :mod:`fpjax.studies.experiment`).

Adding a family is one module that defines a :class:`Family` subclass (its table,
``make_params``, ``system``, the checks) and calls :func:`register` (or an entry in
:data:`BUILTIN`, imported lazily); a new kind of loop goes in :mod:`fpjax.loops`::

    from fpjax import families
    fam = families.get("scalar")
    loop, params = fam.make("proposed", {"plant.a": -0.9, "plant.b": 812.7, "plant.h": 1.0,
                                         "reference.levels": [700.0]}, controller__r=2)
"""
from __future__ import annotations

import importlib

from fpjax.families.base import Family
from fpjax.knobs import REQUIRED, RULE, Knob, KnobTable
from fpjax.validate import FpjaxInputError

BUILTIN = {"scalar": "fpjax.families.scalar:FAMILY", "uav": "fpjax.families.uav:FAMILY",
           "statespace": "fpjax.families.statespace:FAMILY"}
_REGISTRY: dict = {}


def register(family: Family, *, replace: bool = False) -> Family:
    """Make ``family`` available under ``family.name``."""
    if not family.name:
        raise ValueError("a family needs a name")
    if family.name in _REGISTRY and not replace and _REGISTRY[family.name] is not family:
        raise ValueError(f"plant family {family.name!r} is registered already")
    _REGISTRY[family.name] = family
    return family


def names() -> list:
    return sorted(set(BUILTIN) | set(_REGISTRY))


def get(name) -> Family:
    """The family registered as ``name`` (a :class:`Family` passes through)."""
    if isinstance(name, Family):
        return name
    if name not in _REGISTRY:
        if name not in BUILTIN:
            raise FpjaxInputError(f"plant family {name!r} is unknown; known families: {names()}")
        mod, attr = BUILTIN[name].split(":")
        register(getattr(importlib.import_module(mod), attr))
    return _REGISTRY[name]


__all__ = ["Family", "Knob", "KnobTable", "REQUIRED", "RULE", "register", "get", "names"]
