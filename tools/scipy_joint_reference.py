#!/usr/bin/env python3
"""The joint fit's scipy reference (issue 23 item 3): the same problem as
`cargo bench -p magcal-core --bench calibration -- calibration/joint_32x99`, solved by
scipy's MINPACK Levenberg-Marquardt (`least_squares(method="lm")`) with an analytic Jacobian.

Per sensor, 12 unknowns (position 3, gain matrix 9) from the 99 poses of the built-in paper
protocol (3 readings each, 297 residuals), started at the nominal position and gain, the
magnet a point dipole of the rig's moment. The data are synthesised here like the bench's
(positions sigma 6 mm, axes 4 deg, gains 10 %, placement 0.5 mm / 0.5 deg, noise 0.15
counts); only the problem's size and conditioning matter for the timing, not the draw.

    python3 tools/scipy_joint_reference.py [--runs 20]

prints the CPU time (time.process_time) of one whole fit (all 32 sensors), median and range
over the runs, and the worst position error against the synthetic truth.
Needs numpy and scipy (pip install numpy scipy); measured with the versions it prints.
"""

import argparse
import statistics
import time
import tomllib
from pathlib import Path

import numpy as np
import scipy
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parent.parent
MU0_OVER_4PI = 1e-7


def counts_per_tesla(adc):
    """The chain's nominal sensitivity (SPEC section 1): bridge mV/V/G x gain into the ADC."""
    volts_per_tesla = adc["sensitivity_mv_per_v_per_gauss"] * 1e-3 * adc["bridge_v"] * 1e4 * adc["gain"]
    return volts_per_tesla * (2 ** adc["bits"]) / adc["vref_v"]


def poses(protocol):
    """(position, direction) of every pose: heights x points x directions."""
    out = []
    for h in protocol["heights_m"]:
        for x, z in protocol["points_xz_m"]:
            for d in protocol["directions"]:
                d = np.asarray(d, float)
                out.append((np.array([x, h, z]), d / np.linalg.norm(d)))
    return out


def rotation(v):
    """Rotation matrix of the rotation vector v (Rodrigues)."""
    angle = np.linalg.norm(v)
    if angle == 0:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def dipole(strength, magnet_p, magnet_d, point):
    """Field (n x 3) and its Jacobian in the point (n x 3 x 3) of dipoles at magnet_p (n x 3)."""
    r = point[None, :] - magnet_p
    r2 = np.einsum("ij,ij->i", r, r)
    rn = np.sqrt(r2)
    mr = np.einsum("ij,ij->i", magnet_d, r)
    inv3 = strength / (r2 * rn)
    inv5 = inv3 / r2
    field = 3 * (mr * inv5)[:, None] * r - inv3[:, None] * magnet_d
    eye = np.eye(3)[None]
    jac = (
        3 * inv5[:, None, None] * (r[:, :, None] * magnet_d[:, None, :] + mr[:, None, None] * eye
                                   + magnet_d[:, :, None] * r[:, None, :])
        - 15 * (mr * inv5 / r2)[:, None, None] * r[:, :, None] * r[:, None, :]
    )
    return field, jac


def fit_sensor(strength, magnet_p, magnet_d, counts, x0):
    def residuals(x):
        field, _ = dipole(strength, magnet_p, magnet_d, x[:3])
        return (field @ x[3:].reshape(3, 3).T - counts).ravel()

    def jacobian(x):
        field, d_point = dipole(strength, magnet_p, magnet_d, x[:3])
        gain = x[3:].reshape(3, 3)
        n = field.shape[0]
        j = np.zeros((n, 3, 12))
        j[:, :, :3] = np.einsum("ak,nkj->naj", gain, d_point)
        for a in range(3):
            j[:, a, 3 + 3 * a:6 + 3 * a] = field
        return j.reshape(3 * n, 12)

    return least_squares(residuals, x0, jac=jacobian, method="lm", x_scale="jac")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=20)
    args = parser.parse_args()
    rig = tomllib.loads((ROOT / "assets/rigs/wearable32.toml").read_text())
    protocol = tomllib.loads((ROOT / "assets/protocols/paper.toml").read_text())
    c = counts_per_tesla(rig["adc"])
    strength = MU0_OVER_4PI * rig["magnet"]["moment_am2"]
    rng = np.random.default_rng(1)
    nominal_poses = poses(protocol)
    placed_p = np.array([p + rng.normal(0, 0.0005, 3) for p, _ in nominal_poses])
    placed_d = np.array([d + rng.normal(0, 0.0087, 3) for _, d in nominal_poses])
    placed_d /= np.linalg.norm(placed_d, axis=1)[:, None]
    magnet_p = np.array([p for p, _ in nominal_poses])
    magnet_d = np.array([d for _, d in nominal_poses])
    problems = []
    for s in rig["sensors"]:
        axes = np.asarray(s["axes"], float)
        nominal_p = np.asarray(s["position_m"], float)
        true_p = nominal_p + rng.normal(0, 0.006, 3)
        true_gain = np.diag(1 + rng.normal(0, 0.1, 3)) @ axes @ rotation(rng.normal(0, 0.07, 3)) * c
        field, _ = dipole(strength, placed_p, placed_d, true_p)
        counts = field @ true_gain.T + rng.normal(0, 0.15, field.shape)
        x0 = np.concatenate([nominal_p, (axes * c).ravel()])
        problems.append((counts, x0, true_p))
    times = []
    worst_mm = 0.0
    for _ in range(args.runs):
        t0 = time.process_time()
        results = [fit_sensor(strength, magnet_p, magnet_d, counts, x0) for counts, x0, _ in problems]
        times.append(time.process_time() - t0)
        worst_mm = max(np.abs(r.x[:3] - t).max() * 1e3 for r, (_, _, t) in zip(results, problems))
    print(
        f"scipy {scipy.__version__} / numpy {np.__version__}, least_squares(method='lm'), "
        f"{len(problems)} sensors x {len(nominal_poses)} poses: joint fit "
        f"{statistics.median(times) * 1e3:.1f} ms of CPU (median of {args.runs}; "
        f"{min(times) * 1e3:.1f}-{max(times) * 1e3:.1f} ms); worst position error {worst_mm:.3f} mm "
        f"(placement error is not modelled by the joint fit)"
    )


if __name__ == "__main__":
    main()
