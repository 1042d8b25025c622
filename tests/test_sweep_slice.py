"""The sweep as one slice: one fingerprint for the CLI and Python (they share a directory and
resume each other), swept values checked like set values, structural settings refused as axes,
a finished study opened as data, and an import graph without cycles."""
from __future__ import annotations

import ast
import dataclasses
import pathlib

import numpy as np
import pytest

from fpjax.studies import SweepSpec, load, plan_sweep, run_sweep
from fpjax.validate import FpjaxInputError

ROOT = pathlib.Path(__file__).resolve().parents[1]
BASE = ["T=3", "dt=0.01", "h_max=1.5", "controller=pi", "sim.block=0",
        "sweep.axes={plant: {h: {values: [0.5, 0.8]}, db_rel: {values: [0.0, 0.1, 0.2]}}}",
        "sweep.chunk=2", "report.enabled=false", "report.trajectories=0",
        "sweep.progress=false"]
VALUES = {"plant.a": -0.909, "plant.b": 812.7, "plant.h": 1.0, "reference.levels": [700.0]}


def _cfg(*extra):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import fpjax.cli.sweep  # noqa: F401  (resolvers)
    from fpjax.cli.paths import config_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        return compose("sweep", overrides=[*BASE, *extra])


@pytest.fixture(scope="module")
def cli_study(tmp_path_factory):
    """A small grid run through fpjax-sweep's execute (in-process), and its spec."""
    from fpjax.cli.sweep import build_spec, execute

    out = tmp_path_factory.mktemp("slice") / "cli"
    summary = execute(_cfg(), out, log=lambda m: None)
    spec, _ = build_spec(_cfg())
    return out, summary, spec


def _plain(v):
    return [float(x) for x in v] if isinstance(v, (list, tuple)) else v


def test_cli_and_python_share_one_fingerprint_and_directory(cli_study, tmp_path):
    out, summary, cli_spec = cli_study
    # the same study written by hand from Python: the family by name, plain Python values
    spec = SweepSpec(family="scalar", scheme="pi", T=3.0,
                     values={k: _plain(v) for k, v in cli_spec.values.items()},
                     structure=dict(cli_spec.structure),
                     axes={"plant.h": ["values", 0.5, 0.8],
                           "plant.db_rel": ["values", 0.0, 0.1, 0.2]},
                     chunk=3, stability=cli_spec.stability, block=0,
                     report={"enabled": False, "trajectories": 0})
    assert plan_sweep(spec, log=None)["fingerprint"] == summary["fingerprint"]
    logs = []
    again = run_sweep(spec, out, log=logs.append, progress=False)  # the CLI's directory
    assert any("nothing to do" in m for m in logs)
    assert again["fingerprint"] == summary["fingerprint"]
    # a half-finished CLI study is resumed from Python (no chunk recomputed twice)
    import shutil

    half = tmp_path / "half"
    shutil.copytree(out, half)
    (half / "results.npz").unlink()
    for p in sorted((half / "chunks").glob("chunk_00001.npz*")):
        p.unlink()
    logs = []
    run_sweep(spec, half, log=logs.append, progress=False)
    assert any("resuming" in m for m in logs)
    a, b = load(out, as_="dict"), load(half, as_="dict")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # a different numeric value is another study
    other = dataclasses.replace(spec, values={**spec.values, "plant.a": -0.8})
    assert plan_sweep(other, log=None)["fingerprint"] != summary["fingerprint"]


@pytest.mark.parametrize("axis,fix", [("plant.delay.jitter", "must be >= 0"),
                                      ("plant.delay.walk", "must be >= 0"),
                                      ("plant.delay.seed", "must be >= 0")])
def test_swept_values_get_the_checks_of_set_values(axis, fix):
    spec = SweepSpec(family="scalar", scheme="lechappe", T=10.0, values=VALUES,
                     structure={"dt": 0.01, "h_max": 1.5},
                     axes={axis: ["values", 0.0, -1.0]})
    with pytest.raises(FpjaxInputError, match=rf"{axis}=-1.*sweep axis {axis}.*{fix}"):
        plan_sweep(spec, log=None)


def test_drawn_values_are_checked_too():
    spec = SweepSpec(family="scalar", scheme="lechappe", T=10.0, values=VALUES,
                     structure={"dt": 0.01, "h_max": 1.5}, samples=50,
                     axes={"plant.delay.jitter": ["normal", 0.0, 0.05]})
    with pytest.raises(FpjaxInputError, match="plant.delay.jitter=.*sweep axis.*>= 0"):
        plan_sweep(spec, log=None)


def test_a_structural_setting_as_an_axis_names_the_multirun():
    from fpjax.cli.sweep import build_spec

    with pytest.raises(FpjaxInputError, match=r"controller.r is a structural setting.*"
                                              r"-m controller.r="):
        build_spec(_cfg("+sweep.axes.controller.r=[values,0,1]"))


def test_a_structural_setting_as_an_axis_from_python_names_the_structure():
    with pytest.raises(FpjaxInputError, match=r"sweep axis 'controller.r' is a structural "
                                              r"setting.*SweepSpec\(structure="):
        plan_sweep(SweepSpec(family="scalar", scheme="proposed", values=VALUES, T=2.0,
                             structure={"dt": 0.01, "h_max": 1.5},
                             axes={"controller.r": ["values", 1, 2]}), log=None)


def test_a_swept_knob_is_named_by_its_axis_not_by_its_unused_base_value():
    """The base plant.h (1 s) is replaced by the axis: a buffer too short for the axis names
    the axis's largest delay (it named the base value, whose fix failed again); a negative h
    beside an h_ratio axis is named by the plant.h axis, with the axis as the fix."""
    base = dict(family="scalar", scheme="pi", T=2.0, values=VALUES)
    with pytest.raises(FpjaxInputError, match=r"plant.h = 2 s \(from sweep axis plant.h\)"):
        plan_sweep(SweepSpec(**base, structure={"dt": 0.01, "h_max": 0.5},
                             axes={"plant.h": ["values", 0.2, 2.0]}), log=None)
    with pytest.raises(FpjaxInputError, match=r"^plant.h=-0.5 \(from sweep axis plant.h.*"
                                              r"change the values of axis plant.h$"):
        plan_sweep(SweepSpec(**base, structure={"dt": 0.01, "h_max": 1.5},
                             axes={"controller.h_ratio": ["values", 0.5, 1.0],
                                   "plant.h": ["values", -0.5, 1.0]}), log=None)
    with pytest.raises(FpjaxInputError, match=r"plant.a = nan"):  # a value no axis replaces
        plan_sweep(SweepSpec(**{**base, "values": {**VALUES, "plant.a": float("nan")}},
                             structure={"dt": 0.01, "h_max": 1.5},
                             axes={"plant.h": ["values", 0.2, 1.0]}), log=None)


def test_load_as_dataframe_and_dataset(cli_study):
    out, summary, _ = cli_study
    pd = pytest.importorskip("pandas")
    df = load(out)
    assert isinstance(df, pd.DataFrame) and len(df) == 6
    assert df.attrs["fingerprint"] == summary["fingerprint"] and df.attrs["scheme"] == "pi"
    assert df.attrs["units"]["plant.h"] == "s"
    np.testing.assert_array_equal(df["plant.h"].to_numpy(), [0.5] * 3 + [0.8] * 3)
    xr = pytest.importorskip("xarray")
    ds = load(out, as_="xarray")
    assert isinstance(ds, xr.Dataset)
    assert dict(ds.sizes) == {"plant.h": 2, "plant.db_rel": 3}  # first axis slowest
    np.testing.assert_array_equal(ds["plant.h"].values, [0.5, 0.8])
    # the grid cell (h = 0.8, Δb/b = 0.1) is scenario 4 of the table
    assert float(ds["rms_e_tail"].sel({"plant.h": 0.8, "plant.db_rel": 0.1})) == \
        float(df["rms_e_tail"][4])
    assert ds["plant.h"].attrs["units"] == "s"
    assert ds["growth_rate"].attrs == {"long_name": "growth rate σ of the free response",
                                       "units": "1/s"}
    assert ds["rms_e_tail"].attrs["long_name"].startswith("RMS of e = x - x_r(t)")


def test_load_refuses_an_unfinished_study(tmp_path):
    with pytest.raises(FpjaxInputError, match="holds no sweep"):
        load(tmp_path)
    with pytest.raises(FpjaxInputError, match="no such directory"):
        load(tmp_path / "nope")
    (tmp_path / "results.csv").write_text("scenario\n0\n")
    with pytest.raises(FpjaxInputError, match="a file, not a study's directory"):
        load(tmp_path / "results.csv")
    with pytest.raises(FpjaxInputError, match="as_="):
        load(tmp_path, as_="excel")
    (tmp_path / "mr" / "controller=pi").mkdir(parents=True)  # a multirun's directory
    (tmp_path / "mr" / "controller=pi" / "manifest.json").write_text("{}")
    with pytest.raises(FpjaxInputError, match=r"holds no sweep .*; it holds 1 study below it "
                                              r"\(controller=pi\): load each one's own"):
        load(tmp_path / "mr")


def _imports():
    """``{module: modules it imports}`` over fpjax/, function-local imports included; an
    import of ``a.b.c`` also runs packages ``a`` and ``a.b`` (unless the importer is inside
    them)."""
    mods = {}
    for p in (ROOT / "fpjax").rglob("*.py"):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p

    def resolve(name):
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for n in names:
                t = resolve(n) if n.startswith("fpjax") else None
                if not t or t == m or m.startswith(t + "."):
                    continue
                edges[m].add(t)
                q = t
                while "." in q:
                    q = q.rpartition(".")[0]
                    if q in mods and not m.startswith(q + "."):
                        edges[m].add(q)
    return edges


def _cycles(edges):
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_sweep_slice_and_the_store_import_nothing_above_them():
    edges = _imports()
    assert "fpjax.studies" not in edges["fpjax.store"]
    assert not any(t.startswith(("fpjax.studies", "fpjax.cli", "fpjax.report"))
                   for t in edges["fpjax.store"])
    for m in ("fpjax.studies.sweep.axes", "fpjax.studies.sweep.tables",
              "fpjax.studies.sweep.plan", "fpjax.studies.sweep.run"):
        assert not any(t.startswith("fpjax.cli") for t in edges[m]), m
    assert not any(m == "fpjax.sweep" for m in edges)  # the old module is gone



def test_the_import_graph_has_no_cycle():
    """No module of fpjax/ imports, directly or through others (function-local imports and
    package initialisers included), a module that imports it back."""
    assert _cycles(_imports()) == []


def test_one_door_per_room():
    """The compatibility modules are gone (the loops live in fpjax.loops, the families in
    fpjax.families); the batch layer is fpjax.batch alone."""
    import fpjax
    import fpjax.simulate as sm

    for gone in ("sweep", "scenarios", "parallel", "closed_loop", "uav"):
        assert not (ROOT / "fpjax" / f"{gone}.py").exists(), gone
    for name in ("batch_simulator", "run_in_chunks", "stack", "broadcast", "to_numpy"):
        assert not hasattr(sm, name), name
    from fpjax import batch

    assert fpjax.batch_simulator is batch.simulator
