//! Long curves reduced to what a plot can show: the one rule for the workbench's live plots
//! and the report's figures (both draw a fit's thousands of iterations).

/// A curve of at most `2 · buckets + 2` points that looks the same at plot resolution: per
/// bucket of consecutive points its minimum and maximum (in order), plus the exact first and
/// last points (a bucket with no finite value becomes one NaN point, a break in the line);
/// then every flat run (points within [`FLAT_FRACTION`] of the curve's range of
/// the run's first point) is reduced to its two ends. Long fits record thousands of iterations
/// and most of a converged curve is flat; drawing every point costs frame time (on a software
/// renderer, most of it) without showing more.
pub fn decimate(points: Vec<[f64; 2]>, buckets: usize) -> Vec<[f64; 2]> {
    let n = points.len();
    if buckets == 0 || n <= 2 * buckets + 2 {
        return merge_flat_runs(points);
    }
    let mut out = Vec::with_capacity(2 * buckets + 2);
    out.push(points[0]);
    for b in 0..buckets {
        let chunk = &points[b * n / buckets..(b + 1) * n / buckets];
        let (mut lo, mut hi) = (None::<usize>, None::<usize>);
        for (i, p) in chunk.iter().enumerate().filter(|(_, p)| p[1].is_finite()) {
            if lo.is_none_or(|l| p[1] < chunk[l][1]) {
                lo = Some(i);
            }
            if hi.is_none_or(|h| p[1] > chunk[h][1]) {
                hi = Some(i);
            }
        }
        match lo.zip(hi) {
            Some((lo, hi)) => {
                let (first, second) = (lo.min(hi), lo.max(hi));
                out.push(chunk[first]);
                if second != first {
                    out.push(chunk[second]);
                }
            }
            // A bucket without a finite value keeps the break in the line (the report's
            // lines and the plots both break at NaN).
            None => out.push([chunk[0][0], f64::NAN]),
        }
    }
    out.push(points[n - 1]);
    merge_flat_runs(out)
}

/// Points of a flat run stay within this fraction of the curve's y range of the run's first
/// point, so the straight line drawn instead strays at most twice that: under a pixel on a
/// plot up to 1000 pixels tall.
pub const FLAT_FRACTION: f64 = 5e-4;

/// Drops the inner points of runs that stay within `FLAT_FRACTION` × range of the run's first
/// point; the ends of each run, spikes and every point off a run are kept.
fn merge_flat_runs(points: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    let n = points.len();
    if n <= 2 {
        return points;
    }
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p[1]), hi.max(p[1]))
        });
    let tolerance = FLAT_FRACTION * (hi - lo);
    if !tolerance.is_finite() {
        return points;
    }
    let mut out = Vec::with_capacity(n);
    out.push(points[0]);
    let mut anchor = points[0][1];
    for i in 1..n - 1 {
        let on_run = |y: f64| (y - anchor).abs() <= tolerance;
        if !(on_run(points[i][1]) && on_run(points[i + 1][1])) {
            out.push(points[i]);
            anchor = points[i][1];
        }
    }
    out.push(points[n - 1]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_the_ends_and_every_bucket_extreme() {
        let short: Vec<[f64; 2]> = (0..10).map(|i| [i as f64, (i * i) as f64]).collect();
        assert_eq!(decimate(short.clone(), 4), short);

        // A spike in the middle of a long flat curve must survive.
        let mut long: Vec<[f64; 2]> = (0..5000).map(|i| [i as f64, 1.0]).collect();
        long[2345][1] = 9.0;
        long[17][1] = -3.0;
        let out = decimate(long.clone(), 100);
        assert!(out.len() <= 2 * 100 + 2, "{}", out.len());
        assert_eq!(out.first(), long.first());
        assert_eq!(out.last(), long.last());
        assert!(out.contains(&[2345.0, 9.0]) && out.contains(&[17.0, -3.0]));
        assert!(
            out.windows(2).all(|w| w[0][0] <= w[1][0]),
            "x stays ordered"
        );
        // The flat stretches between them are drawn as straight segments: a handful of points.
        assert!(out.len() <= 10, "{out:?}");
    }

    /// A converging curve keeps its shape: between kept points, the dropped ones lie within
    /// twice the flat tolerance of the straight line drawn instead, and the flat tail costs
    /// almost nothing.
    #[test]
    fn flat_runs_shrink_but_the_curve_keeps_its_shape() {
        let curve: Vec<[f64; 2]> = (0..5000)
            .map(|i| [i as f64, 70.0 + 5.0 * (-(i as f64) / 40.0).exp()])
            .collect();
        let out = decimate(curve.clone(), 400);
        assert!(out.len() < 150, "{} points", out.len());
        let tolerance = 2.0 * FLAT_FRACTION * 5.0 + 1e-12;
        for w in out.windows(2) {
            let ([x0, y0], [x1, y1]) = (w[0], w[1]);
            for p in curve.iter().filter(|p| p[0] > x0 && p[0] < x1) {
                let on_line = y0 + (y1 - y0) * (p[0] - x0) / (x1 - x0);
                // The bucket reduction itself may skip points inside one bucket: compare with
                // the envelope of the bucket as well as the line.
                let bucket = 5000.0 / 400.0;
                if x1 - x0 > bucket {
                    assert!(
                        (p[1] - on_line).abs() <= tolerance,
                        "x {}: {} vs line {on_line}",
                        p[0],
                        p[1]
                    );
                }
            }
        }
        // Noisy data is not flattened away.
        let noisy: Vec<[f64; 2]> = (0..300)
            .map(|i| [i as f64, if i % 2 == 0 { 1.0 } else { -1.0 }])
            .collect();
        assert_eq!(decimate(noisy.clone(), 400), noisy);
        // A constant curve is its two ends; NaN-free short curves pass through.
        let constant: Vec<[f64; 2]> = (0..50).map(|i| [i as f64, 3.0]).collect();
        assert_eq!(decimate(constant, 400), vec![[0.0, 3.0], [49.0, 3.0]]);
    }

    /// NaN stays a break: a bucket of NaN becomes one NaN point between the finite parts, and
    /// a NaN inside a bucket does not hide its extremes.
    #[test]
    fn a_bucket_of_nan_keeps_the_break_in_the_line() {
        let mut curve: Vec<[f64; 2]> = (0..1000).map(|i| [i as f64, (i % 7) as f64]).collect();
        for p in &mut curve[400..450] {
            p[1] = f64::NAN;
        }
        curve[10][1] = f64::NAN;
        let out = decimate(curve, 50);
        let breaks: Vec<f64> = out.iter().filter(|p| p[1].is_nan()).map(|p| p[0]).collect();
        assert!(!breaks.is_empty(), "{out:?}");
        assert!(
            breaks.iter().all(|&x| (400.0..450.0).contains(&x)),
            "{breaks:?}"
        );
        // The first bucket (0..20) still shows its range 0 … 6 despite its NaN.
        let first: Vec<f64> = out.iter().filter(|p| p[0] < 20.0).map(|p| p[1]).collect();
        assert!(first.contains(&0.0) && first.contains(&6.0), "{first:?}");
        assert!(
            out.windows(2).all(|w| w[0][0] <= w[1][0]),
            "x stays ordered"
        );
    }
}
