#!/usr/bin/env python3
"""The comparison peer of Tern's particle filter: the same PF propagation step in NumPy.

Same model (eq. 8.20-8.25 with Table 8.1's parameters), same integrator (classical RK4,
one 4 ms step per control period, sin/cos evaluated at every stage as the equations are
written), same particle count, particles stored as a (6, N) array and propagated with
whole-array operations, which is how one writes a fast PF in NumPy. `tern bench --peer`
runs it in the same session as Tern's own kernels so the ratio is measured side by side.

Prints one JSON object: {"peer": "numpy", "numpy": VERSION, "results": [{"particles": N,
"updates_per_s": X, "seconds": S, "steps": K}, ...]}.
"""

import argparse
import json
import time

import numpy as np

IX, IY, IZ = 5.90e-3, 5.90e-3, 1.16e-3
KR = 1.0e-2
ARM, DRAG = 0.255, 2.40e-3


def torques(f):
    f1, f2, f3, f4 = f
    return np.array([ARM * (f4 - f2), ARM * (f3 - f1), DRAG * (f1 - f2 + f3 - f4)])


def derivative(x, tau):
    phi, theta, p, q, r = x[0], x[1], x[3], x[4], x[5]
    sphi, cphi = np.sin(phi), np.cos(phi)
    stheta, ctheta = np.sin(theta), np.cos(theta)
    inv_c = 1.0 / ctheta
    qs_rc = q * sphi + r * cphi
    return np.stack([
        p + qs_rc * stheta * inv_c,
        q * cphi - r * sphi,
        qs_rc * inv_c,
        ((IY - IZ) * q * r + tau[0] - KR * p) / IX,
        ((IZ - IX) * r * p + tau[1] - KR * q) / IY,
        ((IX - IY) * p * q + tau[2] - KR * r) / IZ,
    ])


def rk4(x, tau, h):
    k1 = derivative(x, tau)
    k2 = derivative(x + 0.5 * h * k1, tau)
    k3 = derivative(x + 0.5 * h * k2, tau)
    k4 = derivative(x + h * k3, tau)
    return x + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)


def measure(n, min_seconds):
    rng = np.random.default_rng(1)
    x = np.zeros((6, n))
    x[0] = 0.1 + 0.17 * rng.standard_normal(n)
    x[1] = -0.2 + 0.17 * rng.standard_normal(n)
    x[2] = 0.3 + 0.17 * rng.standard_normal(n)
    x[3:] = 0.01 * rng.standard_normal((3, n))
    tau = torques([1.3, 1.2, 1.25, 1.2])
    steps, t0 = 0, time.perf_counter()
    while True:
        x = rk4(x, tau, 0.004)
        steps += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= min_seconds and steps >= 3:
            break
    assert np.isfinite(x).all()
    return {"particles": n, "updates_per_s": n * steps / elapsed, "seconds": elapsed, "steps": steps}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, nargs="+", default=[100, 1000, 10000, 100000])
    ap.add_argument("--min-seconds", type=float, default=1.0)
    a = ap.parse_args()
    results = [measure(n, a.min_seconds) for n in a.particles]
    print(json.dumps({"peer": "numpy", "numpy": np.__version__, "results": results}))


if __name__ == "__main__":
    main()
