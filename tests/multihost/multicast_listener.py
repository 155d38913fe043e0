#!/usr/bin/env python3
"""Counts the UDP datagrams that reach the RTPS multicast ports of a DDS domain on this
host (the SPDP discovery group 239.255.0.1 and the default ports 7400 + 250 * domain and
the next one), joined on each given local address. Each datagram is a line of OUT:
"<source address>:<port> -> <port> <bytes>". A fleet whose every participant is a client
of a discovery server sends none.

usage: multicast_listener.py DOMAIN OUT ADDRESS...
"""
import select
import socket
import sys

GROUP = "239.255.0.1"


def main() -> None:
    domain, out, addresses = int(sys.argv[1]), sys.argv[2], sys.argv[3:]
    base = 7400 + 250 * domain
    sockets = {}
    for port in (base, base + 1):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # Fast DDS binds these ports with SO_REUSEADDR too: both receive each datagram.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("0.0.0.0", port))
        for address in addresses:
            s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                         socket.inet_aton(GROUP) + socket.inet_aton(address))
        sockets[s] = port
    with open(out, "w", buffering=1) as log:
        log.write("")
        print(f"listening on {GROUP}:{base},{base + 1} via {' '.join(addresses)}", flush=True)
        while True:
            ready, _, _ = select.select(list(sockets), [], [])
            for s in ready:
                data, (host, port) = s.recvfrom(65536)
                log.write(f"{host}:{port} -> {sockets[s]} {len(data)}\n")


if __name__ == "__main__":
    main()
