"""The state-space family: ``x' = (A+ΔA) x + (B+ΔB) u(t-h) + d`` with n states and m inputs,
every scheme of the registry (:mod:`fpjax.schemes`) that names it (seed eq. 1 in matrix form).

**Settings.** The matrix shapes are structure; every entry is a numeric knob (an array leaf,
a sweep axis, nothing recompiles across its values). A family instance is bound to its
dimensions: :meth:`StateSpaceFamily.for_plant` (from matrices, or any object with ``.A``,
``.B`` and optionally ``.C`` such as a python-control ``StateSpace``), ``for_dims(n, m, p)``,
or :meth:`~StateSpaceFamily.specialise` (from the raw arrays of a config); the registered
``statespace`` family is unbound and binds itself on :meth:`~StateSpaceFamily.make` from the
values' ``plant.A`` / ``plant.B`` / ``plant.C``. The knob table of a bound instance:

- ``plant.A.<i>.<j>``, ``plant.B.<i>.<j>``: the nominal matrices — the controller's model and
  the truth's base;
- ``plant.dA.<i>.<j>``, ``plant.dB.<i>.<j>`` (absolute) and ``plant.dA_rel.<i>.<j>``,
  ``plant.dB_rel.<i>.<j>`` (relative to the nominal entry): the truth is
  ``A + dA + dA_rel ∘ A`` (∘ entrywise), the same for B; all default to 0. For a 1×1 plant the
  scalar family's names ``plant.da_rel`` / ``plant.db_rel`` are accepted too (the same entry:
  studies written for the DC motor run on its state-space form);
- ``plant.C.<i>.<j>`` (p×n, only where C is given): the tracked output (below);
- ``plant.x0`` (n), ``plant.u_hist`` (m), ``disturbance.d`` (n): vectors (numbers where the
  length is 1), sweepable per entry as ``plant.x0.<i>``;
- ``plant.h``, ``controller.h`` (absent: ĥ = h), ``controller.p0``, ``controller.ft.*``, the
  reference, ``sim.bound``, ``sim.tail_fraction``: as in the scalar family;
- ``controller.kp.<i>.<j>``, ``controller.ki.<i>.<j>`` (m×n, optional): given gains; absent,
  the rule below with ``controller.lam``.

In a config the matrices are nested lists (``A: [[0, 1], [0, -59.2]]``) and the entry knobs
read them by index; a matrix of the wrong shape is refused by name before anything compiles.

**Tracked output and reference.** The loop tracks a state reference x_r (the engine's PI acts
on X - x_r, the feedforwards use B⁺(x_r' - A x_r)). Without C the reference is given per
state (p = n), as for the scalar family. With ``plant.C`` (p×n, p = m) the reference is given
for y = C x, and the family derives the consistent state reference the engine tracks: each
level y* gives the equilibrium x* of ``A x* + B u* = 0, C x* = y*``; the sinusoid
``y = amp ∘ sin(ω t + phase)`` (one ω for all outputs) gives the steady-state sinusoid
``x_r = Im(X e^{jωt})`` with ``(jωI - A) X = B U, C X = amp ∘ e^{j phase}`` (one bordered
linear solve per scenario). So C x_r = y_r exactly and x_r' - A x_r lies in the range of B.

**Gain rule** (``controller.kp`` / ``controller.ki`` absent): pole placement on the delay-free
predicted loop. With a perfect prediction the error e = X - x_r obeys ``e' = A e + B u`` and the
PI law ``u = -kp e - ki ∫e``; every pole of that loop, augmented by the integrators of the
tracked output, is placed at ``-λ`` (``controller.lam``), the scalar family's double-pole rule
generalised:

- no C and m = n (B invertible, every state tracked): ``kp = B⁻¹(A + 2λI)``, ``ki = λ² B⁻¹``
  (each state's error a double pole at -λ; for n = m = 1 exactly ``(2λ + a)/b``, ``λ²/b``);
- m = 1 with a one-row C: Ackermann's formula on ``[[A, 0], [C, 0]]``, ``[[B], [0]]`` with
  all n + 1 poles at -λ, ``kp`` = its state part, ``ki = k_z C`` (the integral acts on y only);
- otherwise (m < n without C, or several inputs with C) there is no unique rule: give
  ``controller.kp`` and ``controller.ki`` (refused before compiling, with that fix).

**Online delay estimators** (``estimator.name`` = ``timestamp``, ``supertwisting``,
``gradient`` or ``bank``, :mod:`fpjax.estimator`): the same knobs as the scalar family's
(``estimator.*``, declared once there and shared), for any (n, m); ``controller.h`` is the
initial ĥ. The ``bank`` identifies the plant's n×n, n×m and n parameters with the delay. An
estimator needs the sanz disturbance predictor and per-step delay lines (both refused
otherwise before compiling).

Not available here (the scalar family has it): a time-varying true delay.
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fpjax.loops.lti import Params
from fpjax.controller import PIParams
from fpjax.estimator import SIZED as EST_SIZED, EstimatorParams, check_bank
from fpjax.families.base import (Family, check_lti_structure, check_reference_steps,
                                 common_structure, controller_structure)
from fpjax.knobs import REQUIRED, RULE, Knob, KnobTable
from fpjax.observer import LEVANT_LAMBDA, ObserverParams
from fpjax.plant import PlantParams
from fpjax.predictor import ModelParams
from fpjax.reference import RefParams
from fpjax.validate import FpjaxInputError, UnknownSetting

# the config arrays a bound table is shaped by, and the shape each must have
ARRAYS = ("plant.A", "plant.B", "plant.C", "plant.dA", "plant.dA_rel", "plant.dB",
          "plant.dB_rel", "controller.kp", "controller.ki", "plant.x0", "plant.u_hist",
          "disturbance.d")
MATRICES = ("plant.A", "plant.B", "plant.C", "plant.dA", "plant.dA_rel", "plant.dB",
            "plant.dB_rel", "controller.kp", "controller.ki")
ALIASES_1x1 = {"plant.da_rel": "plant.dA_rel.0.0", "plant.db_rel": "plant.dB_rel.0.0"}

_MAT_LABELS = {"plant.A": ("nominal A", "model and truth's base"),
               "plant.B": ("nominal B", "model and truth's base"),
               "plant.C": ("tracked output C", "reference derivation, gain rule"),
               "plant.dA": ("ΔA (absolute)", "plant.dA"),
               "plant.dA_rel": ("ΔA / A (relative)", "plant.dA += dA_rel ∘ A"),
               "plant.dB": ("ΔB (absolute)", "plant.dB"),
               "plant.dB_rel": ("ΔB / B (relative)", "plant.dB += dB_rel ∘ B"),
               "controller.kp": ("PI gain kp", "gains.kp (absent: the pole-placement rule)"),
               "controller.ki": ("PI gain ki", "gains.ki (absent: the pole-placement rule)")}


def _entries(name: str, rows: int, cols: int) -> list:
    return [f"{name}.{i}.{j}" for i in range(rows) for j in range(cols)]


def _scalar_table():
    from fpjax.families.scalar import TABLE

    return TABLE


def _estimator_knobs() -> tuple:
    """The online delay estimator's knobs, those of the scalar family (declared there once)."""
    from fpjax.families.scalar import ESTIMATOR_KNOBS

    return tuple(_scalar_table()[name] for name in ESTIMATOR_KNOBS)


def _structure_knobs() -> tuple:
    return (
        *common_structure(),
        *controller_structure(),
        _scalar_table()["estimator.name"],
        _scalar_table()["estimator.candidates"],
    )


def _common_knobs() -> tuple:
    """The knobs that do not depend on the dimensions."""
    return (
        Knob("plant.h", REQUIRED, unit="s", label="true delay h", lo=0.0, place="plant.h",
             example=1.0),
        Knob("controller.h", RULE, unit="s", label="model delay ĥ", lo=0.0,
             place="model.h (absent: = plant.h)"),
        Knob("controller.lam", 1.0, unit="1/s", label="pole-placement rate λ", lo=0.0,
             open_lo=True, place="gains by the rule (all poles at -λ)"),
        Knob("controller.p0", 10.0, unit="1/s", label="observer pole p0", place="observer.p0"),
        Knob("controller.ft.L", 10.0, label="finite-time gain scale L", place="observer.L"),
        Knob("controller.ft.eps", 1.0e-3, label="finite-time regularisation ε",
             place="observer.eps"),
        Knob("controller.ft.lam", tuple(LEVANT_LAMBDA), kind="vector",
             label="Levant's λ_0..λ_5", place="observer.lam"),
        Knob("reference.times", (), kind="vector", unit="s", label="reference step time",
             place="ref.times"),
        Knob("sim.bound", 1.0e4, label="divergence bound on |x|", lo=0.0, open_lo=True,
             place="bound"),
        Knob("sim.tail_fraction", 1.0 / 3.0, label="tail window", lo=0.0, hi=1.0,
             open_lo=True, place="tail_fraction"),
        *_estimator_knobs(),
    )


def _vec_knob(name, length, default, label, place, required=False):
    """A length-``length`` setting: a number where the length is 1 (as the scalar family's)."""
    if length == 1:
        d = REQUIRED if required else (float(np.ravel(default)[0]) if default is not None
                                       else 0.0)
        return Knob(name, d, label=label, place=place)
    d = REQUIRED if required else (tuple(float(v) for v in np.ravel(default))
                                   if default is not None else (0.0,) * length)
    return Knob(name, d, kind="vector", length=length, label=label, place=place,
                zero_scalar=True, example=[0.0] * length)


def build_table(n: int, m: int, p: int, has_C: bool, nominal: Mapping | None = None
                ) -> KnobTable:
    """The knob table of an n-state, m-input plant tracking p outputs (``has_C``: a given C).
    ``nominal`` (``plant.A`` / ``plant.B`` / ``plant.C`` arrays) become the entries' defaults;
    without it they are required."""
    nominal = dict(nominal or {})
    shapes = {"plant.A": (n, n), "plant.B": (n, m), "plant.C": (p, n), "plant.dA": (n, n),
              "plant.dA_rel": (n, n), "plant.dB": (n, m), "plant.dB_rel": (n, m),
              "controller.kp": (m, n), "controller.ki": (m, n)}
    knobs = []
    for name in MATRICES:
        if name == "plant.C" and not has_C:
            continue
        r, c = shapes[name]
        lab, place = _MAT_LABELS[name]
        base = nominal.get(name)
        for i in range(r):
            for j in range(c):
                if name in ("plant.A", "plant.B", "plant.C"):
                    d = REQUIRED if base is None else float(np.asarray(base)[i, j])
                elif name.startswith("controller."):
                    d = RULE
                else:
                    d = 0.0
                knobs.append(Knob(f"{name}.{i}.{j}", d, label=f"{lab} [{i},{j}]",
                                  place=f"{place} [{i},{j}]"))
    if n == 1 and m == 1:
        knobs += [Knob("plant.da_rel", 0.0, label="Δa / a (= plant.dA_rel.0.0)",
                       place="plant.dA += da_rel · A"),
                  Knob("plant.db_rel", 0.0, label="Δb / b (= plant.dB_rel.0.0)",
                       place="plant.dB += db_rel · B")]
    knobs += [_vec_knob("plant.x0", n, None, "initial state", "plant.x0"),
              _vec_knob("plant.u_hist", m, None, "input held before t = 0", "plant.u_hist"),
              _vec_knob("disturbance.d", n, None, "constant disturbance d", "plant.d")]
    # the reference of the tracked output (p components)
    if p == 1:
        knobs += [Knob("reference.levels", REQUIRED, kind="vector", label="reference level",
                       place="ref.levels", example=[1.0]),
                  Knob("reference.amp", 0.0, label="sine amplitude", place="ref.amp"),
                  Knob("reference.omega", 0.0, unit="rad/s", label="sine frequency",
                       place="ref.omega"),
                  Knob("reference.phase", 0.0, unit="rad", label="sine phase",
                       place="ref.phase")]
    else:
        knobs += [Knob(f"reference.levels.{i}", REQUIRED, kind="vector",
                       label=f"reference level of output {i}", place=f"ref.levels[{i}]",
                       example=[0.0]) for i in range(p)]
        knobs += [Knob("reference.amp", (0.0,) * p, kind="vector", length=p,
                       label="sine amplitude", place="ref.amp"),
                  Knob("reference.omega", 0.0, unit="rad/s", label="sine frequency",
                       place="ref.omega") if has_C else
                  Knob("reference.omega", (0.0,) * p, kind="vector", length=p, unit="rad/s",
                       label="sine frequency", place="ref.omega"),
                  Knob("reference.phase", (0.0,) * p, kind="vector", length=p, unit="rad",
                       label="sine phase", place="ref.phase")]
    return KnobTable(family="statespace", knobs=(*knobs, *_common_knobs(),
                                                 *_structure_knobs()))


# --------------------------------------------------------------------------------------------
# gains and reference (jnp only: vmap-able, every input a leaf)
# --------------------------------------------------------------------------------------------


def _solve(M, R):
    """``M⁻¹ R`` by Gauss-Jordan elimination with partial pivoting (elementwise, unrolled over
    the static size: no LAPACK call per scenario under vmap)."""
    from fpjax.types import _solve_small

    if R.ndim == 1:
        return _solve_small(M, R[:, None])[:, 0]
    return _solve_small(M, R)


@jax.jit
def rule_gains(A, B, C, lam):
    """``(kp, ki)`` of the pole-placement rule (module docstring); ``C`` None: every state
    tracked. NaN where the rule does not apply to these numbers (an uncontrollable pair);
    :meth:`StateSpaceFamily.check_params` refuses such a scenario before compiling."""
    n, m = B.shape
    dt = A.dtype
    if C is None and m == n == 1:  # the scalar family's double-pole rule, operation for operation
        return (2.0 * lam + A) / B, lam * lam / B
    if C is None and m == n:
        eye = jnp.eye(n, dtype=dt)
        return _solve(B, A + 2.0 * lam * eye), _solve(B, lam * lam * eye)
    if m != 1 or C is None or C.shape[0] != 1:
        raise ValueError("the pole-placement rule needs m = n without C, or m = 1 with a "
                         "one-row C")
    N = n + 1
    Ab = jnp.zeros((N, N), dt).at[:n, :n].set(A).at[n, :n].set(C[0])
    Bb = jnp.zeros((N, 1), dt).at[:n, :].set(B)
    cols, v = [], Bb
    for _ in range(N):
        cols.append(v)
        v = Ab @ v
    ctrb = jnp.concatenate(cols, axis=1)
    # φ(Ā) = (Ā + λI)^N
    M = Ab + lam * jnp.eye(N, dtype=dt)
    phi = jnp.eye(N, dtype=dt)
    for _ in range(N):
        phi = phi @ M
    e_last = jnp.zeros((N,), dt).at[N - 1].set(1.0)
    row = _solve(ctrb.T, e_last)          # e_Nᵀ 𝒞⁻¹
    K = (row @ phi)[None, :]              # (1, N)
    kp, kz = K[:, :n], K[:, n:]
    return kp, kz @ C


@jax.jit
def derived_reference(A, B, C, levels_y, amp_y, omega, phase_y):
    """The state reference (levels (n, L), amp (n,), phase (n,)) whose output C x_r is the
    given output reference (module docstring): one bordered solve at ω = 0 for the levels and
    one (real form of the complex one) at ω for the sinusoid."""
    n, m = B.shape
    p = C.shape[0]
    dt = A.dtype
    zpm = jnp.zeros((p, m), dt)
    M0 = jnp.block([[A, B], [C, zpm]])
    rhs0 = jnp.concatenate([jnp.zeros((n, levels_y.shape[1]), dt), levels_y], axis=0)
    lv = _solve(M0, rhs0)[:n]
    w = omega
    I = jnp.eye(n, dtype=dt)
    Z = lambda r, c: jnp.zeros((r, c), dt)  # noqa: E731
    M = jnp.block([[-A, -w * I, -B, Z(n, m)],
                   [w * I, -A, Z(n, m), -B],
                   [C, Z(p, n), Z(p, m), Z(p, m)],
                   [Z(p, n), C, Z(p, m), Z(p, m)]])
    rhs = jnp.concatenate([jnp.zeros((2 * n,), dt), amp_y * jnp.cos(phase_y),
                           amp_y * jnp.sin(phase_y)])
    sol = _solve(M, rhs)
    xr, xi = sol[:n], sol[n:2 * n]
    return lv, jnp.hypot(xr, xi), jnp.arctan2(xi, xr)


# --------------------------------------------------------------------------------------------
# the family
# --------------------------------------------------------------------------------------------


class StateSpaceFamily(Family):
    """LTI plants of any (n, m), with an optional tracked output C (module docstring)."""

    name = "statespace"
    estimators = True
    varying_delay = False
    block_lines = True
    shape_keys = ARRAYS  # the raw config arrays :meth:`specialise` reads

    _BOUND: dict = {}

    def __init__(self, n: int | None = None, m: int | None = None, p: int | None = None,
                 has_C: bool = False, nominal: Mapping | None = None):
        self.dims = None if n is None else (int(n), int(m), int(p), bool(has_C))
        if self.dims is None:
            self.table = KnobTable(family="statespace", knobs=(*_common_knobs(),
                                                               *_structure_knobs()))
            self.output_names = ("x",)
        else:
            self.table = build_table(int(n), int(m), int(p), bool(has_C), nominal)
            self.output_names = ("x",) if n == 1 else tuple(f"x{i}" for i in range(n))

    def __repr__(self):
        if self.dims is None:
            return "StateSpaceFamily(unbound)"
        n, m, p, c = self.dims
        return f"StateSpaceFamily(n={n}, m={m}" + (f", C: p={p})" if c else ")")

    # -- binding to dimensions -----------------------------------------------------------
    @classmethod
    def for_dims(cls, n: int, m: int, p: int | None = None, has_C: bool = False):
        """The family of n-state, m-input plants (p tracked outputs with a C; entries of A and
        B required in the values). One instance per dimensions."""
        p = n if (p is None or not has_C) else p
        key = (int(n), int(m), int(p), bool(has_C))
        if key not in cls._BOUND:
            cls._BOUND[key] = cls(*key)
        return cls._BOUND[key]

    @classmethod
    def for_plant(cls, A, B=None, C=None):
        """The family bound to a plant given as matrices, or as one object with ``.A``,
        ``.B`` (and ``.C``: a python-control ``StateSpace``, or anything alike); its nominal
        entries are the defaults of ``plant.A.<i>.<j>`` etc. A python-control object's C is
        taken as the tracked output unless it is the identity; its D must be zero."""
        if B is None:
            sys_ = A
            if not (hasattr(sys_, "A") and hasattr(sys_, "B")):
                raise FpjaxInputError("for_plant(A, B, C) takes matrices, or one object with "
                                      ".A and .B attributes (e.g. a control.StateSpace)")
            A, B = sys_.A, sys_.B
            C = getattr(sys_, "C", None) if C is None else C
            D = getattr(sys_, "D", None)
            if D is not None and np.size(D) and np.any(np.asarray(D, float) != 0):
                raise FpjaxInputError("plant.D: the plant must have D = 0 (no direct "
                                      "feedthrough from the delayed input to the output)")
            if C is not None:
                Cm = np.atleast_2d(np.asarray(C, float))
                if Cm.shape[0] == Cm.shape[1] == np.shape(A)[0] and np.array_equal(
                        Cm, np.eye(Cm.shape[0])):
                    C = None
        raw = {"plant.A": A, "plant.B": B, "plant.C": C}
        n, m, p, has_C = _dims(raw)
        nominal = {k: np.asarray(v, float) for k, v in
                   (("plant.A", _mat(raw, "plant.A")), ("plant.B", _mat(raw, "plant.B")),
                    ("plant.C", _mat(raw, "plant.C") if has_C else None)) if v is not None}
        return cls(n, m, p, has_C, nominal)

    def specialise(self, raw: Mapping, *, config: bool = False) -> "StateSpaceFamily":
        """The family bound to the dimensions of the raw arrays ``raw`` (config keys of
        :data:`ARRAYS` → nested lists, numbers or None), after checking every array's shape
        against them (errors name the key). ``config``: the arrays come from a config, whose
        entries are read by index, so a matrix must be written as a list of rows there."""
        if config:
            for key in MATRICES:
                v = raw.get(key)
                try:
                    flat = v is not None and np.ndim(v) < 2
                except ValueError:  # ragged rows: named by _dims below
                    flat = False
                if flat:
                    raise FpjaxInputError(
                        f"{key} must be written as a list of rows in a config, e.g. "
                        f"{key}=[[{_show_num(v)}]] for a 1×1 matrix, got {v!r}")
        n, m, p, has_C = _dims(raw)
        fam = self if self.dims == (n, m, p, has_C) else self.for_dims(n, m, p, has_C)
        _check_shapes(raw, n, m, p, has_C)
        return fam

    def bind(self, values: Mapping) -> "StateSpaceFamily":
        """Bound to the shapes of ``values``' whole matrices (``plant.A`` ...) when unbound."""
        return self._bound(values)

    def _bound(self, values: Mapping):
        if self.dims is not None:
            return self
        return self.specialise({k: values.get(k) for k in ARRAYS})

    # -- values --------------------------------------------------------------------------
    def expand(self, values: Mapping) -> dict:
        """Whole matrices given as ``plant.A`` (arrays or nested lists) split into their entry
        knobs, after a shape check; aliases checked against their entries."""
        out = {}
        fam = self._bound(values)
        n, m, p, has_C = fam.dims
        _check_shapes({k: values.get(k) for k in ARRAYS}, n, m, p, has_C)
        for k, v in values.items():
            if k in MATRICES:
                if v is None:
                    continue
                M = _mat({k: v}, k)
                for i in range(M.shape[0]):
                    for j in range(M.shape[1]):
                        out[f"{k}.{i}.{j}"] = float(M[i, j])
            else:
                out[k] = v
        for alias, entry in ALIASES_1x1.items():
            if alias in out and entry in out:
                raise FpjaxInputError(f"{alias} and {entry} name the same entry: give one")
        return out

    def complete(self, values: Mapping, structure: Mapping | None = None) -> dict:
        fam = self._bound(values)
        vals = fam.expand(values)
        unknown = fam.table.unknown(vals)
        if unknown:
            raise UnknownSetting(_unknown_message(fam, unknown))
        out = fam.table.complete(vals, fam.groups(fam.structure(structure)),
                                 what="statespace scenario")
        for name in ("controller.kp", "controller.ki"):
            got = [e for e in _entries(name, fam.dims[1], fam.dims[0]) if e in out]
            if got and len(got) != fam.dims[0] * fam.dims[1]:
                raise FpjaxInputError(f"{name} needs every entry of the {fam.dims[1]}×"
                                      f"{fam.dims[0]} matrix (got {len(got)}): give the whole "
                                      f"matrix, e.g. {name}=[[...]]")
        if ("controller.kp.0.0" in out) != ("controller.ki.0.0" in out):
            raise FpjaxInputError("controller.kp and controller.ki: give both gain matrices, or "
                                  "neither (the pole-placement rule with controller.lam)")
        return out

    def groups(self, structure: Mapping) -> tuple:
        return ("estimator",) if str(structure.get("estimator.name", "none")) != "none" else ()

    def check_structure(self, structure: Mapping, schemes=()) -> dict:
        s = super().check_structure(structure, schemes)
        check_lti_structure(self, s)
        return s

    def check_values(self, values: Mapping, structure: Mapping, where: str = "") -> None:
        from fpjax.validate import check_scalar_values

        fam = self._bound(values)
        s = self.structure(structure)
        check_scalar_values(values, dt=s["dt"], capacity=self.capacity(s), where=where)
        if s["estimator.name"] in EST_SIZED and "estimator.h_min" in values:
            check_bank({k.split(".", 1)[1]: v for k, v in values.items()
                        if k.startswith("estimator.")}, s["estimator.candidates"], s["dt"],
                       names=_bank_names(), where=where)
        fam.table.check(values, where)
        for k in fam.table:  # lengths (scalars or a batch's columns: the last axis)
            if k.name not in values or k.structural:
                continue
            shape = np.shape(values[k.name])
            if k.kind == "vector" and k.length is not None and shape[-1:] != (k.length,):
                raise self.error(f"{k.name} needs {k.length} entries for this plant, got "
                                 f"{_show_value(values[k.name])}{where}")
            if k.kind == "float" and len(shape) > 0:
                raise self.error(f"{k.name} needs 1 number for this plant, got "
                                 f"{_show_value(values[k.name])}{where}")
        for rel, nom, err in (("plant.dA_rel", "plant.A", "plant.dA"),
                              ("plant.dB_rel", "plant.B", "plant.dB")):
            for k in values:  # a relative error of a zero entry is no error at all
                if not k.startswith(rel + ".") or f"{nom}.{k[len(rel) + 1:]}" not in values:
                    continue
                idx = k[len(rel) + 1:]
                v, a = np.asarray(values[k], float), np.asarray(values[f"{nom}.{idx}"], float)
                if np.any((v != 0) & (a == 0)):
                    raise self.error(
                        f"{k}={_show_value(values[k])}{where} has no effect: the nominal "
                        f"{nom}.{idx} is 0, and a relative error of 0 is 0: use {err}.{idx} "
                        "for an absolute error")
        n, m, p, has_C = fam.dims
        keys = ["reference.levels"] if p == 1 else [f"reference.levels.{i}" for i in range(p)]
        lens = set()
        for key in keys:
            if key in values and np.size(values[key]) == 0:
                raise self.error(f"{key} is empty: give at least one level, e.g. "
                                 f"{key}=[1]{where}")
            lens.add(np.shape(values.get(key, ()))[-1] if np.ndim(values.get(key, ())) else 1)
        if len(lens) > 1:
            raise self.error(f"reference.levels: every output needs as many levels, got "
                             f"{sorted(lens)}{where}")
        tm = values.get("reference.times", ())
        n_lv = lens.pop() if lens else 1
        check_reference_steps(n_lv, tm, where)

    def check_params(self, params, structure: Mapping, scheme: str, *, batched: bool = False,
                     block: int = 0, names: Mapping | None = None) -> None:
        from fpjax.families.scalar import FT_NAMES
        from fpjax.validate import check_params

        s = self.structure(structure)
        uses = self.scheme(scheme).uses_disturbance_predictor
        pp = params.plant
        n = np.shape(pp.A)[-1]
        m = np.shape(pp.B)[-1]
        B = np.asarray(params.model.B, float).reshape(-1, n, m)
        B = B[np.isfinite(B).all(axis=(1, 2))]  # non-finite rows: refused by check_params
        if len(B):
            ranks = np.linalg.matrix_rank(B)
            if np.any(ranks < m):
                raise self.error(
                    f"plant.B has rank {int(np.min(ranks))} < m = {m} (its columns are not "
                    "independent): the controller's B⁺ = (BᵀB)⁻¹Bᵀ needs full column rank; "
                    "drop the redundant input or fix plant.B")
        for leaf, what in ((params.reference.levels, "levels"), (params.reference.amp, "amp"),
                           (params.reference.phase, "phase")):
            if not np.all(np.isfinite(np.asarray(leaf))):
                raise self.error(
                    f"plant.C: the state reference cannot be derived from the output reference "
                    f"(its {what}): [[A, B], [C, 0]] (or its version at jω) is singular — C "
                    "needs as many rows as inputs and no transmission zero at s = 0 or at jω")
        for role, leaf in (("controller.kp", params.gains.kp), ("controller.ki",
                                                                 params.gains.ki)):
            if not np.all(np.isfinite(np.asarray(leaf))):
                raise self.error(
                    f"{role}: no finite gain for this plant: the pole-placement rule needs "
                    "m = n without plant.C, or m = 1 with a one-row plant.C, and a controllable "
                    "pair (A, B) whose tracked output has no zero at s = 0: give "
                    "controller.kp and controller.ki (m×n), or fix plant.A / plant.B / plant.C")
        check_params(params, dt=s["dt"], capacity=self.capacity(s), batched=batched,
                     block=block, names={**FT_NAMES, **(names or {})},
                     disturbance=s["controller.disturbance"] if uses else "sanz",
                     r=s["controller.r"])
        if s["estimator.name"] in EST_SIZED and getattr(params, "estimator", ()) != ():
            check_bank(params.estimator, s["estimator.candidates"], s["dt"],
                       names=_bank_names())

    def make_params(self, values, dtype=jnp.float64):
        fam = self._bound(values)
        return make_params(fam.dims, values, dtype)

    def system(self, scheme: str, structure: Mapping, block: int = 0):
        from fpjax.loops.lti import closed_loop

        if self.dims is None:
            raise FpjaxInputError("the statespace family needs its dimensions: use "
                                  "StateSpaceFamily.for_plant(A, B, C) (or make(...) with "
                                  "plant.A / plant.B in the values)")
        s = self.structure(structure)
        n, m, _, _ = self.dims
        return closed_loop(scheme, n=n, m=m, dt=s["dt"], capacity=self.capacity(s),
                           r=s["controller.r"], gain_rule=s["controller.gain_rule"],
                           block=int(block),
                           disturbance=self.disturbance_predictor(scheme, s) or "sanz",
                           estimator=s["estimator.name"],
                           estimator_candidates=s["estimator.candidates"])

    def make(self, scheme: str, values: Mapping | None = None, dtype=jnp.float64,
             block: int = 0, **structure):
        fam = self._bound(dict(values or {}))
        if fam is not self:
            return fam.make(scheme, values, dtype, block, **structure)
        return super().make(scheme, values, dtype, block, **structure)


def make_params(dims, values: Mapping, dtype=jnp.float64) -> Params:
    """Params of one state-space scenario (``values`` completed by the bound family's
    :meth:`~StateSpaceFamily.complete`), jnp only: ``jax.vmap`` it over columns."""
    n, m, p, has_C = dims
    g = lambda k: jnp.asarray(values[k], dtype)  # noqa: E731

    def mat(name, r, c):
        return jnp.stack([jnp.stack([g(f"{name}.{i}.{j}") for j in range(c)])
                          for i in range(r)])

    vec = lambda k, L: jnp.reshape(g(k), (L,))  # noqa: E731
    A, B = mat("plant.A", n, n), mat("plant.B", n, m)
    dA_rel, dB_rel = mat("plant.dA_rel", n, n), mat("plant.dB_rel", n, m)
    if n == 1 and m == 1:
        dA_rel = dA_rel + jnp.reshape(g("plant.da_rel"), (1, 1))
        dB_rel = dB_rel + jnp.reshape(g("plant.db_rel"), (1, 1))
    dA = mat("plant.dA", n, n) + dA_rel * A
    dB = mat("plant.dB", n, m) + dB_rel * B
    C = mat("plant.C", p, n) if has_C else None
    h = g("plant.h")
    hm = g("controller.h") if "controller.h" in values else h
    if "controller.kp.0.0" in values:
        kp, ki = mat("controller.kp", m, n), mat("controller.ki", m, n)
    else:
        lam = g("controller.lam")
        if (C is None and m == n) or (m == 1 and C is not None and p == 1):
            kp, ki = rule_gains(A, B, C, lam)
        else:  # no rule for this shape: NaN gains, refused by check_params with the fix
            kp = ki = jnp.full((m, n), jnp.nan, dtype)
    plant = PlantParams(A, B, dA, dB, vec("disturbance.d", n), h, vec("plant.x0", n),
                        vec("plant.u_hist", m))
    times = jnp.reshape(g("reference.times"), (-1,))
    if p == 1:
        levels = jnp.reshape(g("reference.levels"), (1, -1))
    else:
        levels = jnp.stack([jnp.reshape(g(f"reference.levels.{i}"), (-1,)) for i in range(p)])
    amp, phase = vec("reference.amp", p), vec("reference.phase", p)
    if has_C:
        omega = jnp.reshape(g("reference.omega"), ())
        levels, amp, phase = derived_reference(A, B, C, levels, amp, omega, phase)
        omega = jnp.full((n,), omega, dtype)
    else:
        omega = vec("reference.omega", p)
    ref = RefParams(levels, times, amp, omega, phase)
    obs = ObserverParams(g("controller.p0"), g("controller.ft.L"), g("controller.ft.eps"),
                         jnp.reshape(g("controller.ft.lam"), (-1,)))
    ep = ()
    if "estimator.gamma" in values:
        ep = EstimatorParams(*(g(f"estimator.{k}") for k in EstimatorParams._fields))
    return Params(plant, ModelParams(A, B, hm), PIParams(kp, ki), obs, ref, g("sim.bound"),
                  g("sim.tail_fraction"), (), ep)


# --------------------------------------------------------------------------------------------
# shapes of raw arrays (config values, numpy arrays, nested lists)
# --------------------------------------------------------------------------------------------


def _bank_names() -> dict:
    from fpjax.families.scalar import _BANK_NAMES

    return _BANK_NAMES


def _mat(raw: Mapping, key: str):
    """``raw[key]`` as a 2-D float array (a number is 1×1), None if absent."""
    v = raw.get(key)
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise FpjaxInputError(f"{key} must be a matrix of numbers (a list of rows, e.g. "
                              f"{key}=[[0,1],[0,-1]]), got {v!r}") from None
    if a.ndim == 0:
        a = a.reshape(1, 1)
    if a.ndim != 2:
        raise FpjaxInputError(f"{key} must be a matrix (a list of rows of equal length), got "
                              f"an array of shape {a.shape}")
    return a


def _show_value(v) -> str:
    return np.array2string(np.asarray(v), threshold=6) if np.ndim(v) else f"{float(v):g}"


def _show_num(v) -> str:
    try:
        return ",".join(f"{float(x):g}" for x in np.ravel(v))
    except (TypeError, ValueError):
        return "..."


def _dims(raw: Mapping):
    A, B, C = _mat(raw, "plant.A"), _mat(raw, "plant.B"), _mat(raw, "plant.C")
    if A is None or B is None:
        missing = [k for k, v in (("plant.A", A), ("plant.B", B)) if v is None]
        raise FpjaxInputError(f"the statespace family needs {' and '.join(missing)}: give the "
                              "matrices as lists of rows, e.g. plant.A=[[0,1],[0,-1]] "
                              "plant.B=[[0],[1]]")
    if A.shape[0] != A.shape[1]:
        raise FpjaxInputError(f"plant.A must be square (n×n), got {A.shape[0]}×{A.shape[1]}")
    n = A.shape[0]
    if B.shape[0] != n:
        raise FpjaxInputError(f"plant.B must have n = {n} rows (one per state, as plant.A), "
                              f"got {B.shape[0]}×{B.shape[1]}")
    m = B.shape[1]
    if C is None:
        return n, m, n, False
    if C.shape[1] != n:
        raise FpjaxInputError(f"plant.C must have n = {n} columns (one per state), got "
                              f"{C.shape[0]}×{C.shape[1]}")
    if C.shape[0] != m:
        raise FpjaxInputError(f"plant.C has {C.shape[0]} row(s) for m = {m} input(s): the "
                              "tracked output needs as many components as inputs (the state "
                              "reference is derived from it); give a C with m rows or none "
                              "(every state tracked)")
    return n, m, C.shape[0], True


def _check_shapes(raw: Mapping, n: int, m: int, p: int, has_C: bool) -> None:
    want = {"plant.dA": (n, n), "plant.dA_rel": (n, n), "plant.dB": (n, m),
            "plant.dB_rel": (n, m), "controller.kp": (m, n), "controller.ki": (m, n)}
    for key, shape in want.items():
        M = _mat(raw, key)
        if M is not None and M.shape != shape:
            raise FpjaxInputError(f"{key} must be {shape[0]}×{shape[1]} for this plant (n = {n} "
                                  f"states, m = {m} inputs), got {M.shape[0]}×{M.shape[1]}")
    for key, L in (("plant.x0", n), ("plant.u_hist", m), ("disturbance.d", n)):
        v = raw.get(key)
        if v is None:
            continue
        if np.ndim(v) == 0 and L > 1 and isinstance(v, (int, float)) and float(v) == 0.0:
            continue  # a bare 0: all zeros
        size = np.size(v) if not isinstance(v, (int, float)) else 1
        if size != L or np.ndim(v) > 1:
            eg = "[" + ",".join(["0"] * L) + "]"
            raise FpjaxInputError(f"{key} must have {L} entr{'y' if L == 1 else 'ies'} (one per "
                                  f"{'input' if key == 'plant.u_hist' else 'state'} of this "
                                  f"plant), got {v!r}: set e.g. {key}={eg}"
                                  + (" (or disturbance=none)" if key == "disturbance.d" else ""))


def _unknown_message(fam: StateSpaceFamily, unknown) -> str:
    n, m, p, _ = fam.dims
    bad = []
    for u in unknown:
        parts = u.split(".")
        base = ".".join(parts[:2])
        if base in MATRICES and len(parts) == 4:
            bad.append(f"{u} (the plant has n = {n} states, m = {m} inputs: plant.A/dA "
                       f"indices 0..{n - 1}, plant.B/dB rows 0..{n - 1}, columns 0..{m - 1})")
        else:
            bad.append(u)
    return (f"unknown statespace scenario setting(s) {bad}; known settings: "
            f"{list(fam.table.numeric)}")


FAMILY = StateSpaceFamily()
