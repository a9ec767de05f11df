"""Ground-truth recorder: every vehicle's true state at a fixed rate, as CSV.

One row per vehicle per sample; header on the first line; flushed at least once a
second of wall time (and on close) so that a killed run still leaves a readable file.
Columns: t (s, plant clock), sysid, x y z (m, NED), vx vy vz (m/s, NED), qw qx qy qz
(body-to-NED), p q r (rad/s, body FRD), f1..f4 (N, PX4 motor order), landed (0/1),
armed (0/1), mode (autopilot's mode name).
"""
from __future__ import annotations

import threading

from .vehicle import Vehicle

COLUMNS = ("t", "sysid", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz",
           "p", "q", "r", "f1", "f2", "f3", "f4", "landed", "armed", "mode")


class TruthRecorder:
    """Write rows with :meth:`record`; the caller decides when (e.g. every 10 ms of plant time).

    Rows are written to the file by a thread of their own: a write may block behind the
    disk's writeback on a busy machine, and on the plant's loop that would stall the
    vehicle's physics and its mocap stream."""

    def __init__(self, path: str, flush_interval: float = 1.0) -> None:
        self.path = path
        self._f = open(path, "w", encoding="utf-8", newline="")
        self._f.write(",".join(COLUMNS) + "\n")
        self._f.flush()
        self._flush_interval = flush_interval
        self._rows: list[str] = []
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.rows = 0
        self._thread = threading.Thread(target=self._writer, name="truth", daemon=True)
        self._thread.start()

    def record(self, vehicles: list[Vehicle]) -> None:
        out = []
        for v in vehicles:
            s = v.physics
            c = v.core
            f1, f2, f3, f4 = s.thrust
            out.append(f"{s.t:.4f},{v.sysid},{s.px:.5f},{s.py:.5f},{s.pz:.5f},{s.vx:.5f},{s.vy:.5f},"
                       f"{s.vz:.5f},{s.qw:.6f},{s.qx:.6f},{s.qy:.6f},{s.qz:.6f},{s.wx:.5f},{s.wy:.5f},"
                       f"{s.wz:.5f},{f1:.4f},{f2:.4f},{f3:.4f},{f4:.4f},{int(s.landed)},"
                       f"{int(c.armed)},{c.status().mode_name}\n")
        with self._lock:
            self._rows += out
        self.rows += len(out)

    def _drain(self) -> None:
        with self._lock:
            rows, self._rows = self._rows, []
        if rows:
            self._f.write("".join(rows))
            self._f.flush()

    def _writer(self) -> None:
        while not self._closed.wait(self._flush_interval):
            self._drain()

    def close(self) -> None:
        if self._f.closed:
            return
        self._closed.set()
        self._thread.join()
        self._drain()
        self._f.close()
