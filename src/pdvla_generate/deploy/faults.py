"""Faults for the deployment bench: a slow network between the robot client and the policy server.

A real deployment's robot and GPU are often on two machines, with milliseconds to tens of milliseconds of
network between them. :class:`DelayProxy` stands for that network on loopback without root (no ``tc netem``):
a TCP relay that holds every byte it forwards for ``delay_s`` in each direction, so a gRPC round trip
costs ``2 * delay_s`` more while the bandwidth stays the loopback's (bytes are queued, not throttled).
The server and client faults (kill, restart) are process signals and live in :mod:`.bench`.
"""

from __future__ import annotations

import queue
import socket
import threading
import time
from types import TracebackType

__all__ = ["DelayProxy"]


class DelayProxy:
    """``127.0.0.1:<port>`` forwarding to ``127.0.0.1:<target>``, each byte delayed ``delay_s`` each way."""

    def __init__(self, target: int, delay_s: float) -> None:
        if delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        self.target, self.delay_s = target, delay_s
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port: int = self._listener.getsockname()[1]
        self._closed = threading.Event()
        self._sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True, name="delay-proxy").start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                downstream, _ = self._listener.accept()
            except OSError:  # closed
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target))
            except OSError:  # the server is down: the client sees a refused connection, as it would
                downstream.close()
                continue
            self._sockets += [downstream, upstream]
            for source, sink in ((downstream, upstream), (upstream, downstream)):
                self._relay(source, sink)

    def _relay(self, source: socket.socket, sink: socket.socket) -> None:
        """Two threads per direction: one reads and stamps, one sends each piece when it is due."""
        pieces: queue.Queue[tuple[float, bytes]] = queue.Queue()

        def read() -> None:
            while True:
                try:
                    data = source.recv(65536)
                except OSError:
                    data = b""
                pieces.put((time.monotonic() + self.delay_s, data))
                if not data:
                    return

        def send() -> None:
            while True:
                due, data = pieces.get()
                time.sleep(max(0.0, due - time.monotonic()))
                try:
                    if not data:
                        sink.shutdown(socket.SHUT_WR)
                        return
                    sink.sendall(data)
                except OSError:
                    return

        threading.Thread(target=read, daemon=True).start()
        threading.Thread(target=send, daemon=True).start()

    def close(self) -> None:
        self._closed.set()
        self._listener.close()
        for sock in self._sockets:
            try:
                sock.close()
            except OSError:
                pass

    def __enter__(self) -> DelayProxy:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
