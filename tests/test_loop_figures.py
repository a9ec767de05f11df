"""The control loop's own figures: missed control periods (bench fleet) counted from the
gaps between ticks, the tick-start jitter as lateness against what was due, and each
report's tick work taken from its own ticks only."""
import numpy as np

from companion.lab.bench import _missed_periods
from companion.adapters.pacing import LoopStats


def test_missed_periods_counts_gaps_not_ticks():
    rate = 100.0
    grid = np.arange(0.0, 10.0, 0.01)
    assert _missed_periods(grid, rate) < 1e-9
    # Extra ticks (poses starting their own) do not hide a gap: 1000 ticks, a 0.1 s gap.
    extra = np.sort(np.concatenate([grid, grid[::2] + 0.004]))
    gapped = extra[(extra < 4.0) | (extra >= 4.1)]
    assert len(gapped) > len(grid) * (1 - 0.01)  # by counting ticks nothing was missed
    assert abs(_missed_periods(gapped, rate) - 10 / 999) < 1e-4  # the ticks due at 4.00-4.09 s
    # Jitter alone (ticks 0-40 % of a period late) misses nothing.
    rng = np.random.default_rng(1)
    jittered = grid + rng.uniform(0.0, 0.004, grid.size)
    assert _missed_periods(jittered, rate) == 0.0


def test_jitter_is_lateness_against_what_was_due():
    stats = LoopStats()
    assert stats.report(0.0) is None
    stats.lateness.extend([0.0001] * 98 + [0.002, 0.003])
    # Tick work: the older 50 entries are before this report's window (its 100 ticks).
    stats.compute.extend([1.0] * 50 + [0.0004] * 99 + [0.005])
    stats.ticks = 100
    r = stats.report(1.0)
    assert abs(r["jitter_p50_ms"] - 0.1) < 1e-9
    assert 1.9 < r["jitter_p99_ms"] <= 3.0
    assert abs(r["compute_p50_ms"] - 0.4) < 1e-9 and 0.4 < r["compute_p99_ms"] <= 5.0
    assert r["rate_hz"] == 100.0


def test_the_floor_bench_answers_the_traffic_it_is_sent():
    """`bench floor`: both loops receive the streams and answer each mocap frame and each
    deadline. Margins: a busy machine's loops run late, never ahead (half the rates)."""
    from companion.lab.floor import MAVLINK_HZ, MOCAP_HZ, measure_floor

    f = measure_floor(seconds=1.0, rate_hz=100.0)
    assert set(f["loops"]) == {"asyncio", "select"}
    for r in f["loops"].values():
        assert 0.5 * MOCAP_HZ < r["mocap_per_s"] < 1.2 * MOCAP_HZ, r
        assert 0.5 * MAVLINK_HZ < r["mavlink_per_s"] < 1.2 * MAVLINK_HZ, r
        # one per frame and one per deadline: more than either stream alone
        assert r["sent_per_s"] > r["mocap_per_s"] + 0.5 * 100.0, r
        assert 0.0 < r["cpu_pct"] < 100.0, r
