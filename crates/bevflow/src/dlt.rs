//! Direct linear transform: homographies from point correspondences, on normalised points
//! (centroid at the origin, mean distance sqrt 2; Hartley's normalisation).

use nalgebra::{Matrix3, SMatrix, SVector, SymmetricEigen};

use crate::homography::Homography;

/// A point `(u, v)`.
pub type Point = [f64; 2];

/// The similarity that normalises `points`, or `None` when they all coincide.
pub fn normalising_transform(points: &[Point]) -> Option<Matrix3<f64>> {
    let n = points.len() as f64;
    let (cu, cv) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p[0], b + p[1]));
    let (cu, cv) = (cu / n, cv / n);
    let mean = points
        .iter()
        .map(|p| (p[0] - cu).hypot(p[1] - cv))
        .sum::<f64>()
        / n;
    if mean <= f64::EPSILON * (1.0 + cu.abs() + cv.abs()) {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean;
    Some(Matrix3::new(
        s,
        0.0,
        -s * cu,
        0.0,
        s,
        -s * cv,
        0.0,
        0.0,
        1.0,
    ))
}

/// `t` applied to `p`.
#[inline]
pub fn transform(t: &Matrix3<f64>, p: &Point) -> Point {
    let w = t[(2, 0)] * p[0] + t[(2, 1)] * p[1] + t[(2, 2)];
    [
        (t[(0, 0)] * p[0] + t[(0, 1)] * p[1] + t[(0, 2)]) / w,
        (t[(1, 0)] * p[0] + t[(1, 1)] * p[1] + t[(1, 2)]) / w,
    ]
}

/// `T_dst^-1 h T_src`, scaled to `h[2, 2] == 1`; `None` when not finite or `h[2, 2]` vanishes.
pub fn denormalise(
    h: &Homography,
    t_src: &Matrix3<f64>,
    t_dst: &Matrix3<f64>,
) -> Option<Homography> {
    let full = t_dst.try_inverse()? * h * t_src;
    let scale = full[(2, 2)];
    if scale.abs() < 1e-12 {
        return None;
    }
    let full = full / scale;
    full.iter().all(|x| x.is_finite()).then_some(full)
}

/// Whether any three of the four points are (nearly) collinear.
pub fn has_collinear_triple(points: &[Point; 4]) -> bool {
    const TRIPLES: [[usize; 3]; 4] = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]];
    TRIPLES.iter().any(|&[a, b, c]| {
        let (d1, d2) = (
            [points[b][0] - points[a][0], points[b][1] - points[a][1]],
            [points[c][0] - points[a][0], points[c][1] - points[a][1]],
        );
        let cross = (d1[0] * d2[1] - d1[1] * d2[0]).abs();
        cross <= 1e-7 * (d1[0].abs() + d1[1].abs() + d2[0].abs() + d2[1].abs()).powi(2)
    })
}

/// Exact homography through four correspondences (8 x 8 solve with `h[2, 2] = 1`, on
/// normalised points); `None` for degenerate samples.
pub fn solve_four(src: &[Point; 4], dst: &[Point; 4]) -> Option<Homography> {
    if has_collinear_triple(src) || has_collinear_triple(dst) {
        return None;
    }
    let t_src = normalising_transform(src)?;
    let t_dst = normalising_transform(dst)?;
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let [x, y] = transform(&t_src, &src[i]);
        let [u, v] = transform(&t_dst, &dst[i]);
        let (r0, r1) = (2 * i, 2 * i + 1);
        a.row_mut(r0)
            .copy_from_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]);
        a.row_mut(r1)
            .copy_from_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]);
        b[r0] = u;
        b[r1] = v;
    }
    let h = a.lu().solve(&b)?;
    let hn = Homography::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0);
    denormalise(&hn, &t_src, &t_dst)
}

/// Least-squares homography through `n >= 4` correspondences: the eigenvector of the
/// smallest eigenvalue of `A^T A` on normalised points. `None` for degenerate input.
pub fn solve(src: &[Point], dst: &[Point]) -> Option<Homography> {
    if src.len() < 4 || src.len() != dst.len() {
        return None;
    }
    let t_src = normalising_transform(src)?;
    let t_dst = normalising_transform(dst)?;
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (p, q) in src.iter().zip(dst) {
        let [x, y] = transform(&t_src, p);
        let [u, v] = transform(&t_dst, q);
        let rows = [
            SVector::<f64, 9>::from_column_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u]),
            SVector::<f64, 9>::from_column_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, -v]),
        ];
        for r in &rows {
            ata += r * r.transpose();
        }
    }
    let eigen = SymmetricEigen::new(ata);
    let smallest = eigen.eigenvalues.imin();
    let h = eigen.eigenvectors.column(smallest);
    let hn = Homography::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
    denormalise(&hn, &t_src, &t_dst)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::homography::apply;

    fn known() -> Homography {
        Homography::new(0.98, -0.17, 12.0, 0.16, 1.01, -7.5, 1e-4, -2e-4, 1.0)
    }

    fn project(h: &Homography, points: &[Point]) -> Vec<Point> {
        points
            .iter()
            .map(|p| apply(h, p[0], p[1]).map(|(u, v)| [u, v]).unwrap())
            .collect()
    }

    #[test]
    fn four_points_recover_the_homography_exactly() {
        let src = [[10.0, 12.0], [150.0, 20.0], [140.0, 180.0], [5.0, 170.0]];
        let dst: [Point; 4] = project(&known(), &src).try_into().unwrap();
        let h = solve_four(&src, &dst).unwrap();
        assert!((h - known()).abs().max() < 1e-9, "{h}");
    }

    #[test]
    fn many_noise_free_points_recover_the_homography_exactly() {
        let src: Vec<Point> = (0..30)
            .map(|i| [(i * 37 % 200) as f64, (i * 53 % 190) as f64 + 0.5])
            .collect();
        let dst = project(&known(), &src);
        let h = solve(&src, &dst).unwrap();
        assert!((h - known()).abs().max() < 1e-9, "{h}");
    }

    #[test]
    fn collinear_samples_are_refused() {
        let src = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [5.0, 0.0]];
        let dst = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]];
        assert!(solve_four(&src, &dst).is_none());
        assert!(normalising_transform(&[[3.0, 3.0]; 4]).is_none());
    }
}
