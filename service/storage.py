"""File storage under ``SYSID_DATA_DIR``: records, job documents, results, curves and artifacts.

Layout::

    records/<record_id>/summary.json      the record's summary (name, dt, t0, channels with stats)
    records/<record_id>/data.npz          one float64 array per channel (keys c0, c1, ... in summary order)
    jobs/<job_id>/job.json                the job document (the API's source of truth for status)
    jobs/<job_id>/outcome.zip             a succeeded job's outcome, one uncompressed zip file:
        job.json                          the job document as it ended (the first member)
        result.json                       the kind's result document
        curves/<name>.npz                 one curve (x, series, labels, units)
        artifacts/<name>                  binary artifacts (e.g. .npz)

Every write is atomic: files are written to a temporary name and ``os.replace``-d into place, and a
record is assembled in a temporary directory that is renamed into place in one step, so a reader never
sees half an object and a crash leaves nothing half-written.

A record's ``data.npz`` is begun before the upload is complete, in that temporary directory: a table's
rows are written as they are parsed (:class:`ColumnFile`, one region per column with the zip and
``.npy`` headers written last, so the members may have unwritten gaps between them), or the parsed
arrays are written and fsynced on another thread while the checks run (:meth:`Storage.write_record_data`).
Either way :meth:`Storage.save_record` installs it only when it holds the very arrays the checks kept.

A new job is one durable write: its directory is assembled under ``tmp/`` and renamed into ``jobs/``, then
its ``job.json`` is fsynced once (:func:`make_durable`). A job's outcome is one durable write too: the ending
job document and all outputs go into ``outcome.zip`` (built in memory, written with one ``writev``),
which is renamed into the job's directory and fsynced once (the listing index is written meanwhile).
``job.json`` is not rewritten after it: a bundle exists only for a job that succeeded, so while
``job.json`` shows a status that is not terminal, ``load_job`` looks for the bundle (an ``open``) and
answers with the document in it (one read of the bundle's first page). After a crash the bundle is
there (the job succeeded) or it is not (the job is re-run). A later change of a succeeded job's document
writes ``job.json`` again, from the bundle's document; a terminal ``job.json`` is then the truth.
Progress is not written here (it is kept in the broker, ``service/notify.py``).

One fsync covers the renames before it because the journal of the filesystem commits metadata in order
(ext4, XFS; NFS renames are synchronous): :func:`make_durable` first touches the file's inode, so the
journal transaction its fsync waits for is the one of the rename or a later one. On ext4 without a
journal, the fsync of a newly created file writes its parent directory too, and that directory's parent
while they are new as well (the kernel's ``ext4_sync_parent``): the new job directory's entry in
``jobs/`` and the new bundle's entry in the job's directory, the renames that matter.

Read-modify-write of a job document happens under a lock (a POSIX record lock on the job's lock file
plus a per-process thread lock), so API, workers and the reaper may update it concurrently; every write
of a job document goes through ``_write_job_doc``.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import itertools
import json
import logging
import os
import re
import shutil
import struct
import threading
import time
import uuid
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from isal.isal_zlib import crc32, crc32_combine  # zlib's CRC-32, ~4x as fast (ISA-L)

from service.index import Key, ListingIndex
from service.jobs import TERMINAL

OUTCOME = "outcome.zip"
Buffer = bytes | bytearray | memoryview
_ZIP_HEAD = 16384  # what load_job reads of a bundle to find its first member, the job document
# temporary names in a job's directory: unique per process (pid), host (token) and write (counter)
_TMP_TOKEN = uuid.uuid4().hex[:8]
_tmp_counter = itertools.count()


class NotFound(KeyError):  # noqa: N818 - reads better at call sites
    """The object does not exist in storage."""


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def make_durable(path: Path | str) -> None:
    """Make the file ``path`` and the renames that put it in place survive a power cut, with one fsync.

    The file's inode is touched first (its times set to now): the journal transaction that fsync then
    waits for is at least as new as every rename before, and the journal commits in order (module
    docstring), so the file's data, its name and its directory's name are on disk when this returns.
    """
    fd = os.open(path, os.O_RDONLY)
    try:
        os.utime(fd)
        os.fsync(fd)
    finally:
        os.close(fd)


# the job locks' thread locks (Storage.job_lock), by the job's directory
_THREAD_LOCKS: dict[str, threading.Lock] = {}
_THREAD_LOCKS_GUARD = threading.Lock()

_helper: tuple[int, ThreadPoolExecutor] | None = None  # (pid, this process's helper thread)


def _in_helper(fn: Callable[..., Any], *args: Any) -> Future:
    """``fn(*args)`` on this process's helper thread (a forked child starts its own)."""
    global _helper
    if _helper is None or _helper[0] != os.getpid():
        _helper = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="sysid-storage"))
    return _helper[1].submit(fn, *args)


def dump_doc(doc: Any) -> bytes:
    """A job document as compact JSON (orjson: the same bytes as ``json.dumps`` with compact separators,
    several times faster)."""
    return orjson.dumps(doc)


def atomic_write_bytes(path: Path, data: bytes, *, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` via a temporary file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, value: Any, *, fsync: bool = True) -> None:
    """Write ``value`` as JSON (NaN refused) atomically."""
    atomic_write_bytes(path, json.dumps(value, allow_nan=False, separators=(",", ":")).encode(), fsync=fsync)


def _npy_header(shape: tuple[int, ...]) -> bytes:
    """The ``.npy`` (version 1.0) header of a C-ordered float64 array of ``shape``."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return head.getvalue()


def npz_members(arrays: Mapping[str, np.ndarray]) -> list[tuple[str, list[Buffer]]]:
    """The members of ``np.savez``'s file of ``arrays`` as float64: ``<key>.npy``, each its ``.npy``
    header and the array's own memory (no copy of a contiguous float64 array)."""
    members: list[tuple[str, list[Buffer]]] = []
    for key, a in arrays.items():
        a = np.ascontiguousarray(a, dtype=np.float64)
        members.append((key + ".npy", [_npy_header(a.shape), memoryview(a).cast("B")]))
    return members


def write_npz(fd: int, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` as float64 to the file descriptor ``fd`` as ``np.savez`` does (an uncompressed
    zip of ``.npy`` members that ``np.load`` reads), from each array's own memory.

    ``np.savez`` writes through ``tobytes()`` copies of 16 MiB blocks and ``zipfile``'s CRC-32; here the
    zip is :func:`stored_zip`'s (ISA-L's CRC-32) written with ``writev`` from the arrays' buffers, and
    by ``zipfile`` beyond the plain zip format's 4 GiB.
    """
    members = npz_members(arrays)
    buffers = stored_zip(members)
    if buffers is not None:
        _write_all(fd, buffers)
        return
    with open(fd, "wb", closefd=False) as f, zipfile.ZipFile(f, "w", allowZip64=True) as z:
        for name, parts in members:
            with z.open(name, mode="w", force_zip64=True) as member:
                for part in parts:
                    member.write(part)


def read_json(path: Path) -> Any:
    """Read a JSON file; ``NotFound`` if it does not exist (``json.JSONDecodeError`` if it is not JSON)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise NotFound(str(path)) from exc
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)  # NaN literals and the like, or a JSONDecodeError as before


def _parse_doc(data: bytes) -> Any:
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)  # NaN literals and the like, or a JSONDecodeError


def _read_file(path: str) -> bytes:
    """The bytes of the file ``path`` (``FileNotFoundError`` if there is none): ``os.open``/``os.read``,
    a quarter of ``Path.read_bytes``'s CPU for a job document."""
    fd = os.open(path, os.O_RDONLY)
    try:
        chunks = [os.read(fd, 65536)]
        while len(chunks[-1]) == 65536:
            chunks.append(os.read(fd, 1 << 20))
            if not chunks[-1]:
                break
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)
    finally:
        os.close(fd)


def _unique_suffix() -> str:
    """A name part no other call of any process makes (pid, this process's token, a counter); a name a
    crashed process left with a reused pid is stepped over by the callers (``O_EXCL``, ``mkdir``)."""
    return f"{os.getpid()}-{_TMP_TOKEN}-{next(_tmp_counter)}"


def _write_new_file(path: str, data: bytes) -> None:
    """Write ``data`` to the new file ``path`` (``FileExistsError`` if it exists), without an fsync."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        _write_all(fd, [data])
    finally:
        os.close(fd)


def _write_new_doc(path: str, data: bytes, *, fsync: bool) -> None:
    """Replace the job document ``path`` by ``data`` atomically (a new file renamed over it)."""
    head, _, tail = path.rpartition(os.sep)
    while True:
        tmp = f"{head}{os.sep}.{tail}.{_unique_suffix()}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            break
        except FileExistsError:  # left by a crashed process whose pid this one reuses: the next name
            continue
    try:
        _write_all(fd, [data])
        if fsync:
            os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    os.close(fd)
    try:
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# the stored zip members' headers (version 2.0, no flags, stored): local header, central entry, end
_LOCAL = struct.Struct("<IHHHHHIIIHH")
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")
_END = struct.Struct("<IHHHHIIH")
_ZIP64_LIMIT = 0xFFFFFFFF - (1 << 20)  # beyond (about) 4 GiB the plain zip format's fields overflow


def _dos_time(t: float) -> tuple[int, int]:
    y, mo, d, h, mi, sec = time.localtime(t)[:6]
    return (sec // 2) | (mi << 5) | (h << 11), d | (mo << 5) | ((max(y, 1980) - 1980) << 9)


def _zip_entry(
    name: bytes, crc: int, size: int, offset: int, dos: tuple[int, int], extra: bytes = b""
) -> tuple[bytes, bytes]:
    """A stored (uncompressed) member's local header (its name and ``extra`` included) and its central
    directory entry, for a member at ``offset`` in the file."""
    flags = 0 if name.isascii() else 0x800  # UTF-8 names are flagged
    sizes = (crc, size, size, len(name), len(extra))
    local = _LOCAL.pack(0x04034B50, 20, flags, 0, *dos, *sizes) + name + extra
    central = _CENTRAL.pack(0x02014B50, 20, 20, flags, 0, *dos, *sizes, 0, 0, 0, 0o600 << 16, offset)
    return local, central + name + extra


def _zip_end(entries: int, directory_size: int, directory_offset: int) -> bytes:
    """The end of central directory record."""
    return _END.pack(0x06054B50, 0, 0, entries, entries, directory_size, directory_offset, 0)


def stored_zip(
    members: Sequence[tuple[str, Buffer | list[Buffer]]], when: float | None = None
) -> list[Buffer] | None:
    """An uncompressed zip of ``members`` ((name, data) pairs, in order; a member's data is one buffer or
    a list of buffers that follow each other) as a list of buffers whose concatenation is the file (the
    data buffers themselves, not copies); ``None`` if it would need the zip64 records (about 4 GiB and
    more: write it with ``zipfile``).

    The same format ``zipfile`` writes with ``ZIP_STORED`` (sizes and CRC-32 in the local headers, no
    data descriptors), without its per-member file writes.
    """
    dos = _dos_time(time.time() if when is None else when)
    parts: list[Buffer] = []
    central: list[bytes] = []
    offset = 0
    for name, data in members:
        pieces = data if isinstance(data, list) else [data]
        size, crc = 0, 0
        for piece in pieces:
            size += memoryview(piece).nbytes
            crc = crc32(piece, crc)
        if offset + size >= _ZIP64_LIMIT:
            return None
        local, entry = _zip_entry(name.encode(), crc, size, offset, dos)
        parts += [local, *pieces]
        central.append(entry)
        offset += len(local) + size
    directory = b"".join(central)
    if len(members) >= 0xFFFF:
        return None
    return [*parts, directory, _zip_end(len(members), len(directory), offset)]


def _write_all(fd: int, buffers: list[Buffer]) -> int:
    """Write ``buffers`` to ``fd`` in order with as few ``writev`` calls as the system allows; returns
    the bytes written."""
    total = 0
    views = [v for v in (memoryview(b).cast("B") for b in buffers) if len(v)]
    limit = os.sysconf("SC_IOV_MAX") if hasattr(os, "sysconf") else 1024
    while views:
        n = os.writev(fd, views[:limit])
        total += n
        while views and n >= len(views[0]):
            n -= len(views[0])
            views.pop(0)
        if n:
            views[0] = views[0][n:]
    return total


def _first_member(head: bytes, name: bytes) -> bytes | None:
    """The data of the zip member ``name`` if it is the first one and stored whole within ``head`` (the
    file's first bytes) with its size in its local header; else ``None`` (read it with ``zipfile``)."""
    if len(head) < _LOCAL.size:
        return None
    sig, _, flags, method, _, _, crc, csize, size, nlen, xlen = _LOCAL.unpack_from(head)
    start = _LOCAL.size + nlen + xlen
    if (
        sig != 0x04034B50
        or method != 0
        or flags & 0x9  # encrypted, or sizes in a data descriptor
        or csize != size
        or head[_LOCAL.size : _LOCAL.size + nlen] != name
        or start + size > len(head)
    ):
        return None
    data = head[start : start + size]
    return data if crc32(data) == crc else None


def _bundle_doc(path: str) -> dict[str, Any] | None:
    """The job document in the outcome bundle ``path``; ``None`` if there is no (readable) bundle."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except (FileNotFoundError, NotADirectoryError):
        return None
    try:
        head = os.read(fd, _ZIP_HEAD)
    finally:
        os.close(fd)
    data = _first_member(head, b"job.json")
    if data is None:  # not where this module puts it: read it as any zip
        try:
            with zipfile.ZipFile(path) as z:
                data = z.read("job.json")
        except (FileNotFoundError, KeyError, zipfile.BadZipFile):
            return None
    return orjson.loads(data)


@dataclass(frozen=True)
class JobOutputs:
    """What a succeeded job leaves besides its document: the result document and the files to serve.

    Attributes
    ----------
    result : the result document (JSON bytes).
    curves : curve name -> ``.npz`` bytes (``Curve.to_npz_bytes()``).
    artifacts : file name -> bytes.
    """

    result: bytes
    curves: Mapping[str, bytes] = field(default_factory=dict)
    artifacts: Mapping[str, bytes] = field(default_factory=dict)


def _on_new_thread(fn: Callable[..., Any], *args: Any) -> Future:
    """``fn(*args)`` on a new thread of its own; its outcome in the returned future."""
    future: Future = Future()

    def run() -> None:
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - handed to whoever waits on the future
            future.set_exception(exc)

    threading.Thread(target=run, name="sysid-record-data", daemon=True).start()
    return future


def _write_record_data(scratch: Path, arrays: list[np.ndarray]) -> None:
    """``scratch/data.npz`` with ``arrays`` as ``c0, c1, ...``, fsynced."""
    fd = os.open(scratch / "data.npz", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        write_npz(fd, {f"c{i}": a for i, a in enumerate(arrays)})
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class RecordData:
    """A new record's ``data.npz`` being written in a scratch directory (``Storage.write_record_data``)."""

    arrays: list[np.ndarray]
    scratch: Path
    written: Future

    def holds(self, arrays: list[np.ndarray]) -> bool:
        """Whether this is the data of exactly ``arrays`` (the same array objects, in order)."""
        same = len(arrays) == len(self.arrays)
        return same and all(a is b for a, b in zip(arrays, self.arrays, strict=True))

    def discard(self) -> None:
        """Remove the scratch directory once the write is over (waits for it); nothing if the record was
        installed from it."""
        with contextlib.suppress(Exception):
            self.written.result()
        shutil.rmtree(self.scratch, ignore_errors=True)


class ColumnFile:
    """A new record's ``data.npz`` written column by column while a table is parsed.

    Column ``j``'s samples go to a region of their own at ``j * stride`` (room for ``capacity`` samples
    after 256 bytes for its zip and ``.npy`` headers) as the parser appends rows, and a thread
    ``fdatasync``s what was written every few MiB, so the disk takes the data while the parse runs.
    :meth:`finish` then writes the headers of the columns in the record's order (``c0``, ``c1``, ...),
    the zip's central directory after the last region, and fsyncs the rest: the file is the ``np.savez``
    layout, with unwritten gaps (holes) between the members where a region was not filled.
    """

    HEAD = 256  # bytes before a region's samples: its zip local header (128) and .npy header (128)
    SYNC_BYTES = 8 << 20  # written bytes between background fdatasyncs

    def __init__(self, scratch: Path, n_columns: int, capacity: int) -> None:
        self.scratch = scratch
        self.n_columns = n_columns
        self.capacity = capacity
        self.stride = -(-(self.HEAD + 8 * capacity) // 4096) * 4096
        self.rows = 0
        self.broken = False  # more rows than capacity, or rows that are not float64: not used
        self._crc = [0] * n_columns
        self._unsynced = 0
        self._sync: Future | None = None
        self._fd: int | None = os.open(scratch / "data.npz", os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)

    def append(self, columns: list[np.ndarray]) -> None:
        """Add the next rows: one float64 array per column, all of one length."""
        k = len(columns[0]) if columns else 0
        if self.broken or self._fd is None or self.rows + k > self.capacity or len(columns) != self.n_columns:
            self.broken = True
            return
        for j, values in enumerate(columns):
            if values.dtype != np.float64 or not values.flags.c_contiguous:
                self.broken = True
                return
            data = memoryview(values).cast("B")
            os.pwrite(self._fd, data, j * self.stride + self.HEAD + 8 * self.rows)
            self._crc[j] = crc32(data, self._crc[j])
        self.rows += k
        self._unsynced += 8 * k * self.n_columns
        if self._unsynced >= self.SYNC_BYTES and (self._sync is None or self._sync.done()):
            self._sync = _on_new_thread(os.fdatasync, self._fd)
            self._unsynced = 0

    def fits(self, order: list[int], n_rows: int) -> bool:
        """Whether the file can hold the record whose arrays are columns ``order`` of ``n_rows`` rows: it
        has them all, every column is one of the record's (no region left without a member), and the
        gaps left by an estimate of the rows that was too high are small (the file's size counts them:
        at most 5 % of the data, or 64 KiB)."""
        complete = not self.broken and self._fd is not None and self.rows == n_rows
        gaps = (self.n_columns - 1) * (self.stride - self.HEAD - 8 * self.rows)
        small = gaps <= max(64 << 10, 0.05 * 8 * self.rows * self.n_columns)
        return complete and small and sorted(order) == list(range(self.n_columns))

    def finish(self, order: list[int]) -> None:
        """Make the file the ``.npz`` of columns ``order`` as ``c0, c1, ...`` and fsync it (then closed)."""
        assert self._fd is not None and self.fits(order, self.rows)
        fd, self._fd = self._fd, None
        try:
            if self._sync is not None:
                self._sync.result()
            dos = _dos_time(time.time())
            n = 8 * self.rows
            npy = _npy_header((self.rows,))
            central = []
            for i, j in enumerate(order):
                name = f"c{i}.npy".encode()
                pad = 128 - _LOCAL.size - len(name) - 4
                if len(npy) != 128 or pad < 0:
                    raise ValueError("a column's headers do not fit their room")
                extra = struct.pack("<HH", 0x7061, pad) + bytes(pad)  # an unknown id: readers skip it
                crc = crc32_combine(crc32(npy), self._crc[j], n)
                local, entry = _zip_entry(name, crc, 128 + n, j * self.stride, dos, extra)
                os.pwrite(fd, local + npy, j * self.stride)
                central.append(entry)
            directory = b"".join(central)
            at = (self.n_columns - 1) * self.stride + self.HEAD + n
            end = _zip_end(len(order), len(directory), at)
            os.pwrite(fd, directory + end, at)
            os.ftruncate(fd, at + len(directory) + len(end))
            os.fsync(fd)
        finally:
            os.close(fd)

    def discard(self) -> None:
        """Close and remove the file, once a background fdatasync is over (waits for it); nothing if the
        record was installed from it."""
        fd, self._fd = self._fd, None
        if self._sync is not None:
            with contextlib.suppress(Exception):
                self._sync.result()
        if fd is not None:
            os.close(fd)
        shutil.rmtree(self.scratch, ignore_errors=True)


class Storage:
    """Records, jobs and job outputs in a directory tree (see the module docstring)."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root).resolve()
        self._jobs = f"{self.root}{os.sep}jobs{os.sep}"  # job paths as strings: pathlib costs in hot paths
        for sub in ("records", "jobs", "tmp", "trash"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.index = ListingIndex(self.root)
        if self.index.needs_rebuild():
            self.rebuild_index()

    # ------------------------------------------------------------------ helpers
    def _remove_tree(self, path: Path) -> None:
        """Move ``path`` out of the way atomically, then delete it."""
        if not path.exists():
            return
        trash = self.root / "trash" / uuid.uuid4().hex
        os.replace(path, trash)
        shutil.rmtree(trash, ignore_errors=True)

    def check_writable(self) -> None:
        """Raise ``OSError`` unless the data directory accepts an atomic write."""
        probe = self.root / "tmp" / f"probe-{uuid.uuid4().hex[:8]}"
        atomic_write_bytes(probe, b"ok", fsync=False)
        probe.unlink()

    # ------------------------------------------------------------------ records
    def record_dir(self, record_id: str) -> Path:
        return self.root / "records" / record_id

    def write_record_data(self, arrays: list[np.ndarray]) -> RecordData:
        """Start writing a new record's ``data.npz`` (and its fsync) on another thread, in a scratch
        directory, while the caller finishes the record; :meth:`save_record` with the same arrays
        installs it.

        An upload calls this as soon as its arrays are parsed: the write and the fsync (tens of ms for
        a large record) then run while the checks and the summary's statistics are computed.
        """
        scratch = Path(self._new_scratch_dir())
        return RecordData(arrays, scratch, _on_new_thread(_write_record_data, scratch, arrays))

    def new_column_file(self, n_columns: int, capacity: int) -> ColumnFile | None:
        """A :class:`ColumnFile` for a table of ``n_columns`` columns and up to ``capacity`` rows in a new
        scratch directory; None if it would need the zip64 records (about 4 GiB and more)."""
        if n_columns * (ColumnFile.HEAD + 8 * capacity + 4096) >= _ZIP64_LIMIT:
            return None
        return ColumnFile(Path(self._new_scratch_dir()), n_columns, capacity)

    def column_record_data(
        self, columns: ColumnFile, order: list[int], arrays: list[np.ndarray]
    ) -> RecordData | None:
        """The record data of ``arrays`` (columns ``order`` of the table written to ``columns``), its
        headers and fsync begun on another thread; None if the file cannot hold them
        (:meth:`ColumnFile.fits`)."""
        if not columns.fits(order, len(arrays[0]) if arrays else -1):
            return None
        return RecordData(arrays, columns.scratch, _on_new_thread(columns.finish, order))

    def save_record(
        self,
        record_id: str,
        summary: dict[str, Any],
        arrays: list[np.ndarray],
        data: RecordData | None = None,
    ) -> None:
        """Store a record: summary JSON + one float64 array per channel, installed in one rename.

        ``data`` is the record's data already being written (:meth:`write_record_data`); it is used if
        it holds these very arrays, else discarded.
        """
        final = self.record_dir(record_id)
        if final.exists():
            raise FileExistsError(record_id)
        if data is not None and not data.holds(arrays):
            data.discard()
            data = None
        tmp = Path(self._new_scratch_dir()) if data is None else data.scratch
        try:
            if data is None:
                _write_record_data(tmp, arrays)
            else:
                data.written.result()
            atomic_write_json(tmp / "summary.json", summary)
            os.rename(tmp, final)  # fails if final appeared meanwhile: ids are never reused
            _fsync_dir(final.parent)
            self.index.put_record(summary, _tree_bytes(final))
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def record_summary(self, record_id: str) -> dict[str, Any]:
        """The record's summary (``NotFound`` if there is no such record): one small file read, as
        ``load_job`` reads a job document (every submission reads its record's)."""
        if not _safe_id(record_id):
            raise NotFound(record_id)
        try:
            data = _read_file(f"{self.root}{os.sep}records{os.sep}{record_id}{os.sep}summary.json")
        except (FileNotFoundError, NotADirectoryError) as exc:
            raise NotFound(record_id) from exc
        return _parse_doc(data)

    def record_version(self, record_id: str) -> tuple[int, ...]:
        """What identifies the stored record's files (inode, modification time and size of each); a stat
        per file, no read. ``NotFound`` if the record does not exist."""
        if not _safe_id(record_id):
            raise NotFound(record_id)
        d = f"{self.root}{os.sep}records{os.sep}{record_id}{os.sep}"
        try:
            a, b = os.stat(d + "summary.json"), os.stat(d + "data.npz")
        except (FileNotFoundError, NotADirectoryError) as exc:
            raise NotFound(record_id) from exc
        return a.st_ino, a.st_mtime_ns, a.st_size, b.st_ino, b.st_mtime_ns, b.st_size

    def record_arrays(self, record_id: str) -> dict[str, np.ndarray]:
        """The record's channels by name (float64 arrays), in summary order."""
        summary = self.record_summary(record_id)
        try:
            with np.load(self.record_dir(record_id) / "data.npz", allow_pickle=False) as z:
                return {ch["name"]: z[f"c{i}"] for i, ch in enumerate(summary["channels"])}
        except FileNotFoundError as exc:
            raise NotFound(record_id) from exc

    def list_records(self) -> list[dict[str, Any]]:
        out = []
        for d in (self.root / "records").iterdir():
            with contextlib.suppress(NotFound, json.JSONDecodeError, NotADirectoryError):
                out.append(read_json(d / "summary.json"))
        return out

    def delete_record(self, record_id: str) -> None:
        if not _safe_id(record_id) or not self.record_dir(record_id).exists():
            raise NotFound(record_id)
        self._remove_tree(self.record_dir(record_id))
        self.index.drop_record(record_id)

    # ------------------------------------------------------------------ jobs
    def job_dir(self, job_id: str) -> Path:
        return self.root / "jobs" / job_id

    def create_job(self, doc: dict[str, Any], *, durable: bool = True) -> bool:
        """Create a job document; False if a job with this id already exists (atomic).

        One durable write: the directory (document and lock file) is assembled under ``tmp/``, renamed
        into ``jobs/`` in one step, and the document is then made durable with the rename
        (:func:`make_durable`) and listed in the index. With ``durable=False`` the caller does both later
        with :meth:`make_job_durable` (a submission queues the job first, so that a worker starts it
        while the index row and the fsync are written); readers find the job at once either way (its
        ``GET``; the listing once it is in the index).
        """
        data = dump_doc(doc)
        tmp = self._new_scratch_dir()
        try:
            _write_new_file(f"{tmp}{os.sep}job.json", data)
            os.close(os.open(f"{tmp}{os.sep}.lock", os.O_RDWR | os.O_CREAT, 0o644))
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        final = f"{self._jobs}{doc['id']}"
        try:
            os.rename(tmp, final)  # fails if final exists (non-empty directory)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            if os.path.exists(final):
                return False
            raise
        if durable:
            self.make_job_durable(doc)
        return True

    def _new_scratch_dir(self) -> str:
        """A new empty directory under ``tmp/`` (its path, named by :func:`_unique_suffix`: no ``uuid4``
        per call); a name a crashed process left is stepped over."""
        scratch = f"{self.root}{os.sep}tmp{os.sep}"
        while True:
            path = f"{scratch}{_unique_suffix()}"
            try:
                os.mkdir(path)
                return path
            except FileExistsError:
                continue
            except FileNotFoundError:  # tmp/ itself was removed: make it again
                os.makedirs(scratch, exist_ok=True)

    def make_job_durable(self, doc: dict[str, Any]) -> None:
        """List a job created with ``create_job(..., durable=False)`` (its document ``doc``) in the index
        and make it survive a power cut (one fsync).

        A worker may have rewritten ``job.json`` meanwhile (the job is running, or ended) and listed it
        so: the creation's row is then left out (:meth:`ListingIndex.add_job`), and the fsync of that
        document covers the creation's renames as well (module docstring).
        """
        self.index.add_job(doc)
        make_durable(f"{self._jobs}{doc['id']}{os.sep}job.json")

    def job_stamp(self, job_id: str) -> tuple[int, int, int] | None:
        """What changes whenever ``job.json`` is rewritten (every write replaces the file): its inode,
        modification time and size; ``None`` if it is gone. A cheap "did anyone change this job?" for a
        job that has not succeeded: the outcome bundle is installed without a rewrite of ``job.json``
        (module docstring), so a stamp does not show that a job succeeded."""
        try:
            st = os.stat(f"{self._jobs}{job_id}{os.sep}job.json")
        except (FileNotFoundError, NotADirectoryError):
            return None
        return st.st_ino, st.st_mtime_ns, st.st_size

    def load_job(self, job_id: str) -> dict[str, Any]:
        """The job document: ``job.json``, or the document in the job's outcome bundle while ``job.json``
        shows a status that is not terminal (the outcome is not written into it, module docstring)."""
        if not _safe_id(job_id):
            raise NotFound(job_id)
        d = f"{self._jobs}{job_id}{os.sep}"
        try:
            doc = _parse_doc(_read_file(d + "job.json"))
        except (FileNotFoundError, NotADirectoryError) as exc:
            raise NotFound(job_id) from exc
        except ValueError:  # not JSON (a crash while it was written, before the journal had its data)
            doc = None
        # a bundle exists only for a job that succeeded: until a later change writes the terminal
        # document into job.json, the bundle holds the job's document
        if not isinstance(doc, dict) or doc.get("status") not in TERMINAL:
            ended = _bundle_doc(d + OUTCOME)
            if ended is not None:
                return ended
        if doc is None:
            raise NotFound(job_id)
        return doc

    def list_jobs(self) -> list[dict[str, Any]]:
        out = []
        for d in (self.root / "jobs").iterdir():
            with contextlib.suppress(NotFound, json.JSONDecodeError, NotADirectoryError):
                out.append(self.load_job(d.name))
        return out

    # ------------------------------------------------------------------ listing index (service/index.py)
    def rebuild_index(self) -> int:
        """Rebuild the listing index from the documents under ``records/`` and ``jobs/``; returns rows."""
        def ok(doc: Any) -> bool:
            return isinstance(doc, dict) and _safe_id(str(doc.get("id", "")))

        jobs = [(d, _tree_bytes(self.job_dir(d["id"]))) for d in self.list_jobs() if ok(d)]
        records = [(s, _tree_bytes(self.record_dir(s["id"]))) for s in self.list_records() if ok(s)]
        n = self.index.rebuild(jobs, records)
        logging.getLogger("sysid.index").info(
            "listing index rebuilt: %d jobs, %d records", len(jobs), len(records)
        )
        return n

    def page_jobs(
        self, filters: dict[str, Any], after: Key | None, limit: int, tenant: str | None = None
    ) -> tuple[list[dict[str, Any]], Key | None]:
        """One page of job documents, newest first, from the index: (documents, key of the last one if
        more follow). ``tenant``: only that tenant's (``None``: all)."""
        rows = self.index.page("jobs", tenant, filters, after, limit + 1)
        return [doc for _, doc in rows[:limit]], (rows[limit - 1][0] if len(rows) > limit else None)

    def page_records(
        self, after: Key | None, limit: int, tenant: str | None = None
    ) -> tuple[list[dict[str, Any]], Key | None]:
        """One page of record summaries, newest first (as :meth:`page_jobs`)."""
        rows = self.index.page("records", tenant, {}, after, limit + 1)
        return [doc for _, doc in rows[:limit]], (rows[limit - 1][0] if len(rows) > limit else None)

    @contextlib.contextmanager
    def job_lock(self, job_id: str) -> Iterator[None]:
        """Exclusive lock on one job document, across threads and processes (and NFS hosts).

        The thread lock is the process's, whatever ``Storage`` object asks for it: POSIX record locks do
        not exclude the threads of one process (and closing any descriptor of the lock file drops them).
        """
        with _THREAD_LOCKS_GUARD:
            tlock = _THREAD_LOCKS.setdefault(self._jobs + job_id, threading.Lock())
        with tlock:
            try:
                fd = os.open(f"{self._jobs}{job_id}{os.sep}.lock", os.O_RDWR | os.O_CREAT, 0o644)
            except (FileNotFoundError, NotADirectoryError) as exc:
                raise NotFound(job_id) from exc
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)  # releases the lock

    def update_job(
        self,
        job_id: str,
        change: Callable[[dict[str, Any]], dict[str, Any] | None],
        *,
        fsync: bool = True,
        outputs: JobOutputs | None = None,
        stored: Callable[[dict[str, Any]], None] | None = None,
        installed: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Apply ``change`` to the job document under the lock: every status change goes through here.

        ``change`` receives the current document and returns the new one, or ``None`` to leave it
        unchanged. Returns the document as stored afterwards. ``fsync=False`` for changes that may be
        lost in a power cut (running): the write is still atomic. With ``outputs`` (a job that
        succeeded) the new document and the outputs are installed together in one durable write
        (``outcome.zip``; ``job.json`` is left as it is, see the module docstring).

        ``stored`` (e.g. publishing the change, or taking the :meth:`job_stamp` of what was written) is
        called with the new document, still under the lock, as soon as every reader finds the change
        (with ``outputs``: once the bundle is durable and in the listing index). With ``outputs``,
        ``installed`` is called with it before that, once the bundle is in place (readers find it),
        on the helper thread while the bundle's fsync runs; an error it raises comes out of this call
        after the fsync.
        """
        with self.job_lock(job_id):
            doc = self.load_job(job_id)
            new = change(dict(doc))
            if new is None:
                return doc
            if outputs is not None:
                final, size = self._install_outcome(job_id, new, outputs)

                def meanwhile() -> None:
                    try:
                        if installed is not None:
                            installed(new)
                    finally:  # the bundle is in place: it is listed whatever ``installed`` did
                        self.index.put_job(new, size)

                # ``installed`` and the listing index's row run on the helper thread while this one
                # waits for the bundle's fsync, which it enters at once and which lets the interpreter
                # go (the other way round, the fsync waited for the interpreter, and for a process
                # that ``installed`` woke): readers find the bundle already (load_job), and the index
                # waits for no disk itself (WAL, synchronous=NORMAL)
                helper = _in_helper(meanwhile)
                try:
                    make_durable(final)
                finally:
                    helper.result()
            else:
                self._write_job_doc(job_id, new, fsync=fsync)
            if stored is not None:
                stored(new)
            return new

    def _write_job_doc(self, job_id: str, doc: dict[str, Any], *, fsync: bool) -> None:
        """Write the job document (with the outcome bundle's, the only writes of a job document after
        its creation)."""
        _write_new_doc(f"{self._jobs}{job_id}{os.sep}job.json", dump_doc(doc), fsync=fsync)
        self.index.put_job(doc)  # every status change passes here: the listing index follows

    def _install_outcome(self, job_id: str, doc: dict[str, Any], outputs: JobOutputs) -> tuple[str, int]:
        """Write ``outcome.zip`` (document first, then the outputs) and rename it into the job's directory;
        returns its path (for the caller to make durable with one fsync, :func:`make_durable`) and size.

        The bundle is built in memory (:func:`stored_zip`) and written with one ``writev``; beyond the
        plain zip format's 4 GiB it is written by ``zipfile``.
        """
        members = [("job.json", dump_doc(doc)), ("result.json", outputs.result)]
        members += [(f"curves/{name}.npz", data) for name, data in outputs.curves.items()]
        members += [(f"artifacts/{name}", data) for name, data in outputs.artifacts.items()]
        buffers = stored_zip(members)
        tmp = f"{self.root}{os.sep}tmp{os.sep}{_unique_suffix()}.zip"
        final = f"{self._jobs}{job_id}{os.sep}{OUTCOME}"
        try:
            if buffers is not None:
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                try:
                    size = _write_all(fd, buffers)
                finally:
                    os.close(fd)
            else:
                with open(tmp, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
                    for name, data in members:
                        with z.open(name, "w", force_zip64=True) as member:
                            member.write(data)
                size = os.stat(tmp).st_size
            os.replace(tmp, final)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        return final, size

    def delete_job(self, job_id: str) -> None:
        if not _safe_id(job_id) or not self.job_dir(job_id).exists():
            raise NotFound(job_id)
        self._remove_tree(self.job_dir(job_id))
        self.index.drop_job(job_id)

    # ------------------------------------------------------------------ job outputs
    def _outputs(self, job_id: str) -> _Outputs:
        if not _safe_id(job_id):
            raise NotFound(job_id)
        return _Outputs(self.job_dir(job_id))

    def result_bytes(self, job_id: str) -> bytes:
        """The job's result document as stored (JSON bytes)."""
        return self._outputs(job_id).read("result.json")

    def curve_names(self, job_id: str) -> list[str]:
        return sorted(n.removesuffix(".npz") for n in self._outputs(job_id).names("curves/"))

    def curve_file(self, job_id: str, name: str) -> io.BytesIO:
        """One curve's ``.npz`` as a file object (``Curve.load`` reads it); ``NotFound`` if there is none."""
        if not _safe_id(name):
            raise NotFound(name)
        return io.BytesIO(self._outputs(job_id).read(f"curves/{name}.npz"))

    def artifact_names(self, job_id: str) -> list[str]:
        return sorted(self._outputs(job_id).names("artifacts/"))

    def artifact_size(self, job_id: str, name: str) -> int:
        if not _safe_id(name, allow_dot=True):
            raise NotFound(name)
        return self._outputs(job_id).size(f"artifacts/{name}")

    def artifact_bytes(self, job_id: str, name: str) -> bytes:
        if not _safe_id(name, allow_dot=True):
            raise NotFound(name)
        return self._outputs(job_id).read(f"artifacts/{name}")


class _Outputs:
    """A job's outputs: members of ``outcome.zip``, or files under ``out/`` (data written before it)."""

    def __init__(self, job_dir: Path) -> None:
        self.bundle = job_dir / OUTCOME
        self.tree = job_dir / "out"

    def _zip(self) -> zipfile.ZipFile | None:
        try:
            return zipfile.ZipFile(self.bundle)
        except FileNotFoundError:
            return None

    def names(self, prefix: str) -> list[str]:
        """Member names under ``prefix`` (``curves/``, ``artifacts/``), without it."""
        z = self._zip()
        if z is not None:
            with z:
                return [n[len(prefix) :] for n in z.namelist() if n.startswith(prefix) and n != prefix]
        d = self.tree / prefix
        return [p.name for p in d.iterdir() if p.is_file()] if d.is_dir() else []

    def read(self, member: str) -> bytes:
        z = self._zip()
        if z is not None:
            with z:
                try:
                    return z.read(member)
                except KeyError:
                    raise NotFound(member) from None
        try:
            return (self.tree / member).read_bytes()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            raise NotFound(member) from None

    def size(self, member: str) -> int:
        z = self._zip()
        if z is not None:
            with z:
                try:
                    return z.getinfo(member).file_size
                except KeyError:
                    raise NotFound(member) from None
        try:
            return (self.tree / member).stat().st_size
        except (FileNotFoundError, NotADirectoryError):
            raise NotFound(member) from None


def _tree_bytes(path: Path) -> int:
    """The bytes of the regular files under ``path``."""
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


_SAFE_ID = re.compile(r"[A-Za-z0-9_-]{1,200}")
_SAFE_NAME = re.compile(r"[A-Za-z0-9_.-]{1,200}")


def _safe_id(value: str, *, allow_dot: bool = False) -> bool:
    """Ids and names used as path components: ASCII letters, digits, ``_``, ``-`` (and ``.`` if allowed,
    not first), at most 200 characters."""
    if allow_dot:
        return _SAFE_NAME.fullmatch(value) is not None and not value.startswith(".")
    return _SAFE_ID.fullmatch(value) is not None
