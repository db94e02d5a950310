"""The package locates exactly as `magcal locate`: same rows, same fixes (to 1e-9 m); the
batch is the single call row by row; a bad bundle raises with the core's message."""

import numpy as np
import pytest

import magcal
from conftest import read_locate_output, run_cli, write_recording


def cli_fixes(cli, bundle_path, rows, tmp_path, *extra):
    frames = tmp_path / "rows.csv"
    write_recording(frames, rows)
    done = run_cli(
        cli, "locate", "--bundle", str(bundle_path), "--frames", str(frames), "--exact", *extra
    )
    fixes = read_locate_output(done.stdout)
    assert len(fixes) == rows.shape[0]
    return fixes


def cli_positions(fixes):
    return np.array([[f["x_m"], f["y_m"], f["z_m"]] for f in fixes])


def cli_directions(fixes):
    return np.array([[f["hx"], f["hy"], f["hz"]] for f in fixes])


def test_fixes_equal_magcal_locate(cli, bundle_path, bundle, test_rows, tmp_path):
    fixes = cli_fixes(cli, bundle_path, test_rows, tmp_path)
    ours = [bundle.locate(row) for row in test_rows]
    # The simulated magnet is in the working volume: every row converges, on both sides.
    assert all(f["converged"] for f in fixes)
    assert all(f.converged for f in ours)
    position = np.array([f.position_m for f in ours])
    direction = np.array([f.direction for f in ours])
    assert np.abs(position - cli_positions(fixes)).max() <= 1e-9
    assert np.abs(direction - cli_directions(fixes)).max() <= 1e-9
    residual = np.array([f.residual_rms_counts for f in ours])
    cli_residual = np.array([f["residual_rms_counts"] for f in fixes])
    np.testing.assert_allclose(residual, cli_residual, rtol=1e-9)
    sigma = np.array([f.sigma_position_m for f in ours])
    cli_sigma = np.array([[f["sigma_x_m"], f["sigma_y_m"], f["sigma_z_m"]] for f in fixes])
    np.testing.assert_allclose(sigma, cli_sigma, rtol=1e-9)


def test_the_fixes_are_near_the_truth(bundle, test_rows, simulated):
    """Not only alike: the held-out rows carry the true pose, and the fixes find it."""
    captures = simulated[0].captures
    kinds = np.array(captures.kinds)
    truth = captures.position_m[kinds == "test"]
    fixes = bundle.locate_many(test_rows)
    error_m = np.linalg.norm(fixes.position_m - truth, axis=1)
    assert np.median(error_m) < 2e-3, error_m


def test_warm_batch_equals_magcal_locate_warm(cli, bundle_path, bundle, test_rows, tmp_path):
    fixes = cli_fixes(cli, bundle_path, test_rows, tmp_path, "--warm")
    ours = bundle.locate_many(test_rows, warm=True)
    assert np.abs(ours.position_m - cli_positions(fixes)).max() <= 1e-9
    assert list(ours.converged) == [f["converged"] for f in fixes]


def test_batch_equals_single_calls(bundle, test_rows):
    batch = bundle.locate_many(test_rows)
    assert len(batch) == test_rows.shape[0]
    assert batch.position_m.shape == (test_rows.shape[0], 3)
    for i, row in enumerate(test_rows):
        single = bundle.locate(row)
        np.testing.assert_array_equal(batch.position_m[i], single.position_m)
        np.testing.assert_array_equal(batch.direction[i], single.direction)
        assert batch.residual_rms_counts[i] == single.residual_rms_counts
        assert batch.sigma_direction_rad[i] == single.sigma_direction_rad
        assert bool(batch.converged[i]) == single.converged


def test_field_round_trips_through_locate(bundle):
    """The bundle's predicted counts locate back to the pose they were predicted at, warm
    and cold."""
    position = np.array([0.01, 0.15, -0.02])
    direction = np.array([0.0, 0.6, 0.8])
    counts = bundle.field(position, direction)
    assert counts.shape == (bundle.channel_count,)
    signal = bundle.field(position, direction, include_offsets=False)
    np.testing.assert_allclose(counts - signal, bundle.offsets_counts, atol=1e-6)
    for start in (None, (position + 0.005, direction)):
        fix = bundle.locate(counts, start=start)
        assert fix.converged
        np.testing.assert_allclose(fix.position_m, position, atol=1e-7)
        np.testing.assert_allclose(fix.direction, direction, atol=1e-6)
    warm = bundle.locate(counts, start=bundle.locate(counts))
    np.testing.assert_allclose(warm.position_m, position, atol=1e-7)


def test_offsets_are_subtracted_as_given(bundle):
    position = np.array([-0.02, 0.13, 0.02])
    direction = np.array([1.0, 0.0, 0.0])
    shift = np.linspace(-50.0, 50.0, bundle.channel_count)
    counts = bundle.field(position, direction) + shift
    fix = bundle.locate(counts, offsets=bundle.offsets_counts + shift)
    np.testing.assert_allclose(fix.position_m, position, atol=1e-7)
    many = bundle.locate_many(np.stack([counts, counts]), offsets=bundle.offsets_counts + shift)
    np.testing.assert_allclose(many.position_m[1], position, atol=1e-7)


def test_a_bad_bundle_raises_the_cores_message(cli, bundle_path, tmp_path):
    text = bundle_path.read_text()
    bad = tmp_path / "bad.toml"
    # The first sensor's gain matrix loses a row.
    start = text.index("gain_counts_per_tesla")
    end = text.index("]", text.index("]", start) + 1) + 1
    bad.write_text(text[:start] + "gain_counts_per_tesla = [[1.0, 0.0, 0.0]" + text[end:])
    with pytest.raises(magcal.MagcalError) as raised:
        magcal.Bundle.load(bad)
    # The same message as the command line's (which prefixes "Error: ").
    done = run_cli(
        cli, "locate", "--bundle", str(bad), "--frames", str(bad), check=False
    )
    assert done.returncode != 0
    message = str(raised.value)
    assert str(bad) in message
    assert message in done.stderr, (message, done.stderr)


def test_a_missing_bundle_names_the_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(magcal.MagcalError, match="cannot read bundle .*nope.toml"):
        magcal.Bundle.load(missing)
    assert issubclass(magcal.MagcalError, Exception)


def test_wrong_shapes_raise_value_errors(bundle):
    with pytest.raises(ValueError, match=f"expected {bundle.channel_count}"):
        bundle.locate(np.zeros(5))
    with pytest.raises(ValueError, match=r"expected \(N, "):
        bundle.locate_many(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="direction"):
        bundle.field([0.0, 0.1, 0.0], [0.0, 0.0, 0.0])


def test_a_row_that_cannot_be_located_is_named(bundle, test_rows):
    rows = test_rows[:3].copy()
    rows[1, 4] = np.nan
    with pytest.raises(magcal.MagcalError, match="row 1: .*not a finite number"):
        bundle.locate_many(rows)
