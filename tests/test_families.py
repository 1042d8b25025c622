"""Plant families: the registry, the knob tables and what derives from them."""
import re
import subprocess
import sys

import numpy as np
import pytest

from fpjax import families
from fpjax.knobs import Knob, KnobTable
from fpjax.validate import FpjaxInputError

MOTOR = {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.h": 1.0, "reference.levels": [700.0]}


def test_registry_lists_builtin_families_and_refuses_unknown():
    assert {"scalar", "uav"} <= set(families.names())
    assert families.get("scalar").name == "scalar"
    with pytest.raises(FpjaxInputError, match="plant family 'nope' is unknown"):
        families.get("nope")


def test_importing_the_library_pulls_in_neither_hydra_nor_omegaconf():
    code = ("import sys, fpjax, fpjax.families, fpjax.families.scalar, fpjax.studies.sweep.run; "
            "fpjax.families.get('scalar'); fpjax.families.get('uav'); "
            "print([m for m in sys.modules if m.split('.')[0] in ('hydra', 'omegaconf')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_scenarios_names_derive_from_the_scalar_table():
    from fpjax.families import scalar as scenarios
    from fpjax.families.scalar import TABLE

    assert set(scenarios.KNOBS) == set(TABLE.numeric)
    assert set(scenarios.VECTOR_KNOBS) == {k.name for k in TABLE if k.kind == "vector"}
    assert set(scenarios.DELAY_KNOBS) == {k.name for k in TABLE if k.group == "delay"}
    assert scenarios.DEFAULTS["controller.p0"] == TABLE["controller.p0"].default
    # every structural setting is declared too, none of them is a sweep axis
    assert {"dt", "h_max", "controller.r", "controller.gain_rule"} <= set(TABLE.structural)
    assert not set(TABLE.structural) & set(TABLE.axis_names({"reference.levels": 1}))


@pytest.mark.parametrize("value, words", [
    (1.5, "controller.r must be a whole number, got '1.5'"),
    ("abc", "controller.r must be a whole number, got 'abc'"),
    (-1, "controller.r=-1 must be >= 0 and <= 8"),
    (99, "controller.r=99 must be >= 0 and <= 8"),
    (True, "controller.r must be a whole number"),
])
def test_integers_are_integers_and_orders_are_bounded(value, words):
    fam = families.get("scalar")
    with pytest.raises(FpjaxInputError, match=words.replace("(", r"\(")):
        fam.structure({"controller.r": value})


def test_knob_coercion_refuses_what_is_not_its_type():
    k = Knob("x.flag", False, kind="bool")
    assert k.coerce(True) is True
    with pytest.raises(FpjaxInputError, match="x.flag must be true or false, got 'maybe'"):
        k.coerce("maybe")
    v = Knob("x.levels", (), kind="vector")
    assert v.coerce([1, 2]) == (1.0, 2.0)
    with pytest.raises(FpjaxInputError, match="must be a list of numbers"):
        v.coerce("abc")
    c = Knob("x.rule", "a", kind="choice", choices=("a", "b"))
    with pytest.raises(FpjaxInputError, match=r"x.rule=z is not one of \['a', 'b'\]"):
        c.coerce("z")
    f = Knob("x.p", 1.0, lo=0.0, open_lo=True)
    f.check_array(np.array([0.5, 2.0]))
    with pytest.raises(FpjaxInputError, match="x.p=0 must be > 0"):
        f.check_array(np.array([0.5, 0.0]))
    with pytest.raises(ValueError, match="declared twice"):
        KnobTable((f, f))


def test_labels_units_and_markdown_come_from_the_table():
    t = families.get("scalar").table
    assert t.label("plant.h") == "true delay h [s]"
    assert t.label("reference.levels.1") == "reference level [1]"
    assert t.label("not.a.knob") == "not.a.knob"
    md = t.markdown()
    assert "| `plant.h` | required | float | >= 0 | s | true delay h | plant.h |" in md
    assert "`controller.r`" in md and "structural" in md


def test_make_builds_loop_and_params_and_checks_values():
    fam = families.get("scalar")
    loop, p = fam.make("proposed", MOTOR, controller__r=1)
    assert loop.dt == 1e-3 and float(p.plant.h) == 1.0
    with pytest.raises(FpjaxInputError, match="plant.h"):
        fam.make("proposed", {**MOTOR, "plant.h": 5.0})     # beyond h_max = 2
    with pytest.raises(FpjaxInputError, match="reference.times has 1 entries for 1 level"):
        fam.make("proposed", {**MOTOR, "reference.times": [2.0]})
    with pytest.raises(FpjaxInputError, match="must be increasing"):
        fam.make("proposed", {**MOTOR, "reference.levels": [1.0, 2.0, 3.0],
                              "reference.times": [4.0, 2.0]})
    with pytest.raises(FpjaxInputError, match="reference.levels is empty"):
        fam.make("proposed", {**MOTOR, "reference.levels": []})
    with pytest.raises(KeyError, match="unknown scalar scenario setting"):
        fam.make("proposed", {**MOTOR, "plant.hh": 1.0})
    with pytest.raises(FpjaxInputError, match="not available for plant family scalar"):
        fam.make("sanz2017", MOTOR)


def test_a_huge_delay_buffer_is_refused_before_anything_is_allocated():
    fam = families.get("scalar")
    with pytest.raises(FpjaxInputError, match="h_max=1e\\+07 at dt=0.001 needs a delay buffer"):
        fam.make("proposed", MOTOR, h_max=1e7)


def test_uav_family_matches_its_knob_table():
    from fpjax.families import uav as uav_family

    fam = families.get("uav")
    assert set(fam.table.numeric) == set(uav_family.KNOBS)
    loop, p = fam.make("sanz2017", {}, dt=0.01)
    assert fam.observer_order("sanz2017", fam.structure()) == 0
    assert float(p.plant.h) == uav_family.DEFAULTS["plant.h"]


def test_a_new_family_is_one_registration():
    from fpjax.families.scalar import ScalarFamily

    class Motor2(ScalarFamily):
        name = "motor2"

    fam = families.register(Motor2())
    try:
        assert families.get("motor2") is fam and "motor2" in families.names()
        with pytest.raises(ValueError, match="registered already"):
            families.register(Motor2())
    finally:
        families._REGISTRY.pop("motor2")


def test_python_errors_name_the_setting_and_the_schemes_own_knobs():
    """From Python, as from the CLI: a value that is no number names its setting; an unknown
    name gets its closest known names, the scheme's own knobs among them."""
    fam = families.get("scalar")
    base = {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.h": 1.0,
            "reference.levels": [700.0]}
    with pytest.raises(FpjaxInputError, match=r"controller.p0 = 'half' is not a number"):
        fam.make("proposed", {**base, "controller.p0": "half"}, controller__r=1)
    with pytest.raises(KeyError, match=r"controller.fsp.tff: did you mean controller.fsp.tf"):
        fam.make("filtered_smith", {**base, "controller.fsp.tff": 0.3})
    with pytest.raises(KeyError, match=r"did you mean controller.p0"):
        fam.make("proposed", {**base, "controller.p00": 1.0}, controller__r=1)
    # several values of a scalar setting belong to a batch, not to one scenario's make
    with pytest.raises(FpjaxInputError, match=r"one scenario takes one number for "
                                              r"controller.p0.*make_batch"):
        fam.make("proposed", {**base, "controller.p0": [1.0, 2.0]}, controller__r=1)
    with pytest.raises(FpjaxInputError, match=r"one number for plant.h"):
        fam.make("lechappe", {**base, "plant.h": np.array([0.5, 1.0])})


def test_a_step_or_buffer_that_is_none_is_refused_by_name():
    """dt = 0 or NaN ended in a ZeroDivisionError, h_max <= 0 blamed the delay (a delay of 0
    "beyond the buffer"); both are named, from the family and from closed_loop."""
    import fpjax

    fam = families.get("scalar")
    base = {"plant.a": -0.9, "plant.b": 812.7, "plant.h": 0.0, "controller.h": 0.0,
            "reference.levels": [700.0]}
    for kw, words in ((dict(dt=0.0), "dt must be a finite number > 0"),
                      (dict(dt=float("nan")), "dt must be a finite number > 0"),
                      (dict(h_max=-0.2), "h_max must be a finite number > 0")):
        with pytest.raises(FpjaxInputError, match=words):
            fam.make("proposed", base, **kw)
    with pytest.raises(ValueError, match=r"dt=0.0 must be a finite number of seconds > 0"):
        fpjax.closed_loop("lechappe", n=1, m=1, dt=0.0, capacity=10)


def test_one_scenario_refuses_a_flag_a_nested_list_and_names_a_string_as_one():
    fam = families.get("scalar")
    V = {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.h": 1.0, "disturbance.d": 5.0,
         "reference.levels": [700.0]}
    for v, words in ((True, "plant.h=True must be a number"),
                     ([[1.0]], "plant.h=[[1]]: one scenario takes one number"),
                     ("1.0", "plant.h='1.0' must be a number")):
        with pytest.raises(FpjaxInputError, match=re.escape(words)):
            fam.make("lechappe", {**V, "plant.h": v})


def test_an_unknown_setting_is_an_input_error_and_a_key_error():
    fam = families.get("scalar")
    for exc in (FpjaxInputError, KeyError):
        with pytest.raises(exc, match=r"^unknown scalar scenario setting\(s\) \['plant.hh'\] "
                                      r"\(plant.hh: did you mean plant.h"):
            fam.make("lechappe", {"plant.hh": 1.0})


def test_make_batch_refuses_columns_of_other_shapes_naming_them():
    from fpjax.families.scalar import complete

    fam = families.get("scalar")
    c = complete({"plant.a": -0.9, "plant.b": 812.7, "plant.h": np.linspace(0.2, 0.5, 10),
                  "reference.levels": [700.0]})
    assert np.shape(fam.make_batch(c).plant.h)[0] == 10        # scalars broadcast
    with pytest.raises(FpjaxInputError, match=r"column plant.h has 10 rows, column plant.b 7"):
        fam.make_batch({**c, "plant.b": np.full(7, 812.7)})
    with pytest.raises(FpjaxInputError, match=r"column plant.h has shape \(10, 2\): a scalar"):
        fam.make_batch({**c, "plant.h": np.ones((10, 2))})


def test_a_sine_setting_without_a_sine_is_refused():
    """reference.omega or reference.phase with reference.amp = 0 (no sine at all) ran as if
    unset; a config file's sine carries them for a steps reference (the CLI passes them as
    carried unless the command line sets them)."""
    fam = families.get("scalar")
    V = {"plant.a": -1 / 1.1, "plant.b": 894 / 1.1, "plant.h": 1.0,
         "reference.levels": [700.0], "reference.amp": 0.0}
    for k in ("reference.omega", "reference.phase"):
        with pytest.raises(FpjaxInputError, match=rf"{k}=0.5 has no effect: the reference's "
                                                  r"sine has amplitude reference.amp = 0"):
            fam.make("lechappe", {**V, k: 0.5})
        fam.check_used({**V, k: 0.5}, fam.structure({}), ["lechappe"], carried=(k,))
    fam.make("lechappe", {**V, "reference.amp": 100.0, "reference.omega": 0.5})
