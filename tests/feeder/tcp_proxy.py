"""A TCP proxy on 127.0.0.1 for network-cut tests: forwards to a server's port until :meth:`TcpProxy.cut`, which
swallows the server's next answer (a request the server has committed, never acknowledged to the client), then
closes every connection and the listening socket, so that the address refuses connections until
:meth:`TcpProxy.restore` listens on the same port again."""

from __future__ import annotations

import socket
import threading
from typing import Self

from tests.live_server import free_port


class TcpProxy:
    def __init__(self, target_port: int, port: int | None = None) -> None:
        self.target = ("127.0.0.1", target_port)
        self.port = port or free_port()
        self.severed = threading.Event()
        self.swallowed: bytes = b""  # the start of the answer the cut swallowed
        self._armed = False
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        self._listener: socket.socket | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> Self:
        self.restore()
        return self

    def __exit__(self, *exc) -> None:
        self._sever()

    # ------------------------------------------------------------------------------------------ control
    def restore(self) -> None:
        """Listen (again) on ``port`` and forward."""
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        with self._lock:
            self._listener, self._armed = listener, False
        self.severed.clear()
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def cut(self, timeout_s: float = 10.0) -> bool:
        """Swallow the server's next answer and cut the network; True if an answer was swallowed, False if
        none came within ``timeout_s`` (the network is cut then anyway)."""
        with self._lock:
            self._armed = True
        swallowed = self.severed.wait(timeout_s)
        self._sever()
        return swallowed

    def _sever(self) -> None:
        with self._lock:
            listener, self._listener = self._listener, None
            sockets, self._sockets = self._sockets, set()
            self._armed = False
        for s in [listener, *sockets]:
            if s is None:
                continue
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    # ------------------------------------------------------------------------------------------ forwarding
    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return  # the listener was closed: cut
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                if self._listener is not listener:  # cut while connecting
                    client.close()
                    upstream.close()
                    return
                self._sockets |= {client, upstream}
            threading.Thread(target=self._pump, args=(client, upstream, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, True), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, from_server: bool) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                if from_server:
                    with self._lock:
                        armed = self._armed
                    if armed:
                        self.swallowed = data[:64]
                        self.severed.set()
                        self._sever()
                        return
                dst.sendall(data)
        except OSError:
            pass
        finally:
            with self._lock:
                self._sockets -= {src, dst}
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
