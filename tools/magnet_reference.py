#!/usr/bin/env python3
"""Reference fields of finite magnets for magcal's magnet models (SPEC §3.1).

Computes B with magpylib (an established magnet-field library) for axially magnetised
cylinders of several aspect ratios, a cuboid magnetised along its length and a sphere, at
points on the axis, near the rim and edges, off the axis, inside and far away, and writes the
fixture that `crates/magcal-core/src/magnet.rs`'s tests compare against. CI does not run this:
the tests read only the committed fixture.

    pip install magpylib==6.3.0
    python3 tools/magnet_reference.py > crates/magcal-core/tests/fixtures/magnet_field_magpylib_6.3.0.csv

Conventions (magcal's): the magnet's centre at position_m, magnetised along the unit
direction h; a cuboid's body frame is the shortest rotation taking z to h (width along the
rotated x, height along y, length along h). Remanence in tesla, lengths in metres, B in tesla.
"""

import math
import sys

import magpylib as magpy
import numpy as np
from scipy.spatial.transform import Rotation


def body_rotation(h):
    """(angle, axis) of the shortest rotation taking z to h (magcal's holder frame)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, h)
    s = np.linalg.norm(axis)
    c = float(np.dot(z, h))
    if s < 1e-15:
        return (0.0, np.array([1.0, 0.0, 0.0])) if c > 0 else (math.pi, np.array([1.0, 0.0, 0.0]))
    return math.atan2(s, c), axis / s


def make(shape, dims, br, position, h):
    if shape == "cylinder":
        d, length = dims
        magnet = magpy.magnet.Cylinder(polarization=(0, 0, br), dimension=(d, length))
    elif shape == "cuboid":
        length, width, height = dims
        magnet = magpy.magnet.Cuboid(polarization=(0, 0, br), dimension=(width, height, length))
    elif shape == "sphere":
        (d,) = dims
        magnet = magpy.magnet.Sphere(polarization=(0, 0, br), diameter=d)
    else:
        raise ValueError(shape)
    angle, axis = body_rotation(h)
    if angle != 0.0:
        magnet.rotate_from_angax(angle, axis, degrees=False, anchor=0)
    magnet.move(position)
    return magnet


def points_for(shape, dims):
    """Body-frame points (x, y, z): on axis, near rim/edges, off axis, inside, far."""
    if shape == "cylinder":
        d, length = dims
        a, b = d / 2, length / 2
        pts = [(0, 0, b * f) for f in (1.05, 1.3, 2.0, 4.0, 10.0)]
        pts += [(0, 0, -b * 1.5)]
        pts += [(a * 1e-7, 0, b * 1.6), (a * 3e-5, a * 2e-5, -b * 2.2)]  # next to the axis
        pts += [(a * 1.02, 0, b * 1.02), (a * 0.98, 0, b * 1.03), (a * 1.03, 0, b * 0.97)]  # rim
        pts += [(a * 1.001, 0, 0.0), (a * 1.5, 0, 0.0), (a * 3.0, a * 1.0, b * 0.5)]
        pts += [(a * 2.0, -a * 1.5, b * 2.5), (-a * 0.7, a * 1.9, -b * 1.7)]
        pts += [(a * 0.5, 0, b * 0.5), (0, 0, 0)]  # inside
        s = max(a, b)
        pts += [(20 * s, 5 * s, 30 * s), (-60 * s, 40 * s, -80 * s)]  # far
    elif shape == "cuboid":
        length, width, height = dims
        hx, hy, hz = width / 2, height / 2, length / 2
        pts = [(0, 0, hz * f) for f in (1.05, 1.5, 3.0, 10.0)]
        pts += [(hx * 1.02, hy * 1.02, hz * 1.02), (hx * 1.01, -hy * 0.5, -hz * 1.01)]  # edges
        pts += [(hx * 1.5, 0, 0), (0, hy * 1.5, 0), (hx * 2, hy * 3, hz * 1.2)]
        pts += [(hx * 1.5, hy * 1.5, hz * 5)]  # above a corner
        pts += [(hx, hy * 2.0, hz * 2.0)]  # on the plane x = hx extended (an indeterminate form)
        pts += [(-hx * 2.5, hy * 0.7, -hz * 0.4), (hx * 0.3, -hy * 0.2, hz * 0.1)]  # last inside
        s = max(hx, hy, hz)
        pts += [(20 * s, 5 * s, 30 * s), (-60 * s, 40 * s, -80 * s)]
    else:
        (d,) = dims
        r = d / 2
        pts = [(0, 0, r * 1.2), (r * 1.1, 0, 0), (r, r, r), (-r * 2, r * 3, -r), (r * 0.2, 0, 0.1 * r)]
        pts += [(30 * r, 10 * r, -20 * r)]
    return [np.array(p, dtype=float) for p in pts]


CASES = [
    # shape, dims (cylinder: diameter, length; cuboid: length, width, height; sphere: d), Br
    ("cylinder", (0.010, 0.010), 1.30),
    ("cylinder", (0.006, 0.010), 1.25),
    ("cylinder", (0.020, 0.003), 1.20),
    ("cylinder", (0.002, 0.020), 1.40),
    ("cuboid", (0.010, 0.006, 0.004), 1.30),
    ("cuboid", (0.005, 0.010, 0.010), 1.20),
    ("sphere", (0.010,), 1.30),
]

# A pose at the origin along z (the body frame itself) and one moved and turned.
POSES = [
    (np.zeros(3), np.array([0.0, 0.0, 1.0])),
    (np.array([0.012, -0.034, 0.021]), np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])),
]


def main():
    out = sys.stdout
    out.write(f"# magnet fields from magpylib {magpy.__version__} (numpy {np.__version__})\n")
    out.write("# written by: python3 tools/magnet_reference.py (see its docstring)\n")
    out.write("# lengths m, remanence T, B T; cuboid dims = length (along h) width height\n")
    out.write(
        "shape,dim1_m,dim2_m,dim3_m,remanence_t,px_m,py_m,pz_m,hx,hy,hz,x_m,y_m,z_m,bx_t,by_t,bz_t\n"
    )
    for shape, dims, br in CASES:
        for position, h in POSES:
            magnet = make(shape, dims, br, position, h)
            angle, axis = body_rotation(h)
            world_from_body = Rotation.from_rotvec(angle * axis)
            for q in points_for(shape, dims):
                p = position + world_from_body.apply(q)
                b = magnet.getB(p)
                d = list(dims) + [0.0] * (3 - len(dims))
                row = [shape] + [repr(float(v)) for v in d] + [repr(br)]
                row += [repr(float(v)) for v in position] + [repr(float(v)) for v in h]
                row += [repr(float(v)) for v in p] + [repr(float(v)) for v in b]
                out.write(",".join(row) + "\n")


if __name__ == "__main__":
    main()
