"""`flatfield reproduce`: every scenario row of the paper's simulation section passes
(lockstep, seeded), its figures are written, and the table agrees with the JSON.
Tracking figures are over FOLLOW + 3 s to the end of the field (companion.lab.windows)."""
from __future__ import annotations

import json

import pytest

from companion.cli import main

pytestmark = pytest.mark.timeout(300)


def test_reproduce_every_row_passes(tmp_path, capsys):
    # One process: the suite's xdist workers already use every core, and two more here
    # would starve the real-time flights running beside this test.
    rc = main(["reproduce", "--out", str(tmp_path), "--seed", "0", "--jobs", "1"])
    out = capsys.readouterr().out
    print(out)
    res = json.loads((tmp_path / "results.json").read_text())
    rows = {r["name"]: r for r in res["rows"]}
    failed = [n for n, r in rows.items() if not r["pass"]]
    assert rc == 0 and not failed, failed
    assert len(rows) == 10
    lc = rows["limit cycle (Fig. 4)"]
    assert lc["radial_rms_m"] <= 0.01 and lc["altitude_rms_m"] <= 0.01
    assert lc["radial_max_m"] <= 0.02 and lc["altitude_max_m"] <= 0.02
    acc = rows["ablation: limit cycle, acceleration feed-forward only"]
    pd = rows["ablation: limit cycle without feed-forward"]
    assert pd["ratio"] > 10
    # What the higher derivatives buy, and what the acceleration alone does.
    assert lc["radial_rms_m"] < acc["radial_rms_m"] < pd["radial_rms_m"]
    assert lc["radial_max_m"] < acc["radial_max_m"] < pd["radial_max_m"]
    assert all(r["paper"] and r["goal"] for n, r in rows.items() if "Fig" in n)
    sides = [r["side"] for n, r in rows.items() if n.startswith("obstacle at")]
    assert sides == ["left", "right"]
    table = (tmp_path / "results.md").read_text()
    assert table.count("PASS") == 10 and "FAIL" not in table
    assert "FOLLOW + 3 s" in table and "this project's own" in table
    for name in ("fig3_flow_derivatives.png", "fig4_limit_cycle.png", "fig6_log_spiral.png",
                 "fig8_obstacle.png", "speed_sweep.png"):
        assert (tmp_path / name).stat().st_size > 20_000
    # How long it took is a figure, not a check: the suite runs it at nice 10 beside the
    # flights, where it took 56 s on an idle 2-core machine and 107 s with a core busy.
    print(f"reproduce wall time {res['wall_s']:.0f} s")
