"""Mocap poses over zenoh (mocap.source = zenoh): real sessions on 127.0.0.1, a
publisher standing in for a ground-side mocap bridge."""
from __future__ import annotations

import asyncio
import socket

import pytest

from companion.adapters.bridge import PoseMessage
from companion.config import MocapConfig, ZenohConfig
from companion.adapters.zenoh_pose import ZenohPoseReceiver
from companion.adapters.zenoh_session import open_session, session_config

pytestmark = pytest.mark.timeout(60)


def _endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def test_poses_arrive_stamped_and_bad_samples_are_counted():
    ep = _endpoint()
    got = []
    clock_now = [100.0]

    async def main():
        rx = ZenohPoseReceiver(ZenohConfig(listen=ep), MocapConfig(latency=0.004), "uav1",
                               got.append, clock=lambda: clock_now[0])
        await rx.start()
        pub_session = await asyncio.to_thread(open_session, session_config(ZenohConfig(connect=ep)))
        try:
            pub = pub_session.declare_publisher("flatfield/uav1/pose")
            other = pub_session.declare_publisher("flatfield/uav2/pose")
            await asyncio.sleep(0.5)  # routing established
            for i in range(20):
                pub.put(PoseMessage((1.0, 2.0, -0.5 - i * 0.01), (1.0, 0.0, 0.0, 0.0), i + 1).encode())
                other.put(PoseMessage((9.0, 9.0, -9.0), (1.0, 0.0, 0.0, 0.0), i + 1).encode())
            for bad in (b"{", b'{"position": [1, 2], "q": [1, 0, 0, 0], "seq": 1}',
                        b'{"position": [1, 2, NaN], "q": [1, 0, 0, 0], "seq": 2}',
                        b'{"position": [1, 2, 3], "q": [1, 0, 0, 0], "seq": "x"}', b"\xff\xfe"):
                pub.put(bad)
            for _ in range(100):
                if rx.received + rx.malformed >= 25:
                    break
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.1)
            return rx.received, rx.malformed
        finally:
            await asyncio.to_thread(pub_session.close)
            await rx.close()

    received, malformed = asyncio.run(main())
    assert (received, malformed) == (20, 5)
    assert [p.seq for p in got] == list(range(1, 21))  # only uav1's, in order
    p = got[-1]
    assert p.position == (1.0, 2.0, pytest.approx(-0.69)) and p.q == (1.0, 0.0, 0.0, 0.0)
    assert p.t == pytest.approx(100.0 - 0.004) and p.t_arrival == 100.0
