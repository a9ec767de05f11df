"""asyncio sockets for the MAVLink endpoints: UDP as PX4 SITL does it, and a TCP server.

UDP (``udp://HOST:PORT[?local=LPORT]``): the vehicle binds LPORT on HOST (PX4 SITL:
14580 + instance) and sends to HOST:PORT (14540 + instance, where an offboard API such
as MAVSDK listens); once it hears a peer it answers the address it last heard from.
TCP (``tcp://HOST:PORT``): the vehicle listens and talks to every connected client.
Nothing here blocks the loop: datagram sends are non-blocking and TCP writes are
buffered, with a slow client dropped past a buffer limit rather than waited for.
"""
from __future__ import annotations

import asyncio
import itertools
import logging
import socket
from dataclasses import dataclass
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger("sitl_plant.transport")

TCP_WRITE_LIMIT = 1 << 20  # bytes buffered for one TCP client before it is dropped


@dataclass(frozen=True)
class LinkSpec:
    """A parsed --mavlink URL; ``offset(i)`` gives vehicle i's ports."""

    scheme: str          # "udp" or "tcp"
    host: str
    port: int            # UDP: remote port; TCP: listening port
    local_port: int      # UDP only: bound port (0 = ephemeral)

    @classmethod
    def parse(cls, url: str) -> "LinkSpec":
        u = urlsplit(url)
        if u.scheme not in ("udp", "tcp") or not u.hostname or u.port is None:
            raise ValueError(f"MAVLink URL {url!r}: expected udp://HOST:PORT[?local=PORT] "
                             "or tcp://HOST:PORT")
        local = parse_qs(u.query).get("local", [None])[0]
        local_port = int(local) if local is not None else (u.port + 40 if u.scheme == "udp" else 0)
        return cls(u.scheme, u.hostname, u.port, local_port)

    def offset(self, i: int) -> "LinkSpec":
        return LinkSpec(self.scheme, self.host, self.port + i,
                        self.local_port + i if self.local_port else 0)


class _UdpProtocol(asyncio.DatagramProtocol):
    """Hands on each datagram, then the rest queued in the socket. asyncio reads one
    datagram per loop pass; a plant short of CPU (many vehicles, many companions on one
    machine) then falls behind its sockets, and a setpoint is flown a second after it
    was sent. An autopilot takes its messages as they come: drained, the newest is never
    behind the ones before it by more than one pass."""

    DRAIN = 256  # datagrams per wake-up at most: a flood cannot hold the loop

    def __init__(self, link: "UdpLink", sock: socket.socket) -> None:
        self.link = link
        self.sock = sock

    def datagram_received(self, data: bytes, addr) -> None:
        received = self.link._received
        received(data, addr)
        recvfrom = self.sock.recvfrom
        for _ in range(self.DRAIN):
            try:
                data, addr = recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # a pending socket error: left for the transport's own read
                return
            received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port-unreachable while nobody listens on the remote port: expected, quiet.
        self.link.send_errors += 1


class UdpLink:
    """One UDP socket of one vehicle. ``receiver(data, addr)`` gets every datagram."""

    def __init__(self, remote: tuple[str, int]) -> None:
        self.remote = remote
        self.receiver = None
        self.local: tuple[str, int] | None = None
        self.send_errors = 0
        self._transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def open(cls, host: str, local_port: int, remote: tuple[str, int]) -> "UdpLink":
        link = cls(remote)
        loop = asyncio.get_running_loop()
        family, _, _, _, address = socket.getaddrinfo(host, local_port, type=socket.SOCK_DGRAM)[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        sock.bind(address)
        link._transport, _ = await loop.create_datagram_endpoint(
            lambda: _UdpProtocol(link, sock), sock=sock)
        link.local = link._transport.get_extra_info("sockname")[:2]
        return link

    def _received(self, data: bytes, addr) -> None:
        if addr != self.remote:
            log.info("UDP %s:%d: now talking to %s:%d", *self.local, *addr[:2])
            self.remote = addr[:2]
        if self.receiver is not None:
            self.receiver(data, addr)

    def send(self, data: bytes) -> None:
        if self._transport is not None and not self._transport.is_closing():
            self._transport.sendto(data, self.remote)

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()


class TcpServerLink:
    """A listening TCP socket; every connected client gets everything sent."""

    def __init__(self) -> None:
        self.receiver = None
        self.on_disconnect = None
        self.local: tuple[str, int] | None = None
        self._server: asyncio.base_events.Server | None = None
        self._writers: dict[int, asyncio.StreamWriter] = {}
        self._ids = itertools.count(1)
        self._tasks: set[asyncio.Task] = set()

    @classmethod
    async def open(cls, host: str, port: int) -> "TcpServerLink":
        link = cls()
        link._server = await asyncio.start_server(link._client, host, port)
        link.local = link._server.sockets[0].getsockname()[:2]
        return link

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        cid = next(self._ids)
        peer = writer.get_extra_info("peername")
        log.info("TCP %s:%d: client %s connected", *self.local, peer)
        self._writers[cid] = writer
        try:
            while data := await reader.read(4096):
                if self.receiver is not None:
                    self.receiver(data, ("tcp", cid), False)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._writers.pop(cid, None)
            if self.on_disconnect is not None:
                self.on_disconnect(("tcp", cid))
            writer.close()
            log.info("TCP %s:%d: client %s disconnected", *self.local, peer)

    def send(self, data: bytes) -> None:
        for cid, w in list(self._writers.items()):
            if w.is_closing():
                continue
            if w.transport.get_write_buffer_size() > TCP_WRITE_LIMIT:
                log.warning("TCP client %d is not reading; dropping it", cid)
                w.close()
                continue
            w.write(data)

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for w in self._writers.values():
            w.close()


async def open_link(spec: LinkSpec):
    """Open the socket described by spec (already offset for its vehicle)."""
    if spec.scheme == "udp":
        return await UdpLink.open(spec.host, spec.local_port, (spec.host, spec.port))
    return await TcpServerLink.open(spec.host, spec.port)
