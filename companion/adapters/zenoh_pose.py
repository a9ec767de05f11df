"""Mocap poses over zenoh: a subscriber on ``flatfield/<id>/pose`` (mocap.source = zenoh).

For set-ups where the mocap PC cannot stream NatNet to the vehicle, a ground-side bridge
publishes :class:`companion.adapters.bridge.PoseMessage` values. Each becomes a
:class:`companion.flight.values.MocapPose` stamped, like NatNet poses, with its arrival time
minus ``mocap.latency`` on the companion's clock. zenoh delivers on its own thread: the
sample is decoded there and handed to the event loop; malformed samples are counted.
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from companion.adapters.bridge import MessageError, PoseMessage, key
from companion.config import MocapConfig, ZenohConfig
from companion.flight.values import MocapPose
from companion.adapters.zenoh_session import open_session, session_config

__all__ = ["ZenohPoseReceiver"]


class ZenohPoseReceiver:
    def __init__(self, zcfg: ZenohConfig, mocap: MocapConfig, vehicle_id: str,
                 on_pose: Callable[[MocapPose], None], *, clock=time.monotonic) -> None:
        self.zcfg, self.latency, self.id = zcfg, mocap.latency, vehicle_id
        self.on_pose, self.clock = on_pose, clock
        self.received = 0
        self.malformed = 0
        self._session = self._sub = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._session = await asyncio.to_thread(open_session, session_config(self.zcfg))
        self._sub = self._session.declare_subscriber(key(self.id, "pose"), self._sample)

    def _sample(self, sample) -> None:  # zenoh thread
        t = self.clock()
        try:
            msg = PoseMessage.decode(sample.payload.to_bytes())
        except MessageError:
            self.malformed += 1
            return
        self.received += 1
        pose = MocapPose(t - self.latency, msg.position, msg.q, msg.seq, msg.tracking_valid,
                         0.0, t)
        self._loop.call_soon_threadsafe(self.on_pose, pose)

    async def close(self) -> None:
        if self._session is not None:
            await asyncio.to_thread(self._session.close)
            self._session = None
