"""Lockstep against a plant the service does not know: mocap poses stamped as the
service's receiver stamps them (never their exact exposure time), and a short version
of `flatfield bench robustness` (random vehicles per autopilot profile)."""
from __future__ import annotations

import math

import numpy as np
import pytest

import fields
from companion.config import Config
from companion.lab import robustness
from companion.lab.lockstep import LockstepSim, MocapModel
from fields.paper import limit_cycle

LC = fields.from_spec(limit_cycle(1.4))


def test_lockstep_pose_stamps_are_not_the_exposure_time():
    """10 ms of true latency with 1 ms of jitter against the service's assumed 5 ms: the
    stamps run about 2.5 ms late of the exposure (least delay of the last 2 s minus the
    assumed latency), and the arrival's jitter shows beside them."""
    cfg = Config()
    assert cfg.mocap.latency == 0.005  # the service keeps its nominal assumption
    sim = LockstepSim(cfg, LC, start=(0.5, 0.0, 0.0), mocap=MocapModel(latency=0.010, jitter=0.001))
    seen = []
    on_pose = sim.core.on_pose

    def record(pose):
        seen.append(pose)
        return on_pose(pose)

    sim.core.on_pose = record
    sim.run(3.0)
    err = np.array(sim.stamp_errors)
    late = np.array([p.t_arrival - p.t for p in seen])
    print(f"stamp - exposure: median {np.median(err) * 1e3:.2f} ms, range "
          f"{err.min() * 1e3:.2f}..{err.max() * 1e3:.2f} ms; arrival - stamp std "
          f"{late.std() * 1e3:.2f} ms")
    assert len(err) > 300 and 0 <= len(err) - len(seen) <= 2  # the last still on their way
    assert np.all(np.abs(err) > 1e-9)  # never the exposure time itself
    assert 0.001 < np.median(err) < 0.0045
    assert late.min() >= cfg.mocap.latency - 1e-9 and late.std() > 0.0005
    # The default model is also off the service's assumption.
    assert MocapModel().latency != cfg.mocap.latency and MocapModel().jitter > 0


def test_short_robustness_bench_every_vehicle_follows_without_failsafe():
    """Three random vehicles per profile, still air, short flights: every flight reaches
    FOLLOW, has finite figures over its window, hits no failsafe and does not diverge."""
    f = robustness.measure(vehicles=3, duration=14.0, airs=("still air",), jobs=1)
    print(robustness.format_table(f))
    assert f["vehicles"] == 3 and len(f["flights"]) == 9
    for r in f["flights"]:
        where = (r["profile"], r["vehicle"])
        assert r["reached_follow"], where
        assert not r["failsafes"], (where, r["failsafes"])
        assert not r["diverged"], where
        for k in ("radial_rms_m", "radial_max_m", "altitude_rms_m", "altitude_max_m"):
            assert math.isfinite(r[k]) and r[k] < robustness.DIVERGED_M, (where, k, r[k])
    assert [s["profile"] for s in f["summary"]] == list(robustness.PROFILES)
    for s in f["summary"]:
        assert s["flights"] == 3 and s["failsafe"] == 0 and s["without_figures"] == 0
        st = s["radial_rms_m"]
        assert st["median"] <= st["p95"] <= st["max"]
    assert len(f["drawn_vehicles"]) == 3
    table = robustness.format_table(f)
    assert "px4 rates" in table and "<= 10" in table


def test_bench_cli_takes_vehicles_and_seed_only_where_they_apply(capsys, monkeypatch):
    from companion.cli import main

    assert main(["bench", "fields", "--vehicles", "3"]) == 2
    assert "does not apply" in capsys.readouterr().out
    with pytest.raises(ValueError, match="unknown air"):
        robustness.measure(vehicles=1, airs=("outdoors",), jobs=1)
    called = {}

    def fake(quick=False, **options):
        called.update(options, quick=quick)
        return {"vehicles": options["vehicles"]}

    monkeypatch.setattr(robustness, "measure", fake)
    assert main(["bench", "robustness", "--vehicles", "4", "--seed", "9", "--json"]) == 0
    assert called == {"vehicles": 4, "seed": 9, "quick": False}
    assert '"vehicles": 4' in capsys.readouterr().out
