"""`sim.processes.free_ports`: ports a process may listen on, never one handed out just before."""

import socket

from sim.processes import _HANDED_MOST, free_ports


def test_a_port_handed_out_but_not_yet_bound_is_not_handed_out_again():
    # a gpsd that gpsfake is still starting has not bound its port: it is free to bind, yet taken
    first = set(free_ports(300))
    later = set(free_ports(300))
    assert len(first) == len(later) == 300 and not first & later


def test_every_port_handed_out_is_free_below_the_ephemeral_range():
    low = int(open("/proc/sys/net/ipv4/ip_local_port_range").read().split()[0])
    for port in free_ports(20):
        assert 1024 <= port < low
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))


def test_the_memory_of_handed_ports_is_bounded():
    for _ in range(3):
        free_ports(_HANDED_MOST // 2)
    from sim.processes import _HANDED

    assert len(_HANDED) <= _HANDED_MOST
