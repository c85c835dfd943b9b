//! RANSAC homography on given correspondences, in the manner of OpenCV's `findHomography`
//! with `RANSAC`: 4-point samples, inlier when the squared reprojection error is at most the
//! squared threshold, adaptive iteration count, refit on all inliers, Levenberg-Marquardt
//! refinement. Deterministic for a seed.

use crate::dlt::{solve, solve_four, transform, Point};
use crate::error::{InputError, Result};
use crate::homography::Homography;
use crate::refine::refine;

/// Options of [`find_homography`].
#[derive(Debug, Clone, Copy)]
pub struct RansacParams {
    /// Largest reprojection error of an inlier, in pixels.
    pub threshold: f64,
    /// Most samples drawn.
    pub max_iters: usize,
    /// Wanted probability that one sample was outlier-free.
    pub confidence: f64,
    pub seed: u64,
    /// Levenberg-Marquardt iterations after the refit (0: none).
    pub refine_iters: usize,
}

impl RansacParams {
    /// Fails unless the threshold is finite and positive, the confidence in (0, 1) and at
    /// least one sample may be drawn.
    pub fn check(&self) -> Result<()> {
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return Err(InputError::new(
                "ransac_threshold",
                format!("expected a finite number > 0, got {}", self.threshold),
            ));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(InputError::new(
                "confidence",
                format!("expected a number in (0, 1), got {}", self.confidence),
            ));
        }
        if self.max_iters == 0 {
            return Err(InputError::new(
                "max_iters",
                "expected an integer >= 1, got 0",
            ));
        }
        Ok(())
    }
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            threshold: 3.0,
            max_iters: 2000,
            confidence: 0.995,
            seed: 0,
            refine_iters: 10,
        }
    }
}

/// A homography with its inlier mask.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub h: Homography,
    pub inliers: Vec<bool>,
}

impl Fit {
    /// Number of inliers.
    pub fn count(&self) -> usize {
        self.inliers.iter().filter(|&&x| x).count()
    }
}

/// SplitMix64: a tiny deterministic generator, enough for drawing samples.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Iterations needed so that, with outlier ratio `outliers`, a sample of `sample_size` points
/// is outlier-free with probability `confidence`: `log(1 - p) / log(1 - (1 - eps)^s)`,
/// rounded, never above `max_iters`.
pub fn update_iterations(
    confidence: f64,
    outliers: f64,
    sample_size: i32,
    max_iters: usize,
) -> usize {
    let p = confidence.clamp(0.0, 1.0);
    let eps = outliers.clamp(0.0, 1.0);
    let num = (1.0 - p).max(f64::MIN_POSITIVE).ln();
    let denom = 1.0 - (1.0 - eps).powi(sample_size);
    if denom < f64::MIN_POSITIVE {
        return 0;
    }
    let denom = denom.ln();
    if denom >= 0.0 || -num >= max_iters as f64 * -denom {
        max_iters
    } else {
        (num / denom).round() as usize
    }
}

/// The points of a row-major float64 array of shape `(N, 2)`.
pub fn points(argument: &'static str, shape: &[usize], data: &[f64]) -> Result<Vec<Point>> {
    match *shape {
        [n, 2] if data.len() == 2 * n => Ok(data.chunks_exact(2).map(|p| [p[0], p[1]]).collect()),
        _ => Err(InputError::new(
            argument,
            format!("expected an (N, 2) float64 array of points, got shape {shape:?}"),
        )),
    }
}

/// Checks the correspondences: same length, at least 4, finite.
pub fn check_points(src: &[Point], dst: &[Point]) -> Result<()> {
    if src.len() != dst.len() {
        return Err(InputError::new(
            "dst_pts",
            format!(
                "expected as many points as src_pts ({}), got {}",
                src.len(),
                dst.len()
            ),
        ));
    }
    if src.len() < 4 {
        return Err(InputError::new(
            "src_pts",
            format!("expected at least 4 correspondences, got {}", src.len()),
        ));
    }
    for (name, points) in [("src_pts", src), ("dst_pts", dst)] {
        if points.iter().flatten().any(|x| !x.is_finite()) {
            return Err(InputError::new(
                name,
                "expected finite coordinates, found NaN or inf",
            ));
        }
    }
    Ok(())
}

/// Inlier mask of `h`: squared reprojection error at most `threshold^2`.
pub fn inlier_mask(h: &Homography, src: &[Point], dst: &[Point], threshold: f64) -> Vec<bool> {
    let limit = threshold * threshold;
    src.iter()
        .zip(dst)
        .map(|(p, q)| {
            let r = transform(h, p);
            let e = (r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2);
            e <= limit
        })
        .collect()
}

/// Robust homography from `src` to `dst`; `Ok(None)` when no sample gives a model.
pub fn find_homography(src: &[Point], dst: &[Point], params: &RansacParams) -> Result<Option<Fit>> {
    check_points(src, dst)?;
    params.check()?;
    Ok(fit_checked(src, dst, params))
}

/// [`find_homography`] of correspondences and options already checked (the caller made the
/// points: as many of each, at least 4, finite).
pub(crate) fn fit_checked(src: &[Point], dst: &[Point], params: &RansacParams) -> Option<Fit> {
    let n = src.len();
    let mut rng = SplitMix64(params.seed);
    let mut best: Option<(Homography, usize)> = None;
    let mut iterations = if n == 4 { 1 } else { params.max_iters };
    let mut i = 0;
    while i < iterations {
        i += 1;
        let Some(h) = draw_model(src, dst, &mut rng) else {
            continue;
        };
        let count = inlier_mask(&h, src, dst, params.threshold)
            .iter()
            .filter(|&&x| x)
            .count();
        if best.is_none_or(|(_, c)| count > c) {
            best = Some((h, count));
            let outliers = (n - count) as f64 / n as f64;
            iterations = update_iterations(params.confidence, outliers, 4, iterations);
        }
    }
    let (sample_model, count) = best?;
    if count < 4 {
        return None;
    }
    let mask = inlier_mask(&sample_model, src, dst, params.threshold);
    let (ins, outs): (Vec<Point>, Vec<Point>) = src
        .iter()
        .zip(dst)
        .zip(&mask)
        .filter(|(_, &m)| m)
        .map(|((p, q), _)| (*p, *q))
        .unzip();
    let mut h = solve(&ins, &outs).unwrap_or(sample_model);
    if params.refine_iters > 0 {
        h = refine(&h, &ins, &outs, params.refine_iters);
    }
    let inliers = inlier_mask(&h, src, dst, params.threshold);
    Some(Fit { h, inliers })
}

/// Model of one random non-degenerate 4-point sample (a few tries), or `None`.
fn draw_model(src: &[Point], dst: &[Point], rng: &mut SplitMix64) -> Option<Homography> {
    let n = src.len();
    for _ in 0..100 {
        let mut idx = [0usize; 4];
        for k in 0..4 {
            loop {
                let j = rng.below(n);
                if !idx[..k].contains(&j) {
                    idx[k] = j;
                    break;
                }
            }
        }
        let s = idx.map(|j| src[j]);
        let d = idx.map(|j| dst[j]);
        if let Some(h) = solve_four(&s, &d) {
            return Some(h);
        }
        if n == 4 {
            return None;
        }
    }
    None
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn truth() -> Homography {
        Homography::new(0.996, -0.087, 6.0, 0.087, 0.996, -4.0, 0.0, 0.0, 1.0)
    }

    /// 60 inliers with +-0.2 px noise and 60 gross outliers.
    fn data() -> (Vec<Point>, Vec<Point>, Vec<bool>) {
        let mut rng = SplitMix64(42);
        let (mut src, mut dst, mut is_inlier) = (vec![], vec![], vec![]);
        for i in 0..120 {
            let p = [rng.below(2000) as f64 / 10.0, rng.below(2000) as f64 / 10.0];
            let q = if i % 2 == 0 {
                let r = transform(&truth(), &p);
                let noise = |g: &mut SplitMix64| (g.below(401) as f64 - 200.0) / 1000.0;
                [r[0] + noise(&mut rng), r[1] + noise(&mut rng)]
            } else {
                [rng.below(2000) as f64 / 10.0, rng.below(2000) as f64 / 10.0]
            };
            src.push(p);
            dst.push(q);
            is_inlier.push(i % 2 == 0);
        }
        (src, dst, is_inlier)
    }

    #[test]
    fn recovers_a_known_homography_with_half_outliers() {
        let (src, dst, is_inlier) = data();
        let fit = find_homography(&src, &dst, &RansacParams::default())
            .unwrap()
            .unwrap();
        let err = crate::homography::mean_grid_error(&fit.h, &truth(), 200, 200);
        assert!(err < 0.1, "mean grid error {err}");
        for (i, (&got, &want)) in fit.inliers.iter().zip(&is_inlier).enumerate() {
            if want {
                assert!(got, "inlier {i} missed");
            }
        }
        assert!(fit.count() <= 64, "{} inliers", fit.count());
    }

    #[test]
    fn same_seed_same_result() {
        let (src, dst, _) = data();
        let params = RansacParams {
            refine_iters: 0,
            ..RansacParams::default()
        };
        let a = find_homography(&src, &dst, &params).unwrap();
        let b = find_homography(&src, &dst, &params).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn adaptive_iteration_formula() {
        // log(0.005) / log(1 - 0.5^4) = 82.4 -> 82
        assert_eq!(update_iterations(0.995, 0.5, 4, 2000), 82);
        // no outliers: a single sample is enough
        assert_eq!(update_iterations(0.995, 0.0, 4, 2000), 0);
        // hopeless: capped
        assert_eq!(update_iterations(0.995, 0.99, 4, 2000), 2000);
        let expected = ((1.0f64 - 0.99).ln() / (1.0 - 0.7f64.powi(4)).ln()).round() as usize;
        assert_eq!(update_iterations(0.99, 0.3, 4, 2000), expected);
    }

    #[test]
    fn bad_input_is_named() {
        let p = vec![[0.0, 0.0]; 3];
        assert_eq!(
            find_homography(&p, &p, &RansacParams::default())
                .unwrap_err()
                .argument,
            "src_pts"
        );
        let q = vec![[0.0, 0.0]; 5];
        assert_eq!(
            find_homography(&q, &p, &RansacParams::default())
                .unwrap_err()
                .argument,
            "dst_pts"
        );
        let mut r = q.clone();
        r[2][1] = f64::NAN;
        assert_eq!(
            find_homography(&q, &r, &RansacParams::default())
                .unwrap_err()
                .argument,
            "dst_pts"
        );
        let bad = |params: RansacParams| find_homography(&q, &q, &params).unwrap_err().argument;
        let p = RansacParams::default();
        assert_eq!(
            bad(RansacParams {
                threshold: 0.0,
                ..p
            }),
            "ransac_threshold"
        );
        assert_eq!(
            bad(RansacParams {
                threshold: f64::NAN,
                ..p
            }),
            "ransac_threshold"
        );
        assert_eq!(
            bad(RansacParams {
                confidence: 1.0,
                ..p
            }),
            "confidence"
        );
        assert_eq!(bad(RansacParams { max_iters: 0, ..p }), "max_iters");
    }

    #[test]
    fn points_of_an_n_by_2_array() {
        let data = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(
            points("src_pts", &[2, 2], &data).unwrap(),
            vec![[1.0, 2.0], [3.0, 4.0]]
        );
        let e = points("src_pts", &[4], &data).unwrap_err();
        assert_eq!(
            e.to_string(),
            "src_pts: expected an (N, 2) float64 array of points, got shape [4]"
        );
        assert!(points("dst_pts", &[1, 4], &data).is_err());
    }
}
