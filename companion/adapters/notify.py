"""systemd service notification (sd_notify), spoken directly over the notify socket.

Under ``Type=notify`` the service manager passes ``$NOTIFY_SOCKET``: an AF_UNIX datagram
socket, given as a file-system path or, with a leading ``@``, a name in the abstract
namespace. The service reports ``READY=1`` once it can fly, ``STATUS=...`` lines that
``systemctl status`` shows, ``WATCHDOG=1`` keep-alives and ``STOPPING=1``. With
``WatchdogSec=`` set, the manager exports ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``) and
kills the service if no keep-alive arrives within that interval; sd_watchdog_enabled(3)
advises pinging every half interval.

Notification is best effort: outside systemd (no ``$NOTIFY_SOCKET``) every call is a
no-op returning False, and a socket that has gone or is full never raises - the call
returns False and :attr:`Notifier.errors` counts it - so the control loop can call
:meth:`Notifier.watchdog` on every tick without guarding it. The socket is non-blocking:
a send never stalls the asyncio loop.
"""
from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Mapping

__all__ = ["Notifier"]


def _address(value: str) -> str | bytes | None:
    """``$NOTIFY_SOCKET`` as a sendto() address; None if it is not an AF_UNIX name."""
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        # Abstract namespace: the leading '@' stands for a NUL byte.
        return b"\0" + value[1:].encode()
    return None  # empty, relative, or a transport (vsock:) systemd 252 does not use


def _interval(env: Mapping[str, str]) -> float | None:
    """Watchdog interval, s, from $WATCHDOG_USEC, if it is meant for this process."""
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid is not None:
        # As sd_watchdog_enabled(3): a watchdog armed for another process (our parent,
        # say) is not ours to feed.
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1e6


class Notifier:
    """Sends service-manager notifications; a no-op when not run under systemd.

    ``address`` is a sendto() address (a path str, or bytes starting with NUL for the
    abstract namespace) or None; ``watchdog_interval`` is the manager's watchdog timeout
    in seconds or None; ``clock`` is a monotonic clock in seconds.
    """

    def __init__(self, address: str | bytes | None = None, watchdog_interval: float | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self._address = address
        self._interval = watchdog_interval
        self._clock = clock
        self._last_ping: float | None = None
        self._sock: socket.socket | None = None
        self.sent = 0    # datagrams delivered to the socket
        self.errors = 0  # sends that failed (socket gone, refused, full)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> Notifier:
        """From ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID`` (default: os.environ)."""
        env = os.environ if env is None else env
        address = _address(env.get("NOTIFY_SOCKET", ""))
        return cls(address, _interval(env) if address is not None else None, clock)

    @property
    def enabled(self) -> bool:
        """True when there is a notify socket to talk to."""
        return self._address is not None

    @property
    def watchdog_interval(self) -> float | None:
        """The manager's watchdog timeout, s (None: no watchdog)."""
        return self._interval

    def ready(self, status: str | None = None) -> bool:
        """Start-up complete (``READY=1``), optionally with a status line in the same datagram."""
        return self._send("READY=1" if status is None else f"READY=1\nSTATUS={_line(status)}")

    def status(self, text: str) -> bool:
        """One line for ``systemctl status`` (newlines become spaces: no field injection)."""
        return self._send(f"STATUS={_line(text)}")

    def stopping(self, status: str | None = None) -> bool:
        """Orderly shutdown has begun (``STOPPING=1``)."""
        return self._send("STOPPING=1" if status is None else f"STOPPING=1\nSTATUS={_line(status)}")

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for ``seconds`` more before the current start/stop timeout fires (e.g. to land)."""
        if not seconds > 0:
            return False
        return self._send(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    def watchdog(self) -> bool:
        """Keep-alive, safe to call every control tick: sends ``WATCHDOG=1`` at most once per
        half watchdog interval; True only for a tick whose keep-alive was delivered."""
        if self._interval is None:
            return False
        now = self._clock()
        if self._last_ping is not None and now - self._last_ping < self._interval / 2:
            return False
        # Count the attempt even if it fails, so a vanished socket costs one failed
        # syscall per half interval rather than one per tick.
        self._last_ping = now
        return self._send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _send(self, message: str) -> bool:
        if self._address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            # sendto each time rather than connect once: a manager that re-creates its
            # socket (daemon-reexec) is found again by name.
            self._sock.sendto(message.encode(), self._address)
        except OSError:  # ENOENT, ECONNREFUSED, EAGAIN (queue full), EPERM, ...
            self.errors += 1
            return False
        self.sent += 1
        return True

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _line(text: str) -> str:
    return " ".join(str(text).replace("\0", " ").splitlines())
