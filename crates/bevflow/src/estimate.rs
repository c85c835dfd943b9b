//! Homography between two height maps: tracked corners, then RANSAC; the identity with
//! ratio 0 when the maps carry too little structure or the fit is implausible for ego motion.

use crate::dlt::Point;
use crate::error::{InputError, Result};
use crate::homography::{apply, Homography};
use crate::matching::{Correspondence, MapPair, TrackParams};
use crate::ransac::{fit_checked, RansacParams};

/// Options of [`estimate_homography`].
#[derive(Debug, Clone, Copy)]
pub struct EstimateParams {
    pub ransac: RansacParams,
    pub track: TrackParams,
    /// Fewest inliers accepted.
    pub min_inliers: usize,
    /// Re-track every corner from the first fit and fit again (sharper, fewer lost tracks);
    /// skipped when the direct refinement runs, which supersedes it.
    pub guided_pass: bool,
    /// Final model: the general homography of the paper (default) or the rotation +
    /// translation closest to the RANSAC inliers (ego motion is rigid on a BEV grid).
    pub rigid: bool,
    /// Direct alignment of the height images after the homography fit (not for `rigid`).
    pub direct: crate::direct::DirectParams,
}

impl Default for EstimateParams {
    fn default() -> Self {
        Self {
            ransac: RansacParams {
                threshold: 1.0,
                ..RansacParams::default()
            },
            track: TrackParams::default(),
            min_inliers: 8,
            guided_pass: true,
            rigid: false,
            direct: crate::direct::DirectParams::default(),
        }
    }
}

impl EstimateParams {
    /// These options with the model named `model`: `"homography"` or `"rigid"`.
    pub fn with_model(self, model: &str) -> Result<Self> {
        let rigid = match model {
            "homography" => false,
            "rigid" => true,
            other => {
                return Err(InputError::new(
                    "model",
                    format!("expected \"homography\" or \"rigid\", got {other:?}"),
                ))
            }
        };
        Ok(Self { rigid, ..self })
    }

    /// Fails unless the options of the RANSAC fit are usable (see [`RansacParams::check`]).
    pub fn check(&self) -> Result<()> {
        self.ransac.check()
    }
}

/// `(rows, cols)` of the height maps `h0` and `h1` of the shapes given: both `(X, Y)`, alike.
pub fn map_size(h0: &[usize], h1: &[usize]) -> Result<(usize, usize)> {
    let [rows, cols] = *h0 else {
        return Err(InputError::new(
            "h0",
            format!("expected a uint8 height map of shape (X, Y), got shape {h0:?}"),
        ));
    };
    if h1 != h0 {
        return Err(InputError::new(
            "h1",
            format!("expected the shape of h0 {h0:?}, got {h1:?}"),
        ));
    }
    Ok((rows, cols))
}

/// Homography from height map `h0` to `h1` (`rows x cols`) and its inlier ratio.
pub fn estimate_homography(
    h0: &[u8],
    h1: &[u8],
    rows: usize,
    cols: usize,
    params: &EstimateParams,
) -> Result<(Homography, f64)> {
    if rows == 0 || cols == 0 || Some(h0.len()) != rows.checked_mul(cols) {
        return Err(InputError::new(
            "h0",
            format!("expected a non-empty ({rows}, {cols}) height map"),
        ));
    }
    if h1.len() != h0.len() {
        return Err(InputError::new(
            "h1",
            format!("expected the shape of h0, ({rows}, {cols})"),
        ));
    }
    params.check()?;
    Ok(estimate_checked(h0, h1, rows, cols, params))
}

/// [`estimate_homography`] of maps and options already checked.
pub(crate) fn estimate_checked(
    h0: &[u8],
    h1: &[u8],
    rows: usize,
    cols: usize,
    params: &EstimateParams,
) -> (Homography, f64) {
    let pair = MapPair::new(h0, h1, rows, cols, &params.track);
    let none = (Homography::identity(), 0.0);
    // the strongest corners first; all of them when those are not enough
    let all = TrackParams {
        first_pass: usize::MAX,
        ..params.track
    };
    let first = fit(&pair.correspondences(&params.track, None), params)
        .or_else(|| fit(&pair.correspondences(&all, None), params));
    let Some((mut h, mut ratio)) = first else {
        return none;
    };
    let direct = !params.rigid && params.direct.iterations > 0;
    if params.guided_pass && !direct {
        if let Some(better) = fit(&pair.correspondences(&params.track, Some(&h)), params) {
            (h, ratio) = better;
        }
    }
    if direct {
        h = pair.refine_direct(&h, &params.direct);
    }
    if !plausible(&h, rows, cols) {
        return none;
    }
    (h, ratio)
}

/// RANSAC on the correspondences (then the rigid fit on the inliers when asked); `None`
/// when too few inliers. The tracks are finite, one `dst` per `src`.
fn fit(matches: &[Correspondence], params: &EstimateParams) -> Option<(Homography, f64)> {
    if matches.len() < params.min_inliers.max(4) {
        return None;
    }
    let src: Vec<Point> = matches.iter().map(|m| m.src).collect();
    let dst: Vec<Point> = matches.iter().map(|m| m.dst).collect();
    let found = fit_checked(&src, &dst, &params.ransac)?;
    let count = found.count();
    if count < params.min_inliers {
        return None;
    }
    let h = if params.rigid {
        let pick = |points: &[Point]| -> Vec<Point> {
            points
                .iter()
                .zip(&found.inliers)
                .filter(|(_, &m)| m)
                .map(|(p, _)| *p)
                .collect()
        };
        rigid_fit(&pick(&src), &pick(&dst)).unwrap_or(found.h)
    } else {
        found.h
    };
    Some((h, count as f64 / matches.len() as f64))
}

/// Least-squares rotation + translation from `src` to `dst` (2-D Procrustes).
pub fn rigid_fit(src: &[Point], dst: &[Point]) -> Option<Homography> {
    let n = src.len() as f64;
    if src.len() < 2 || src.len() != dst.len() {
        return None;
    }
    let mean = |p: &[Point]| {
        p.iter()
            .fold([0.0, 0.0], |a, q| [a[0] + q[0] / n, a[1] + q[1] / n])
    };
    let (cs, cd) = (mean(src), mean(dst));
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (p, q) in src.iter().zip(dst) {
        let (a, b) = ([p[0] - cs[0], p[1] - cs[1]], [q[0] - cd[0], q[1] - cd[1]]);
        sxx += a[0] * b[0] + a[1] * b[1];
        sxy += a[0] * b[1] - a[1] * b[0];
    }
    if sxx.abs() + sxy.abs() < 1e-12 {
        return None;
    }
    let angle = sxy.atan2(sxx);
    let (s, c) = angle.sin_cos();
    let t = [
        cd[0] - (c * cs[0] - s * cs[1]),
        cd[1] - (s * cs[0] + c * cs[1]),
    ];
    Some(Homography::new(c, -s, t[0], s, c, t[1], 0.0, 0.0, 1.0))
}

/// Whether `h` looks like the motion of a ground vehicle between two frames: nearly
/// rigid (singular values of the linear part near 1), small perspective, the grid centre
/// staying within one grid side.
pub fn plausible(h: &Homography, rows: usize, cols: usize) -> bool {
    let side = rows.max(cols) as f64;
    let linear = h.fixed_view::<2, 2>(0, 0).into_owned();
    let sv = linear.singular_values();
    let (smax, smin) = (sv.max(), sv.min());
    let perspective = (h[(2, 0)].abs() + h[(2, 1)].abs()) * side;
    let (cu, cv) = ((cols as f64 - 1.0) / 2.0, (rows as f64 - 1.0) / 2.0);
    let moved = apply(h, cu, cv).map(|(u, v)| (u - cu).hypot(v - cv));
    h.iter().all(|x| x.is_finite())
        && smin > 0.75
        && smax < 1.33
        && perspective < 0.1
        && moved.is_some_and(|d| d < side)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::homography::mean_grid_error;

    /// A 96 x 96 map with boxes, and the same scene rotated by `angle` about the centre and
    /// shifted by `(du, dv)` cells, resampled by nearest neighbour.
    fn scene(angle: f64, du: f64, dv: f64) -> (Vec<u8>, Vec<u8>, Homography) {
        let n = 96usize;
        let c = (n as f64 - 1.0) / 2.0;
        let height = |u: f64, v: f64| -> u8 {
            let specs = [
                (10., 12., 8., 14., 7u8),
                (50., 20., 10., 6., 4),
                (30., 60., 12., 9., 12),
                (70., 70., 7., 15., 9),
                (20., 40., 5., 5., 5),
                (60., 45., 9., 9., 14),
            ];
            for (v0, u0, dv, du, h) in specs {
                if v >= v0 && v < v0 + dv && u >= u0 && u < u0 + du {
                    return h;
                }
            }
            1
        };
        let (s, co) = angle.sin_cos();
        // forward map: p' = R (p - c) + c + t
        let h = Homography::new(
            co,
            -s,
            c - co * c + s * c + du,
            s,
            co,
            c - s * c - co * c + dv,
            0.0,
            0.0,
            1.0,
        );
        let inv = h.try_inverse().unwrap();
        let mut a = vec![0u8; n * n];
        let mut b = vec![0u8; n * n];
        for v in 0..n {
            for u in 0..n {
                a[v * n + u] = height(u as f64, v as f64);
                let (us, vs) = apply(&inv, u as f64, v as f64).unwrap();
                b[v * n + u] = height(us.round(), vs.round());
            }
        }
        (a, b, h)
    }

    #[test]
    fn recovers_rotation_and_translation() {
        let (a, b, truth) = scene(0.06, 3.0, -2.0);
        for rigid in [false, true] {
            let params = EstimateParams {
                rigid,
                ..EstimateParams::default()
            };
            let (h, ratio) = estimate_homography(&a, &b, 96, 96, &params).unwrap();
            let err = mean_grid_error(&h, &truth, 96, 96);
            assert!(
                err < 0.5,
                "rigid {rigid}: grid error {err}, ratio {ratio}, h {h}"
            );
            assert!(ratio > 0.3);
        }
    }

    #[test]
    fn rigid_fit_recovers_a_rotation() {
        let (s, c) = 0.2f64.sin_cos();
        let truth = Homography::new(c, -s, 3.0, s, c, -1.0, 0.0, 0.0, 1.0);
        let src: Vec<Point> = (0..10).map(|i| [i as f64 * 7.0, (i * i) as f64]).collect();
        let dst: Vec<Point> = src
            .iter()
            .map(|p| apply(&truth, p[0], p[1]).map(|(u, v)| [u, v]).unwrap())
            .collect();
        let h = rigid_fit(&src, &dst).unwrap();
        assert!((h - truth).abs().max() < 1e-9);
    }

    #[test]
    fn flat_maps_give_identity_and_zero() {
        let flat = vec![1u8; 64 * 64];
        let (h, ratio) =
            estimate_homography(&flat, &flat, 64, 64, &EstimateParams::default()).unwrap();
        assert_eq!(h, Homography::identity());
        assert_eq!(ratio, 0.0);
    }

    #[test]
    fn bad_maps_and_options_are_named_even_without_structure() {
        let flat = vec![1u8; 64];
        let p = EstimateParams::default();
        let e = |r, c, a: &[u8], b: &[u8], p: &EstimateParams| {
            estimate_homography(a, b, r, c, p).unwrap_err().argument
        };
        assert_eq!(e(8, 9, &flat, &flat, &p), "h0");
        assert_eq!(e(8, 8, &flat, &flat[..63], &p), "h1");
        let mut zero = p;
        zero.ransac.threshold = 0.0;
        // flat maps fit nothing: the threshold is checked before any fit
        assert_eq!(e(8, 8, &flat, &flat, &zero), "ransac_threshold");
    }

    #[test]
    fn models_by_name_and_map_shapes() {
        let p = EstimateParams::default();
        assert!(p.with_model("rigid").unwrap().rigid);
        assert!(!p.with_model("homography").unwrap().rigid);
        let e = p.with_model("affine").unwrap_err();
        assert_eq!(
            e.to_string(),
            "model: expected \"homography\" or \"rigid\", got \"affine\""
        );
        assert_eq!(map_size(&[4, 5], &[4, 5]).unwrap(), (4, 5));
        assert_eq!(map_size(&[4, 5, 1], &[4, 5, 1]).unwrap_err().argument, "h0");
        let e = map_size(&[8, 8], &[4, 8]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "h1: expected the shape of h0 [8, 8], got [4, 8]"
        );
    }

    #[test]
    fn implausible_motions_are_refused() {
        assert!(plausible(&Homography::identity(), 50, 50));
        let zoom = Homography::new(2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 1.0);
        assert!(!plausible(&zoom, 50, 50));
        let far = Homography::new(1.0, 0.0, 80.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        assert!(!plausible(&far, 50, 50));
    }
}
