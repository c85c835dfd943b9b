//! Correspondences between two height maps: corners of the first tracked into the second by
//! pyramidal Lucas-Kanade, started from a coarse global shift, kept when the backward track
//! returns to the start.

use crate::features::{corners, CornerParams};
use crate::image::{floor, pyramid, Image};

/// Parameters of the tracker.
#[derive(Debug, Clone, Copy)]
pub struct TrackParams {
    /// Half side of the square window (at most 4).
    pub radius: usize,
    /// Pyramid levels at most, counted from the finest tracked one (the coarsest side
    /// stays >= 12).
    pub levels: usize,
    /// Finest level tracked on maps whose sides are all >= 192: 0 (full resolution) or 1
    /// (half resolution, 4x cheaper; the sub-cell Lucas-Kanade estimate keeps the precision).
    /// Smaller maps are tracked at full resolution.
    pub finest_level: usize,
    /// Gauss-Newton iterations per level at most.
    pub iterations: usize,
    /// Largest global shift searched on the coarsest level, in its cells.
    pub search: isize,
    /// Corners tracked (strongest first) before a guide homography is known.
    pub first_pass: usize,
    /// Largest forward-backward disagreement kept, in cells.
    pub max_fb_error: f32,
    pub corners: CornerParams,
}

impl Default for TrackParams {
    fn default() -> Self {
        Self {
            radius: 3,
            levels: 3,
            finest_level: 1,
            iterations: 10,
            search: 4,
            first_pass: 48,
            max_fb_error: 0.5,
            corners: CornerParams::default(),
        }
    }
}

/// One correspondence, `(u, v)` in the first map to `(u, v)` in the second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub src: [f64; 2],
    pub dst: [f64; 2],
}

/// A pyramid with the gradients of every level.
struct Levels {
    images: Vec<Image>,
    gradients: Vec<(Image, Image)>,
}

impl Levels {
    /// The blurred pyramid of `heights` from level `finest` (0 or 1) up.
    fn new(heights: &[u8], rows: usize, cols: usize, levels: usize, finest: usize) -> Self {
        let base = if finest == 0 {
            Image::from_heights(heights, rows, cols).blur()
        } else {
            Image::from_heights(heights, rows, cols).downsample()
        };
        let images = pyramid(base, levels, 12);
        let gradients = images.iter().map(Image::gradients).collect();
        Self { images, gradients }
    }
}

/// Two height maps ready for tracking: their pyramids and the corners of the first.
pub struct MapPair {
    first: Levels,
    second: Levels,
    /// Cells of the full map per cell of the finest tracked level (the binomial pyramid keeps
    /// cell 0 at cell 0, so `full = unit * level`).
    unit: f32,
    corners: Vec<[f32; 2]>,
}

impl MapPair {
    /// Pyramids of `h0` and `h1` (both `rows x cols`, row-major) and the corners of `h0`.
    pub fn new(h0: &[u8], h1: &[u8], rows: usize, cols: usize, params: &TrackParams) -> Self {
        let finest = if rows.min(cols) >= 192 {
            params.finest_level.min(1)
        } else {
            0
        };
        let first = Levels::new(h0, rows, cols, params.levels, finest);
        let second = Levels::new(h1, rows, cols, params.levels, finest);
        let corners = corners(&first.images[0], &first.gradients[0], &params.corners)
            .iter()
            .map(|c| [c.u as f32, c.v as f32])
            .collect();
        Self {
            first,
            second,
            unit: (1u32 << finest) as f32,
            corners,
        }
    }

    /// `h` (full-map pixels) refined by direct alignment of the finest tracked levels.
    pub fn refine_direct(
        &self,
        h: &crate::homography::Homography,
        params: &crate::direct::DirectParams,
    ) -> crate::homography::Homography {
        let unit = f64::from(self.unit);
        let to_level =
            nalgebra::Matrix3::new(1.0 / unit, 0.0, 0.0, 0.0, 1.0 / unit, 0.0, 0.0, 0.0, 1.0);
        let to_full = nalgebra::Matrix3::new(unit, 0.0, 0.0, 0.0, unit, 0.0, 0.0, 0.0, 1.0);
        let level = to_level * h * to_full;
        let refined = crate::direct::refine_direct(
            &self.first.images[0],
            &self.first.gradients[0],
            &self.second.images[0],
            &level,
            params,
        );
        let full = to_full * refined * to_level;
        full / full[(2, 2)]
    }

    /// Corners tracked from the first map into the second. Without `guide` the tracks start
    /// from a global shift on the coarsest level and only the `params.first_pass` strongest
    /// corners are tracked; with it, every corner starts where `guide` (full-map pixels)
    /// sends it and only the finest level is used.
    pub fn correspondences(
        &self,
        params: &TrackParams,
        guide: Option<&crate::homography::Homography>,
    ) -> Vec<Correspondence> {
        let (first, second) = (&self.first, &self.second);
        let top = first.images.len() - 1;
        let global = if guide.is_none() {
            let shift = global_shift(&first.images[top], &second.images[top], params.search);
            let scale = (1usize << top) as f32;
            [shift[0] as f32 * scale, shift[1] as f32 * scale]
        } else {
            [0.0, 0.0] // unused: every track starts from the guide
        };
        let unit = self.unit;
        let mut out = Vec::new();
        let count = if guide.is_some() {
            self.corners.len()
        } else {
            params.first_pass
        };
        for &p in self.corners.iter().take(count) {
            let (start, levels) = match guide {
                None => (global, usize::MAX),
                Some(h) => {
                    let (pu, pv) = (f64::from(unit * p[0]), f64::from(unit * p[1]));
                    let Some((u, v)) = crate::homography::apply(h, pu, pv) else {
                        continue;
                    };
                    let level = |x: f64| x as f32 / unit;
                    ([level(u) - p[0], level(v) - p[1]], 1)
                }
            };
            let Some(d) = track(first, second, p, start, levels, params) else {
                continue;
            };
            let q = [p[0] + d[0], p[1] + d[1]];
            let q_cell = [q[0].round(), q[1].round()];
            let back_levels = levels.min(1);
            let Some(b) = track(second, first, q_cell, [-d[0], -d[1]], back_levels, params) else {
                continue;
            };
            let back = [q_cell[0] + b[0], q_cell[1] + b[1]];
            let fb = ((back[0] - p[0]).powi(2) + (back[1] - p[1]).powi(2)).sqrt();
            if fb <= params.max_fb_error {
                let full = |x: f32| f64::from(unit * x);
                out.push(Correspondence {
                    src: [full(p[0]), full(p[1])],
                    dst: [full(q[0]), full(q[1])],
                });
            }
        }
        out
    }
}

/// Correspondences from height map `h0` to `h1` (both `rows x cols`, row-major).
pub fn correspondences(
    h0: &[u8],
    h1: &[u8],
    rows: usize,
    cols: usize,
    params: &TrackParams,
) -> Vec<Correspondence> {
    MapPair::new(h0, h1, rows, cols, params).correspondences(params, None)
}

/// Integer shift `(du, dv)` of the coarsest level maximising the normalised cross-correlation
/// over the overlap (a plain difference would favour shifts that push the few structures of a
/// mostly flat map out of the overlap).
fn global_shift(a: &Image, b: &Image, search: isize) -> [isize; 2] {
    let (rows, cols) = (a.rows as isize, a.cols as isize);
    // sums and sums of squares over any rectangle from summed-area tables; only the cross
    // term needs a pass per shift
    let (ta, tb) = (SummedArea::new(a), SummedArea::new(b));
    let mut best = ([0, 0], f32::NEG_INFINITY);
    for dv in -search..=search {
        for du in -search..=search {
            let (v0, v1) = (0.max(-dv), rows.min(rows - dv));
            let (u0, u1) = (0.max(-du), cols.min(cols - du));
            if v1 - v0 < rows / 2 || u1 - u0 < cols / 2 {
                continue;
            }
            let (ra, rb) = ([v0, v1, u0, u1], [v0 + dv, v1 + dv, u0 + du, u1 + du]);
            let ([sa, saa], [sb, sbb]) = (ta.sums(ra), tb.sums(rb));
            let mut sab = 0.0f32;
            for v in v0..v1 {
                let x = &a.data[(v * cols + u0) as usize..(v * cols + u1) as usize];
                let start = ((v + dv) * cols + u0 + du) as usize;
                let y = &b.data[start..start + x.len()];
                sab += x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>();
            }
            let n = ((v1 - v0) * (u1 - u0)) as f32;
            let cov = sab - sa * sb / n;
            let var = (saa - sa * sa / n) * (sbb - sb * sb / n);
            // flat maps correlate nowhere: keep the smallest shift
            let score = if var > 1e-6 { cov / var.sqrt() } else { 0.0 };
            let score = score - 1e-4 * (du.abs() + dv.abs()) as f32;
            if score > best.1 {
                best = ([du, dv], score);
            }
        }
    }
    best.0
}

/// Summed-area tables of an image and of its square, `(rows + 1) x (cols + 1)`, in f64
/// (f32 would lose the small differences of large sums).
struct SummedArea {
    cols: usize,
    sum: Vec<[f64; 2]>,
}

impl SummedArea {
    fn new(img: &Image) -> Self {
        let cols = img.cols + 1;
        let mut sum = vec![[0.0; 2]; (img.rows + 1) * cols];
        for v in 0..img.rows {
            let mut row = [0.0f64; 2];
            for u in 0..img.cols {
                let x = f64::from(img.at(v, u));
                row = [row[0] + x, row[1] + x * x];
                let above = sum[v * cols + u + 1];
                sum[(v + 1) * cols + u + 1] = [above[0] + row[0], above[1] + row[1]];
            }
        }
        Self { cols, sum }
    }

    /// `[sum, sum of squares]` over rows `v0..v1` and columns `u0..u1`.
    fn sums(&self, [v0, v1, u0, u1]: [isize; 4]) -> [f32; 2] {
        let at = |v: isize, u: isize| self.sum[v as usize * self.cols + u as usize];
        let (a, b, c, d) = (at(v1, u1), at(v0, u1), at(v1, u0), at(v0, u0));
        [0, 1].map(|k| (a[k] - b[k] - c[k] + d[k]) as f32)
    }
}

/// Displacement `(du, dv)` of the window around `p` (cells of the finest level) from `from` to `to`,
/// starting at `start`, on at most `max_levels` levels; `None` when the window has no
/// texture or leaves the map.
fn track(
    from: &Levels,
    to: &Levels,
    p: [f32; 2],
    start: [f32; 2],
    max_levels: usize,
    params: &TrackParams,
) -> Option<[f32; 2]> {
    let levels = from
        .images
        .len()
        .min(to.images.len())
        .min(max_levels.max(1));
    let top = levels - 1;
    let mut d = [start[0] / (1 << top) as f32, start[1] / (1 << top) as f32];
    for level in (0..levels).rev() {
        let scale = (1usize << level) as f32;
        let centre = [(p[0] / scale).round(), (p[1] / scale).round()];
        let tracked = track_level(
            &from.images[level],
            &from.gradients[level],
            &to.images[level],
            centre,
            d,
            params,
        );
        // a coarse level without texture at the corner (or cut by the border) is skipped;
        // the finest one decides
        d = match tracked {
            Some(next) => next,
            None if level > 0 => d,
            None => return None,
        };
        if level > 0 {
            d = [2.0 * d[0], 2.0 * d[1]];
        }
    }
    let base = &to.images[0];
    let q = [p[0] + d[0], p[1] + d[1]];
    let inside = q[0] >= 0.0
        && q[1] >= 0.0
        && q[0] <= (base.cols - 1) as f32
        && q[1] <= (base.rows - 1) as f32;
    inside.then_some(d)
}

/// Largest window side (`2 radius + 1`) the tracker supports.
const MAX_SIDE: usize = 9;

/// Lucas-Kanade on one level: the template is the window of `image` at integer `centre`, its
/// gradients fixed; `target` is sampled bilinearly at the window shifted by `d`.
fn track_level(
    image: &Image,
    gradients: &(Image, Image),
    target: &Image,
    centre: [f32; 2],
    mut d: [f32; 2],
    params: &TrackParams,
) -> Option<[f32; 2]> {
    let r = params.radius.min(MAX_SIDE / 2);
    let side = 2 * r + 1;
    let (cu, cv) = (centre[0] as isize, centre[1] as isize);
    let ri = r as isize;
    if cu < ri || cv < ri || cu + ri >= image.cols as isize || cv + ri >= image.rows as isize {
        return None;
    }
    let (u0, v0) = ((cu - ri) as usize, (cv - ri) as usize);
    let (gu, gv) = gradients;
    let mut template = [[0.0f32; 3]; MAX_SIDE * MAX_SIDE];
    let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
    for i in 0..side {
        for j in 0..side {
            let (v, u) = (v0 + i, u0 + j);
            let (x, y) = (gu.at(v, u), gv.at(v, u));
            template[i * side + j] = [image.at(v, u), x, y];
            a += x * x;
            b += x * y;
            c += y * y;
        }
    }
    let det = a * c - b * b;
    let min_eig = 0.5 * (a + c) - ((0.5 * (a - c)).powi(2) + b * b).sqrt();
    if min_eig < 1e-4 || det.abs() < 1e-8 {
        return None;
    }
    for _ in 0..params.iterations {
        let (eu, ev) = window_errors(target, &template[..side * side], side, [u0, v0], d);
        let step = [-(c * eu - b * ev) / det, -(a * ev - b * eu) / det];
        d = [d[0] + step[0], d[1] + step[1]];
        if !(d[0].is_finite() && d[1].is_finite()) {
            return None;
        }
        if step[0] * step[0] + step[1] * step[1] < 1e-4 {
            break;
        }
    }
    Some(d)
}

/// `sum (target(x + d) - T(x)) * grad T(x)` over the window with top-left `origin`.
fn window_errors(
    target: &Image,
    template: &[[f32; 3]],
    side: usize,
    origin: [usize; 2],
    d: [f32; 2],
) -> (f32, f32) {
    let (fu, fv) = (floor(d[0]), floor(d[1]));
    let (wu, wv) = (d[0] - fu, d[1] - fv);
    let base_u = origin[0] as isize + fu as isize;
    let base_v = origin[1] as isize + fv as isize;
    let inside = base_u >= 0
        && base_v >= 0
        && base_u + (side as isize) < target.cols as isize
        && base_v + (side as isize) < target.rows as isize;
    let (mut eu, mut ev) = (0.0f32, 0.0f32);
    if inside {
        let (w00, w01) = ((1.0 - wu) * (1.0 - wv), wu * (1.0 - wv));
        let (w10, w11) = ((1.0 - wu) * wv, wu * wv);
        let cols = target.cols;
        for i in 0..side {
            let top = &target.data[(base_v as usize + i) * cols + base_u as usize..][..side + 1];
            let bottom =
                &target.data[(base_v as usize + i + 1) * cols + base_u as usize..][..side + 1];
            for j in 0..side {
                let value = w00 * top[j] + w01 * top[j + 1] + w10 * bottom[j] + w11 * bottom[j + 1];
                let [t, x, y] = template[i * side + j];
                eu += (value - t) * x;
                ev += (value - t) * y;
            }
        }
    } else {
        for i in 0..side {
            for j in 0..side {
                let v = (origin[1] + i) as f32 + d[1];
                let u = (origin[0] + j) as f32 + d[0];
                let [t, x, y] = template[i * side + j];
                let diff = target.sample(v, u) - t;
                eu += diff * x;
                ev += diff * y;
            }
        }
    }
    (eu, ev)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A map of boxes of several heights; `shift` moves them by whole cells.
    fn boxes(rows: usize, cols: usize, shift: [usize; 2]) -> Vec<u8> {
        let mut h = vec![1u8; rows * cols];
        let specs = [
            (8, 10, 6, 9, 7),
            (30, 12, 8, 5, 4),
            (15, 35, 7, 7, 12),
            (40, 40, 5, 10, 9),
        ];
        for (v0, u0, dv, du, height) in specs {
            for v in v0..v0 + dv {
                for u in u0..u0 + du {
                    h[(v + shift[1]) * cols + u + shift[0]] = height;
                }
            }
        }
        h
    }

    #[test]
    fn tracks_an_integer_shift() {
        let (rows, cols) = (64, 64);
        let a = boxes(rows, cols, [0, 0]);
        let b = boxes(rows, cols, [5, 3]);
        let found = correspondences(&a, &b, rows, cols, &TrackParams::default());
        assert!(found.len() >= 8, "only {} correspondences", found.len());
        let close = found
            .iter()
            .filter(|m| {
                (m.dst[0] - m.src[0] - 5.0).abs() < 0.3 && (m.dst[1] - m.src[1] - 3.0).abs() < 0.3
            })
            .count();
        assert!(
            close * 10 >= found.len() * 8,
            "{close} of {} close",
            found.len()
        );
    }

    #[test]
    fn flat_maps_give_nothing() {
        let flat = vec![2u8; 48 * 48];
        assert!(correspondences(&flat, &flat, 48, 48, &TrackParams::default()).is_empty());
    }

    #[test]
    fn global_shift_finds_the_offset() {
        let (rows, cols) = (64, 64);
        let a = Image::from_heights(&boxes(rows, cols, [0, 0]), rows, cols).blur();
        let b = Image::from_heights(&boxes(rows, cols, [4, 2]), rows, cols).blur();
        assert_eq!(global_shift(&a, &b, 6), [4, 2]);
    }
}
