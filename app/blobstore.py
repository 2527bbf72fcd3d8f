"""Content-addressed, crash-safe storage of raw uploads and canonical traces.

A blob lives at ``<root>/<sha256[:2]>/<sha256[2:]>``. Writing goes to a temporary file in the same
folder, is fsynced, renamed into place (atomic on POSIX), and the folder is fsynced, so a blob that
exists is complete and durable. Writing the same bytes twice is a no-op.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_durably(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """Write a file atomically: ``write(fh)`` into a temporary sibling, fsync, rename, fsync the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


class BlobStore:
    """Raw bytes addressed by their SHA-256 under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, sha256: str) -> Path:
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise ValueError(f"sha256 must be 64 lowercase hex digits, got {sha256!r}")
        return self.root / sha256[:2] / sha256[2:]

    def put(self, data: bytes) -> tuple[str, bool]:
        """Store ``data``; returns its SHA-256 and whether a new file was written.

        Storing bytes that already exist touches the file (mtime = now), so a sweeper with a grace period
        (``ecoleaf gc-blobs``) never takes a blob that an upload in flight has just reused.
        """
        sha256 = hashlib.sha256(data).hexdigest()
        path = self.path(sha256)
        if path.exists():
            try:
                os.utime(path)
            except FileNotFoundError:  # swept between the check and the touch: write it again
                write_durably(path, lambda fh: fh.write(data))
                return sha256, True
            return sha256, False
        write_durably(path, lambda fh: fh.write(data))
        return sha256, True

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).exists()

    def read(self, sha256: str) -> bytes:
        return self.path(sha256).read_bytes()

    def delete(self, sha256: str) -> None:
        path = self.path(sha256)
        path.unlink(missing_ok=True)
        try:
            path.parent.rmdir()
        except OSError:
            pass

    def files(self) -> list[Path]:
        """Every stored blob (temporary files excluded)."""
        if not self.root.exists():
            return []
        return sorted(p for p in self.root.glob("*/*") if p.is_file() and not p.name.startswith(".tmp-"))
