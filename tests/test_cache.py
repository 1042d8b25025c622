"""The persistent compilation cache (fpjax.cache): a second identical ``fpjax-sim`` in a fresh
process compiles nothing that the first one wrote, a different fpjax version never reads another
version's entries, and a directory that cannot be used warns and runs on without a cache."""
import json
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from omegaconf import OmegaConf, open_dict

import fpjax
from fpjax import cache
from fpjax.cli.cache import use_cache_setting

ROOT = Path(__file__).resolve().parents[1]

# Runs in a fresh interpreter: records the persistent cache's hits and misses by cache key
# (JAX's own log lines) and the programs it writes (JAX's monitoring event), then runs either
# the real fpjax-sim entry point or a small Python-API loop; writes what it saw as JSON.
DRIVER = r"""
import atexit, json, logging, os, runpy, sys
events = {"hit": [], "miss": [], "written": 0}
class Grab(logging.Handler):
    def emit(self, rec):
        msg = rec.getMessage()
        key = msg.rsplit("with key ", 1)[-1].strip("'")
        if msg.startswith("Persistent compilation cache hit for '"):
            events["hit"].append(key)
        elif msg.startswith("PERSISTENT COMPILATION CACHE MISS for '"):
            events["miss"].append(key)
log = logging.getLogger("jax._src.compiler")
log.setLevel(logging.DEBUG)
log.addHandler(Grab())
import jax
from jax import monitoring
def on_event(name, **kw):
    if name == "/jax/compilation_cache/cache_misses":
        events["written"] += 1
monitoring.register_event_listener(on_event)
out = sys.argv[1]
atexit.register(lambda: open(out, "w").write(json.dumps(events)))
import fpjax
if len(sys.argv) > 2 and sys.argv[2] == "--version":
    fpjax.__version__ = sys.argv[3]
    events["dir"] = str(fpjax.cache.configure())
    import jax.numpy as jnp
    f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 2.0))
    f(jnp.arange(5.0)).block_until_ready()
else:
    events["dir"] = fpjax.cache.info()["dir"]
    sys.argv = ["fpjax-sim"] + sys.argv[2:]
    runpy.run_module("fpjax.cli.sim", run_name="__main__")
"""


def _drive(tmp, cache_root, *args, threshold=None, base=None):
    env = dict(os.environ if base is None else base, FPJAX_CACHE_DIR=str(cache_root),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("FPJAX_CACHE", None)
    env.pop("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", None)  # fpjax's default threshold
    if threshold is not None:
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(threshold)
    out = Path(tempfile.mkstemp(suffix=".json", dir=tmp)[1])
    r = subprocess.run([sys.executable, "-c", DRIVER, str(out), *args], cwd=tmp, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(out.read_text())


def _files(d):
    return sorted(p.name for p in Path(d).rglob("*") if p.is_file() and
                  not p.name.startswith(".probe-"))


@pytest.fixture
def restore_cache():
    """Tests that switch the cache in this process put the session's cache back after."""
    yield
    cache.configure()


@pytest.mark.slow
def test_second_identical_fpjax_sim_in_a_fresh_process_compiles_nothing_it_wrote(
        tmp_path, default_build_env):
    # fpjax's own threshold, so the user's build (the suite's compiles are faster than it),
    # and a program that compiles for well over that threshold on a fast machine too (the
    # proposed loop with its growth rate: 0.9 s where pi at T = 2 took 0.3 s, at the threshold)
    root = tmp_path / "cache"
    argv = ["controller=proposed", "controller.r=1", "controller.p0=1", "T=20", "plots=false",
            "record_every=0",
            f"hydra.run.dir={tmp_path / 'run'}"]
    base = default_build_env()
    first = _drive(tmp_path, root, *argv, base=base)
    assert first["dir"] == str(root / cache.version_key())
    assert first["written"] > 0 and first["hit"] == []
    entries = _files(first["dir"])                   # one file per program: <key>-cache
    assert len(entries) == first["written"]
    written = {name[: -len("-cache")] for name in entries}
    assert written <= set(first["miss"])
    # the simulation: the largest program (the scan over the horizon)
    sim = max(Path(first["dir"]).glob("*-cache"), key=lambda p: p.stat().st_size).name[:-6]

    second = _drive(tmp_path, root, *argv, base=base)
    assert sim in second["hit"] and sim not in second["miss"]
    assert written <= set(second["hit"])             # every kept program was reused
    assert not written & set(second["miss"])
    assert second["written"] == 0 and _files(first["dir"]) == entries


@pytest.mark.slow
def test_a_different_fpjax_version_never_reads_another_versions_entries(tmp_path):
    root = tmp_path / "cache"
    a = _drive(tmp_path, root, "--version", "0.1.0", threshold=0)
    b = _drive(tmp_path, root, "--version", "9.9.9-other", threshold=0)
    assert Path(a["dir"]).name.startswith("fpjax-0.1.0_jax-")
    assert Path(b["dir"]).name.startswith("fpjax-9.9.9-other_jax-")
    assert a["dir"] != b["dir"] and Path(a["dir"]).parent == Path(b["dir"]).parent
    assert a["written"] > 0 and b["written"] == a["written"]
    assert b["hit"] == []                            # the same programs, compiled again
    assert len(_files(b["dir"])) == len(_files(a["dir"])) == a["written"]
    again = _drive(tmp_path, root, "--version", "0.1.0", threshold=0)
    assert again["written"] == 0 and set(again["hit"]) == set(a["miss"])


def test_the_version_key_names_fpjax_jax_and_jaxlib():
    import jaxlib

    key = cache.version_key()
    assert key == f"fpjax-{fpjax.__version__}_jax-{jax.__version__}_jaxlib-{jaxlib.__version__}"


def test_the_session_cache_is_on_and_temporary():
    info = cache.info()
    assert info["state"] == "on"
    assert info["dir"] == str(Path(os.environ["FPJAX_TEST_CACHE_DIR"]) / cache.version_key())
    assert jax.config.jax_compilation_cache_dir == info["dir"]
    assert jax.config.jax_enable_compilation_cache


def test_an_unwritable_cache_directory_warns_and_runs_without_cache(tmp_path, restore_cache):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.warns(cache.CacheWarning, match="cannot be used.*running without the cache"):
        assert cache.configure(blocker / "cache") is None
    assert cache.info()["dir"] is None and not jax.config.jax_enable_compilation_cache
    f = jax.jit(lambda x: jnp.sin(x) + 1.0)                # the run goes on
    np.testing.assert_allclose(f(jnp.zeros(3)), np.ones(3))


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (a full device)")
def test_a_full_cache_directory_warns_and_runs_without_cache(tmp_path, monkeypatch,
                                                             restore_cache):
    real_mkstemp = tempfile.mkstemp

    def full_mkstemp(*a, **kw):  # a file whose writes fail as on a full disk (ENOSPC)
        fd, name = real_mkstemp(*a, **kw)
        os.close(fd)
        return os.open("/dev/full", os.O_WRONLY), name

    monkeypatch.setattr(cache.tempfile, "mkstemp", full_mkstemp)
    with pytest.warns(cache.CacheWarning, match="No space left"):
        assert cache.configure(tmp_path / "cache") is None
    assert not jax.config.jax_enable_compilation_cache
    monkeypatch.undo()
    np.testing.assert_allclose(jax.jit(lambda x: x * 2.0)(jnp.ones(2)), [2.0, 2.0])


def test_off_switches(tmp_path, monkeypatch, restore_cache):
    for off in (False, "off", "0", "false"):
        assert cache.configure(off) is None
        assert cache.info() == {"dir": None, "state": "turned off", "entries": 0, "bytes": 0}
    monkeypatch.setenv("FPJAX_CACHE", "0")
    assert cache.configure() is None and not jax.config.jax_enable_compilation_cache
    monkeypatch.delenv("FPJAX_CACHE")
    monkeypatch.setenv("JAX_ENABLE_COMPILATION_CACHE", "false")
    assert cache.configure() is None
    monkeypatch.delenv("JAX_ENABLE_COMPILATION_CACHE")
    monkeypatch.setenv("FPJAX_CACHE_DIR", str(tmp_path / "env"))
    assert cache.configure() == tmp_path / "env" / cache.version_key()
    assert jax.config.jax_enable_compilation_cache


def test_default_root_follows_the_platform_convention(monkeypatch, tmp_path):
    monkeypatch.delenv("FPJAX_CACHE_DIR", raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setattr(cache.sys, "platform", "linux")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache._root(None) == tmp_path / "xdg" / "fpjax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache._root(None) == Path.home() / ".cache" / "fpjax"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jaxdir"))
    assert cache._root(None) == tmp_path / "jaxdir"
    monkeypatch.setenv("FPJAX_CACHE_DIR", str(tmp_path / "mine"))
    assert cache._root(None) == tmp_path / "mine"
    assert cache._root(str(tmp_path / "arg")) == tmp_path / "arg"


def test_the_cache_root_is_kept_under_its_bound_oldest_first(tmp_path, monkeypatch,
                                                             restore_cache):
    root = tmp_path / "cache"
    old = root / "fpjax-0.0.1_jax-0_jaxlib-0"
    old.mkdir(parents=True)
    for i in range(4):  # 4 x 0.4 MiB, the oldest first
        p = old / f"entry{i}"
        p.write_bytes(b"\0" * (400 * 1024))
        os.utime(p, (1000 + i, 1000 + i))
    monkeypatch.setenv("FPJAX_CACHE_MAX_MB", "1")
    cache.configure(root)
    assert sorted(p.name for p in old.iterdir()) == ["entry2", "entry3"]


def test_the_cli_setting_configures_and_leaves_the_config(tmp_path, restore_cache):
    cfg = OmegaConf.create({"T": 1.0, "cache_dir": str(tmp_path / "c")})
    OmegaConf.set_struct(cfg, True)
    use_cache_setting(cfg)
    assert "cache_dir" not in cfg                       # never part of a run's identity
    assert cache.info()["dir"] == str(tmp_path / "c" / cache.version_key())
    cfg = OmegaConf.create({"T": 1.0, "cache_dir": "off"})
    use_cache_setting(cfg)
    assert cache.info()["dir"] is None
    cfg = OmegaConf.create({"T": 1.0, "cache_dir": None})
    use_cache_setting(cfg)                              # null: the environment's choice stands
    assert cache.info()["dir"] is None and "cache_dir" not in cfg


def test_bad_cache_bound_warns(monkeypatch, tmp_path, restore_cache):
    monkeypatch.setenv("FPJAX_CACHE_MAX_MB", "lots")
    with pytest.warns(cache.CacheWarning, match="FPJAX_CACHE_MAX_MB"):
        assert cache.configure(tmp_path / "c") is not None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        monkeypatch.setenv("FPJAX_CACHE_MAX_MB", "64")
        cache.configure(tmp_path / "c")


def test_where_the_cache_lives_is_not_part_of_a_sweeps_identity():
    """A sweep composed with cache_dir set, null, or taken out has one fingerprint (the same
    result directory resumes whichever cache a run used)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import fpjax.cli.sweep as cli_sweep
    from fpjax.cli.paths import config_dir
    from fpjax.studies import plan_sweep

    over = ["T=3", "dt=0.01", "h_max=1.5", "controller=pi",
            "sweep.axes={plant: {h: {values: [0.5, 0.8]}}}"]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base=None):
        cfgs = [compose("sweep", overrides=over), compose("sweep", overrides=over),
                compose("sweep", overrides=[*over, "cache_dir=/somewhere/else"])]
    with open_dict(cfgs[1]):
        cfgs[1].pop("cache_dir")
    fps = {plan_sweep(cli_sweep.build_spec(c)[0], log=None)["fingerprint"] for c in cfgs}
    assert len(fps) == 1


def test_a_compile_says_whether_it_was_loaded_from_the_cache(tmp_path, restore_cache):
    from fpjax.batch import compile_ahead

    cache.configure(tmp_path / "c")
    old = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    try:
        fn = jax.jit(lambda x: jnp.cumsum(jnp.cos(x) * 3.0) - 0.5)
        first = compile_ahead(fn.trace(jnp.arange(7.0)).lower())
        first.result()
        assert first.info["from_cache"] is False
        jax.clear_caches()                       # the process forgets; the directory does not
        again = compile_ahead(fn.trace(jnp.arange(7.0)).lower())
        np.testing.assert_allclose(again.result()(jnp.arange(7.0)),
                                   np.cumsum(np.cos(np.arange(7.0)) * 3.0) - 0.5)
        assert again.info["from_cache"] is True
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", old)


def test_switching_the_cache_prints_no_info_line(caplog, tmp_path, restore_cache):
    import logging

    with caplog.at_level(logging.INFO):           # a CLI's logging shows INFO
        cache.configure(False)
        cache.configure(tmp_path / "c")
    assert not [r for r in caplog.records if "Resetting cache" in r.getMessage()]


def test_turning_the_cache_off_leaves_no_directory_the_import_made(tmp_path):
    """`import fpjax` opens the default cache before a CLI reads its cache_dir=off: switching
    away before anything is written removes the directories it created (and only those)."""
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"))
    for k in ("FPJAX_CACHE_DIR", "FPJAX_CACHE", "JAX_COMPILATION_CACHE_DIR"):
        env.pop(k, None)
    code = ("import os, fpjax; d = fpjax.cache.info()['dir']; assert os.path.isdir(d), d; "
            "fpjax.cache.configure(False); print(os.path.exists(d))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "False" and not (tmp_path / "xdg").exists()
    assert tmp_path.is_dir()  # what existed before stays
