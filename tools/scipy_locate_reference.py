#!/usr/bin/env python3
"""The scipy reference for `magcal locate` (issue 23): the same model and data, located with
MINPACK's Levenberg-Marquardt (scipy.optimize.least_squares(method="lm")) from the best of a
60-point start grid, so that the two can be timed side by side on the same rows.

    python3 tools/scipy_locate_reference.py --bundle B.toml --frames ROWS.csv [--out FIXES.csv]
        [--compare MAGCAL_FIXES.csv]

It reads what `magcal locate --bundle B.toml --frames ROWS.csv` reads and follows the recipe
at the top of crates/magcal-core/src/bundle.rs: channels of `[[excluded]]` and of unfitted
sensors left out, readings at the ADC rails (`adc_max_counts`, `rail_margin_counts`) left
out, signal = row - the file's baseline row (or the bundle's offsets), residuals weighted by
sigma_ref / sigma_c (`noise_counts` floored at 1/sqrt(12)), the point dipole of SPEC section 3
with the bundle's moment, 5 unknowns (position, and the direction in a tangent chart). The
start: the 60-point grid of the bundle's `[volume]` (a 4 x 4 x 4 lattice over its bounding
box, the nodes inside the shape and at least 20 mm from every sensor, the 60 nearest the
centre), each scored by the moment solved linearly there; LM starts from the best node,
pointing along its moment. Only the point dipole is modelled (a bundle with a finite
`[magnet]` is refused) and one baseline (the first baseline row; magcal interpolates between
several).

Writes one row per located row (x_m,y_m,z_m,hx,hy,hz,residual_rms_counts,converged) and, on
stderr, the time spent locating (wall and CPU, per fix) and in the whole process (`time` it
for the process's CPU, as for `magcal locate`); with --compare, the
largest position and direction differences from magcal's fixes of the same rows.
Needs numpy and scipy (pip install numpy scipy).
"""

import argparse
import csv
import math
import sys
import time
import tomllib

START = time.perf_counter()

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

MU0_OVER_4PI = 1e-7
MIN_NOISE_COUNTS = 1.0 / math.sqrt(12.0)
CLEARANCE_M = 0.02
GRID_POINTS = 60


def fail(message):
    print(f"scipy_locate_reference: {message}", file=sys.stderr)
    sys.exit(1)


def load_bundle(path):
    with open(path, "rb") as f:
        b = tomllib.load(f)
    if "magnet" in b and b["magnet"].get("shape", "dipole") != "dipole":
        fail(f"{path}: [magnet] shape {b['magnet']['shape']!r}: only the point dipole is modelled")
    sensors = b["sensors"]
    excluded = set()
    for e in b.get("excluded", []):
        if e.get("what") == "channel":
            excluded.add(int(e["index"]))
        elif e.get("what") == "sensor":
            for i, s in enumerate(sensors):
                if s["id"] == e["id"]:
                    excluded.update(range(3 * i, 3 * i + 3))
    for i, s in enumerate(sensors):
        if not s.get("fitted", True):
            excluded.update(range(3 * i, 3 * i + 3))
    positions = np.array([s["position_m"] for s in sensors], dtype=float)
    gains = np.array([s["gain_counts_per_tesla"] for s in sensors], dtype=float)
    offsets = np.array([s["offset_counts"] for s in sensors], dtype=float).reshape(-1)
    noise = None
    if all("noise_counts" in s for s in sensors):
        noise = np.maximum(
            np.array([s["noise_counts"] for s in sensors], dtype=float).reshape(-1),
            MIN_NOISE_COUNTS,
        )
    rails = None
    if "adc_max_counts" in b and "rail_margin_counts" in b:
        rails = (float(b["adc_max_counts"]), float(b["rail_margin_counts"]))
    if "volume" not in b:
        fail(f"{path}: no [volume] (the start grid needs the volume the bundle was fitted over)")
    return {
        "ids": [int(s["id"]) for s in sensors],
        "positions": positions,
        "gains": gains,
        "offsets": offsets,
        "noise": noise,
        "excluded": excluded,
        "rails": rails,
        "strength": MU0_OVER_4PI * float(b["moment_am2"]),
        "volume": b["volume"],
    }


def volume_frame(v):
    """The volume's axes as the columns of a rotation (SPEC section 7.1)."""
    z = np.array(v.get("axis", [0.0, 0.0, 1.0]), dtype=float)
    z /= np.linalg.norm(z)
    if "x_axis" in v:
        x = np.array(v["x_axis"], dtype=float)
    else:
        x = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = x - z * (x @ z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def start_grid(bundle):
    v = bundle["volume"]
    centre = np.array(v["centre_m"], dtype=float)
    half = np.array(v["half_extents_m"], dtype=float)
    frame = volume_frame(v)
    shape = v.get("shape", "box")
    steps = np.linspace(-1.0, 1.0, 6)[1:-1]  # 4 nodes per axis, off the faces
    nodes = []
    for a in steps:
        for b in steps:
            for c in steps:
                q = np.array([a, b, c])
                if shape == "cylinder" and a * a + b * b > 1.0:
                    continue
                if shape == "ellipsoid" and a * a + b * b + c * c > 1.0:
                    continue
                p = centre + frame @ (q * half)
                if np.min(np.linalg.norm(bundle["positions"] - p, axis=1)) >= CLEARANCE_M:
                    nodes.append(p)
    for scale in (0.8, 0.6):  # a round shape keeps few of the box's corners: fill in closer
        if len(nodes) >= GRID_POINTS:
            break
        for a in steps * scale:
            for b in steps * scale:
                for c in steps * scale:
                    p = centre + frame @ (np.array([a, b, c]) * half)
                    if np.min(np.linalg.norm(bundle["positions"] - p, axis=1)) >= CLEARANCE_M:
                        nodes.append(p)
    nodes = np.array(nodes)
    order = np.argsort(np.linalg.norm(nodes - centre, axis=1), kind="stable")
    return nodes[order[:GRID_POINTS]]


def read_rows(path, ids):
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        column = {name: i for i, name in enumerate(header)}
        try:
            cols = [column[f"s{i:02d}_{a}"] for i in ids for a in "xyz"]
        except KeyError as e:
            fail(f"{path}: no column {e.args[0]} for the bundle's sensors")
        baseline, rows = None, []
        for n, cells in enumerate(reader, start=2):
            if not cells or not "".join(cells).strip():
                continue
            counts = np.array([float(cells[c]) for c in cols])
            if cells[0] == "baseline":
                if baseline is None:
                    baseline = counts
            else:
                rows.append((n, counts))
    return baseline, rows


def dipole(strength, p, h, sensors):
    r = sensors - p
    r2 = np.einsum("ij,ij->i", r, r)
    inv_r = 1.0 / np.sqrt(r2)
    inv_r3 = inv_r**3
    inv_r5 = inv_r3 * inv_r * inv_r
    hr = r @ h
    field = strength * (3.0 * (hr * inv_r5)[:, None] * r - inv_r3[:, None] * h)
    return field, r, r2, inv_r3, inv_r5, hr


def tangent_basis(h):
    axis = np.eye(3)[int(np.argmin(np.abs(h)))]
    e1 = axis - h * (h @ axis)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(h, e1)


class Problem:
    """Weighted residuals of one row over the used channels, and their Jacobian."""

    def __init__(self, bundle, used, weights, signal):
        self.strength = bundle["strength"]
        self.positions = bundle["positions"]
        self.wg = (weights[:, None] * bundle["gains"].reshape(-1, 3)).reshape(-1, 3, 3)
        self.used = used
        self.measured = (weights * signal)[used]

    def set_chart(self, h):
        self.centre = h / np.linalg.norm(h)
        self.e1, self.e2 = tangent_basis(self.centre)

    def pose(self, x):
        v = self.centre + x[3] * self.e1 + x[4] * self.e2
        n = np.linalg.norm(v)
        h = v / n
        tangent = np.column_stack([self.e1 - h * (h @ self.e1), self.e2 - h * (h @ self.e2)]) / n
        return x[:3], h, tangent

    def residuals(self, x):
        p, h, _ = self.pose(x)
        field = dipole(self.strength, p, h, self.positions)[0]
        counts = np.einsum("sij,sj->si", self.wg, field).reshape(-1)
        return counts[self.used] - self.measured

    def jacobian(self, x):
        p, h, tangent = self.pose(x)
        _, r, _, inv_r3, inv_r5, hr = dipole(self.strength, p, h, self.positions)
        inv_r7 = inv_r5 / np.einsum("ij,ij->i", r, r)
        s = self.strength
        eye = np.eye(3)
        rr = np.einsum("si,sj->sij", r, r)
        d_point = s * (
            3.0 * inv_r5[:, None, None]
            * (np.einsum("si,j->sij", r, h) + hr[:, None, None] * eye + np.einsum("i,sj->sij", h, r))
            - 15.0 * (hr * inv_r7)[:, None, None] * rr
        )
        d_dir = s * (3.0 * inv_r5[:, None, None] * rr - inv_r3[:, None, None] * eye)
        j_pos = -np.einsum("sij,sjk->sik", self.wg, d_point)
        j_dir = np.einsum("sij,sjk,kl->sil", self.wg, d_dir, tangent)
        j = np.concatenate([j_pos, j_dir], axis=2).reshape(-1, 5)
        return j[self.used]


def locate(bundle, grid, grid_maps, raw, offsets):
    channels = 3 * len(bundle["ids"])
    used = np.ones(channels, dtype=bool)
    used[list(bundle["excluded"])] = False
    if bundle["rails"] is not None:
        top, margin = bundle["rails"]
        used &= ~((raw <= margin) | (raw >= top - margin))
    if bundle["noise"] is not None:
        sigma_ref = math.sqrt(np.mean(bundle["noise"][used] ** 2))
        weights = sigma_ref / bundle["noise"]
    else:
        weights = np.ones(channels)
    signal = raw - offsets
    problem = Problem(bundle, used, weights, signal)
    # Start: the grid node whose linear moment solve leaves the least misfit.
    a = np.einsum("sij,gsjk->gsik", problem.wg, grid_maps).reshape(len(grid), -1, 3)[:, used, :]
    best, start, moment = math.inf, None, None
    for g in range(len(grid)):
        m, res, _, _ = np.linalg.lstsq(a[g], problem.measured, rcond=None)
        cost = float(res[0]) if len(res) else float(np.sum((a[g] @ m - problem.measured) ** 2))
        if cost < best:
            best, start, moment = cost, grid[g], m
    problem.set_chart(moment if np.linalg.norm(moment) > 0 else np.array([0.0, 1.0, 0.0]))
    x = np.concatenate([start, [0.0, 0.0]])
    for _ in range(4):
        fit = least_squares(problem.residuals, x, jac=problem.jacobian, method="lm",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12)
        p, h, _ = problem.pose(fit.x)
        if math.hypot(fit.x[3], fit.x[4]) < 0.2:
            break
        problem.set_chart(h)
        x = np.concatenate([p, [0.0, 0.0]])
    residual_rms = math.sqrt(np.mean(fit.fun**2))
    signal_rms = math.sqrt(np.mean(problem.measured**2))
    converged = bool(fit.status > 0 and residual_rms <= 0.5 * signal_rms)
    return p, h, residual_rms, converged


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", required=True)
    parser.add_argument("--frames", required=True)
    parser.add_argument("--out")
    parser.add_argument("--compare", help="magcal locate's output for the same rows")
    args = parser.parse_args()
    bundle = load_bundle(args.bundle)
    baseline, rows = read_rows(args.frames, bundle["ids"])
    offsets = baseline if baseline is not None else bundle["offsets"]
    grid = start_grid(bundle)
    # dB/dh at every grid node for every sensor (the moment's linear map), per node.
    r = bundle["positions"][None, :, :] - grid[:, None, :]
    r2 = np.einsum("gsi,gsi->gs", r, r)
    inv_r3 = r2**-1.5
    grid_maps = bundle["strength"] * (
        3.0 * (inv_r3 / r2)[:, :, None, None] * np.einsum("gsi,gsj->gsij", r, r)
        - inv_r3[:, :, None, None] * np.eye(3)
    )
    located_from, located_cpu_from = time.perf_counter(), time.process_time()
    fixes = [locate(bundle, grid, grid_maps, raw, offsets) for _, raw in rows]
    located_s = time.perf_counter() - located_from
    located_cpu_s = time.process_time() - located_cpu_from
    lines = ["x_m,y_m,z_m,hx,hy,hz,residual_rms_counts,converged"]
    for p, h, rms, ok in fixes:
        lines.append(",".join(f"{v:.6f}" for v in [*p, *h]) + f",{rms:.4f},{str(ok).lower()}")
    text = "\n".join(lines) + "\n"
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    converged = sum(1 for f in fixes if f[3])
    print(
        f"scipy reference: {len(fixes)} rows ({converged} converged) from a {len(grid)}-point "
        f"start grid; locating {located_s:.3f} s wall, {located_cpu_s:.3f} s CPU "
        f"({1e3 * located_cpu_s / max(len(fixes), 1):.3f} ms of CPU a fix); whole process "
        f"{time.perf_counter() - START:.3f} s wall (imports included)",
        file=sys.stderr,
    )
    if args.compare:
        with open(args.compare, newline="") as f:
            theirs = list(csv.DictReader(f))
        if len(theirs) != len(fixes):
            fail(f"{args.compare}: {len(theirs)} rows, {len(fixes)} located here")
        dp, dh, both = 0.0, 0.0, 0
        for (p, h, _, ok), row in zip(fixes, theirs):
            if not (ok and row["converged"] == "true"):
                continue
            q = np.array([float(row[k]) for k in ("x_m", "y_m", "z_m")])
            g = np.array([float(row[k]) for k in ("hx", "hy", "hz")])
            dp = max(dp, float(np.linalg.norm(p - q)))
            dh = max(dh, math.atan2(np.linalg.norm(np.cross(h, g)), float(h @ g)))
            both += 1
        print(
            f"against {args.compare}: {both} rows converged in both; largest difference "
            f"{dp * 1e6:.1f} um in position, {dh * 1e3:.3f} mrad in direction "
            "(magcal writes 6 decimals: 1 um, 1e-6)",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
