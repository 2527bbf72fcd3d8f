"""Content-addressed blob store: layout, idempotent writes, no partial files."""

from __future__ import annotations

import hashlib
import os
import time

import pytest

from app.blobstore import BlobStore, write_durably


def test_layout_and_idempotence(tmp_path) -> None:
    store = BlobStore(tmp_path / "blobs")
    data = b"(1625042000.000000) can0 7E8#03410D3200000000\n"
    sha = hashlib.sha256(data).hexdigest()
    assert store.put(data) == (sha, True)
    path = tmp_path / "blobs" / sha[:2] / sha[2:]
    os.utime(path, (1_000_000_000, 1_000_000_000))  # an old blob (2001) ...
    assert store.put(data) == (sha, False)
    assert path.stat().st_mtime > time.time() - 60  # ... is touched when the same bytes come again
    assert path.read_bytes() == data and store.read(sha) == data
    assert store.files() == [path]
    store.delete(sha)
    assert not store.exists(sha) and store.files() == []
    assert not (tmp_path / "blobs" / sha[:2]).exists()


def test_failed_write_leaves_no_file(tmp_path) -> None:
    target = tmp_path / "traces" / "1.parquet"

    def broken(fh) -> None:
        fh.write(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_durably(target, broken)
    assert list((tmp_path / "traces").iterdir()) == []


def test_rejects_bad_addresses(tmp_path) -> None:
    store = BlobStore(tmp_path)
    for bad in ("../etc/passwd", "A" * 64, "0" * 63):
        with pytest.raises(ValueError, match="sha256"):
            store.path(bad)
