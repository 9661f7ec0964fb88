"""Atomic file output, checksums and small JSON helpers (I/O at the edges)."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


class NBVError(Exception):
    """A user-facing error: the message names the file or option and what is wrong."""


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


# a write the disk or a limit refused: what it says
_NO_ROOM = {errno.EFBIG: "file too large (a file size limit: `ulimit -f`, or the file system's)",
            errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded"}


def no_room(e: BaseException) -> tuple[str, str | None] | None:
    """(what, file name or None) when ``e`` or an error it arose from (torch wraps the OSError of a
    full disk in a RuntimeError) is a write the disk refused: file too large (EFBIG, as under
    ``ulimit -f``), no space left on device (ENOSPC), disk quota exceeded (EDQUOT); else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _NO_ROOM:
            return _NO_ROOM[e.errno], e.filename
        e = e.__cause__ or e.__context__
    return None


def short_write(path: str | os.PathLike) -> str:
    """Why a writer that raises no error of its own (a C library: Open3D) left ``path`` short or
    unwritten: a file size limit it reached, a full disk, else that it is incomplete."""
    import resource

    p = Path(path)
    size = p.stat().st_size if p.is_file() else 0
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and size >= limit:
        return _NO_ROOM[errno.EFBIG]
    try:
        st = os.statvfs(p.parent)
        if st.f_bavail * st.f_frsize < (1 << 20):
            return _NO_ROOM[errno.ENOSPC]
    except OSError:
        pass
    return f"the file is incomplete ({size} bytes written)"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``path`` only if the block succeeds.

    Nothing half-written is ever visible under ``path``: on error the temporary file is removed.
    A full disk or a file size limit (:func:`no_room`) raises :class:`NBVError` naming ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception as e:
        full = None if isinstance(e, NBVError) else no_room(e)
        if full is None:
            raise
        raise NBVError(f"writing {path}: {full[0]}") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def save_npz(path: str | os.PathLike, compress: bool = False, **arrays: np.ndarray) -> str:
    """Write arrays atomically as a deterministic ``.npz`` (no pickled objects, fixed zip
    timestamps, optional deflate); return the file's SHA-256. ``np.load`` reads it."""
    for k, a in arrays.items():
        if np.asarray(a).dtype == object:
            raise NBVError(f"{path}: array {k!r} has dtype object, which would need pickle")
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
            for k, a in arrays.items():
                # fixed timestamps: the same arrays always give the same bytes
                info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = method
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)
    return sha256_file(path)


def load_npz(path: str | os.PathLike, what: str = "file") -> dict[str, np.ndarray]:
    """Read every array of an ``.npz`` without pickle; a clear error if it is missing or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise NBVError(f"{what} {path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError, EOFError, OSError ...
        raise NBVError(f"{what} {path}: cannot be read as .npz ({type(e).__name__}: {e}); "
                       "it is truncated or corrupt, delete it and rerun") from e


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON atomically (sorted keys, so the same content gives the same bytes)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    path = Path(path)
    if not path.is_file():
        raise NBVError(f"{what} {path}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise NBVError(f"{what} {path}: invalid JSON ({e})") from e


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


# ------------------------------------------------------------------------------ lock files

class FileLock:
    """An exclusive ``flock`` on the file ``path`` that is removed when it is released, so that no
    lock file stays behind a job (a ``kill -9`` leaves one; the kernel has let go of its lock, and
    the next holder removes it).

    Only the holder removes the file, while it still holds the lock; a process that was waiting
    on the file meanwhile (or had it open) finds, once it has the lock, that the path now names
    another file or none and takes the lock again on what the path names: a lock that a live
    process holds is never removed by another, and two processes never both hold one. ``block``:
    wait for the lock; else :class:`BlockingIOError` when another process holds it (``self.file``
    then reads what the holder wrote into it)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.file = None

    def acquire(self, block: bool = True) -> "FileLock":
        import fcntl

        while True:
            f = open(self.path, "a+")
            try:
                fcntl.flock(f, fcntl.LOCK_EX | (0 if block else fcntl.LOCK_NB))
            except OSError:
                self.file = f        # for the holder's note; closed by the caller (release)
                raise
            try:
                st, now = os.fstat(f.fileno()), os.stat(self.path)
                same = (st.st_ino, st.st_dev) == (now.st_ino, now.st_dev)
            except FileNotFoundError:
                same = False
            if same:
                self.file = f
                return self
            f.close()                # its holder removed it as this process waited: again

    def note(self, text: str) -> None:
        """Write ``text`` (who holds it) into the lock file, replacing what was there."""
        f = self.file
        f.seek(0)
        f.truncate()
        f.write(text)
        f.flush()

    def read_note(self) -> str:
        f = self.file
        f.seek(0)
        return f.read().strip()

    def release(self) -> None:
        """Remove the file (when this process holds its lock) and let go of it."""
        f, self.file = self.file, None
        if f is None:
            return
        try:
            import fcntl

            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)     # ours already: a no-op
            st, now = os.fstat(f.fileno()), os.stat(self.path)
            if (st.st_ino, st.st_dev) == (now.st_ino, now.st_dev):
                self.path.unlink()
        except OSError:
            pass                     # not ours (a failed non-blocking acquire), or gone already
        finally:
            f.close()

    def __enter__(self) -> "FileLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def file_lock(path: str | os.PathLike, block: bool = True) -> Iterator[FileLock | None]:
    """``with file_lock(p):`` holds :class:`FileLock` ``p`` inside (removed at the end, also on
    error); with ``block=False`` it yields None at once when another process holds it."""
    lock = FileLock(path)
    try:
        lock.acquire(block)
    except BlockingIOError:
        lock.release()
        yield None
        return
    try:
        yield lock
    finally:
        lock.release()
