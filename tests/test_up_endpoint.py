"""`comdrive up` listens on the stack's endpoint, or beside it where another stack holds it
(services/launch/up.py, free_if_taken); real sockets on loopback."""

from __future__ import annotations

import socket

from services.launch.up import free_if_taken


def test_a_free_endpoint_is_kept() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    assert free_if_taken(f"tcp/127.0.0.1:{port}") == f"tcp/127.0.0.1:{port}"


def test_a_taken_endpoint_gives_way_to_a_free_port_on_the_same_host(caplog) -> None:
    with socket.socket() as other_stack:
        other_stack.bind(("127.0.0.1", 0))
        other_stack.listen()
        port = other_stack.getsockname()[1]
        chosen = free_if_taken(f"tcp/127.0.0.1:{port}")
        proto, _, address = chosen.partition("/")
        host, _, new_port = address.rpartition(":")
        assert (proto, host) == ("tcp", "127.0.0.1") and int(new_port) != port
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", int(new_port)))  # it is free
    assert f"127.0.0.1:{port} is taken" in caplog.text and chosen in caplog.text


def test_endpoints_without_a_port_are_kept() -> None:
    for endpoint in ("tcp/localhost", "unixsock-stream//tmp/zenoh.sock", "nonsense"):
        assert free_if_taken(endpoint) == endpoint
