"""indoornav.ports: ports handed out to the processes a test or a command starts."""

import socket

from indoornav.ports import free_port


def test_free_port_never_hands_out_one_port_twice():
    # CI once gave a Ray node one port for two of its servers, and the node refused to
    # start: the kernel had given the same port to two probes in a row.
    ports = [free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)


def test_free_port_is_free_to_bind():
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
