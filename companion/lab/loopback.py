"""A fleet on loopback: one plant process with N vehicles, N companion processes and a
zenoh router process, every part as it runs in the field, on 127.0.0.1; and a single
vehicle without zenoh (:func:`solo`: one plant process, one companion process).

Used by the fleet and fault tests, `flatfield bench fleet` and `bench soak-realtime`.
In a fleet, vehicle i (from 0) is the plant's sysid 1 + i, starting at (0, i, 0) m NED
(the plant's 1 m spacing), MAVLink on base port + i, mocap rigid body 1 + i; its
companion is ``uav{i+1}``, a zenoh client of the router.
"""
from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from companion.config import config_from_dict, describe
from companion.lab.demo import SERVICE_GRACE, free_port, plant_command
from companion.lab.processes import Children

__all__ = ["Fleet", "fleet", "consecutive_ports", "Solo", "solo"]


def _merged(base: dict, over: dict | None) -> dict:
    """Config sections ({section: {key: value}}) with ``over``'s keys laid over ``base``'s."""
    out = dict(base)
    for section, values in (over or {}).items():
        out[section] = {**out.get(section, {}), **values}
    return out


def consecutive_ports(n: int) -> int:
    """A base port with n consecutive free UDP ports on 127.0.0.1 (the plant uses base + i)."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {n} consecutive free UDP ports")


@dataclass
class Fleet:
    folder: Path
    router: str  # zenoh endpoint of the router
    children: Children  # a test may restart one: children.spawn(name, ...)

    @property
    def procs(self) -> Mapping[str, subprocess.Popen]:
        return self.children.procs

    @property
    def truth(self) -> Path:
        return self.folder / "truth.csv"

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text()

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is not None]


@contextlib.contextmanager
def fleet(folder: Path, specs: list[dict], *, rate_hz: float = 100.0, zenoh: dict | None = None,
          region=((-1.5, -1.5, -1.0), (2.5, 3.5, -0.2)), physics_hz: float = 500.0,
          plant_args: tuple = (), config: dict | None = None):
    """Start the router, the plant (len(specs) vehicles; ``plant_args`` added to its
    command line) and one companion per spec (its first field; ``config``, sections as
    in the TOML, merged over each one's); yields a :class:`Fleet`; stops the companions
    with SIGTERM (they land), then the plant and the router. One plant process steps every vehicle: at
    1000 Hz three of them take most of a core and, on a busy 2-core machine, fall behind
    real time (measured: 160 ms without a mocap frame, a coasting failsafe); 500 Hz is
    still twice the emulated autopilots' 250 Hz inner loop."""
    n = len(specs)
    mav, local = consecutive_ports(n), consecutive_ports(n)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b, \
            socket.socket(socket.AF_INET, socket.SOCK_STREAM) as c:
        for s in (a, b, c):
            s.bind(("127.0.0.1", 0))
        natnet, data, router_port = a.getsockname()[1], b.getsockname()[1], c.getsockname()[1]
    children = Children()
    f = Fleet(folder, f"tcp/127.0.0.1:{router_port}", children)

    def spawn(name: str, argv: list[str], grace: float = 10.0) -> None:
        children.spawn(name, argv, folder / f"{name}.log", grace=grace)

    with children:
        spawn("router", [sys.executable, "-m", "companion", "router", "--listen", f.router])
        spawn("plant", plant_command("--vehicles", str(n), "--physics-rate", str(physics_hz),
                                     "--mavlink", f"udp://127.0.0.1:{mav}?local={local}",
                                     "--natnet", f"127.0.0.1:{natnet}:{data}",
                                     "--truth", str(f.truth), *plant_args))
        time.sleep(1.0)  # the router listening before the vehicles connect
        for i, spec in enumerate(specs):
            vid = f"uav{i + 1}"
            (folder / f"{vid}.json").write_text(json.dumps(spec))
            sections = {
                "vehicle": {"id": vid},
                "control": {"rate_hz": rate_hz},
                # Three services, a plant stepping three vehicles and a router on a 2-core
                # machine: mocap gaps of 150-200 ms are that machine's (measured), and a
                # coasting hold at 0.15 s would end the fleet's flight for a reason that is
                # not what a fleet test looks at. The solo fault tests keep the default.
                "estimator": {"coast_after": 0.3},
                "link": {"url": f"udpin:127.0.0.1:{mav + i}", "system_id": 1 + i},
                "mocap": {"command_port": natnet, "data_port": data, "rigid_body": 1 + i},
                "zenoh": {"mode": "client", "connect": f.router, **(zenoh or {})},
                "field": {"spec": str(folder / f"{vid}.json"), "region_min": list(region[0]),
                          "region_max": list(region[1])},
                "log": {"dir": str(folder / "flights")}}
            cfg = config_from_dict(_merged(sections, config))
            (folder / f"{vid}.toml").write_text(describe(cfg))
            spawn(vid, [sys.executable, "-m", "companion", "companion", "--config",
                        str(folder / f"{vid}.toml")], SERVICE_GRACE)
        try:
            yield f
        finally:
            # The services land together; then the plant and the router stop (on the
            # way out of `children`, the last started first), as on a signal.
            children.stop(*[name for name in f.procs if name.startswith("uav")])


@dataclass
class Solo:
    folder: Path
    ports: dict  # mavlink (the service's), local (the plant's), natnet, data
    plant: subprocess.Popen
    companion: subprocess.Popen
    children: Children  # a test may start another: children.spawn(name, ...)

    @property
    def truth(self) -> Path:
        return self.folder / "truth.csv"

    @property
    def flights(self) -> Path:
        return self.folder / "flights"


@contextlib.contextmanager
def solo(folder: Path, config: dict | None = None, plant_args: tuple = (), *,
         mavlink_port: int | None = None):
    """One plant process (PX4 profile, truth to ``folder/truth.csv``) and one companion
    process on its own free ports, zenoh off unless ``config`` says otherwise;
    ``config`` (sections as in the TOML) is merged over the ports; ``mavlink_port``
    points the plant elsewhere (a relay in front of the service). Yields a
    :class:`Solo`; stops the companion (SIGTERM: it lands), then the plant."""
    p = {k: free_port() for k in ("mavlink", "local", "natnet", "data")}
    base = {"link": {"url": f"udpin:127.0.0.1:{p['mavlink']}"},
            "mocap": {"command_port": p["natnet"], "data_port": p["data"]},
            "zenoh": {"enabled": False}, "log": {"dir": str(folder / "flights")}}
    (folder / "uav1.toml").write_text(describe(config_from_dict(_merged(base, config))))
    with Children() as children:  # on the way out the companion lands, then the plant stops
        plant = children.spawn("plant", plant_command(
            "--mavlink", f"udp://127.0.0.1:{mavlink_port or p['mavlink']}?local={p['local']}",
            "--natnet", f"127.0.0.1:{p['natnet']}:{p['data']}",
            "--truth", str(folder / "truth.csv"), *plant_args), folder / "plant.log")
        comp = children.spawn("companion", [sys.executable, "-m", "companion", "companion",
                                            "--config", str(folder / "uav1.toml")],
                              folder / "companion.log", grace=SERVICE_GRACE)
        yield Solo(folder, p, plant, comp, children)
