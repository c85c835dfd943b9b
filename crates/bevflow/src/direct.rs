//! Direct (photometric) refinement of a homography between two height images: inverse
//! compositional Gauss-Newton over every textured cell, Huber-weighted against moving
//! objects. Sparse corners give few, quantised constraints from which the 8 entries of a
//! general homography extrapolate poorly; the edges of every structure pin them down.

use nalgebra::{Matrix3, SMatrix, SVector};

use crate::homography::Homography;
use crate::image::Image;

type Vec8 = SVector<f32, 8>;
type Mat8 = SMatrix<f32, 8, 8>;

/// Options of [`refine_direct`].
#[derive(Debug, Clone, Copy)]
pub struct DirectParams {
    /// Gauss-Newton iterations at most (0: no refinement); it stops earlier once a step
    /// moves the grid by less than about 0.01 cell.
    pub iterations: usize,
    /// Cells whose squared gradient is below this are ignored (flat ground).
    pub min_gradient: f32,
    /// Most cells used (an even subsample beyond).
    pub max_cells: usize,
}

impl Default for DirectParams {
    fn default() -> Self {
        Self {
            iterations: 12,
            min_gradient: 0.01,
            max_cells: 2000,
        }
    }
}

/// One template cell: normalised position, value and steepest-descent row.
#[derive(Clone)]
struct Cell {
    x: f32,
    y: f32,
    value: f32,
    sd: Vec8,
}

/// `h` (pixels of `template`, mapping it onto `target`) refined so that
/// `target(H p) = template(p)` on the textured cells; `h` itself when too little texture
/// or when the refinement diverges.
pub fn refine_direct(
    template: &Image,
    gradients: &(Image, Image),
    target: &Image,
    h: &Homography,
    params: &DirectParams,
) -> Homography {
    let (rows, cols) = (template.rows, template.cols);
    if params.iterations == 0 || rows < 8 || cols < 8 {
        return *h;
    }
    // normalised coordinates: centre at the origin, half side 1
    let (cx, cy) = ((cols as f64 - 1.0) / 2.0, (rows as f64 - 1.0) / 2.0);
    let s = cx.max(cy);
    let n = Matrix3::new(1.0 / s, 0.0, -cx / s, 0.0, 1.0 / s, -cy / s, 0.0, 0.0, 1.0);
    let n_inv = Matrix3::new(s, 0.0, cx, 0.0, s, cy, 0.0, 0.0, 1.0);
    let cells = textured_cells(template, gradients, s as f32, params);
    if cells.len() < 64 {
        return *h;
    }
    let mut hn = n * h * n_inv;
    // coarse to fine: most steps on every fourth cell, the last ones on all of them
    let coarse: Vec<Cell> = cells.iter().step_by(4).cloned().collect();
    let stages = [(&coarse, COARSE_TOLERANCE), (&cells, FINE_TOLERANCE)];
    for (stage, tolerance) in stages {
        if stage.len() < 64 {
            continue;
        }
        let converged = crate::simd::vectorized(
            #[inline(always)]
            || gauss_newton(stage, target, &n_inv, &mut hn, params.iterations, tolerance),
        );
        if !converged {
            return *h;
        }
    }
    let out = n_inv * hn * n;
    out / out[(2, 2)]
}

/// Steps of normalised coordinates below which a stage has converged (0.1 and 0.02 cell
/// on a 200-cell grid).
const COARSE_TOLERANCE: f64 = 1e-3;
const FINE_TOLERANCE: f64 = 2e-4;

/// At most `iterations` Gauss-Newton steps of `hn` (normalised template -> normalised
/// target) on `cells`; false when the system is singular, too few cells fall inside the
/// target or the estimate diverges.
#[inline(always)]
fn gauss_newton(
    cells: &[Cell],
    target: &Image,
    n_inv: &Matrix3<f64>,
    hn: &mut Matrix3<f64>,
    iterations: usize,
    tolerance: f64,
) -> bool {
    let (rows, cols) = (target.rows, target.cols);
    // the Hessian of all cells at weight 1; each iteration takes off what the cells with a
    // smaller weight (Huber) or outside the target miss, usually a small part
    let mut full = Mat8::zeros();
    for cell in cells {
        full.syger(1.0, &cell.sd, &cell.sd, 1.0);
    }
    let mut errors = vec![0.0f32; cells.len()];
    let mut valid = vec![false; cells.len()];
    let mut scratch = Vec::with_capacity(cells.len());
    let mut scale = 0.0;
    for iteration in 0..iterations {
        let to_pixels = n_inv * *hn; // normalised template -> target pixels
        let m = to_pixels.map(|x| x as f32);
        for ((cell, e), ok) in cells.iter().zip(&mut errors).zip(&mut valid) {
            let w = m[(2, 0)] * cell.x + m[(2, 1)] * cell.y + m[(2, 2)];
            let u = (m[(0, 0)] * cell.x + m[(0, 1)] * cell.y + m[(0, 2)]) / w;
            let v = (m[(1, 0)] * cell.x + m[(1, 1)] * cell.y + m[(1, 2)]) / w;
            *ok = u >= 0.0 && v >= 0.0 && u <= (cols - 1) as f32 && v <= (rows - 1) as f32;
            *e = if *ok {
                target.sample_inside(v, u) - cell.value
            } else {
                0.0
            };
        }
        // the error scale settles within a few steps: estimated on the first three only
        if iteration < 3 {
            let Some(found) = robust_scale(&errors, &valid, &mut scratch) else {
                return false;
            };
            scale = found;
        }
        let k = 1.345 * scale;
        let mut hess = full;
        let mut grad = Vec8::zeros();
        for ((cell, &e), &ok) in cells.iter().zip(&errors).zip(&valid) {
            let w = if !ok {
                0.0
            } else if e.abs() <= k {
                1.0
            } else {
                k / e.abs()
            };
            if w < 1.0 {
                hess.syger(w - 1.0, &cell.sd, &cell.sd, 1.0);
            }
            grad.axpy(w * e, &cell.sd, 1.0);
        }
        let Some(step) = hess.cholesky().map(|c| c.solve(&grad)) else {
            return false;
        };
        let d = step.map(f64::from);
        let delta = Matrix3::new(
            1.0 + d[0],
            d[1],
            d[2],
            d[3],
            1.0 + d[4],
            d[5],
            d[6],
            d[7],
            1.0,
        );
        let Some(delta_inv) = delta.try_inverse() else {
            return false;
        };
        *hn *= delta_inv;
        *hn /= hn[(2, 2)];
        if !hn.iter().all(|x| x.is_finite()) {
            return false;
        }
        if d.norm() < tolerance {
            break;
        }
    }
    true
}

/// The textured cells of `template` (away from the border), evenly subsampled to at most
/// `params.max_cells`, with their steepest-descent rows in normalised coordinates.
fn textured_cells(
    template: &Image,
    (gu, gv): &(Image, Image),
    s: f32,
    params: &DirectParams,
) -> Vec<Cell> {
    let (rows, cols) = (template.rows, template.cols);
    let (cx, cy) = ((cols as f32 - 1.0) / 2.0, (rows as f32 - 1.0) / 2.0);
    let mut textured = Vec::new();
    for v in 2..rows - 2 {
        for i in v * cols + 2..(v + 1) * cols - 2 {
            if gu.data[i].powi(2) + gv.data[i].powi(2) >= params.min_gradient {
                textured.push(i as u32);
            }
        }
    }
    let stride = textured.len().div_ceil(params.max_cells.max(1)).max(1);
    textured
        .iter()
        .step_by(stride)
        .map(|&i| {
            let i = i as usize;
            let (x, y) = (((i % cols) as f32 - cx) / s, ((i / cols) as f32 - cy) / s);
            // gradient with respect to normalised coordinates
            let (a, b) = (gu.data[i] * s, gv.data[i] * s);
            let sd = Vec8::from_column_slice(&[
                a * x,
                a * y,
                a,
                b * x,
                b * y,
                b,
                -(a * x + b * y) * x,
                -(a * x + b * y) * y,
            ]);
            Cell {
                x,
                y,
                value: template.data[i],
                sd,
            }
        })
        .collect()
}

/// 1.4826 times the median absolute error of the valid cells (a floor against exact fits).
fn robust_scale(errors: &[f32], valid: &[bool], abs: &mut Vec<f32>) -> Option<f32> {
    abs.clear();
    abs.extend(
        errors
            .iter()
            .zip(valid)
            .filter(|(_, &ok)| ok)
            .map(|(e, _)| e.abs()),
    );
    if abs.len() < 64 {
        return None;
    }
    let mid = abs.len() / 2;
    let (_, median, _) = abs.select_nth_unstable_by(mid, f32::total_cmp);
    Some((1.4826 * *median).max(0.02))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::homography::{apply, mean_grid_error};

    /// Blurred boxes of several heights on a 64 x 64 image.
    fn template() -> Image {
        let (rows, cols) = (64, 64);
        let mut data = vec![1.0f32; rows * cols];
        for (v0, u0, dv, du, h) in [
            (8, 10, 9, 12, 7.0),
            (30, 6, 12, 8, 4.0),
            (20, 36, 14, 10, 9.0),
        ] {
            for v in v0..v0 + dv {
                for u in u0..u0 + du {
                    data[v * cols + u] = h;
                }
            }
        }
        Image { rows, cols, data }.blur().blur()
    }

    #[test]
    fn recovers_a_homography_from_a_rough_start() {
        let t = template();
        let truth = Homography::new(0.995, -0.06, 1.7, 0.06, 0.995, -1.2, 2e-4, -1e-4, 1.0);
        let inv = truth.try_inverse().unwrap();
        // target(H p) = template(p)
        let mut target = t.clone();
        for v in 0..t.rows {
            for u in 0..t.cols {
                let (x, y) = apply(&inv, u as f64, v as f64).unwrap();
                target.data[v * t.cols + u] = t.sample(y as f32, x as f32);
            }
        }
        let start = Homography::new(1.0, 0.0, 1.0, 0.0, 1.0, -0.5, 0.0, 0.0, 1.0);
        let params = DirectParams {
            iterations: 30,
            ..DirectParams::default()
        };
        let refined = refine_direct(&t, &t.gradients(), &target, &start, &params);
        let before = mean_grid_error(&start, &truth, 64, 64);
        let after = mean_grid_error(&refined, &truth, 64, 64);
        assert!(after < 0.05 && after < 0.1 * before, "{before} -> {after}");
    }

    #[test]
    fn flat_images_leave_the_start_alone() {
        let flat = Image {
            rows: 32,
            cols: 32,
            data: vec![3.0; 1024],
        };
        let start = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let out = refine_direct(
            &flat,
            &flat.gradients(),
            &flat,
            &start,
            &DirectParams::default(),
        );
        assert_eq!(out, start);
    }
}
