"""Short versions of the soaks (`flatfield bench soak` and `bench soak-realtime` run the
long ones by hand): regressions in memory, control rate or log growth show in seconds.
Tracking per chunk is taken from FOLLOW + 3 s on (companion.lab.windows): RMS and the
largest error, both bounded; a missing figure (nan) fails the bound."""
from __future__ import annotations

import pytest

from companion.lab.bench import measure_soak, measure_soak_realtime
from realtime import RATE_FLOOR


@pytest.mark.lockstep
def test_lockstep_soak_short():
    f = measure_soak(1.0)  # two 30 s chunks of the limit cycle
    assert not f["failsafes"], f["failsafes"]
    assert f["rss_mb_last"] - f["rss_mb_first"] < 5.0
    assert f["radial_rms_mm_max"] < 5.0
    assert f["radial_max_mm_max"] < 20.0  # on the cycle (2 cm) through every chunk


@pytest.mark.timeout(120)
def test_realtime_soak_short():
    """The service and plant processes over UDP, 2 chunks of 6 s: the control rate holds
    in every chunk, the logs grow by the same bytes per tick, nothing fails over."""
    f = measure_soak_realtime(0.2, chunk_s=6.0, settle=12.0)
    print(f)
    assert not f["failsafes"], f["failsafes"]
    assert f["tick_hz_min"] >= RATE_FLOOR * f["rate_hz"]  # in every 6 s chunk
    assert abs(f["log_bytes_per_tick_last"] / f["log_bytes_per_tick_first"] - 1.0) < 0.2
    assert f["rss_mb_last"] - f["rss_mb_first"] < 10.0
    assert f["radial_rms_mm_max"] < 20.0
    assert f["radial_max_mm_max"] < 50.0
