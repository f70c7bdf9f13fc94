"""The slow network of the deployment bench's fault runs: a real TCP relay on loopback."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from pdvla_generate.deploy.faults import DelayProxy


def _echo_server() -> tuple[socket.socket, int]:
    server = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        connection, _ = server.accept()
        with connection:
            while data := connection.recv(65536):
                connection.sendall(data)

    threading.Thread(target=serve, daemon=True).start()
    return server, server.getsockname()[1]


def _round_trip(port: int, payload: bytes) -> tuple[bytes, float]:
    with socket.create_connection(("127.0.0.1", port)) as sock:
        started = time.monotonic()
        sock.sendall(payload)
        sock.shutdown(socket.SHUT_WR)
        received = b""
        while data := sock.recv(65536):
            received += data
        return received, time.monotonic() - started


def test_delay_proxy_delays_each_way_and_keeps_every_byte():
    payload = bytes(range(256)) * 4096  # 1 MiB: many recv pieces, each delayed, none lost or reordered
    server, port = _echo_server()
    with server, DelayProxy(port, 0.15) as proxy:
        received, elapsed = _round_trip(proxy.port, payload)
    assert received == payload
    assert elapsed >= 0.3  # 150 ms out and 150 ms back
    server, port = _echo_server()
    with server:
        received, direct = _round_trip(port, payload)
    assert received == payload and direct < 0.3  # negative control: the delay is the proxy's


def test_delay_proxy_refuses_a_negative_delay():
    with pytest.raises(ValueError, match="delay_s must be >= 0"):
        DelayProxy(1, -0.1)
