"""Fixtures of the magcal package's tests: the `magcal` command line (to compare with) and a
bundle fitted on a simulated session.

The binary is `$MAGCAL_BIN` (set by .ci/run), else `magcal` under `$CARGO_TARGET_DIR` (or the
repository's `target/`), release first.
"""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import magcal

REPO = Path(__file__).resolve().parents[3]
# The device's seed and the session's: frames of the same virtual rig the bundle was fitted on.
SEED = 5


def find_cli() -> Path:
    named = os.environ.get("MAGCAL_BIN")
    if named:
        return Path(named)
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    for profile in ("release", "debug"):
        candidate = target / profile / "magcal"
        if candidate.exists():
            return candidate
    raise RuntimeError(
        "no magcal binary: set MAGCAL_BIN or build it (cargo build --release)"
    )


@pytest.fixture(scope="session")
def cli() -> Path:
    path = find_cli()
    assert path.exists(), f"MAGCAL_BIN={path} does not exist"
    return path


def run_cli(cli: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [str(cli), *args], capture_output=True, text=True, timeout=600
    )
    if check and done.returncode != 0:
        raise AssertionError(f"magcal {' '.join(args)} failed:\n{done.stderr}")
    return done


@pytest.fixture(scope="session")
def simulated(tmp_path_factory, cli):
    """A session simulated through the package (with 60 held-out test rows at random poses),
    and the bundle `magcal fit` makes of it."""
    root = tmp_path_factory.mktemp("simulated")
    session = magcal.simulate(None, SEED, root / "s", frames=40, test_poses=60)
    bundle_path = root / "b.toml"
    run_cli(cli, "fit", str(session.dir), "--out", str(bundle_path))
    return session, bundle_path


@pytest.fixture(scope="session")
def bundle_path(simulated) -> Path:
    return simulated[1]


@pytest.fixture(scope="session")
def bundle(bundle_path) -> "magcal.Bundle":
    return magcal.Bundle.load(bundle_path)


@pytest.fixture(scope="session")
def test_rows(simulated) -> np.ndarray:
    """The raw counts of the session's held-out test captures, (N, channels)."""
    session = simulated[0]
    captures = session.captures
    kinds = np.array(captures.kinds)
    rows = captures.mean_counts[kinds == "test"]
    assert rows.shape[0] == 60
    return rows


def write_recording(path: Path, rows: np.ndarray) -> None:
    """Rows as a `magcal record` CSV (`seq,t_us,c…`), numbers in full, so `magcal locate`
    reads exactly the doubles the package gets."""
    channels = rows.shape[1]
    header = ["seq", "t_us"] + [f"c{i}" for i in range(channels)]
    lines = [",".join(header)]
    for i, row in enumerate(rows):
        lines.append(",".join([str(i), str(10_000 * i)] + [repr(float(v)) for v in row]))
    path.write_text("\n".join(lines) + "\n")


def read_locate_output(text: str) -> list:
    """`magcal locate --exact` rows as dicts of floats (None for an unusable row's cells)."""
    lines = text.strip().splitlines()
    header = lines[0].split(",")
    out = []
    for line in lines[1:]:
        cells = line.split(",")
        row = {}
        for name, cell in zip(header, cells):
            if name == "converged":
                row[name] = cell == "true"
            else:
                row[name] = float(cell) if cell else None
        out.append(row)
    return out
