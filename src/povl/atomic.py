"""Write outputs so that a failure never leaves a half-written file behind.

Everything is written to a temporary sibling first and renamed into place; a rename within one
directory is atomic on POSIX file systems. ``tempfile`` creates its files 0600 and its folders 0700
whatever the umask, so the temporaries are given the modes any other tool's output would have
(0666 or 0777 less the umask) before they are renamed into place.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from povl.errors import OutputLocationError

_UMASK_LOCK = threading.Lock()


def _umask_from_proc() -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return None


def current_umask() -> int:
    """The process's file-mode creation mask, read anew on every call (it may change at run time).

    Linux (4.7 and later) reports it in ``/proc/self/status``, which reads it without changing it.
    Elsewhere it can only be read by setting it and restoring it; that is done under a lock so that
    two threads reading it here never see each other's stand-in value. A thread that creates a file
    in the instant between can still get a wider mode than its umask asks for, which is why the
    ``/proc`` route comes first.
    """
    mask = _umask_from_proc()
    if mask is not None:
        return mask
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """Permission bits of a new regular file under the current umask (0644 under umask 022)."""
    return 0o666 & ~current_umask()


def directory_mode() -> int:
    """Permission bits of a new folder under the current umask (0755 under umask 022)."""
    return 0o777 & ~current_umask()


def temporary_file_beside(target: str | os.PathLike[str]) -> Path:
    """Create an empty hidden file beside ``target`` with the mode of an ordinary new file."""
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise OutputLocationError(target, exc) from None
    try:
        os.fchmod(fd, file_mode())
    finally:
        os.close(fd)
    return Path(tmp_name)


def temporary_directory_beside(target: str | os.PathLike[str]) -> Path:
    """Create an empty hidden folder beside ``target`` with the mode of an ordinary new folder."""
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    except OSError as exc:
        raise OutputLocationError(target, exc) from None
    os.chmod(tmp, directory_mode())
    return tmp


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` only on success."""
    target = Path(target)
    tmp = temporary_file_beside(target)
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(target: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(target: str | os.PathLike[str], payload: Any) -> None:
    """Write ``payload`` as indented, key-sorted JSON to ``target`` atomically."""
    write_text_atomic(target, json.dumps(payload, indent=2, sort_keys=True) + "\n")


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary directory beside ``target``; it replaces ``target`` only on success."""
    target = Path(target)
    tmp = temporary_directory_beside(target)
    try:
        yield tmp
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def save_png(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> None:
    """Write the matplotlib figure ``fig`` to ``path`` as PNG atomically (creating its folder) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    plt.close(fig)


def file_sha256(path: str | os.PathLike[str], chunk_bytes: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def config_hash(payload: Any) -> str:
    """Short, stable hash of a JSON-serialisable configuration."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]
