"""Content-addressed, crash-safe storage of raw uploads and canonical traces, checked on read.

A blob lives at ``<root>/<sha256[:2]>/<sha256[2:]>``. Writing goes to a temporary file in the same
folder, is fsynced, renamed into place (atomic on POSIX), and the folder is fsynced, so a blob that
exists is complete and durable. Writing the same bytes twice is a no-op.

Faults of the disk become the service's errors: a full filesystem (``ENOSPC``, ``EDQUOT``) while writing is
:class:`app.errors.InsufficientStorage` (507, the temporary file removed), and a stored file whose bytes no
longer hash to the SHA-256 recorded for them is :class:`app.errors.CorruptFile` when it is read.
"""

from __future__ import annotations

import errno
import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from app.errors import CorruptFile, InsufficientStorage

#: errno values of a filesystem that is out of space or of the user's quota
NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
_READ_CHUNK = 1024 * 1024


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_durably(
    path: Path, write: Callable[[BinaryIO], None], *, what: str = "a file", store: str = "data folder"
) -> None:
    """Write a file atomically: ``write(fh)`` into a temporary sibling, fsync, rename, fsync the folder.

    A full filesystem raises :class:`InsufficientStorage` naming ``what`` and ``store`` (e.g. "the upload's raw
    bytes (5 120 bytes)", "blob store"); the temporary file is gone and ``path`` untouched either way.
    """
    try:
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
    except OSError as exc:
        if exc.errno not in NO_SPACE_ERRNOS:
            raise
        raise InsufficientStorage(
            f"No space left on the server's disk for {what} in its {store}; nothing was kept. "
            "Retry later (with the same Idempotency-Key).",
            store=store,
        ) from exc


def sha256_of_file(path: Path) -> str:
    """The SHA-256 of a stored file, read in 1 MiB pieces (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_READ_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def corrupt_file(what: str, name: str, expected: str, actual: str) -> CorruptFile:
    """The error for a stored file ``name`` (relative to the data folder) that hashes to ``actual``, not ``expected``."""
    return CorruptFile(
        f"The stored {what} ({name}) is corrupt: its SHA-256 is {actual}, but {expected} was recorded when it "
        "was written. It is not used; restore it from a backup or upload the trip again.",
        file=name,
        expected_sha256=expected,
        actual_sha256=actual,
    )


def read_verified(path: Path, expected_sha256: str | None, *, what: str, name: str) -> bytes:
    """The bytes of ``path``, checked against ``expected_sha256`` (None: no checksum recorded, not checked).

    Raises :class:`CorruptFile` (``what`` and ``name`` say which file) when they differ.
    """
    data = path.read_bytes()
    if expected_sha256 is not None:
        actual = hashlib.sha256(data).hexdigest()
        if actual != expected_sha256:
            raise corrupt_file(what, name, expected_sha256, actual)
    return data


class BlobStore:
    """Raw bytes addressed by their SHA-256 under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, sha256: str) -> Path:
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise ValueError(f"sha256 must be 64 lowercase hex digits, got {sha256!r}")
        return self.root / sha256[:2] / sha256[2:]

    def name(self, sha256: str) -> str:
        """The blob's path relative to the data folder (``blobs/ab/cdef…``), for messages."""
        return f"{self.root.name}/{sha256[:2]}/{sha256[2:]}"

    def put(self, data: bytes, sha256: str | None = None) -> tuple[str, bool]:
        """Store ``data``; returns its SHA-256 and whether a new file was written.

        ``sha256`` is the caller's hex SHA-256 of these very bytes when it has one (not hashed again: 2.4 ms of a
        one-hour upload's 3.8 MB); it is the blob's address, so it must be the digest of ``data``.

        Storing bytes that already exist touches the file (mtime = now), so a sweeper with a grace period
        (``ecoleaf gc-blobs``) never takes a blob that an upload in flight has just reused. A full disk raises
        :class:`InsufficientStorage` and leaves no file.
        """
        if sha256 is None:
            sha256 = hashlib.sha256(data).hexdigest()
        path = self.path(sha256)
        what = f"the upload's raw bytes ({len(data)} bytes)"
        if path.exists():
            try:
                os.utime(path)
            except FileNotFoundError:  # swept between the check and the touch: write it again
                write_durably(path, lambda fh: fh.write(data), what=what, store="blob store")
                return sha256, True
            return sha256, False
        write_durably(path, lambda fh: fh.write(data), what=what, store="blob store")
        return sha256, True

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).exists()

    def read(self, sha256: str) -> bytes:
        """The blob's bytes, checked against its address: :class:`CorruptFile` when they no longer match."""
        return read_verified(self.path(sha256), sha256, what="raw upload", name=self.name(sha256))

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
