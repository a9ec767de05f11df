"""`flatfield bench floor`: what the service's datagram traffic costs this machine with
no work done on it, the floor under `bench cpu`'s figure.

A sender process streams what the service receives in the 200 Hz flight of `bench cpu`:
mocap frames at 120 Hz (one datagram each, of a one-body NatNet 4.1 frame's size) and
MAVLink at 190 datagrams a second (the flight's telemetry, measured). The receiver
answers as the service does: a datagram out per mocap frame (the tick it starts) and per
timer deadline at the control rate (sent on absolute deadlines, about 320 a second in
all, where the flight sends 250 setpoints and 50 vision poses). It does nothing else: no
parse, no estimate, no log. Its CPU (its own thread's rusage, user and system) in % of
one core, once on the service's event loop (companion.service.event_loop: asyncio on
select, datagram protocols, a pacer's sleep) and once on a bare select() loop (no
asyncio), each under the normal scheduler. On a 2-core cloud host a wake-up costs more
than its code: what ran on the core (or its sibling thread) meanwhile has evicted the
caches, which the figures take in as the service's own wake-ups do.
"""
from __future__ import annotations

import asyncio
import resource
import select
import socket
import sys
import time

__all__ = ["measure", "format_table", "measure_floor"]

MOCAP_HZ = 120.0  # datagrams/s: the plant's mocap rate in `bench cpu`
MAVLINK_HZ = 190.0  # datagrams/s: the telemetry the service received in its 200 Hz flight
MOCAP_BYTES, MAVLINK_BYTES, OUT_BYTES = 180, 40, 60  # a one-body frame, a typical message, a setpoint
WARM_S = 2.0  # s of traffic before the window


def _send(ports: tuple[int, int], seconds: float) -> None:
    """The streams, on absolute deadlines, to 127.0.0.1 ``ports`` (mocap, MAVLink)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mocap, mavlink = b"m" * MOCAP_BYTES, b"a" * MAVLINK_BYTES
    t0 = time.monotonic()
    na = nb = 0
    while (now := time.monotonic() - t0) < seconds:
        while na / MOCAP_HZ <= now:
            s.sendto(mocap, ("127.0.0.1", ports[0]))
            na += 1
        while nb / MAVLINK_HZ <= now:
            s.sendto(mavlink, ("127.0.0.1", ports[1]))
            nb += 1
        time.sleep(0.0005)


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_THREAD)
    return ru.ru_utime + ru.ru_stime


class _Sockets:
    """The receiver's sockets on 127.0.0.1: mocap and MAVLink in, one out to a sink."""

    def __init__(self) -> None:
        self.mocap, self.mavlink, self.sink, self.out = (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4))
        for s in (self.mocap, self.mavlink, self.sink):
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        self.to = self.sink.getsockname()
        self.counts = {"mocap": 0, "mavlink": 0, "sent": 0}

    def ports(self) -> tuple[int, int]:
        return self.mocap.getsockname()[1], self.mavlink.getsockname()[1]

    def send(self) -> None:
        self.out.sendto(b"s" * OUT_BYTES, self.to)
        self.counts["sent"] += 1

    def close(self) -> None:
        for s in (self.mocap, self.mavlink, self.sink, self.out):
            s.close()


def _on_asyncio(socks: _Sockets, rate_hz: float, seconds: float) -> float:
    """CPU s of the window on the service's event loop."""
    from companion.service import run_service

    class Protocol(asyncio.DatagramProtocol):
        def __init__(self, kind: str, answer: bool) -> None:
            self.kind, self.answer = kind, answer

        def datagram_received(self, data, addr) -> None:
            socks.counts[self.kind] += 1
            if self.answer:
                socks.send()

    async def main() -> float:
        loop = asyncio.get_running_loop()
        ends = [await loop.create_datagram_endpoint(lambda k=k, a=a: Protocol(k, a), sock=s)
                for k, a, s in (("mocap", True, socks.mocap), ("mavlink", False, socks.mavlink))]
        loop.add_reader(socks.sink.fileno(), socks.sink.recv, 2048)
        period, t = 1.0 / rate_hz, time.monotonic()
        cpu0, end = None, t + WARM_S + seconds
        while t < end:
            if cpu0 is None and t >= end - seconds:
                cpu0 = _cpu()
            t += period
            await asyncio.sleep(max(t - time.monotonic(), 0.0))
            socks.send()
        used = _cpu() - cpu0
        loop.remove_reader(socks.sink.fileno())
        for transport, _ in ends:
            transport.abort()
        return used

    return run_service(main())


def _on_select(socks: _Sockets, rate_hz: float, seconds: float) -> float:
    """CPU s of the window on a bare select() loop."""
    period, t_next = 1.0 / rate_hz, time.monotonic()
    end = t_next + WARM_S + seconds
    cpu0 = None
    ins = [socks.mocap, socks.mavlink, socks.sink]
    while (now := time.monotonic()) < end:
        if cpu0 is None and now >= end - seconds:
            cpu0 = _cpu()
        ready, _, _ = select.select(ins, [], [], max(t_next - now, 0.0))
        for s in ready:
            while True:
                try:
                    s.recv(2048)
                except BlockingIOError:
                    break
                if s is socks.mocap:
                    socks.counts["mocap"] += 1
                    socks.send()
                elif s is socks.mavlink:
                    socks.counts["mavlink"] += 1
        if time.monotonic() >= t_next:
            t_next += period
            socks.send()
    return _cpu() - cpu0


def measure_floor(seconds: float = 20.0, rate_hz: float = 200.0) -> dict:
    """The floor on each loop: CPU % of one core over ``seconds`` after WARM_S of traffic,
    and the datagrams a second it received and sent."""
    from companion.lab.processes import Children

    out = {"seconds": seconds, "rate_hz": rate_hz, "mocap_hz": MOCAP_HZ,
           "mavlink_hz": MAVLINK_HZ, "loops": {}}
    with Children() as children:
        for name, run in (("asyncio", _on_asyncio), ("select", _on_select)):
            socks = _Sockets()
            children.spawn("sender", [sys.executable, "-m", "companion.lab.floor",
                                      *map(str, socks.ports()), str(WARM_S + seconds + 1.0)],
                           None)  # its output, if any, is this process's
            try:
                t0 = time.monotonic()
                used = run(socks, rate_hz, seconds)
                wall = time.monotonic() - t0
            finally:
                children.stop("sender")
                socks.close()
            out["loops"][name] = {"cpu_pct": 100.0 * used / seconds,
                                  **{f"{k}_per_s": v / wall for k, v in socks.counts.items()}}
    return out


def measure(quick: bool = False) -> dict:
    return {"quick": quick, **measure_floor(5.0 if quick else 20.0)}


def format_table(f: dict) -> str:
    lines = [f"the service's datagram traffic with no work on it ({f['seconds']:.0f} s; mocap "
             f"{f['mocap_hz']:.0f}/s and MAVLink {f['mavlink_hz']:.0f}/s in, one out per mocap "
             f"frame and per {f['rate_hz']:.0f} Hz deadline)"]
    for name, r in f["loops"].items():
        what = "the service's event loop (asyncio on select)" if name == "asyncio" else "a bare select() loop"
        lines.append(f"  {what}: CPU {r['cpu_pct']:.1f} % of one core; received "
                     f"{r['mocap_per_s']:.0f} + {r['mavlink_per_s']:.0f}/s, sent {r['sent_per_s']:.0f}/s")
    return "\n".join(lines)


if __name__ == "__main__":  # the sender, a process of its own: mocap port, MAVLink port, s
    _send((int(sys.argv[1]), int(sys.argv[2])), float(sys.argv[3]))
