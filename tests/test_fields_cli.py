"""The `flatfield field ...` and `flatfield bench fields` commands, run as a user would."""
import json
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np


def flatfield(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True,
                          text=True, timeout=240, cwd=cwd)


def test_plot_paper_limit_cycle(tmp_path):
    out = tmp_path / "fig3.png"
    r = flatfield("field", "plot", "unit_limit_cycle", "-o", str(out), "-n", "15")
    assert r.returncode == 0, r.stderr
    img = mpimg.imread(out)
    h, w = img.shape[:2]
    assert w > 3 * h  # four panels side by side
    assert np.std(img[..., :3]) > 0.05  # not blank


def test_check_exit_codes_and_messages(tmp_path):
    ok = flatfield("field", "check", "limit_cycle", "--json")
    assert ok.returncode == 0, ok.stderr
    cert = json.loads(ok.stdout)
    assert cert["feasible"] is True and cert["max_speed_scale"] > 1.0
    fast = tmp_path / "fast.json"
    fast.write_text(json.dumps({"type": "limit_cycle", "center": [0.9, 1.5], "speed": 6.0}))
    r = flatfield("field", "check", str(fast))
    assert r.returncode == 3 and "INFEASIBLE" in r.stdout and "exceeds" in r.stdout
    bad = tmp_path / "bad.json"
    bad.write_text('{"type": "sum", "terms": [{"type": "repeller", "at": [0,0,0], "sigma": -1}]}')
    r = flatfield("field", "check", str(bad))
    assert r.returncode == 1
    assert "sum.terms[0].repeller.sigma: must be > 0, got -1" in r.stderr
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    r = flatfield("field", "check", str(broken))
    assert r.returncode == 1 and "not readable as JSON" in r.stderr


def test_bench_fields_json_smoke():
    r = flatfield("bench", "fields", "--quick", "--json")
    assert r.returncode == 0, r.stderr
    fig = json.loads(r.stdout)
    assert set(fig["fields"]) == {"limit_cycle", "log_spiral", "obstacle"}
    for f in fig["fields"].values():
        assert f["max_abs_diff_vs_baseline"] < 1e-9  # ours and the sympy baseline agree
        assert all(v > 0 for v in f["one_point_us"].values())
        assert all(v > 0 for v in f["many_points_per_s"].values())
    assert fig["ten_term_ready_s"] > 0
