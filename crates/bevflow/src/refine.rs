//! Levenberg-Marquardt refinement of a homography on its inliers: minimises the sum of
//! squared forward reprojection errors over the 8 entries (`h[2, 2] = 1`), on normalised
//! points for conditioning.

use nalgebra::{SMatrix, SVector};

use crate::dlt::{denormalise, normalising_transform, transform, Point};
use crate::homography::Homography;

type Params = SVector<f64, 8>;

fn to_params(h: &Homography) -> Params {
    Params::from_column_slice(&[
        h[(0, 0)],
        h[(0, 1)],
        h[(0, 2)],
        h[(1, 0)],
        h[(1, 1)],
        h[(1, 2)],
        h[(2, 0)],
        h[(2, 1)],
    ])
}

fn from_params(p: &Params) -> Homography {
    Homography::new(p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], 1.0)
}

/// Sum of squared reprojection errors of `h` on the correspondences.
pub fn cost(h: &Homography, src: &[Point], dst: &[Point]) -> f64 {
    src.iter()
        .zip(dst)
        .map(|(p, q)| {
            let r = transform(h, p);
            (r[0] - q[0]).powi(2) + (r[1] - q[1]).powi(2)
        })
        .sum()
}

/// `J^T J` and `J^T r` of the reprojection residuals at `p`.
fn normal_equations(p: &Params, src: &[Point], dst: &[Point]) -> (SMatrix<f64, 8, 8>, Params) {
    let mut jtj = SMatrix::<f64, 8, 8>::zeros();
    let mut jtr = Params::zeros();
    for (s, d) in src.iter().zip(dst) {
        let [x, y] = *s;
        let w = p[6] * x + p[7] * y + 1.0;
        if w.abs() < 1e-12 {
            continue;
        }
        let pu = (p[0] * x + p[1] * y + p[2]) / w;
        let pv = (p[3] * x + p[4] * y + p[5]) / w;
        let ju = Params::from_column_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -pu * x, -pu * y]) / w;
        let jv = Params::from_column_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -pv * x, -pv * y]) / w;
        jtj += ju * ju.transpose() + jv * jv.transpose();
        jtr += ju * (pu - d[0]) + jv * (pv - d[1]);
    }
    (jtj, jtr)
}

/// `h` refined by at most `iterations` Levenberg-Marquardt steps; `h` itself when nothing
/// improves it or the points are degenerate.
pub fn refine(h: &Homography, src: &[Point], dst: &[Point], iterations: usize) -> Homography {
    let (Some(t_src), Some(t_dst)) = (normalising_transform(src), normalising_transform(dst))
    else {
        return *h;
    };
    let Some(t_src_inv) = t_src.try_inverse() else {
        return *h;
    };
    let hn = t_dst * h * t_src_inv;
    if hn[(2, 2)].abs() < 1e-12 {
        return *h;
    }
    let src_n: Vec<Point> = src.iter().map(|p| transform(&t_src, p)).collect();
    let dst_n: Vec<Point> = dst.iter().map(|p| transform(&t_dst, p)).collect();
    let mut p = to_params(&(hn / hn[(2, 2)]));
    let mut current = cost(&from_params(&p), &src_n, &dst_n);
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        let (jtj, jtr) = normal_equations(&p, &src_n, &dst_n);
        let mut damped = jtj;
        for i in 0..8 {
            damped[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&(-jtr))) else {
            lambda *= 10.0;
            continue;
        };
        let candidate = p + step;
        let trial = cost(&from_params(&candidate), &src_n, &dst_n);
        if trial.is_finite() && trial < current {
            let gain = current - trial;
            p = candidate;
            current = trial;
            lambda = (lambda / 10.0).max(1e-12);
            if gain <= 1e-15 * (1.0 + current) {
                break;
            }
        } else {
            lambda *= 10.0;
        }
    }
    denormalise(&from_params(&p), &t_src, &t_dst).unwrap_or(*h)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::dlt::solve;

    #[test]
    fn refinement_lowers_the_reprojection_cost() {
        let truth = Homography::new(1.0, -0.1, 4.0, 0.1, 1.0, -3.0, 2e-4, 1e-4, 1.0);
        let src: Vec<Point> = (0..40)
            .map(|i| [(i * 29 % 100) as f64, (i * 31 % 90) as f64])
            .collect();
        // deterministic pseudo-noise of +-0.3 px
        let dst: Vec<Point> = src
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let q = transform(&truth, p);
                let n = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
                [q[0] + 0.6 * n, q[1] - 0.6 * n]
            })
            .collect();
        let start = solve(&src, &dst).unwrap();
        let refined = refine(&start, &src, &dst, 10);
        assert!(cost(&refined, &src, &dst) <= cost(&start, &src, &dst));
        let perturbed = start + Homography::new(0.0, 0.0, 0.7, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0);
        let fixed = refine(&perturbed, &src, &dst, 10);
        assert!(cost(&fixed, &src, &dst) < 1.0001 * cost(&refined, &src, &dst));
    }
}
