#!/usr/bin/env python3
"""Time per fix of a 10,000-row batch locate from Python against `magcal locate`'s on the
same rows (the speed clause of the package: within 1.2× of the command line).

    python crates/magcal-py/bench/locate_speed.py --cli target/release/magcal [--rows 10000]

It simulates a session on the virtual rig with that many held-out test poses (random poses
in the working volume), fits it with `magcal fit`, and locates the test rows both ways, cold
(each row from the grid search), best of --repeats runs each. The command line's time is the
whole process (start, reading the CSV, writing the output): what a user of it waits for. The
package's is `Bundle.load` plus `locate_many`. Not a test: run it on an idle machine.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import magcal


def write_recording(path: Path, rows) -> None:
    channels = rows.shape[1]
    lines = [",".join(["seq", "t_us"] + [f"c{i}" for i in range(channels)])]
    for i, row in enumerate(rows):
        lines.append(",".join([str(i), str(10_000 * i)] + [repr(float(v)) for v in row]))
    path.write_text("\n".join(lines) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cli", default=os.environ.get("MAGCAL_BIN"),
                        help="the magcal binary (a release build; default $MAGCAL_BIN)")
    parser.add_argument("--rows", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not args.cli:
        parser.error("--cli (or MAGCAL_BIN) is needed")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        session = magcal.simulate(None, 7, tmp / "s", frames=10, test_poses=args.rows)
        bundle_path = tmp / "b.toml"
        subprocess.run([args.cli, "fit", str(session.dir), "--out", str(bundle_path)],
                       check=True, capture_output=True)
        captures = session.captures
        rows = captures.mean_counts[[k == "test" for k in captures.kinds]]
        frames = tmp / "rows.csv"
        write_recording(frames, rows)
        out = tmp / "fixes.csv"

        cli_s = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            subprocess.run([args.cli, "locate", "--bundle", str(bundle_path), "--frames",
                            str(frames), "--out", str(out)], check=True, capture_output=True)
            cli_s.append(time.perf_counter() - t0)
        py_s = []
        converged = 0
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            bundle = magcal.Bundle.load(bundle_path)
            fixes = bundle.locate_many(rows)
            py_s.append(time.perf_counter() - t0)
            converged = int(fixes.converged.sum())

    n = rows.shape[0]
    cli_us = min(cli_s) / n * 1e6
    py_us = min(py_s) / n * 1e6
    print(f"{n} rows ({converged} converged), best of {args.repeats}:")
    print(f"  magcal locate:        {cli_us:8.1f} µs per fix ({min(cli_s):.2f} s)")
    print(f"  Bundle.locate_many:   {py_us:8.1f} µs per fix ({min(py_s):.2f} s)")
    print(f"  Python / CLI:         {py_us / cli_us:8.3f} (the clause: ≤ 1.2)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
