//! Nearest-neighbour column warping of label volumes and the BEV flow field.

use rayon::prelude::*;

use crate::components::is_movable;
use crate::error::{InputError, Result};
use crate::grid::{frame_count, Grid};
use crate::homography::{apply, inverse_unscaled, Homography};
use crate::simd::vectorized;
use crate::FREE;

/// Warps one validated frame: output column `p` takes the source column nearest to
/// `H^-1 p` (ties to even, as OpenCV's `INTER_NEAREST`); columns from outside become free,
/// or with [`Edge::Extend`] take the static voxels of the nearest source column.
/// Exact ties (a source coordinate of k + 0.5 to the last bit) may round otherwise than in a
/// given OpenCV version; everywhere else the result is OpenCV's.
pub fn warp_frame(vol: &[u8], grid: Grid, inv: &Homography, edge: Edge, out: &mut [u8]) {
    if grid.z == 16 {
        warp_columns::<16>(vol, grid, inv, edge, out);
    } else {
        warp_any(vol, grid, inv, edge, out);
    }
}

/// 1.5 * 2^52: adding it to `|x| < 2^31` leaves round(x) in the low 32 bits, in the default
/// rounding mode (ties to even), without a libm call on baseline x86-64.
const MAGIC: f64 = 6_755_399_441_055_744.0;

/// The cell of the homogeneous point `p` (nearest, ties to even), or `None` outside the grid
/// or at infinity.
#[inline]
pub(crate) fn source_cell(p: [f64; 3], grid: Grid) -> Option<usize> {
    if p[2].abs() < f64::EPSILON {
        return None;
    }
    let w = 1.0 / p[2];
    Some(rounded_index(p[1] * w, grid.x)? * grid.y + rounded_index(p[0] * w, grid.y)?)
}

/// The cell `H (u, v)` falls in (nearest, ties to even), or `None` outside the grid.
#[inline]
pub(crate) fn cell_of(h: &Homography, u: f64, v: f64, grid: Grid) -> Option<usize> {
    source_cell(
        [0, 1, 2].map(|r| h[(r, 0)] * u + h[(r, 1)] * v + h[(r, 2)]),
        grid,
    )
}

/// `x` rounded to the nearest integer (ties to even) when that lies in `0..n`.
#[inline(always)]
pub(crate) fn rounded_index(x: f64, n: usize) -> Option<usize> {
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

/// Source cells of one output row (`grid.cells()` where the source is outside), in
/// OpenCV's arithmetic, branch-free in f64 so that it vectorises; `us[u] = u as f64`.
#[inline(always)]
fn row_sources(inv: &Homography, start: [f64; 3], grid: Grid, us: &[f64], sources: &mut [u32]) {
    let (cols, max_u, max_v) = (grid.y as f64, grid.y as f64 - 1.0, grid.x as f64 - 1.0);
    let outside = grid.cells() as f64;
    let (a, c, g) = (inv[(0, 0)], inv[(1, 0)], inv[(2, 0)]);
    for (s, &uf) in sources.iter_mut().zip(us) {
        let w = start[2] + g * uf;
        let reciprocal = 1.0 / w;
        let scale = if w != 0.0 { reciprocal } else { 0.0 };
        let x = (start[0] + a * uf) * scale;
        let y = (start[1] + c * uf) * scale;
        // round half to even (exact for |x| < 2^51; larger, NaN and inf fail the range test)
        let (ru, rv) = ((x + MAGIC) - MAGIC, (y + MAGIC) - MAGIC);
        let inside = (ru >= 0.0) & (ru <= max_u) & (rv >= 0.0) & (rv <= max_v);
        let index = if inside { rv * cols + ru } else { outside };
        *s = (index + MAGIC).to_bits() as u32;
    }
}

/// Columns of `Z` levels moved as arrays (no `memcpy` call per column): the source cells of
/// a row first, then one gather.
fn warp_columns<const Z: usize>(
    vol: &[u8],
    grid: Grid,
    inv: &Homography,
    edge: Edge,
    out: &mut [u8],
) {
    let (src, _) = vol.as_chunks::<Z>();
    let (dst, _) = out.as_chunks_mut::<Z>();
    // f64 column numbers: u64 -> f64 conversions are slow on x86-64
    let us: Vec<f64> = (0..grid.y as u32).map(f64::from).collect();
    let mut sources = vec![0u32; grid.y];
    let outside = grid.cells() as u32;
    vectorized(
        #[inline(always)]
        || {
            for (v, row) in dst.chunks_exact_mut(grid.y).enumerate() {
                let start = row_start(inv, v);
                row_sources(inv, start, grid, &us, &mut sources);
                for (column, &s) in row.iter_mut().zip(&sources) {
                    *column = *src.get(s as usize).unwrap_or(&[FREE; Z]);
                }
                if edge == Edge::Extend {
                    // only the band's cells are clamped, one at a time
                    for (u, column) in row.iter_mut().enumerate() {
                        if sources[u] == outside {
                            if let Some(i) = edge_source(inv, start, u, grid) {
                                extend_column(&src[i], column);
                            }
                        }
                    }
                }
            }
        },
    );
}

/// Any number of levels.
fn warp_any(vol: &[u8], grid: Grid, inv: &Homography, edge: Edge, out: &mut [u8]) {
    let z = grid.z;
    for (v, row) in out.chunks_exact_mut(grid.y * z).enumerate() {
        let start = row_start(inv, v);
        for (u, column) in row.chunks_exact_mut(z).enumerate() {
            match source_index(inv, start, u, grid) {
                Some(i) => column.copy_from_slice(&vol[i * z..(i + 1) * z]),
                None if edge == Edge::Extend => match edge_source(inv, start, u, grid) {
                    Some(i) => extend_column(&vol[i * z..(i + 1) * z], column),
                    None => column.fill(FREE),
                },
                None => column.fill(FREE),
            }
        }
    }
}

/// [`Edge::Extend`]'s column: the static voxels of `source`, its movable ones free.
#[inline(always)]
fn extend_column(source: &[u8], column: &mut [u8]) {
    for (o, &label) in column.iter_mut().zip(source) {
        *o = if is_movable(label) { FREE } else { label };
    }
}

/// What a forecast puts in the columns that enter the grid from outside, which no history
/// frame saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Edge {
    /// Free, as the warp leaves them (FSF-Net).
    #[default]
    Free,
    /// The scene goes on past the edge: such a column takes the static voxels of the source
    /// column nearest to where it came from (the source cell clamped to the grid, OpenCV's
    /// `BORDER_REPLICATE`); the voxels of movable classes there become free, so that an object
    /// at the edge is not drawn out across the band.
    Extend,
}

impl Edge {
    /// The edge named `name` as the Python API names it: `"free"` or `"extend"`.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "free" => Ok(Edge::Free),
            "extend" => Ok(Edge::Extend),
            other => Err(InputError::new(
                "edge",
                format!("expected \"free\" or \"extend\", got {other:?}"),
            )),
        }
    }
}

/// The grid cell nearest to the source of output cell `(u, v)` (`start` = [`row_start`]),
/// when that source lies outside the grid; `None` inside (the warp filled the cell) or
/// without a finite source. OpenCV's arithmetic, as [`source_index`].
#[inline(always)]
fn edge_source(inv: &Homography, start: [f64; 3], u: usize, grid: Grid) -> Option<usize> {
    let uf = u as f64;
    let w = start[2] + inv[(2, 0)] * uf;
    let scale = if w != 0.0 { 1.0 / w } else { 0.0 };
    let x = ((start[0] + inv[(0, 0)] * uf) * scale).round_ties_even();
    let y = ((start[1] + inv[(1, 0)] * uf) * scale).round_ties_even();
    let (max_u, max_v) = (grid.y as f64 - 1.0, grid.x as f64 - 1.0);
    let inside = (0.0..=max_u).contains(&x) && (0.0..=max_v).contains(&y);
    if inside || !x.is_finite() || !y.is_finite() {
        return None;
    }
    Some(y.clamp(0.0, max_v) as usize * grid.y + x.clamp(0.0, max_u) as usize)
}

/// Warps every frame of `(N, X, Y, Z)` labels by `h`, frames in parallel; `edge` says what
/// the columns entering from outside hold.
pub fn warp(vols: &[u8], grid: Grid, h: &Homography, edge: Edge) -> Result<Vec<u8>> {
    frame_count("vol", vols, grid)?;
    crate::grid::check_labels("vol", vols)?;
    let inv = inverse_unscaled("H", h)?;
    let mut out = crate::error::filled_vec("vol", Some(vols.len()), FREE)?;
    out.par_chunks_mut(grid.voxels())
        .zip(vols.par_chunks(grid.voxels()))
        .for_each(|(dst, src)| warp_frame(src, grid, &inv, edge, dst));
    Ok(out)
}

/// BEV flow `H p - p` on an `(X, Y)` grid as `(X, Y, 2)` float32 with channels `(du, dv)`;
/// cells that `h` sends to infinity get NaN. A singular `h` is refused, as [`warp`] refuses
/// it: it is no motion of the plane (it would give NaN or a collapse everywhere).
pub fn flow(h: &Homography, rows: usize, cols: usize) -> Result<Vec<f32>> {
    inverse_unscaled("H", h)?;
    if rows == 0 || cols == 0 {
        return Err(crate::InputError::new(
            "shape",
            format!("expected a non-empty (X, Y) grid, got ({rows}, {cols})"),
        ));
    }
    let len = rows.checked_mul(cols).and_then(|n| n.checked_mul(2));
    let mut out = crate::error::filled_vec("shape", len, 0f32)?;
    for (i, cell) in out.chunks_exact_mut(2).enumerate() {
        let (v, u) = (i / cols, i % cols);
        let (du, dv) = apply(h, u as f64, v as f64)
            .map_or((f64::NAN, f64::NAN), |(x, y)| (x - u as f64, y - v as f64));
        cell[0] = du as f32;
        cell[1] = dv as f32;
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
        assert_eq!(
            warp(&vol, grid, &Homography::identity(), Edge::Free).unwrap(),
            vol
        );
    }

    #[test]
    fn labels_above_free_are_refused() {
        let grid = Grid::new("vol", 2, 2, 1).unwrap();
        let err = warp(&[0, 18, 3, 17], grid, &Homography::identity(), Edge::Free).unwrap_err();
        assert_eq!(err.argument, "vol");
    }

    #[test]
    fn integer_shift_moves_columns_and_frees_the_border() {
        let grid = Grid::new("vol", 4, 5, 2).unwrap();
        let vol = ramp(grid);
        // u (axis 1) += 2, v (axis 0) += 1
        let h = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0);
        let out = warp(&vol, grid, &h, Edge::Free).unwrap();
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
    fn extended_edge_repeats_the_static_border_columns() {
        let grid = Grid::new("vol", 4, 5, 2).unwrap();
        let vol = ramp(grid);
        // u (axis 1) += 2, v (axis 0) += 1: rows x < 1 and columns y < 2 enter from outside
        let h = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0);
        let out = warp(&vol, grid, &h, Edge::Extend).unwrap();
        for x in 0..grid.x {
            for y in 0..grid.y {
                let (sx, sy) = ((x.max(1) - 1), (y.max(2) - 2));
                for k in 0..grid.z {
                    let source = vol[(sx * grid.y + sy) * grid.z + k];
                    let want = if x >= 1 && y >= 2 || !is_movable(source) {
                        source
                    } else {
                        FREE
                    };
                    assert_eq!(
                        out[(x * grid.y + y) * grid.z + k],
                        want,
                        "cell ({x}, {y}, {k})"
                    );
                }
            }
        }
        assert_eq!(Edge::parse("extend").unwrap(), Edge::Extend);
        assert_eq!(Edge::parse("replicate").unwrap_err().argument, "edge");
    }

    #[test]
    fn flow_of_a_shift_is_constant() {
        let h = Homography::new(1.0, 0.0, 2.0, 0.0, 1.0, -1.0, 0.0, 0.0, 1.0);
        let f = flow(&h, 3, 4).unwrap();
        assert_eq!(f.len(), 24);
        assert!(f.chunks(2).all(|c| c == [2.0, -1.0]));
        assert_eq!(flow(&h, 0, 4).unwrap_err().argument, "shape");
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
    fn fast_path_equals_the_per_cell_formula() {
        let grid = Grid::new("vol", 23, 31, 16).unwrap();
        let vol = ramp(grid);
        for h in [
            Homography::new(0.9613, -0.2756, 3.31, 0.2756, 0.9613, -2.13, 0.0, 0.0, 1.0),
            Homography::new(1.01, -0.05, -4.2, 0.04, 0.98, 6.7, 2e-3, -1e-3, 1.0),
        ] {
            let inv = h.try_inverse().unwrap();
            let (z, mut slow) = (grid.z, vec![0u8; vol.len()]);
            for (i, column) in slow.chunks_exact_mut(z).enumerate() {
                let start = row_start(&inv, i / grid.y);
                match source_index(&inv, start, i % grid.y, grid) {
                    Some(j) => column.copy_from_slice(&vol[j * z..(j + 1) * z]),
                    None => column.fill(FREE),
                }
            }
            // every instruction set the CPU has, each against the scalar formula
            let warps = crate::simd::tests::every_level(|| {
                let mut fast = vec![0u8; vol.len()];
                warp_columns::<16>(&vol, grid, &inv, Edge::Free, &mut fast);
                fast
            });
            for (level, fast) in warps {
                assert!(fast == slow, "{level}");
            }
        }
    }

    #[test]
    fn singular_homography_is_rejected() {
        let grid = Grid::new("vol", 2, 2, 1).unwrap();
        assert!(warp(&[0; 4], grid, &Homography::zeros(), Edge::Free).is_err());
        assert!(flow(&Homography::zeros(), 2, 2).is_err());
        // rows 0 and 1 dependent: a collapse onto a line
        let rank_two = Homography::new(1.0, 2.0, 0.0, 2.0, 4.0, 0.0, 0.0, 0.0, 1.0);
        assert!(flow(&rank_two, 2, 2).is_err());
    }
}
