"""Atomic, byte-deterministic file writers.

Every output is written to a temporary file in the destination folder and renamed into place,
so an interrupted run never leaves a half-written file and never destroys an older complete one.
NPZ archives are written with fixed zip timestamps so the same arrays give the same bytes.
"""

from __future__ import annotations

import io
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import numpy as np

from ..errors import TunnelgraphError

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def current_umask() -> int:
    """The process's umask (read without changing it for longer than a call)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | Path, writer: Callable[[IO[bytes]], object]) -> Path:
    """Call `writer(fileobj)` on a temporary file beside `path`, then rename it to `path`.
    The file gets the permissions a plain `open(path, "w")` would give (mkstemp's are 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            writer(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


@contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path`, with its suffix (for writers that pick the format by
    the file name, like OpenCV's), renamed to `path` when the block succeeds and removed when
    it fails. The file gets the permissions a plain `open(path, "w")` would give."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically."""
    return write_atomic(path, lambda f: f.write(data))


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write UTF-8 `text` to `path` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Serialise arrays as a deflate-compressed NPZ with fixed timestamps (deterministic bytes).

    Level 1 compression: noisy float pixels barely compress, and level 6 costs 4x the time.

    The result loads with `numpy.load`; entries are written in sorted key order.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            arr = np.asarray(arrays[name])
            if arr.dtype == object:
                raise TypeError(f"array {name!r} has dtype object; NPZ files must not need pickle")
            entry = io.BytesIO()
            np.lib.format.write_array(entry, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, entry.getvalue(), compresslevel=1)
    return buf.getvalue()


def write_npz_atomic(path: str | Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write `arrays` as a deterministic NPZ file, atomically."""
    return write_bytes_atomic(path, npz_bytes(arrays))


def check_output_dir(path: str | Path, what: str) -> Path:
    """Raise a one-line TunnelgraphError unless `path` is, or can become, a writable folder.

    Checked before any work starts, without writing anything that stays: `path` (and every
    existing parent) must be a folder, not a file, and the nearest existing one must accept a
    new file (probed by creating and removing a temporary file, which also catches read-only
    file systems and pseudo file systems like /proc, whatever the permission bits say)."""
    path = Path(path)
    probe = path
    while not probe.exists():
        if probe.is_symlink():  # dangling link
            raise TunnelgraphError(f"{probe}: {what} is a broken symbolic link")
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        where = "is a file" if probe == path else f"cannot be created: {probe} is a file"
        raise TunnelgraphError(f"{path}: {what} {where}, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tunnelgraph-probe.", dir=probe)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise TunnelgraphError(f"{path}: {what} is not writable ({probe}: {reason})") from None
    os.close(fd)
    os.unlink(tmp)
    return path


@contextmanager
def folder_lock(folder: str | Path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on `folder` (FOLDER/.tunnelgraph.lock, with the holder's pid)
    for the block; a second process gets a one-line TunnelgraphError naming the holder.

    The lock is an advisory `flock`: the kernel releases it when the holder exits, however it
    exits (SIGKILL included), so a stale lock file never blocks a later run. On a normal exit
    the lock file is removed, and so is `folder` when this call created it and it stayed
    empty: a command that fails before writing leaves nothing behind."""
    import fcntl

    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / ".tunnelgraph.lock"
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666 & ~current_umask())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            os.close(fd)
            raise TunnelgraphError(
                f"{folder}: {what} is in use by another tunnelgraph process (pid {holder}); "
                "wait for it to finish or stop it"
            ) from None
        try:  # the holder before us may have removed the file after we opened it
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield
    finally:
        lock.unlink(missing_ok=True)  # while holding it: a waiter re-checks the inode
        os.close(fd)
        if created:
            try:
                folder.rmdir()  # only when empty
            except OSError:
                pass
