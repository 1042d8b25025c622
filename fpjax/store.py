"""The result store of a sweep: chunk files that describe and verify themselves, a manifest
whose completion is a verified fact, and file locks that let several processes (the parts of a
split sweep, a rerun beside a running one) write one directory without corrupting it.

NumPy and the standard library (``fcntl`` locks). Layout of a sweep directory ``out``:

- ``manifest.json``: the sweep's fingerprint (a hash of every setting that changes its rows),
  the number of scenarios ``n`` and the chunk size ``c``: chunk ``i`` holds scenarios
  ``[i·c, min((i+1)·c, n))``. When the study is assembled it gains ``complete: true`` and
  ``results``: the SHA-256 of ``results.npz``, ``results.csv`` and ``summary.json``.
- ``chunks/chunk_{i:05d}.npz``: the outputs of chunk ``i`` plus a ``__chunk__`` record (the
  fingerprint, the chunk index and its scenario range), and beside it
  ``chunk_{i:05d}.npz.sha256``, the SHA-256 of the file (written first). A chunk is used only if
  its checksum, fingerprint, index, range and row count all match; anything else (truncated,
  modified, a copy of another chunk, a chunk of another sweep left behind a deleted manifest,
  a file of an older fpjax without the record) is recomputed.
- ``.manifest.lock``, ``.writers.lock``, ``chunks/.claims``: the locks below.

Coordination. The directory must be on a filesystem with working POSIX locks (local disks,
NFS with its lock service, Lustre mounted with ``flock``); where locks are unsupported a warning
says so and writers go uncoordinated (chunks may then be computed twice; every write stays
atomic and every read verified, so rows are never mixed).

- Every process writing the directory holds a shared ``flock`` on ``.writers.lock`` while it
  runs; the kernel drops it when the process ends, however it ends.
- ``manifest.json`` is created, checked and completed under an exclusive ``flock`` on
  ``.manifest.lock``; the study is assembled under it too, so it is assembled once.
- Chunk ``i`` is computed under an exclusive lock on byte ``i`` of ``chunks/.claims``
  (``lockf``): no two processes compute the same chunk at once. A process that finds a chunk
  claimed goes on with others, then waits for it and computes it itself if its claimant died
  before writing it.

A manifest of another sweep is refused (:class:`fpjax.validate.FpjaxInputError`), unless that
sweep stopped before its first chunk and no process holds the directory (a crash while
compiling, say): then it is replaced. Every write is atomic (a uniquely named temp file in the
same directory, fsync, ``os.replace``).
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import re
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from fpjax.batch import take_rows
from fpjax.validate import FpjaxInputError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no locks
    fcntl = None

RESULT_FILES = ("results.npz", "results.csv", "summary.json")
_RECORD = "__chunk__"
_NO_LOCKS = tuple(e for e in (getattr(errno, n, None) for n in ("ENOLCK", "EOPNOTSUPP",
                                                                  "ENOTSUP", "ENOSYS", "EINVAL"))
                  if e is not None)
_warned = []


class NotReady(Exception):
    """A sweep directory that holds no finished, verified study; the message says what to do."""


# ------------------------------------------------------------------------------------------
# Atomic writes, checksums
# ------------------------------------------------------------------------------------------


def _tmp(path: Path) -> Path:
    # unique across processes and hosts sharing the directory
    return path.with_name(f".{path.name}.{socket.gethostname()}.{os.getpid()}."
                          f"{uuid.uuid4().hex[:8]}.tmp")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees either the old file or the whole new one
    (temp file in the same directory, fsync, ``os.replace``)."""
    path = Path(path)
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def atomic_savez(path: Path, **arrays) -> None:
    atomic_write_bytes(path, npz_bytes(**arrays))


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str | None:
    """SHA-256 of a file (None if it does not exist)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except FileNotFoundError:
        return None
    return h.hexdigest()


# ------------------------------------------------------------------------------------------
# Locks
# ------------------------------------------------------------------------------------------


def _lock(fd: int, op: int, byte: int | None = None) -> str:
    """``flock`` (or, with ``byte``, ``lockf`` of that one byte): ``"ok"``, ``"busy"`` (a
    non-blocking request that another holder refused) or ``"unsupported"`` (warned once)."""
    if fcntl is None:
        return _unsupported(None)
    try:
        if byte is None:
            fcntl.flock(fd, op)
        else:
            fcntl.lockf(fd, op, 1, byte)
        return "ok"
    except BlockingIOError:
        return "busy"
    except OSError as err:
        if err.errno in (errno.EACCES, errno.EAGAIN):
            return "busy"
        if err.errno in _NO_LOCKS:
            return _unsupported(err)
        raise


def _unsupported(err) -> str:
    if not _warned:
        _warned.append(True)
        print(f"fpjax-sweep: warning: file locks are not supported here ({err}): processes "
              "writing one sweep directory are not coordinated (chunks may be computed twice; "
              "rows stay verified)", file=sys.stderr, flush=True)
    return "unsupported"


def _open_lock(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)


# ------------------------------------------------------------------------------------------
# Manifest
# ------------------------------------------------------------------------------------------


def read_manifest(out: Path) -> dict | None:
    """``manifest.json`` of ``out`` (None if absent); an unreadable one raises NotReady."""
    path = Path(out) / "manifest.json"
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        m = json.loads(text)
        if not isinstance(m, dict) or "fingerprint" not in m:
            raise ValueError("not a manifest")
        return m
    except ValueError:
        raise NotReady(f"{path} is unreadable (not a sweep manifest): restore it, or delete "
                       f"{Path(out)} and rerun the sweep") from None


def write_manifest(out: Path, manifest: dict) -> None:
    atomic_write_text(Path(out) / "manifest.json", json.dumps(manifest, indent=2, default=str))


def n_chunks(manifest: Mapping) -> int:
    n, c = int(manifest["n_scenarios"]), int(manifest["chunk"])
    return -(-n // c)


def verify_results(out: Path, manifest: Mapping | None) -> tuple[bool, str]:
    """Is the study in ``out`` finished and intact? ``(True, "")`` if the manifest says complete
    and every result file matches the checksum recorded then; else ``(False, why)``. (A
    manifest written before checksums existed: the result files must exist and load.)"""
    out = Path(out)
    if manifest is None:
        return False, f"{out} holds no sweep (no manifest.json)"
    if not manifest.get("complete"):
        return False, f"{out} is not finished"
    sums = manifest.get("results")
    if sums is None:  # legacy manifest
        try:
            with np.load(out / "results.npz", allow_pickle=False) as z:
                z.files  # noqa: B018 - opens the archive
            json.loads((out / "summary.json").read_text())
        except Exception:  # noqa: BLE001
            return False, f"{out}/results.npz or summary.json is missing or unreadable"
        return True, ""
    for name, want in sums.items():
        got = sha256_file(out / name)
        if got is None:
            return False, f"{out / name} is missing"
        if got != want:
            return False, (f"{out / name} does not match the checksum recorded when the sweep "
                           "finished (truncated or modified)")
    return True, ""


def status(out: Path) -> tuple[str, str]:
    """``("complete", "")``, or ``(state, message)`` with state ``"none"`` (no sweep here),
    ``"unfinished"`` or ``"damaged"``; the message tells the user what to do."""
    out = Path(out)
    try:
        m = read_manifest(out)
    except NotReady as err:
        return "damaged", str(err)
    if m is None:
        return "none", f"{out} holds no sweep (no manifest.json)"
    ok, why = verify_results(out, m)
    if ok:
        return "complete", ""
    if m.get("complete"):
        return "damaged", f"{why}: rerun the sweep's command to rebuild it from its chunks"
    try:
        total = n_chunks(m)
    except (KeyError, ValueError, ZeroDivisionError):
        total = None
    done = sum(1 for p in (out / "chunks").glob("chunk_*.npz")
               if p.with_name(p.name + ".sha256").exists())
    if total is not None and done >= total:
        return "unfinished", (f"{out} is not finished: all {total} chunks are done but the "
                              "study was not assembled: rerun the sweep's command (any part's) "
                              "to assemble it")
    of = f"{done}/{total}" if total is not None else str(done)
    return "unfinished", (f"{out} is not finished ({of} chunks done): rerun the sweep's "
                          "command (every part's, for a split sweep) to resume it")


# ------------------------------------------------------------------------------------------
# Chunks
# ------------------------------------------------------------------------------------------


def chunk_path(out: Path, i: int) -> Path:
    return Path(out) / "chunks" / f"chunk_{i:05d}.npz"


def _sum_path(p: Path) -> Path:
    return p.with_name(p.name + ".sha256")


def write_chunk(out: Path, i: int, lo: int, hi: int, arrays: Mapping[str, np.ndarray],
                fingerprint: str | None) -> None:
    """Chunk ``i`` (scenarios ``lo..hi-1``) with its record, its checksum beside it (written
    first: a chunk file never outlives a checksum that does not match it unnoticed)."""
    rec = json.dumps({"fingerprint": fingerprint, "index": int(i), "lo": int(lo),
                      "hi": int(hi)})
    data = npz_bytes(**{_RECORD: np.asarray(rec)}, **{k: np.asarray(v) for k, v in
                                                      arrays.items()})
    p = chunk_path(out, i)
    atomic_write_text(_sum_path(p), sha256_bytes(data) + "\n")
    atomic_write_bytes(p, data)


def read_chunk(out: Path, i: int, lo: int, hi: int,
               fingerprint: str | None) -> tuple[dict | None, str | None]:
    """``(arrays, None)`` for a verified chunk ``i`` of scenarios ``lo..hi-1`` of the sweep
    ``fingerprint`` (None: any); ``(None, None)`` if absent; ``(None, why)`` if present but
    not to be trusted."""
    p = chunk_path(out, i)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        return None, None
    try:
        want = _sum_path(p).read_text().split()[0]
    except (FileNotFoundError, IndexError):
        return None, "it has no checksum beside it"
    if sha256_bytes(data) != want:
        return None, "it does not match its checksum (truncated or modified)"
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        rec = json.loads(str(arrays.pop(_RECORD)))
    except KeyError:
        return None, "it carries no chunk record (written by an older fpjax)"
    except Exception:  # noqa: BLE001
        return None, "it is unreadable"
    if fingerprint is not None and rec.get("fingerprint") != fingerprint:
        return None, f"it belongs to another sweep (fingerprint {rec.get('fingerprint')})"
    if (rec.get("index"), rec.get("lo"), rec.get("hi")) != (i, lo, hi):
        return None, (f"it holds scenarios {rec.get('lo')}..{rec.get('hi', 0) - 1} (chunk "
                      f"{rec.get('index')}), not {lo}..{hi - 1}")
    if not arrays or any(np.ndim(v) < 1 or len(v) != hi - lo for v in arrays.values()):
        return None, f"its rows do not number {hi - lo}"
    return arrays, None


_TMP = re.compile(r"^\.chunk_(\d+)\.npz")


class Progress:
    """Chunks done, scenarios/s and time left, on stderr (tqdm if available, else lines)."""

    def __init__(self, total_scn: int, n_chunks: int, done_chunks: int, done_scn: int,
                 enabled: bool = True):
        self.n_chunks, self.done_chunks = n_chunks, done_chunks
        self.total, self.done0 = total_scn, done_scn
        self.done = done_scn
        self.t0 = time.perf_counter()
        self.enabled = enabled
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total_scn, initial=done_scn, unit="scn", file=sys.stderr,
                                desc=self._desc(), dynamic_ncols=True, smoothing=0.1)
            except ImportError:
                self.bar = None

    def _desc(self):
        return f"chunks {self.done_chunks}/{self.n_chunks}"

    def update(self, n_scn: int):
        self.done_chunks += 1
        self.done += n_scn
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_description(self._desc(), refresh=False)
            self.bar.update(n_scn)
            return
        el = time.perf_counter() - self.t0
        rate = (self.done - self.done0) / max(el, 1e-9)
        left = (self.total - self.done) / max(rate, 1e-9)
        print(f"fpjax-sweep: {self._desc()}  {rate:.1f} scenarios/s  ~{left:.0f} s left",
              file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class Store:
    """One sweep directory, opened by one process (a context manager: closing it drops this
    process's locks). See the module docstring for the protocol."""

    def __init__(self, out: Path, log: Callable[[str], None] | None = None,
                 where: str = ""):
        self.out = Path(out)
        self.log = log or (lambda msg: None)
        self.where = where  # how a front-end chooses the directory, for messages
        self._writers = None
        self._claims = None
        self.created = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        for name in ("_claims", "_writers"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)

    # ---- manifest ------------------------------------------------------------------------

    @contextlib.contextmanager
    def manifest_lock(self):
        """Exclusive: manifest decisions and the study's assembly."""
        self.out.mkdir(parents=True, exist_ok=True)
        fd = _open_lock(self.out / ".manifest.lock")
        try:
            _lock(fd, fcntl.LOCK_EX if fcntl else 0)
            yield
        finally:
            os.close(fd)

    def _nobody_writing(self) -> bool:
        """No process holds the directory (probe: an exclusive writers lock, let go at once)."""
        if fcntl is None:
            return False  # cannot tell: assume someone is
        fd = _open_lock(self.out / ".writers.lock")
        try:
            return _lock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB) == "ok"
        finally:
            os.close(fd)

    def _has_results(self) -> bool:
        return ((self.out / "results.npz").exists()
                or next((self.out / "chunks").glob("chunk_*.npz"), None) is not None)

    def open(self, manifest: dict) -> dict:
        """Create ``manifest.json`` or check that the existing one describes the same sweep
        (same fingerprint), and join the directory's writers. Returns the manifest in effect
        (an existing one keeps its chunk size: chunk files are indexed by it)."""
        (self.out / "chunks").mkdir(parents=True, exist_ok=True)
        with self.manifest_lock():
            try:
                old = read_manifest(self.out)
            except NotReady as err:
                raise FpjaxInputError(str(err)) from None
            new_fp = manifest["fingerprint"]
            if old is not None and old.get("fingerprint") != new_fp:
                old_fp = old.get("fingerprint")
                if self._has_results():
                    raise FpjaxInputError(
                        f"{self.out} already holds a different sweep (fingerprint {old_fp} vs "
                        f"{new_fp}): use another output directory{self.where} or "
                        "delete that one")
                if not self._nobody_writing():
                    who = old.get("owner", {})
                    raise FpjaxInputError(
                        f"{self.out} is being written by a different sweep right now "
                        f"(fingerprint {old_fp}, started by pid {who.get('pid')} on "
                        f"{who.get('host')}): use another output directory{self.where} "
                        "or wait for it to finish")
                self.log(f"fpjax-sweep: {self.out}: replacing the manifest of a sweep that "
                         f"stopped before its first chunk (fingerprint {old_fp})")
                old = None
            if old is None:
                manifest = {**manifest, "owner": {"host": socket.gethostname(),
                                                  "pid": os.getpid()}}
                write_manifest(self.out, manifest)
                self.created = True
            else:
                if int(old["chunk"]) != int(manifest["chunk"]) and not old.get("complete"):
                    self.log(f"fpjax-sweep: resuming with the first run's chunk size "
                             f"{old['chunk']} (this run's would be {manifest['chunk']}: the "
                             "chunks of one sweep keep one size)")
                manifest = old
            if self._writers is None:
                self._writers = _open_lock(self.out / ".writers.lock")
                _lock(self._writers, fcntl.LOCK_SH if fcntl else 0)
        return manifest

    def seal(self, manifest: dict) -> dict:
        """Mark the study complete, with the checksums of its result files (call under
        :meth:`manifest_lock`, after writing them)."""
        m = {k: v for k, v in manifest.items() if k not in ("complete", "results")}
        m["complete"] = True
        m["results"] = {f: sha256_file(self.out / f) for f in RESULT_FILES
                        if (self.out / f).exists()}
        m["completed"] = time.time()
        write_manifest(self.out, m)
        return m

    # ---- chunks --------------------------------------------------------------------------

    def _claim_state(self, i: int, block: bool) -> str:
        if self._claims is None:
            (self.out / "chunks").mkdir(parents=True, exist_ok=True)
            self._claims = _open_lock(self.out / "chunks" / ".claims")
        if fcntl is None:
            return "unsupported"
        op = fcntl.LOCK_EX if block else fcntl.LOCK_EX | fcntl.LOCK_NB
        return _lock(self._claims, op, byte=i)

    def _claim(self, i: int, block: bool) -> bool:
        """Claim chunk ``i`` (False: another process holds it; without locks: always True)."""
        return self._claim_state(i, block) != "busy"

    def _release(self, i: int) -> None:
        if fcntl is not None and self._claims is not None:
            try:
                fcntl.lockf(self._claims, fcntl.LOCK_UN, 1, i)
            except OSError:
                pass

    def _clean_temps(self) -> None:
        """Temp files of a killed writer: removed under the chunk's claim (a live writer holds
        it while its temp file exists)."""
        for tmp in (self.out / "chunks").glob(".chunk_*.tmp"):
            m = _TMP.match(tmp.name)
            if not m:
                continue
            i = int(m.group(1))
            if self._claim_state(i, block=False) == "ok":
                tmp.unlink(missing_ok=True)
                self._release(i)

    def run(self, fn: Callable, columns: Mapping[str, np.ndarray], chunk: int,
            fingerprint: str | None = None, *, part: tuple[int, int] = (0, 1),
            steal: bool = True, progress: bool = True, prepare: Callable | None = None,
            stats: dict | None = None) -> int:
        """Compute the missing chunks of part ``part = (i, n)``: chunks ``c`` with
        ``c mod n == i`` first, in order, then (``steal``) any other missing chunk, from the
        end backwards (away from the parts that own them). Chunks claimed by another process
        are waited for at the end (and computed here if their claimant died without writing
        them). ``fn(cols) -> {name: (chunk, ...) array}`` sees fixed shapes (the last chunk is
        padded by repeating its last scenario; the padding is cut). ``prepare(example) -> fn``
        is called once, when this call has claimed the first chunk it computes (a part whose
        chunks other parts compute compiles nothing). Returns the number of verified chunks of
        the sweep seen by this call."""
        S = len(next(iter(columns.values())))
        chunk = max(1, min(int(chunk), S))
        total = -(-S // chunk)
        me, n_parts = part
        rng = lambda c: (c * chunk, min((c + 1) * chunk, S))  # noqa: E731
        self._clean_temps()
        done, todo = set(), []
        for c in range(total):
            got, why = read_chunk(self.out, c, *rng(c), fingerprint)
            if got is not None:
                done.add(c)
                continue
            if why:
                self.log(f"fpjax-sweep: chunk {c} rejected ({why}): recomputed")
            todo.append(c)
        own = [c for c in todo if c % n_parts == me]
        mine = own + ([c for c in reversed(todo) if c % n_parts != me] if steal else [])
        if done and todo:
            self.log(f"fpjax-sweep: resuming: {len(done)}/{total} chunks already done")
        if n_parts > 1:
            self.log(f"fpjax-sweep: part {me}/{n_parts}: {len(own)} of its "
                     f"{len(range(me, total, n_parts))} chunks to compute"
                     + (", then any chunk left by the other parts" if steal else ""))
            if me >= total:
                self.log(f"fpjax-sweep: part {me}/{n_parts} has no chunk of its own: the sweep "
                         f"has {total} chunk(s) of {chunk} scenarios, fewer than its {n_parts} "
                         "parts (a smaller sweep.chunk splits it finer)")
        rows = lambda c: take_rows({k: np.asarray(v) for k, v in columns.items()},  # noqa: E731
                                   *rng(c), chunk)
        bar = Progress(S, total, len(done), sum(rng(c)[1] - rng(c)[0] for c in done),
                       enabled=progress and bool(mine))

        def compute(c):
            nonlocal fn, prepare
            if prepare is not None:  # (the first chunk this call computes)
                fn, prepare = prepare(rows(0)), None
            lo, hi = rng(c)
            res = fn(rows(c))
            res = {k: np.asarray(v)[: hi - lo] for k, v in res.items()}
            write_chunk(self.out, c, lo, hi, res, fingerprint)
            done.add(c)
            bar.update(hi - lo)
            if stats is not None:
                stats["ran_scenarios"] = stats.get("ran_scenarios", 0) + hi - lo
                stats["ran_chunks"] = stats.get("ran_chunks", 0) + 1

        def attempt(c, block):
            if not self._claim(c, block):
                return False
            try:
                if read_chunk(self.out, c, *rng(c), fingerprint)[0] is None:
                    compute(c)
                else:
                    done.add(c)  # written by another process meanwhile
            finally:
                self._release(c)
            return True

        try:
            waiting = [c for c in mine if not attempt(c, block=False)]
            for c in waiting:  # claimed elsewhere: wait for it (the claimant may have died)
                if read_chunk(self.out, c, *rng(c), fingerprint)[0] is None:
                    attempt(c, block=True)
                else:
                    done.add(c)
        finally:
            bar.close()
        if stats is not None:
            stats["missing_chunks"] = sorted(set(range(total)) - done)
        return len(done)

    def load(self, S: int, chunk: int, fingerprint: str | None = None) -> dict | None:
        """Every chunk verified and concatenated (``S`` rows), or None if one is missing or
        not to be trusted."""
        chunk = max(1, min(int(chunk), S))
        parts = []
        for c in range(-(-S // chunk)):
            got, _ = read_chunk(self.out, c, c * chunk, min((c + 1) * chunk, S), fingerprint)
            if got is None:
                return None
            parts.append(got)
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
