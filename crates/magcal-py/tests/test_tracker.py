"""`magcal.Tracker` is `magcal track`: the same frames, sent to the command line through a
pseudo-terminal as v1 bytes from the core's encoder, give the same JSON line per frame when
pushed to the package's tracker at the times the command line stamped them."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import magcal

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="needs a pseudo-terminal")


def frames_for(bundle, seed=3):
    """Frames of the bundle's array: the magnet away, then moving along an arc, then away
    again, with 2 counts of noise, quantised to the 16-bit wire."""
    rng = np.random.default_rng(seed)
    offsets = bundle.offsets_counts
    counts = []
    for _ in range(40):
        counts.append(offsets)
    for t in np.linspace(0.0, 1.0, 120):
        position = np.array([0.03 * np.cos(3 * t), 0.14 + 0.02 * t, 0.03 * np.sin(3 * t)])
        direction = np.array([np.sin(2 * t), 0.6, np.cos(2 * t)])
        counts.append(bundle.field(position, direction / np.linalg.norm(direction)))
    for _ in range(40):
        counts.append(offsets)
    frames = []
    for seq, c in enumerate(counts):
        noisy = np.clip(np.rint(c + rng.normal(0.0, 2.0, c.shape)), 0, 65535)
        frames.append(magcal.Frame(seq, noisy.astype(np.uint16), device_time_us=10_000 * seq))
    return frames


def track_through_pty(cli, bundle_path, frames, *extra):
    """`magcal track` reading `frames` from a pseudo-terminal at 100 frames/s; its JSON
    lines."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    seconds = 2.0 + len(frames) / 100.0
    process = subprocess.Popen(
        [str(cli), "track", "--port", port, "--bundle", str(bundle_path), "--format", "jsonl",
         "--seconds", str(seconds), "--timeout", "10", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        # The command opens the port on start; bytes written before that wait in the
        # terminal's buffer, and the decoder hunts for the first frame's sync either way.
        time.sleep(1.0)
        for frame in frames:
            os.write(master, frame.encode())
            time.sleep(0.01)
        out, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
        os.close(master)
        os.close(slave)
    assert process.returncode == 0, err
    return [json.loads(line) for line in out.splitlines()], out.splitlines(), err


@pytest.mark.parametrize(
    "flags, options",
    [
        ((), {}),
        (("--follow-no-magnet",), {"follow_no_magnet": True}),
        (("--baseline-seconds", "0.2"), {"baseline_seconds": 0.2}),
    ],
    ids=["plain", "follow-no-magnet", "baseline"],
)
def test_tracker_equals_magcal_track(cli, bundle_path, bundle, flags, options):
    frames = frames_for(bundle)
    records, lines, err = track_through_pty(cli, bundle_path, frames, *flags)
    # Nearly every frame reached the command line (a dropped one is counted there, and
    # skipped here: the tracker only sees what the command line located).
    assert len(records) >= 0.9 * len(frames), err
    states = {r["state"] for r in records}
    assert "fix" in states and "no_magnet" in states, states
    if "baseline_seconds" in options:
        assert "baseline" in states
    tracker = magcal.Tracker(bundle, **options)
    by_seq = {f.seq: f for f in frames}
    for record, line in zip(records, lines):
        ours = tracker.push(by_seq[record["seq"]], t_s=record["t_s"])
        assert ours.to_json() == line


def test_tracker_takes_bare_counts_like_frames(bundle):
    """A frame's counts as an array locate as the frame does."""
    frames = frames_for(bundle, seed=4)
    from_frames = magcal.Tracker(bundle)
    from_counts = magcal.Tracker(bundle)
    for i, frame in enumerate(frames):
        a = from_frames.push(frame, t_s=0.01 * i)
        b = from_counts.push(frame.counts.astype(float), t_s=0.01 * i)
        assert a.to_json() == b.to_json()
    assert a.state == "no_magnet" and a.fix is None


def test_a_frame_of_another_array_is_refused_by_name(bundle):
    tracker = magcal.Tracker(bundle, source_name="the test port")
    other = magcal.Frame(7, np.full(3 * (bundle.sensor_count - 1), 32768, dtype=np.uint16))
    with pytest.raises(magcal.MagcalError, match="frame 7 from the test port has"):
        tracker.push(other)


def test_a_baseline_moves_the_offsets(bundle):
    tracker = magcal.Tracker(bundle, baseline_seconds=0.1)
    shifted = bundle.offsets_counts + 40.0
    fixes = [tracker.push(shifted, t_s=0.01 * i) for i in range(12)]
    assert fixes[0].state == "baseline"
    assert tracker.last_baseline is not None
    np.testing.assert_allclose(tracker.offsets_counts, shifted, atol=1e-9)
    assert tracker.push(shifted, t_s=0.2).state == "no_magnet"
