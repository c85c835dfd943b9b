//! Corner selection on a height image: Shi-Tomasi minimum eigenvalue of the structure tensor,
//! one best cell per bucket so that corners spread over the map, flat ground ignored.

use crate::image::Image;

/// A selected corner at integer cell `(u, v)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corner {
    pub u: usize,
    pub v: usize,
    pub score: f32,
}

/// Parameters of the corner selection.
#[derive(Debug, Clone, Copy)]
pub struct CornerParams {
    /// Most corners returned (best first).
    pub max_corners: usize,
    /// Side of the buckets that keep one corner each.
    pub spacing: usize,
    /// Corners closer than this to the border are skipped (the tracker's window must fit).
    pub border: usize,
    /// Corners scoring under `quality` times the best score are dropped.
    pub quality: f32,
    /// Absolute score floor, in squared height units (flat ground scores 0).
    pub min_score: f32,
}

impl Default for CornerParams {
    fn default() -> Self {
        Self {
            max_corners: 160,
            spacing: 6,
            border: 4,
            quality: 0.02,
            min_score: 1e-3,
        }
    }
}

/// Minimum-eigenvalue map of the 5 x 5 structure tensor of `img` (0 within 2 cells of the
/// border), from its gradients `(gu, gv)` (see [`Image::gradients`]).
pub fn min_eigenvalues(img: &Image, (gu, gv): &(Image, Image)) -> Vec<f32> {
    const R: usize = 2;
    let (rows, cols) = (img.rows, img.cols);
    let mut guu = Vec::with_capacity(rows * cols);
    let mut guv = Vec::with_capacity(rows * cols);
    let mut gvv = Vec::with_capacity(rows * cols);
    for (&a, &b) in gu.data.iter().zip(&gv.data) {
        guu.push(a * a);
        guv.push(a * b);
        gvv.push(b * b);
    }
    let (guu, guv, gvv) = (
        box_sum(&guu, rows, cols, R),
        box_sum(&guv, rows, cols, R),
        box_sum(&gvv, rows, cols, R),
    );
    guu.iter()
        .zip(&guv)
        .zip(&gvv)
        .map(|((&a, &b), &c)| {
            let half_trace = 0.5 * (a + c);
            let d = 0.5 * (a - c);
            (half_trace - (d * d + b * b).sqrt()).max(0.0)
        })
        .collect()
}

/// Sum over the `(2r + 1)^2` window around each pixel (running sums); 0 where the window
/// leaves the image.
fn box_sum(data: &[f32], rows: usize, cols: usize, r: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; rows * cols];
    if rows <= 2 * r || cols <= 2 * r {
        return out;
    }
    let side = 2 * r + 1;
    // vertical sums of `side` rows, for every output row
    let mut column_sums = vec![0.0f32; cols];
    for row in data.chunks_exact(cols).take(side) {
        for (s, x) in column_sums.iter_mut().zip(row) {
            *s += x;
        }
    }
    for v in r..rows - r {
        if v > r {
            let (old, new) = (
                &data[(v - r - 1) * cols..][..cols],
                &data[(v + r) * cols..][..cols],
            );
            for ((s, o), n) in column_sums.iter_mut().zip(old).zip(new) {
                *s += n - o;
            }
        }
        let out_row = &mut out[v * cols..(v + 1) * cols];
        for (u, window) in column_sums.windows(side).enumerate() {
            out_row[u + r] = window.iter().sum();
        }
    }
    out
}

/// Best corners of `img` whose gradients are `gradients`, best first.
pub fn corners(img: &Image, gradients: &(Image, Image), params: &CornerParams) -> Vec<Corner> {
    let scores = min_eigenvalues(img, gradients);
    let (rows, cols) = (img.rows, img.cols);
    let border = params.border.max(2);
    if rows <= 2 * border || cols <= 2 * border {
        return Vec::new();
    }
    let spacing = params.spacing.max(1);
    let mut found = Vec::new();
    for bv in (border..rows - border).step_by(spacing) {
        for bu in (border..cols - border).step_by(spacing) {
            let mut best = Corner {
                u: 0,
                v: 0,
                score: 0.0,
            };
            for v in bv..(bv + spacing).min(rows - border) {
                for u in bu..(bu + spacing).min(cols - border) {
                    let score = scores[v * cols + u];
                    if score > best.score {
                        best = Corner { u, v, score };
                    }
                }
            }
            if best.score > params.min_score {
                found.push(best);
            }
        }
    }
    let top = found.iter().map(|c| c.score).fold(0.0f32, f32::max);
    found.retain(|c| c.score >= params.quality * top);
    found.sort_by(|a, b| b.score.total_cmp(&a.score));
    found.truncate(params.max_corners);
    found
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn square(rows: usize, cols: usize, v0: usize, u0: usize, side: usize) -> Image {
        let mut data = vec![1.0f32; rows * cols];
        for v in v0..v0 + side {
            for u in u0..u0 + side {
                data[v * cols + u] = 9.0;
            }
        }
        Image { rows, cols, data }.blur()
    }

    #[test]
    fn flat_map_has_no_corners() {
        let img = Image {
            rows: 32,
            cols: 32,
            data: vec![2.0; 1024],
        };
        assert!(corners(&img, &img.gradients(), &CornerParams::default()).is_empty());
    }

    #[test]
    fn corners_of_a_square_are_found() {
        let img = square(40, 40, 12, 15, 10);
        let found = corners(
            &img,
            &img.gradients(),
            &CornerParams {
                spacing: 3,
                ..CornerParams::default()
            },
        );
        for (v, u) in [(12, 15), (12, 24), (21, 15), (21, 24)] {
            let near = found
                .iter()
                .any(|c| c.v.abs_diff(v) <= 2 && c.u.abs_diff(u) <= 2);
            assert!(near, "corner ({v}, {u}) missing from {found:?}");
        }
    }

    #[test]
    fn box_sum_matches_a_direct_sum() {
        let (rows, cols) = (9, 11);
        let data: Vec<f32> = (0..rows * cols).map(|i| ((i * 7) % 5) as f32).collect();
        let fast = box_sum(&data, rows, cols, 2);
        for v in 2..rows - 2 {
            for u in 2..cols - 2 {
                let direct: f32 = (v - 2..=v + 2)
                    .flat_map(|w| (u - 2..=u + 2).map(move |x| (w, x)))
                    .map(|(w, x)| data[w * cols + x])
                    .sum();
                assert!((fast[v * cols + u] - direct).abs() < 1e-4);
            }
        }
        assert_eq!(fast[0], 0.0);
    }

    #[test]
    fn straight_edges_score_low() {
        let img = square(40, 40, 5, 5, 30);
        let scores = min_eigenvalues(&img, &img.gradients());
        // middle of the top edge vs the top-left corner
        assert!(scores[5 * 40 + 20] < 0.1 * scores[5 * 40 + 5]);
    }
}
