"""Fault injection for the tests and the soak bench: a TCP proxy on loopback that can cut a real
server off (connections reset, new ones refused) or freeze it (connections stay open, nothing
is forwarded: the silent failure that hangs a client without timeouts)."""

from __future__ import annotations

import socket
import threading
import time


class TcpProxy:
    def __init__(self, target_host: str, target_port: int):
        self.target = (target_host, target_port)
        self._ls = socket.socket()
        self._ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._ls.bind(("127.0.0.1", 0))
        self.port = self._ls.getsockname()[1]
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._up = False  # refusing until start()
        self._frozen = False
        self._closed = False
        self._ls.listen(64)
        self._ls.settimeout(0.2)
        threading.Thread(target=self._accept, daemon=True).start()

    def start(self) -> None:
        self._frozen = False
        self._up = True

    restore = start

    def cut(self) -> None:
        """The server goes away: every connection reset, new ones closed at once."""
        self._up = False
        with self._lock:
            for c in list(self._conns):
                try:
                    c.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                c.close()
            self._conns.clear()

    def freeze(self) -> None:
        """The server stops answering but the connections stay open."""
        self._frozen = True

    def close(self) -> None:
        self.cut()
        self._closed = True
        self._ls.close()

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self._ls.accept()
            except (socket.timeout, OSError):
                continue
            if not self._up:
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            client.settimeout(None)
            with self._lock:
                self._conns.update((client, upstream))
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                while self._frozen and self._up:
                    time.sleep(0.05)  # hold the bytes: the peer hears nothing
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)  # a FIN now, even while the other pipe blocks in recv
                except OSError:
                    pass
                try:
                    s.close()
                except OSError:
                    pass
