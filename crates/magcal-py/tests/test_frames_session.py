"""Frames through the core's decoders (bytes from the core's encoders), and sessions read
through the package."""

from pathlib import Path

import numpy as np
import pytest

import magcal

REPO = Path(__file__).resolve().parents[3]


def some_frames(sensors, n=20, seed=1):
    rng = np.random.default_rng(seed)
    return [
        magcal.Frame(100 + i, rng.integers(0, 65536, 3 * sensors, dtype=np.uint16),
                     device_time_us=1000 * i)
        for i in range(n)
    ]


def test_v1_bytes_decode_in_any_chunks_and_after_noise():
    frames = some_frames(32)
    stream = b"\x00\xff noise before the first frame" + b"".join(f.encode() for f in frames)
    decoder = magcal.FrameDecoder()
    assert decoder.format == "v1"
    rng = np.random.default_rng(2)
    decoded = []
    at = 0
    while at < len(stream):
        step = int(rng.integers(1, 200))
        decoded += decoder.feed(stream[at:at + step])
        at += step
    assert [f.seq for f in decoded] == [f.seq for f in frames]
    for a, b in zip(decoded, frames):
        np.testing.assert_array_equal(a.counts, b.counts)
        assert a.device_time_us == b.device_time_us
    assert decoder.frames == len(frames)


def test_a_text_link_decodes_the_lines_its_encoder_writes():
    rig = magcal.Rig.load(REPO / "assets" / "rigs" / "wearable32-text.toml")
    decoder = magcal.FrameDecoder(rig)
    assert decoder.format == "text" and decoder.baud == rig.baud
    frames = some_frames(rig.sensor_count, n=5)
    stream = b"".join(f.encode(rig) for f in frames)
    assert stream.startswith(b"Raw:")
    decoded = decoder.feed(stream)
    assert len(decoded) == len(frames)
    for a, b in zip(decoded, frames):
        np.testing.assert_array_equal(a.counts, b.counts)


def test_a_frame_needs_three_counts_per_sensor():
    with pytest.raises(ValueError, match="3 per sensor"):
        magcal.Frame(0, [1, 2, 3, 4])


def test_a_simulated_session_reads_back(simulated, bundle):
    session, _ = simulated
    reopened = magcal.Session.open(session.dir)
    captures = reopened.captures
    assert len(captures) == len(session.captures)
    assert captures.mean_counts.shape == (len(captures), 3 * reopened.rig.sensor_count)
    kinds = np.array(captures.kinds)
    assert set(kinds) == {"baseline", "pose", "test"}
    # Baselines have no pose; poses have unit directions.
    assert np.isnan(captures.position_m[kinds == "baseline"]).all()
    np.testing.assert_allclose(
        np.linalg.norm(captures.direction[kinds == "pose"], axis=1), 1.0, atol=1e-9
    )
    assert (captures.n_frames == 40).all()
    assert reopened.exclusions == {"items": []}
    # `magcal fit --out` wrote a file, and the session keeps that fit as its active one.
    fits = reopened.fits
    assert len(fits) == 1 and reopened.active_fit_id == fits[0]["id"]
    kept = reopened.bundle()
    assert kept.sensor_ids == bundle.sensor_ids
    row = captures.mean_counts[kinds == "test"][0]
    np.testing.assert_allclose(kept.locate(row).position_m, bundle.locate(row).position_m,
                               atol=1e-12)


def test_opening_a_session_writes_nothing(simulated):
    session, _ = simulated
    before = {p: p.stat().st_mtime_ns for p in Path(session.dir).rglob("*")}
    magcal.Session.open(session.dir).captures.mean_counts
    after = {p: p.stat().st_mtime_ns for p in Path(session.dir).rglob("*")}
    assert before == after


def test_errors_of_sessions_and_rigs_carry_the_cores_messages(tmp_path):
    with pytest.raises(magcal.MagcalError, match=str(tmp_path / "none")):
        magcal.Session.open(tmp_path / "none")
    bad = tmp_path / "rig.toml"
    bad.write_text("name = 3\n")
    with pytest.raises(magcal.MagcalError, match="rig.toml"):
        magcal.Rig.load(bad)
    with pytest.raises(magcal.MagcalError, match="not an empty folder"):
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x").write_text("x")
        magcal.simulate(None, 1, tmp_path / "full", test_poses=0)
