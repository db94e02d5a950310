"""The README's example runs as written, and the serial example tracks from a port."""

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import magcal

REPO = Path(__file__).resolve().parents[3]
PACKAGE = REPO / "crates" / "magcal-py"


def readme_example() -> str:
    text = (REPO / "README.md").read_text()
    section = text[text.index("## Using a bundle from Python"):]
    section = section[: section.index("\n## ", 1)]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the section has one Python example"
    return blocks[0]


def test_the_readme_example_runs(bundle_path, tmp_path):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 12
    shutil.copy(bundle_path, tmp_path / "bundle.toml")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    # It prints the fix (converged) and the batch's shape.
    assert "True" in done.stdout and "(2, 3) True" in done.stdout, done.stdout


def test_the_serial_example_tracks_from_a_port(bundle_path, bundle):
    pytest.importorskip("serial")
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    process = subprocess.Popen(
        [sys.executable, str(PACKAGE / "examples" / "track_serial.py"), "--port", port,
         "--bundle", str(bundle_path), "--frames", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        time.sleep(1.0)
        rng = np.random.default_rng(1)
        position = np.array([0.02, 0.14, -0.03])
        for seq in range(60):
            counts = bundle.field(position, [0.0, 0.6, 0.8]) + rng.normal(0, 2, bundle.channel_count)
            frame = magcal.Frame(seq, np.clip(np.rint(counts), 0, 65535).astype(np.uint16))
            os.write(master, frame.encode())
            time.sleep(0.01)
            if process.poll() is not None:
                break
        out, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
        os.close(master)
        os.close(slave)
    assert process.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) == 30, out
    assert all(" fix " in line for line in lines), out
    # The printed position is the magnet's (mm).
    found = re.search(r"x\s+(-?[\d.]+) y\s+(-?[\d.]+) z\s+(-?[\d.]+) mm", lines[-1])
    assert found, lines[-1]
    np.testing.assert_allclose([float(v) for v in found.groups()], position * 1e3, atol=1.0)
