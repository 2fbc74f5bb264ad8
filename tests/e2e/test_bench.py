"""`tern bench` runs end to end with its NumPy peer and reports every figure it promises
(the numbers themselves are measured, never asserted: machines are shared and noisy)."""

import json
import subprocess
import sys

from conftest import BIN, ROOT  # noqa: E402


def test_bench_reports_every_figure_with_the_numpy_peer():
    out = subprocess.run(
        [str(BIN / "tern"), "bench", "--peer", "--python", sys.executable, "--seconds", "0.05",
         "--no-sitl", "--json"],
        check=True, capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    r = json.loads(out.stdout)
    assert [f["particles"] for f in r["pf"]] == [100, 1000, 10000, 100000]
    for f in r["pf"]:
        assert f["single_thread_updates_per_s"] > 0 and f["all_threads_updates_per_s"] > 0
        assert f["numpy_updates_per_s"] > 0
    assert r["numpy"] and r["rk4_fast_updates_per_s"] > 0 and r["sim_realtime_factor"] > 0


def test_the_numpy_peer_propagates_the_same_model():
    # At rest, no torque: nothing moves. A pure roll torque from rest: the roll rate
    # follows the closed form of J ω' = τ − k_r ω, ω(h) = τ/k_r (1 − exp(−k_r h / J)),
    # which RK4 matches to 1e-12 over one 4 ms step.
    code = (
        "import math, numpy as np, sys; sys.path.insert(0, 'bench'); import pf_numpy as p;"
        "x = np.zeros((6, 4)); x[0] = [0.1, -0.2, 0.3, 1.0];"
        "still = float(abs(p.rk4(x, np.zeros(3), 0.004) - x).max());"
        "tau = p.torques([1.2, 1.2, 1.2, 1.3]); z = np.zeros((6, 1));"
        "w = float(p.rk4(z, tau, 0.004)[3, 0]);"
        "exact = tau[0] / p.KR * (1 - math.exp(-p.KR * 0.004 / p.IX));"
        "print(still, abs(w - exact))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=ROOT)
    still, err = map(float, out.stdout.split())
    assert still == 0.0
    assert err < 1e-12
