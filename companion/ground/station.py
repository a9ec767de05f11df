"""Ground-station client: push fields, send commands, watch the fleet, over zenoh.

The request methods (:meth:`GroundStation.push_field`, :meth:`show_field`,
:meth:`command`, :meth:`alive`) block until the reply or the timeout (zenoh has no
asyncio API); from a coroutine, call them through ``loop.run_in_executor``.
:meth:`watch` is an async iterator fed from zenoh's callback thread through
``call_soon_threadsafe``.
"""
from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

from companion.adapters.bridge import (COMMANDS, ActiveField, CommandReply, FieldDecision,
                              FieldRequest, MessageError, VehicleState, key)
from companion.config import ZenohConfig
from companion.adapters.zenoh_session import PREFIX, open_session, session_config

__all__ = ["GroundStation", "Unreachable"]


class Unreachable(RuntimeError):
    """No (decodable) reply from the vehicle within the timeout."""


class GroundStation:
    """A zenoh session of a ground station (opened here, blocking; ``close()`` it)."""

    def __init__(self, cfg: ZenohConfig, *, password: str | None = None) -> None:
        self.cfg = cfg
        self._session = open_session(session_config(cfg, password=password))

    def close(self) -> None:
        self._session.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _ask(self, vehicle_id: str, what: str, payload: bytes | None, timeout: float) -> bytes:
        kwargs = {} if payload is None else {"payload": payload}
        errors = []
        for reply in self._session.get(key(vehicle_id, what), timeout=timeout, **kwargs):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            errors.append(reply.err.payload.to_string())
        detail = f" ({'; '.join(errors)})" if errors else ""
        raise Unreachable(f"{key(vehicle_id, what)}: no reply within {timeout:g} s{detail}")

    def push_field(self, vehicle_id: str, spec: dict, yaw: str | None = None,
                   region: tuple | None = None, timeout: float = 10.0) -> FieldDecision:
        """Send a field (fields spec dict, yaw ``fixed``/``velocity``, region ((min), (max))
        NED m) and return the vehicle's decision. Raises :class:`Unreachable`."""
        if region is not None:
            region = (tuple(float(c) for c in region[0]), tuple(float(c) for c in region[1]))
        payload = FieldRequest(spec, yaw, region).encode()
        raw = self._ask(vehicle_id, "field", payload, timeout)
        try:
            return FieldDecision.decode(raw)
        except MessageError as exc:
            raise Unreachable(f"{key(vehicle_id, 'field')}: undecodable reply: {exc}") from None

    def show_field(self, vehicle_id: str, timeout: float = 5.0) -> ActiveField:
        """The field the vehicle flies (spec, version). Raises :class:`Unreachable`."""
        raw = self._ask(vehicle_id, "field", None, timeout)
        try:
            return ActiveField.decode(raw)
        except MessageError as exc:
            raise Unreachable(f"{key(vehicle_id, 'field')}: undecodable reply: {exc}") from None

    def command(self, vehicle_id: str, name: str, timeout: float = 5.0) -> CommandReply:
        """Send ``arm|takeoff|follow|hold|land``; the vehicle's reply. Raises
        :class:`Unreachable` (and ValueError for an unknown name, before sending)."""
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r} (one of {', '.join(COMMANDS)})")
        raw = self._ask(vehicle_id, "command", name.encode(), timeout)
        try:
            return CommandReply.decode(raw)
        except MessageError as exc:
            raise Unreachable(f"{key(vehicle_id, 'command')}: undecodable reply: {exc}") from None

    def alive(self, timeout: float = 2.0) -> list[str]:
        """Ids of the vehicles whose liveliness token is present now."""
        ids = set()
        for reply in self._session.liveliness().get(f"{PREFIX}/*/alive", timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) == 3:
                    ids.add(parts[1])
        return sorted(ids)

    def subscribe_alive(self, callback) -> object:
        """``callback(vehicle_id, alive: bool)`` on every token appearing or vanishing
        (zenoh thread: hand over, do not block). Returns the subscriber (keep it)."""
        import zenoh

        def on_sample(sample):
            parts = str(sample.key_expr).split("/")
            if len(parts) == 3:
                callback(parts[1], sample.kind == zenoh.SampleKind.PUT)
        return self._session.liveliness().declare_subscriber(f"{PREFIX}/*/alive", on_sample,
                                                             history=True)

    async def watch(self, queue_size: int = 1000) -> AsyncIterator[VehicleState]:
        """Every :class:`VehicleState` from ``flatfield/*/state`` as it arrives (whose id
        matches its key; undecodable ones are skipped). Samples beyond ``queue_size``
        waiting are dropped, oldest kept, rather than grow without bound."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[VehicleState] = asyncio.Queue(queue_size)

        def put(st: VehicleState) -> None:
            if not queue.full():
                queue.put_nowait(st)

        def on_sample(sample) -> None:  # zenoh thread
            try:
                st = VehicleState.decode(sample.payload.to_bytes())
            except MessageError:
                return
            if str(sample.key_expr) == key(st.vehicle_id, "state"):
                try:
                    loop.call_soon_threadsafe(put, st)
                except RuntimeError:  # the loop has closed: nobody is watching
                    pass

        sub = self._session.declare_subscriber(f"{PREFIX}/*/state", on_sample)
        try:
            while True:
                yield await queue.get()
        finally:
            sub.undeclare()
