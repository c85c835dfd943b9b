//! Nearest-neighbour column warping of label volumes and the BEV flow field.

use rayon::prelude::*;

use crate::error::Result;
use crate::grid::{frame_count, Grid};
use crate::homography::{apply, inverse_unscaled, Homography};
use crate::FREE;

/// Warps one validated frame: output column `p` takes the source column nearest to
/// `H^-1 p` (ties to even, as OpenCV's `INTER_NEAREST`); columns from outside become free.
/// Exact ties (a source coordinate of k + 0.5 to the last bit) may round otherwise than in a
/// given OpenCV version; everywhere else the result is OpenCV's.
pub fn warp_frame(vol: &[u8], grid: Grid, inv: &Homography, out: &mut [u8]) {
    let affine = inv[(2, 0)] == 0.0 && inv[(2, 1)] == 0.0 && inv[(2, 2)] != 0.0;
    match (grid.z, affine) {
        (16, true) => warp_affine::<16>(vol, grid, inv, out),
        (16, false) => warp_columns::<16>(vol, grid, inv, out),
        _ => warp_any(vol, grid, inv, out),
    }
}

/// 1.5 * 2^52: adding it to `|x| < 2^31` leaves round(x) in the low 32 bits, in the default
/// rounding mode (ties to even), without a libm call on baseline x86-64.
const MAGIC: f64 = 6_755_399_441_055_744.0;

/// `x` rounded to the nearest integer (ties to even) when that lies in `0..n`.
#[inline(always)]
fn rounded_index(x: f64, n: usize) -> Option<usize> {
    if x.is_nan() || x.abs() >= 1e9 {
        return None;
    }
    let i = (x + MAGIC).to_bits() as u32 as i32;
    (i >= 0 && (i as usize) < n).then_some(i as usize)
}

/// The source cell `vs * Y + us` of output cell `(u, v)` (`row` = `H^-1 (0, v, 1)`), or
/// `None` outside; OpenCV's arithmetic (reciprocal of `w`).
#[inline(always)]
fn source_index(inv: &Homography, row: [f64; 3], u: usize, grid: Grid) -> Option<usize> {
    let uf = u as f64;
    let w = row[2] + inv[(2, 0)] * uf;
    let scale = if w != 0.0 { 1.0 / w } else { 0.0 };
    let us = rounded_index((row[0] + inv[(0, 0)] * uf) * scale, grid.y)?;
    let vs = rounded_index((row[1] + inv[(1, 0)] * uf) * scale, grid.x)?;
    Some(vs * grid.y + us)
}

/// `H^-1 (0, v, 1)`: the start of output row `v`.
#[inline(always)]
fn row_start(inv: &Homography, v: usize) -> [f64; 3] {
    let v = v as f64;
    [
        inv[(0, 1)] * v + inv[(0, 2)],
        inv[(1, 1)] * v + inv[(1, 2)],
        inv[(2, 1)] * v + inv[(2, 2)],
    ]
}

/// Affine maps (every rigid motion): along a row the source moves by a constant step, so
/// the columns whose source is surely inside are found once per row and copied unchecked.
fn warp_affine<const Z: usize>(vol: &[u8], grid: Grid, inv: &Homography, out: &mut [u8]) {
    let (src, _) = vol.as_chunks::<Z>();
    let (dst, _) = out.as_chunks_mut::<Z>();
    let scale = 1.0 / inv[(2, 2)];
    let (du, dv) = (inv[(0, 0)] * scale, inv[(1, 0)] * scale);
    let (cols, rows) = (grid.y as u32, grid.x as u32);
    let checked = |us: f64, vs: f64| -> [u8; Z] {
        let finite = us.abs() < 1e9 && vs.abs() < 1e9; // false for NaN too
                                                       // negative values wrap to large u32 and fail the range test
        let ui = (us + MAGIC).to_bits() as u32;
        let vi = (vs + MAGIC).to_bits() as u32;
        if finite && ui < cols && vi < rows {
            src.get(vi as usize * grid.y + ui as usize)
                .copied()
                .unwrap_or([FREE; Z])
        } else {
            [FREE; Z]
        }
    };
    for (v, row) in dst.chunks_exact_mut(grid.y).enumerate() {
        let start = row_start(inv, v);
        let (u0, v0) = (start[0] * scale, start[1] * scale);
        let (a, b) = inside_span(u0, du, grid.y, row.len());
        let (c, d) = inside_span(v0, dv, grid.x, row.len());
        let (first, last) = (a.max(c), b.min(d).max(a.max(c)));
        let at = |u: usize| (u0 + du * u as f64, v0 + dv * u as f64);
        let (head, rest) = row.split_at_mut(first);
        let (middle, tail) = rest.split_at_mut(last - first);
        for (u, column) in head.iter_mut().enumerate() {
            let (us, vs) = at(u);
            *column = checked(us, vs);
        }
        let mut uf = first as f64; // an f64 counter: u64 -> f64 conversions are slow on x86-64
        for column in middle.iter_mut() {
            let (us, vs) = (u0 + du * uf, v0 + dv * uf);
            let (ui, vi) = ((us + MAGIC).to_bits() as u32, (vs + MAGIC).to_bits() as u32);
            *column = src[vi as usize * grid.y + ui as usize];
            uf += 1.0;
        }
        for (u, column) in (last..).zip(tail.iter_mut()) {
            let (us, vs) = at(u);
            *column = checked(us, vs);
        }
    }
}

/// Columns `first..last` of a row of `len` where `start + step * u` rounds safely inside
/// `0..n` (a margin of 0.01 cell and one column on each side against rounding error).
fn inside_span(start: f64, step: f64, n: usize, len: usize) -> (usize, usize) {
    let (lo, hi) = (-0.49, n as f64 - 0.51);
    if !(start.is_finite() && step.is_finite()) {
        return (0, 0);
    }
    let (from, to) = if step == 0.0 {
        if start >= lo && start <= hi {
            (0.0, len as f64)
        } else {
            return (0, 0);
        }
    } else {
        let (a, b) = ((lo - start) / step, (hi - start) / step);
        if step > 0.0 {
            (a, b)
        } else {
            (b, a)
        }
    };
    let first = from.max(0.0).ceil() + 1.0;
    let last = to.min(len as f64).floor() - 1.0;
    if first < last && first.is_finite() && last.is_finite() {
        (first as usize, last as usize)
    } else {
        (0, 0)
    }
}

/// Columns of `Z` levels moved as arrays (no `memcpy` call per column).
fn warp_columns<const Z: usize>(vol: &[u8], grid: Grid, inv: &Homography, out: &mut [u8]) {
    let (src, _) = vol.as_chunks::<Z>();
    let (dst, _) = out.as_chunks_mut::<Z>();
    for (v, row) in dst.chunks_exact_mut(grid.y).enumerate() {
        let start = row_start(inv, v);
        for (u, column) in row.iter_mut().enumerate() {
            *column = match source_index(inv, start, u, grid) {
                Some(i) => src[i],
                None => [FREE; Z],
            };
        }
    }
}

/// Any number of levels.
fn warp_any(vol: &[u8], grid: Grid, inv: &Homography, out: &mut [u8]) {
    let z = grid.z;
    for (v, row) in out.chunks_exact_mut(grid.y * z).enumerate() {
        let start = row_start(inv, v);
        for (u, column) in row.chunks_exact_mut(z).enumerate() {
            match source_index(inv, start, u, grid) {
                Some(i) => column.copy_from_slice(&vol[i * z..(i + 1) * z]),
                None => column.fill(FREE),
            }
        }
    }
}

/// Warps every frame of `(N, X, Y, Z)` labels by `h`, frames in parallel.
/// Labels are not inspected (a warp only moves them).
pub fn warp(vols: &[u8], grid: Grid, h: &Homography) -> Result<Vec<u8>> {
    frame_count("vol", vols, grid)?;
    let inv = inverse_unscaled("H", h)?;
    let mut out = vec![FREE; vols.len()];
    out.par_chunks_mut(grid.voxels())
        .zip(vols.par_chunks(grid.voxels()))
        .for_each(|(dst, src)| warp_frame(src, grid, &inv, dst));
    Ok(out)
}

/// BEV flow `H p - p` on an `(X, Y)` grid as `(X, Y, 2)` float32 with channels `(du, dv)`;
/// cells that `h` sends to infinity get NaN.
pub fn flow(h: &Homography, rows: usize, cols: usize) -> Result<Vec<f32>> {
    crate::homography::check_finite("H", h)?;
    let mut out = Vec::with_capacity(rows * cols * 2);
    for v in 0..rows {
        for u in 0..cols {
            let (du, dv) = apply(h, u as f64, v as f64)
                .map_or((f64::NAN, f64::NAN), |(x, y)| (x - u as f64, y - v as f64));
            out.push(du as f32);
            out.push(dv as f32);
        }
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn ramp(grid: Grid) -> Vec<u8> {
        (0..grid.voxels()).map(|i| (i % 17) as u8).collect()
    }

    #[test]
    fn identity_warp_is_a_copy() {
        let grid = Grid::new("vol", 5, 7, 3).unwrap();
        let vol = ramp(grid);
        assert_eq!(warp(&vol, grid, &Homography::identity()).unwrap(), vol);
    }

    #[test]
    fn integer_shift_moves_columns_and_frees_the_border() {
        let grid = Grid::new("vol", 4, 5, 2).unwrap();
        let vol = ramp(grid);
        // u (axis 1) += 2, v (axis 0) += 1
        let h = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0);
        let out = warp(&vol, grid, &h).unwrap();
        for x in 0..grid.x {
            for y in 0..grid.y {
                for k in 0..grid.z {
                    let got = out[(x * grid.y + y) * grid.z + k];
                    let want = if x >= 1 && y >= 2 {
                        vol[((x - 1) * grid.y + y - 2) * grid.z + k]
                    } else {
                        FREE
                    };
                    assert_eq!(got, want, "cell ({x}, {y}, {k})");
                }
            }
        }
    }

    #[test]
    fn flow_of_a_shift_is_constant() {
        let h = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, -1.0, 0.0, 0.0, 1.0);
        let f = flow(&h, 3, 4).unwrap();
        assert_eq!(f.len(), 24);
        assert!(f.chunks(2).all(|c| c == [2.0, -1.0]));
    }

    #[test]
    fn rounding_matches_the_standard_library() {
        for x in [
            0.5f64, 1.5, 2.5, -0.5, -1.5, 2.4999, 2.5001, -3.7, 199.5, 198.49, 0.0, -0.0,
        ] {
            let want = x.round_ties_even();
            let expected = (0.0..200.0).contains(&want).then_some(want as usize);
            assert_eq!(rounded_index(x, 200), expected, "{x}");
        }
        for x in [1e16, -1e16, f64::NAN, f64::INFINITY, 200.5, -0.51] {
            assert_eq!(rounded_index(x, 200), None, "{x}");
        }
    }

    #[test]
    fn inside_spans_stay_inside() {
        for (start, step) in [
            (-5.3, 0.97),
            (150.2, -1.01),
            (3.0, 0.0),
            (-3.0, 0.0),
            (0.2, 1e-9),
        ] {
            let (first, last) = inside_span(start, step, 100, 120);
            for u in first..last {
                let x = start + step * u as f64;
                assert!((-0.49..=99.49).contains(&x), "{start} {step} {u}: {x}");
            }
        }
        assert_eq!(inside_span(3.0, 0.0, 100, 120), (1, 119));
        assert_eq!(inside_span(f64::NAN, 1.0, 100, 120), (0, 0));
    }

    #[test]
    fn affine_and_general_paths_agree() {
        let grid = Grid::new("vol", 23, 31, 16).unwrap();
        let vol = ramp(grid);
        let h = Homography::new(0.9613, -0.2756, 3.31, 0.2756, 0.9613, -2.13, 0.0, 0.0, 1.0);
        let inv = h.try_inverse().unwrap();
        let (mut fast, mut general) = (vec![0u8; vol.len()], vec![0u8; vol.len()]);
        warp_affine::<16>(&vol, grid, &inv, &mut fast);
        warp_columns::<16>(&vol, grid, &inv, &mut general);
        assert_eq!(fast, general);
    }

    #[test]
    fn singular_homography_is_rejected() {
        let grid = Grid::new("vol", 2, 2, 1).unwrap();
        assert!(warp(&[0; 4], grid, &Homography::zeros()).is_err());
    }
}
