"""Helpers for tests against a real server on 127.0.0.1: the app under uvicorn in a thread or in a child process,
an SSE reader."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from urllib.parse import urlsplit

import httpx

from tests.samples import ROOT


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serve(settings, port: int | None = None) -> Iterator[str]:
    """The app with ``settings`` under uvicorn in a thread; yields its base URL. Open SSE streams are cut one
    second into the shutdown."""
    import uvicorn

    from app.main import create_app

    port = port or free_port()
    config = uvicorn.Config(
        create_app(settings), host="127.0.0.1", port=port, log_level="warning", timeout_graceful_shutdown=1
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start within 30 s")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=15)


class SseReader:
    """Reads one Server-Sent Events stream on a plain socket in a thread (so that closing it closes the connection
    at once): ``events`` is [(arrival [s, time.time()], id, kind, data)], ``status`` the HTTP status, ``problem``
    the body of an error answer, ``retry_ms`` the stream's ``retry:``."""

    def __init__(self, url: str, headers: dict[str, str] | None = None) -> None:
        parts = urlsplit(url)
        self.address = (parts.hostname, parts.port)
        target = parts.path + (f"?{parts.query}" if parts.query else "")
        lines = [
            f"GET {target} HTTP/1.1",
            f"Host: {parts.netloc}",
            "Accept: text/event-stream",
            "Connection: close",
        ]
        lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
        self._request = ("\r\n".join(lines) + "\r\n\r\n").encode()
        self.events: list[tuple[float, int, str, dict]] = []
        self.status: int | None = None
        self.problem: dict | None = None
        self.retry_ms: int | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError(f"no answer from {url}")

    def _chunks(self, sock: socket.socket):
        """The body's bytes as they arrive (chunked transfer decoded), until the stream ends or close()."""
        buffer = b""
        head_done, chunked = False, False
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            if not data:
                return
            buffer += data
            if not head_done:
                if b"\r\n\r\n" not in buffer:
                    continue
                head, buffer = buffer.split(b"\r\n\r\n", 1)
                status_line, *header_lines = head.decode("latin-1").split("\r\n")
                self.status = int(status_line.split()[1])
                chunked = any(h.lower() == "transfer-encoding: chunked" for h in header_lines)
                head_done = True
            if not chunked:
                yield buffer
                buffer = b""
                continue
            while b"\r\n" in buffer:
                size_line, rest = buffer.split(b"\r\n", 1)
                size = int(size_line.split(b";")[0], 16)
                if size == 0:
                    return
                if len(rest) < size + 2:
                    break
                yield rest[:size]
                buffer = rest[size + 2 :]

    def _run(self) -> None:
        try:
            with socket.create_connection(self.address, timeout=30) as sock:
                sock.sendall(self._request)
                sock.settimeout(0.1)
                text = ""
                event_id, kind = None, None
                for chunk in self._chunks(sock):
                    if self.status != 200:
                        text += chunk.decode()
                        continue
                    self._ready.set()
                    text += chunk.decode()
                    *lines, text = text.split("\n")
                    for line in lines:
                        if line.startswith("retry:"):
                            self.retry_ms = int(line[6:])
                        elif line.startswith("id:"):
                            event_id = int(line[3:])
                        elif line.startswith("event:"):
                            kind = line[6:].strip()
                        elif line.startswith("data:"):
                            self.events.append((time.time(), event_id, kind, json.loads(line[5:])))
                if self.status != 200 and text:
                    self.problem = json.loads(text)
        except OSError:
            pass
        finally:
            self._ready.set()

    def wait(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not predicate(self.events):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class ServerProcess:
    """``uvicorn app.main:create_app`` in a child process with the test's database and data folder;
    ``processes`` > 1 is ``uvicorn --workers N`` (N API processes behind one port)."""

    def __init__(
        self, database_url: str, data_dir, port: int, *, processes: int = 1, environ=None, **settings
    ) -> None:
        self.port = port
        self.processes = processes
        self.env = {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "ECOLEAF_DATABASE_URL": database_url,
            "ECOLEAF_DATA_DIR": str(data_dir),
            "ECOLEAF_RATE_LIMIT_PER_MINUTE": "0",
            "ECOLEAF_LIVE_POLL_S": "0.1",
            **{f"ECOLEAF_{k.upper()}": str(v) for k, v in settings.items()},
            **(environ or {}),  # other variables, as they are
        }
        self.proc: subprocess.Popen | None = None
        self.log = None  # the server's stderr (a temporary file) while it runs

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> ServerProcess:
        cmd = [sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host", "127.0.0.1",
               "--port", str(self.port), "--log-level", "warning", "--timeout-graceful-shutdown", "1",
               "--workers", str(self.processes)]  # fmt: skip
        # the server's log goes to a file, not a pipe: nobody reads a pipe while the server runs, and a server
        # that logged 64 KB into one (a traceback per failing request) would block in its next log call
        self.log = tempfile.TemporaryFile()  # noqa: SIM115 - closed by kill() and stop()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=subprocess.DEVNULL, stderr=self.log)
        deadline = time.monotonic() + 90
        while True:
            assert self.proc.poll() is None, self.log_tail()
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the server did not answer within 90 s"
            time.sleep(0.2)

    def log_tail(self, size: int = 3000) -> str:
        """The last ``size`` bytes of the server's log (its stderr), as text."""
        self.log.seek(0, os.SEEK_END)
        self.log.seek(max(0, self.log.tell() - size))
        return self.log.read().decode(errors="replace")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)
        self._close_log()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._close_log()

    def _close_log(self) -> None:
        """Hand the server's stderr to the run's log (grepped for secrets at the end), then drop it."""
        if self.log is not None:
            self.log.seek(0)
            child_output(f"server :{self.port}", self.log.read())
            self.log.close()
            self.log = None


def child_output(name: str, data: bytes) -> None:
    """A child process's stderr into the test run's log (tests/log_capture.py), when pytest runs with it: bench/
    scripts use these helpers without it (and without importing it, which wraps app functions)."""
    capture = sys.modules.get("tests.log_capture")
    if capture is not None:
        capture.add_child_output(name, data)
