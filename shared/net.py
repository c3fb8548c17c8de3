"""Loopback helpers shared by the processes, the runner, the benchmarks and the tests."""

from __future__ import annotations

import socket

LOOPBACK = "127.0.0.1"


def free_udp_port(host: str = LOOPBACK) -> int:
    """A UDP port on ``host`` that was free a moment ago (bind to port 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_tcp_port(host: str = LOOPBACK) -> int:
    """A TCP port on ``host`` that was free a moment ago (Zenoh endpoints)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
