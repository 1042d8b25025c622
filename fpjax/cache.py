"""The persistent compilation cache: compiled programs kept on disk and reused by later processes.

``import fpjax`` turns JAX's persistent compilation cache on, so a second run of the same job
(any CLI, or the Python API) loads its compiled loops instead of compiling them again; a sweep
rerun with new numeric values compiles nothing, since values are array leaves and never enter a
program.

Where it lives (first that applies):

1. ``configure(cache_dir)`` from Python, or the CLIs' ``cache_dir=...`` setting;
2. ``FPJAX_CACHE_DIR`` in the environment;
3. ``JAX_COMPILATION_CACHE_DIR`` in the environment (JAX's own setting; used as the root);
4. the per-user cache directory of the platform: ``$XDG_CACHE_HOME/fpjax`` (default
   ``~/.cache/fpjax``) on Linux, ``~/Library/Caches/fpjax`` on macOS,
   ``%LOCALAPPDATA%\\fpjax\\cache`` on Windows.

Entries go to a subdirectory of that root named by the fpjax, JAX and jaxlib versions
(``fpjax-0.1.0_jax-0.10.2_jaxlib-0.10.2``), so a different version of any of them never reads
another's entries (JAX's own key also covers the program, the backend and ``XLA_FLAGS``).

Turn it off with ``FPJAX_CACHE=0`` (or JAX's ``JAX_ENABLE_COMPILATION_CACHE=false``) in the
environment, ``cache_dir=off`` on a CLI, or
``fpjax.cache.configure(False)``. Only programs that took at least ``MIN_COMPILE_SECS`` to compile
are written (``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` in the environment chooses another
threshold). The root is kept under ``FPJAX_CACHE_MAX_MB`` (default ``DEFAULT_MAX_MB``): when a
process configures the cache and the root holds more, the oldest entries (by modification time)
are deleted first. A directory that cannot be created or written, or a full disk, is reported
with a warning (``CacheWarning``) and the run goes on without the cache.
"""
from __future__ import annotations

import os
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import jax

__all__ = ["CacheWarning", "configure", "info", "lookups", "default_root", "version_key",
           "MIN_COMPILE_SECS", "DEFAULT_MAX_MB"]

#: programs compiled faster than this [s] are not written: loading them would save little, and
#: the many small helper programs would only fill the directory
MIN_COMPILE_SECS = 0.3
#: default bound of the whole cache root [MiB] (``FPJAX_CACHE_MAX_MB`` chooses another)
DEFAULT_MAX_MB = 1024

_OFF = {"0", "false", "no", "off", "none", "disable", "disabled"}
_state: dict = {"dir": None, "reason": "not configured"}


_ASKED = "/jax/compilation_cache/compile_requests_use_cache"
_FOUND = "/jax/compilation_cache/cache_hits"
_counts = threading.local()


def _count(event: str, **_kwargs) -> None:
    if event in (_ASKED, _FOUND):
        setattr(_counts, event, getattr(_counts, event, 0) + 1)


jax.monitoring.register_event_listener(_count)


def lookups() -> tuple[int, int]:
    """``(asked, found)``: how many compiles on the calling thread so far looked their
    program up in the persistent cache, and how many found it there (loaded, not compiled)."""
    return getattr(_counts, _ASKED, 0), getattr(_counts, _FOUND, 0)


class CacheWarning(UserWarning):
    """The persistent compilation cache could not be used; the run goes on without it."""


def default_root() -> Path:
    """The per-user cache root of this platform (without the version subdirectory)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base) / "fpjax" / "cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "fpjax"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fpjax"


def version_key() -> str:
    """The subdirectory name for this fpjax, JAX and jaxlib: entries are never shared across
    versions of any of them."""
    import jaxlib

    fpjax_version = getattr(sys.modules.get("fpjax"), "__version__", "unknown")
    jaxlib_version = getattr(jaxlib, "__version__", None)
    if jaxlib_version is None:
        from jaxlib.version import __version__ as jaxlib_version
    return f"fpjax-{fpjax_version}_jax-{jax.__version__}_jaxlib-{jaxlib_version}"


def _is_off(value) -> bool:
    return value is False or (isinstance(value, str) and value.strip().lower() in _OFF)


def _root(cache_dir) -> Path | None:
    """The root the settings choose, or None when the cache is off."""
    if cache_dir is not None:
        if _is_off(cache_dir) or (isinstance(cache_dir, str) and not cache_dir.strip()):
            return None
        if cache_dir is True:
            cache_dir = None
        else:
            return Path(os.path.expanduser(str(cache_dir)))
    if _is_off(os.environ.get("FPJAX_CACHE", "1")) or _is_off(
            os.environ.get("JAX_ENABLE_COMPILATION_CACHE", "1")):
        return None
    env = os.environ.get("FPJAX_CACHE_DIR", "").strip()
    if env:
        return None if _is_off(env) else Path(os.path.expanduser(env))
    env = os.environ.get("JAX_COMPILATION_CACHE_DIR", "").strip()
    if env:
        return Path(os.path.expanduser(env))
    return default_root()


def _probe(path: Path) -> str | None:
    """None when ``path`` can be created and written (a small file goes in and out), else why.
    The directories it creates are remembered, so that switching away before anything was
    written leaves none of them behind (:func:`_drop_unused`)."""
    try:
        new = [p for p in (path, *path.parents) if not p.exists()]
        path.mkdir(parents=True, exist_ok=True)
        _state.setdefault("created", []).extend(new)  # deepest first
        fd, name = tempfile.mkstemp(prefix=".probe-", dir=path)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(b"\0" * 4096)
                f.flush()
                os.fsync(f.fileno())
        finally:
            os.unlink(name)
    except OSError as err:
        return f"{type(err).__name__}: {err}"
    return None


def _drop_unused() -> None:
    """Remove the directories this process created for a cache it is switching away from,
    while they are still empty (``import fpjax`` makes the default one before a CLI's
    ``cache_dir=off`` is read)."""
    for p in _state.pop("created", []):
        try:
            p.rmdir()  # only when empty; the deepest first
        except OSError:
            break


def _max_bytes() -> int:
    raw = os.environ.get("FPJAX_CACHE_MAX_MB", "").strip()
    try:
        mb = float(raw) if raw else float(DEFAULT_MAX_MB)
    except ValueError:
        warnings.warn(f"FPJAX_CACHE_MAX_MB={raw!r} is not a number; using {DEFAULT_MAX_MB}",
                      CacheWarning, stacklevel=3)
        mb = float(DEFAULT_MAX_MB)
    return int(mb * 2**20)


def _entries(root: Path):
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            if name.startswith(".probe-"):
                continue
            p = os.path.join(dirpath, name)
            try:
                st = os.stat(p)
            except OSError:
                continue
            yield p, st.st_size, st.st_mtime


def _prune(root: Path, limit: int) -> None:
    """Delete the oldest files under ``root`` until it holds at most ``limit`` bytes."""
    files = list(_entries(root))
    total = sum(s for _, s, _ in files)
    if total <= limit:
        return
    for p, size, _ in sorted(files, key=lambda e: e[2]):
        if total <= limit:
            break
        try:
            os.unlink(p)
            total -= size
        except OSError:
            pass


def _reset_jax_cache() -> None:
    """JAX's cache object closed (reopened on next use), without its INFO line, which a CLI
    whose logging shows INFO would print on every start."""
    import logging

    from jax.experimental.compilation_cache import compilation_cache as cc

    logger = logging.getLogger("jax._src.compilation_cache")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        cc.reset_cache()
    finally:
        logger.setLevel(level)


def _jax_off() -> None:
    jax.config.update("jax_enable_compilation_cache", False)
    _reset_jax_cache()


def configure(cache_dir=None) -> Path | None:
    """Turn the persistent compilation cache on (in the directory the settings choose) or off.

    ``cache_dir``: None follows the environment (see the module doc), a path uses that root,
    ``False`` or ``"off"``/``"0"`` turns the cache off. Returns the directory entries go to (the
    root's version subdirectory), or None when the cache is off. A directory that cannot be
    created or written warns (``CacheWarning``) and leaves the cache off: nothing is raised.
    Takes effect for the next compile, also after earlier compiles in this process.
    """
    root = _root(cache_dir)
    if root is None:
        _jax_off()
        _drop_unused()
        _state.update(dir=None, reason="turned off")
        return None
    path = root / version_key()
    if _state["dir"] != str(path):
        _drop_unused()
    why = _probe(path)
    if why is not None:
        _jax_off()
        _state.update(dir=None, reason=f"{path} is not writable ({why})")
        warnings.warn(f"fpjax: the compilation cache directory {path} cannot be used ({why}); "
                      "running without the cache (set FPJAX_CACHE_DIR or cache_dir= to a "
                      "writable directory, or FPJAX_CACHE=0 to silence this)",
                      CacheWarning, stacklevel=2)
        return None
    _prune(root, _max_bytes())
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    if _state["dir"] != str(path):
        _reset_jax_cache()  # a cache JAX already opened elsewhere is closed; reopened on next use
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    _state.update(dir=str(path), reason="on")
    return path


def info() -> dict:
    """Where the cache is (``dir``, None when off), why (``state``), and its ``entries`` and
    ``bytes`` in that directory."""
    d = _state["dir"]
    files = list(_entries(Path(d))) if d and os.path.isdir(d) else []
    return {"dir": d, "state": _state["reason"], "entries": len(files),
            "bytes": sum(s for _, s, _ in files)}
