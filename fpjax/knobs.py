"""Knob tables: the one declaration of every setting a plant family has.

A :class:`Knob` names a setting by its dotted path (the same string a config key and a sweep
axis use: ``plant.h``, ``controller.r``, ``reference.levels``), and carries its default, its
type, its admissible range, its unit and label, where it lands in the params pytree, and
whether it is *structural* (it changes the compiled program: an observer order, a step size)
or *numeric* (an array leaf: a sweep may vary it without recompiling). A family's
:class:`KnobTable` is the only place these facts live; from it derive

- defaults and completion (:meth:`KnobTable.complete`),
- validation with messages that name the setting and the fix (:meth:`KnobTable.check`,
  :meth:`Knob.coerce`), applied by every entry point before anything compiles,
- the axis names a sweep accepts (:meth:`KnobTable.axis_names`),
- report labels and units (:meth:`KnobTable.label`), and the table in the docs
  (:meth:`KnobTable.markdown`).

Only NumPy is used here (no JAX, no Hydra): checks run on concrete values, scalars or a batch's
columns alike.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from fpjax.validate import FpjaxInputError, UnknownSetting, whole_number  # noqa: F401  (re-exported)

KINDS = ("float", "int", "bool", "vector", "choice", "seed")


class _Required:
    def __repr__(self):
        return "required"


REQUIRED = _Required()   # no default: the setting must be given
RULE = None              # no default value: absent means "derived" (say how in ``place``)


@dataclass(frozen=True)
class Knob:
    """One setting. ``lo``/``hi`` bound numeric values (``open_lo``/``open_hi``: strict);
    ``choices`` for ``kind="choice"``; ``length`` (vectors) a fixed length or ``None``;
    ``group``: settings that exist only with a structural option (``"delay"``: a time-varying
    delay, ``"estimator"``: an online delay estimator); ``fix``: what to write instead;
    ``zero_scalar``: a vector of fixed ``length`` also accepts a bare 0 (all zeros)."""

    name: str
    default: Any = REQUIRED
    kind: str = "float"
    unit: str = ""
    label: str = ""
    place: str = ""
    lo: float | None = None
    hi: float | None = None
    open_lo: bool = False
    open_hi: bool = False
    choices: tuple = ()
    length: int | None = None
    structural: bool = False
    group: str = ""
    fix: str = ""
    example: Any = None
    zero_scalar: bool = False  # vectors of fixed length: a bare 0 means all zeros
    # a knob of a ``group`` whose value other than its default asks for the group's effect
    # (a delay amplitude, a jitter): set while the group is off, it is refused, not ignored
    activates: bool = False


    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"knob {self.name}: kind {self.kind!r} is not one of {KINDS}")

    @property
    def sweepable(self) -> bool:
        return not self.structural and self.kind in ("float", "vector", "seed")

    # -- messages ------------------------------------------------------------------------
    def _range_text(self) -> str:
        lo = None if self.lo is None else f"{'>' if self.open_lo else '>='} {_num(self.lo)}"
        hi = None if self.hi is None else f"{'<' if self.open_hi else '<='} {_num(self.hi)}"
        return " and ".join(p for p in (lo, hi) if p)

    def _hint(self) -> str:
        if self.fix:
            return self.fix
        eg = self.example if self.example is not None else (
            self.default if self.default not in (REQUIRED, RULE) else None)
        if eg is None:
            return ""
        if isinstance(eg, bool):
            eg = str(eg).lower()
        elif isinstance(eg, (list, tuple, np.ndarray)):
            eg = "[" + ",".join(f"{float(v):g}" for v in np.ravel(eg)) + "]"
        elif isinstance(eg, float):
            eg = f"{eg:.4g}"
        return f"e.g. {self.name}={eg}"

    def error(self, value, what: str, where: str = "", *, typed: bool = False,
              fix: str | None = None) -> FpjaxInputError:
        """``name must be <type>, got <value>`` (``typed``) or ``name=<value> <what>``, then
        where it came from and the fix (``fix``: instead of the knob's own, e.g. for a value
        that came from a sweep axis or a range rather than from one setting)."""
        hint = self._hint() if fix is None else fix
        shown = (repr(str(value)) if isinstance(value, (str, np.str_)) and self.kind != "choice"
                 else _show(value))
        head = (f"{self.name} {what}, got {_show(value)!r}{where}" if typed
                else f"{self.name}={shown}{where} {what}")  # a string in quotes: '1.0'
        return FpjaxInputError(head + (f": set {hint}" if hint and hint.startswith("e.g.")
                                       else (f": {hint}" if hint else "")))

    # -- coercion and checks -------------------------------------------------------------
    def coerce(self, value, where: str = ""):
        """The value as this knob's type (a float, an int, a tuple of floats, a choice),
        refusing what is not (``1.5`` for an integer, ``abc`` for a number, ``maybe`` for a
        flag) — never silently rounded. Integers are range-checked here; numbers are checked
        for finiteness and range by :meth:`check_array` (after the family's own checks)."""
        if self.kind == "bool":
            if isinstance(value, (bool, np.bool_)):
                return bool(value)
            raise self.error(value, "must be true or false", where, typed=True)
        if self.kind == "choice":
            if str(value) not in tuple(str(c) for c in self.choices):
                raise self.error(value, f"is not one of {list(self.choices)}", where)
            return str(value)
        if self.kind in ("int", "seed"):
            v = whole_number(value)
            if v is None:
                raise self.error(value, "must be a whole number", where, typed=True)
            self._bounds(np.asarray(v), value, where)
            return v
        if self.kind == "vector":
            if (self.zero_scalar and self.length is not None and np.ndim(value) == 0
                    and isinstance(value, (int, float, np.number))
                    and not isinstance(value, (bool, np.bool_)) and float(value) == 0.0):
                return (0.0,) * self.length
            if isinstance(value, (str, bytes)) or np.ndim(value) == 0 and not isinstance(
                    value, (list, tuple, np.ndarray)):
                raise self.error(value, "must be a list of numbers", where, typed=True)
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise self.error(value, "must be a list of numbers", where, typed=True) from None
            if arr.ndim != 1:
                raise self.error(value, "must be a flat list of numbers", where, typed=True)
            if self.length is not None and arr.size != self.length:
                raise self.error(value, f"needs {self.length} entries, got {arr.size}", where)
            return tuple(float(v) for v in arr)
        # float
        if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
            if isinstance(value, str):
                try:
                    value = float(value)
                except ValueError:
                    raise self.error(value, "must be a number", where, typed=True) from None
            else:
                raise self.error(value, "must be a number", where, typed=True)
        try:
            return float(value)
        except (TypeError, ValueError):
            raise self.error(value, "must be a number", where, typed=True) from None

    def check_array(self, arr, where: str = "", fix: str | None = None) -> None:
        """Range and finiteness of a batch column (or a scalar) of this knob (``fix``: the
        fix a refusal names, instead of the knob's own)."""
        a = np.asarray(arr)
        if self.kind in ("float", "vector", "int", "seed") and a.dtype.kind not in "iuf":
            raise self.error(arr, "must be a number" + (" or a list of numbers"
                                                         if self.kind == "vector" else ""),
                             where, fix=fix)
        if self.kind in ("float", "vector"):
            self._finite(a.astype(float), arr, where, fix)
        if self.kind in ("int", "seed") and a.dtype.kind == "f" and np.any(a != np.round(a)):
            raise self.error(arr, "must hold whole numbers", where, fix=fix)
        if self.kind != "choice":
            self._bounds(a.astype(float), arr, where, fix)

    def _finite(self, arr, value, where, fix=None):
        if not np.all(np.isfinite(arr)):
            raise self.error(value, "is not a finite number", where, fix=fix)

    def _bounds(self, arr, value, where, fix=None):
        if arr.size == 0:
            return
        bad = np.zeros(arr.shape, bool)
        if self.lo is not None:
            bad |= (arr <= self.lo) if self.open_lo else (arr < self.lo)
        if self.hi is not None:
            bad |= (arr >= self.hi) if self.open_hi else (arr > self.hi)
        if np.any(bad):
            shown = value if np.ndim(value) == 0 else np.asarray(arr)[bad].ravel()[0]
            raise self.error(shown, f"must be {self._range_text()}", where, fix=fix)


def _num(v) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 2 ** 53 else f"{v:g}"


def _show(value) -> str:
    if isinstance(value, np.ndarray):
        return np.array2string(value, threshold=6)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_show(v) for v in value) + "]"
    if isinstance(value, str):
        return value if value else "''"
    return f"{value:g}" if isinstance(value, float) else str(value)


# what switches a knob group on (the knobs of a group exist only with it): in words, and the
# setting that does it
GROUP_NEEDS = {"delay": ("a time-varying true delay", "plant.delay.varying=true"),
               "estimator": ("an online delay estimator", "estimator=<kind>")}


def is_default(k: Knob, value) -> bool:
    """Whether ``value`` (a value or a column of them) is the knob's default everywhere."""
    try:
        a, d = np.asarray(value, float), np.asarray(k.default, float)
        if a.size == 0 or d.size == 0:
            return a.size == d.size
        return bool(np.all(a == d))
    except (TypeError, ValueError):  # another shape than the default's: not the default
        return False


@dataclass(frozen=True)
class KnobTable:
    """The knobs of one family, in declaration order."""

    knobs: tuple
    family: str = ""
    _by_name: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        by = {}
        for k in self.knobs:
            if k.name in by:
                raise ValueError(f"knob {k.name} declared twice in family {self.family}")
            by[k.name] = k
        object.__setattr__(self, "_by_name", by)

    def __getitem__(self, name: str) -> Knob:
        return self._by_name[name]

    def __contains__(self, name) -> bool:
        return name in self._by_name

    def __iter__(self):
        return iter(self.knobs)

    def get(self, name: str, default=None):
        return self._by_name.get(name, default)

    @property
    def names(self) -> tuple:
        return tuple(self._by_name)

    @property
    def numeric(self) -> tuple:
        """Names of the numeric knobs (array leaves of the params)."""
        return tuple(k.name for k in self.knobs if not k.structural)

    @property
    def structural(self) -> tuple:
        return tuple(k.name for k in self.knobs if k.structural)

    def group(self, name: str) -> tuple:
        return tuple(k.name for k in self.knobs if k.group == name)

    def defaults(self, groups: Iterable[str] = ()) -> dict:
        """Default values of the numeric knobs (optional ones without a default left out);
        knobs of a ``group`` only for the groups given."""
        groups = set(groups)
        return {k.name: k.default for k in self.knobs
                if not k.structural and k.default not in (REQUIRED, RULE)
                and (not k.group or k.group in groups)}

    def unknown(self, names: Iterable[str], allowed: Sequence[str] = ()) -> list:
        return sorted(set(names) - set(self.numeric) - set(allowed))

    def complete(self, values: Mapping, groups: Iterable[str] = (), *,
                 what: str = "scenario") -> dict:
        """Defaults filled; unknown names are a ``KeyError`` that lists the known ones; a
        required knob missing is a ``KeyError`` naming it; knobs of groups not switched on are
        dropped."""
        groups = set(groups)
        unknown = self.unknown(values)
        if unknown:
            raise UnknownSetting(unknown_message(unknown, list(self.numeric), what))
        self.check_groups(values, groups)
        out = self.defaults(groups)
        out.update(values)
        for k in self.knobs:
            if not k.structural and k.default is REQUIRED and k.name not in out:
                raise UnknownSetting(f"{what} needs {k.name!r}")
            if k.group and k.group not in groups:
                out.pop(k.name, None)
        return out

    def check_groups(self, values: Mapping, groups: Iterable[str], where: str = "") -> None:
        """A knob that ``activates`` its group, set to another value than its default while the
        group is off, is refused naming the setting that switches the group on (it would be
        dropped: the loop built without the group never reads it)."""
        groups = set(groups)
        for name, v in values.items():
            k = self._by_name.get(name)
            if k is None or not k.activates or not k.group or k.group in groups:
                continue
            if not is_default(k, v):
                need, switch = GROUP_NEEDS.get(k.group, (f"the {k.group} group", k.group))
                raise FpjaxInputError(
                    f"{name}={_show(v)}{where} has no effect without {need}: set {switch}, or "
                    f"leave {name} at {_show(k.default)}")

    def check(self, values: Mapping, where: str = "", fix: str | None = None) -> None:
        """Types, finiteness and ranges of known knobs in ``values`` (scalars or columns);
        ``fix``: the fix a refusal names, instead of each knob's own."""
        for name, v in values.items():
            k = self._by_name.get(name)
            if k is not None:
                k.check_array(v, where, fix)

    def check_one(self, values: Mapping, where: str = "") -> None:
        """Values of one scenario: a scalar setting holds one number (a column of several
        values belongs to a batch, not to one scenario)."""
        for name, v in values.items():
            k = self._by_name.get(name)
            if (k is not None and k.kind in ("float", "int", "seed", "bool")
                    and (np.size(v) > 1 or np.ndim(v) > 1)):
                raise FpjaxInputError(
                    f"{name}={_show(v)}{where}: one scenario takes one number for {name}: for "
                    "several values build a batch (the family's make_batch with columns) or "
                    "sweep it (an axis of fpjax.studies.SweepSpec)")

    def coerce(self, values: Mapping, where: str = "") -> dict:
        """Each known value as its knob's type (see :meth:`Knob.coerce`)."""
        return {n: (self._by_name[n].coerce(v, where) if n in self._by_name else v)
                for n, v in values.items()}

    def axis_names(self, vector_lengths: Mapping[str, int]) -> list:
        """The names a sweep axis may take: every sweepable scalar knob, and ``<name>.<i>``
        for each entry of a vector knob (its length from ``vector_lengths``)."""
        out = []
        for k in self.knobs:
            if not k.sweepable:
                continue
            if k.kind == "vector":
                out += [f"{k.name}.{i}" for i in range(int(vector_lengths.get(k.name, 0)))]
            else:
                out.append(k.name)
        return out

    def label(self, name: str) -> str:
        """A report label, ``"true delay h [s]"``, for a knob (or a vector entry
        ``name.<i>``); the name itself for anything not declared."""
        base, _, idx = name.rpartition(".")
        k = self._by_name.get(name) or (self._by_name.get(base) if idx.isdigit() else None)
        if k is None or not k.label:
            return name
        lab = k.label + (f" [{idx}]" if k.name != name else "")
        return f"{lab} [{k.unit}]" if k.unit else lab

    def markdown(self) -> str:
        """The table as markdown (name, default, type, range, unit, meaning, place)."""
        rows = ["| setting | default | type | range | unit | meaning | in the params |",
                "|---|---|---|---|---|---|---|"]
        for k in self.knobs:
            d = "required" if k.default is REQUIRED else ("rule" if k.default is RULE
                                                          else _show(k.default))
            rng = k._range_text() or (", ".join(map(str, k.choices)) if k.choices else "")
            kind = k.kind + (" (structural)" if k.structural else "")
            rows.append(f"| `{k.name}` | {d} | {kind} | {rng} | {k.unit} | {k.label} | "
                        f"{k.place} |")
        return "\n".join(rows)


def show(value) -> str:
    """A value as messages show it (``[1,2]`` for a list)."""
    return _show(value)


def unknown_message(unknown: Sequence[str], known: Sequence[str], what: str) -> str:
    """The message for settings no table knows: each with its closest known names, then every
    known one."""
    import difflib

    near = {u: difflib.get_close_matches(u, known, n=2, cutoff=0.6) for u in unknown}
    hint = "; ".join(f"{u}: did you mean {' or '.join(n)}?" for u, n in near.items() if n)
    return (f"unknown {what} setting(s) {list(unknown)}" + (f" ({hint})" if hint else "")
            + f"; known settings: {list(known)}")
