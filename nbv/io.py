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
