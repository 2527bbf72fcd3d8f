"""A throwaway PostgreSQL cluster of the test's own, for tests that stop and start the server under a running app.

``pg_cluster()`` makes one with ``initdb`` in a fresh temporary folder (``fsync=off``, trust authentication,
listening on 127.0.0.1 only, on a free port), starts it, yields a :class:`PgCluster` and removes it all at the end.
As root the binaries run as the ``postgres`` user (``runuser``), and the folder is made outside pytest's
``tmp_path``, whose parent is private to root. Without the binaries (``ECOLEAF_PG_BIN``, default the Debian path of
PostgreSQL 15) the test is skipped, and fails under CI, which has them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from tests.conftest import skip_unless_ci
from tests.live_server import free_port

PG_BIN = Path(os.environ.get("ECOLEAF_PG_BIN", "/usr/lib/postgresql/15/bin"))
#: the command prefix running a binary as the cluster's owner (root may not run PostgreSQL)
AS_OWNER = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []


def _run(*args: str) -> None:
    subprocess.run([*AS_OWNER, *args], check=True, capture_output=True, timeout=60)


@dataclass(frozen=True)
class PgCluster:
    """A cluster in ``root`` on 127.0.0.1:``port``; ``stop()`` / ``start()`` take the server away and back."""

    root: Path
    port: int

    @property
    def data(self) -> Path:
        return self.root / "data"

    def url(self, database: str = "postgres") -> str:
        """The SQLAlchemy URL of ``database`` (psycopg 3, user postgres, no password)."""
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def start(self) -> None:
        """Start the server and wait until it accepts connections."""
        options = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off"
        _run(
            str(PG_BIN / "pg_ctl"),
            "-D",
            str(self.data),
            "-l",
            str(self.root / "log"),
            "-o",
            options,
            "-w",
            "start",
        )

    def stop(self) -> None:
        """Stop the server at once (``-m fast``: open sessions are cut, their transactions rolled back)."""
        _run(str(PG_BIN / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop")

    def create_database(self, name: str) -> str:
        """Create database ``name``; returns its URL."""
        _run(str(PG_BIN / "createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres", name)
        return self.url(name)


@contextmanager
def pg_cluster() -> Iterator[PgCluster]:
    """A started throwaway cluster (module docstring); stopped and deleted when the block ends."""
    if not (PG_BIN / "initdb").exists() or (AS_OWNER and shutil.which("runuser") is None):
        skip_unless_ci(f"a throwaway PostgreSQL cluster needs initdb and pg_ctl in {PG_BIN} (ECOLEAF_PG_BIN)")
    root = Path(tempfile.mkdtemp(prefix="ecoleaf-pg-"))
    if AS_OWNER:
        shutil.chown(root, "postgres")
    cluster = PgCluster(root, free_port())
    try:
        _run(str(PG_BIN / "initdb"), "-D", str(cluster.data), "-U", "postgres", "--auth=trust", "-E", "UTF8")
        cluster.start()
        yield cluster
    finally:
        subprocess.run(
            [*AS_OWNER, str(PG_BIN / "pg_ctl"), "-D", str(cluster.data), "-m", "immediate", "-w", "stop"],
            check=False,  # already stopped, or never started
            capture_output=True,
            timeout=60,
        )
        shutil.rmtree(root, ignore_errors=True)
