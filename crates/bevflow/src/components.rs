//! Objects of the movable classes in a bird's-eye view: a class per column, connected
//! components of one class, and their shape moments.

use crate::grid::Grid;
use crate::simd::vectorized;

/// Classes that move on their own (Occ3D-nuScenes): bicycle, bus, car, construction vehicle,
/// motorcycle, pedestrian, trailer, truck.
pub const MOVABLE: [u8; 8] = [2, 3, 4, 5, 6, 7, 9, 10];

/// Marks a column with no movable voxel in [`movable_map`].
pub const NONE: u8 = u8::MAX;

/// Whether `label` is one of [`MOVABLE`]: 2..=10 but the traffic cone, 8 (two compares,
/// which vectorise, where a table lookup would not).
#[inline(always)]
pub fn is_movable(label: u8) -> bool {
    label.wrapping_sub(2) <= 8 && label != 8
}

/// The movable class of every column of a frame `(X, Y, Z)`: that of its highest movable
/// voxel, or [`NONE`].
pub fn movable_map(vol: &[u8], grid: Grid) -> Vec<u8> {
    let mut out = vec![NONE; grid.cells()];
    if grid.z == 16 {
        vectorized(
            #[inline(always)]
            || highest_movable_16(vol, &mut out),
        );
    } else {
        for (o, column) in out.iter_mut().zip(vol.chunks_exact(grid.z)) {
            *o = highest_movable(column);
        }
    }
    out
}

/// [`movable_map`] of columns of 16 levels, a block of columns at a time: every voxel that is
/// not movable set to 0 (a byte-wise select, many voxels an instruction), then each column
/// read as one 128-bit word whose highest non-zero byte is its highest movable voxel.
#[inline(always)]
fn highest_movable_16(vol: &[u8], out: &mut [u8]) {
    const COLUMNS: usize = 64; // a block of 1 KiB, in the L1 cache
    let mut movable = [0u8; 16 * COLUMNS];
    for (out, block) in out.chunks_mut(COLUMNS).zip(vol.chunks(16 * COLUMNS)) {
        let movable = &mut movable[..block.len()];
        for (m, &label) in movable.iter_mut().zip(block) {
            *m = if is_movable(label) { label } else { 0 };
        }
        let (columns, _) = movable.as_chunks::<16>();
        for (o, column) in out.iter_mut().zip(columns) {
            let word = u128::from_le_bytes(*column);
            if word != 0 {
                *o = column[((127 - word.leading_zeros()) / 8) as usize];
            }
        }
    }
}

/// [`highest_movable_16`] for any height.
fn highest_movable(column: &[u8]) -> u8 {
    let top = column.iter().rposition(|&l| is_movable(l));
    top.map_or(NONE, |level| column[level])
}

/// One connected object of a [`movable_map`]: its class and the moments of its cells, in
/// pixel coordinates `(u, v)` = (axis-1, axis-0 index).
#[derive(Debug, Clone, PartialEq)]
pub struct Component {
    pub class: u8,
    pub cells: usize,
    /// Mean `(u, v)`.
    pub centroid: (f64, f64),
    /// Central second moments `(uu, uv, vv)`, per cell.
    pub spread: (f64, f64, f64),
    /// The box of its cells: `(u_min, u_max, v_min, v_max)`.
    pub bounds: (usize, usize, usize, usize),
}

impl Component {
    /// The angle of the long axis in `(-pi/2, pi/2]` and how elongated the shape is (the
    /// ratio of the axis variances, 1 for a disc).
    pub fn axis(&self) -> (f64, f64) {
        let (uu, uv, vv) = self.spread;
        let angle = 0.5 * (2.0 * uv).atan2(uu - vv);
        let mean = 0.5 * (uu + vv);
        let half_gap = (0.25 * (uu - vv).powi(2) + uv * uv).sqrt();
        let (major, minor) = (mean + half_gap, (mean - half_gap).max(1e-9));
        (angle, major / minor)
    }
}

/// Labels the 8-connected components of equal class in `map` (`rows x cols`, [`NONE`] is
/// background): `(ids, components)` with `ids[cell]` the index of its component or
/// `u32::MAX`. Components are numbered in raster order of their first cell.
pub fn components(map: &[u8], rows: usize, cols: usize) -> (Vec<u32>, Vec<Component>) {
    let mut ids = vec![u32::MAX; map.len()];
    let mut found = Vec::new();
    let mut stack = Vec::new();
    // most cells hold no object: skip eight at a time where all are NONE
    let (blocks, _) = map.as_chunks::<8>();
    let occupied = blocks
        .iter()
        .enumerate()
        .filter(|(_, block)| u64::from_le_bytes(**block) != u64::MAX)
        .flat_map(|(i, _)| i * 8..i * 8 + 8)
        .chain(blocks.len() * 8..map.len());
    for start in occupied {
        if map[start] == NONE || ids[start] != u32::MAX {
            continue;
        }
        let (id, class) = (found.len() as u32, map[start]);
        let mut sums = [0.0f64; 5]; // u, v, uu, uv, vv
        let mut cells = 0usize;
        let mut bounds = (usize::MAX, 0, usize::MAX, 0);
        ids[start] = id;
        stack.push(start);
        while let Some(cell) = stack.pop() {
            let (v, u) = (cell / cols, cell % cols);
            let (uf, vf) = (u as f64, v as f64);
            cells += 1;
            bounds = (
                bounds.0.min(u),
                bounds.1.max(u),
                bounds.2.min(v),
                bounds.3.max(v),
            );
            for (s, x) in sums.iter_mut().zip([uf, vf, uf * uf, uf * vf, vf * vf]) {
                *s += x;
            }
            let (u_lo, u_hi) = (u.saturating_sub(1), (u + 1).min(cols - 1));
            for nv in v.saturating_sub(1)..=(v + 1).min(rows - 1) {
                let row = nv * cols;
                for next in row + u_lo..=row + u_hi {
                    if ids[next] == u32::MAX && map[next] == class {
                        ids[next] = id;
                        stack.push(next);
                    }
                }
            }
        }
        let n = cells as f64;
        let (mu, mv) = (sums[0] / n, sums[1] / n);
        found.push(Component {
            class,
            cells,
            centroid: (mu, mv),
            spread: (
                sums[2] / n - mu * mu,
                sums[3] / n - mu * mv,
                sums[4] / n - mv * mv,
            ),
            bounds,
        });
    }
    (ids, found)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map from rows of characters: `.` background, a digit the class.
    fn map(rows: &[&str]) -> (Vec<u8>, usize, usize) {
        let cols = rows[0].len();
        let cells = rows
            .iter()
            .flat_map(|r| r.bytes())
            .map(|b| if b == b'.' { NONE } else { b - b'0' })
            .collect();
        (cells, rows.len(), cols)
    }

    #[test]
    fn components_are_8_connected_and_split_by_class() {
        let (m, rows, cols) = map(&[
            "44...7", //
            "4.4..7", //
            "...3..", //
            "....33", //
        ]);
        let (ids, found) = components(&m, rows, cols);
        // the 4s touch diagonally; the 3s too; the 3 touching a 4 diagonally is another class
        assert_eq!(found.len(), 3, "{found:?}");
        assert_eq!(found[0].class, 4);
        assert_eq!(found[0].cells, 4);
        assert_eq!(found[1].class, 7);
        assert_eq!(found[1].cells, 2);
        assert_eq!(found[2].class, 3);
        assert_eq!(found[2].cells, 3);
        assert_eq!(ids[0], 0);
        assert_eq!(ids[5], 1);
        assert_eq!(ids[1], 0);
        assert_eq!(ids[cols + 1], u32::MAX);
        assert_eq!(found[1].centroid, (5.0, 0.5));
    }

    #[test]
    fn the_axis_of_a_bar_is_its_direction() {
        let (m, rows, cols) = map(&["......", ".4444.", "......"]);
        let (_, found) = components(&m, rows, cols);
        let (angle, elongation) = found[0].axis();
        assert!(
            angle.abs() < 1e-9 && elongation > 100.0,
            "{angle} {elongation}"
        );
        let (m, rows, cols) = map(&["4..", ".4.", "..4"]);
        let (angle, _) = components(&m, rows, cols).1[0].axis();
        assert!(
            (angle - std::f64::consts::FRAC_PI_4).abs() < 1e-9,
            "{angle}"
        );
    }

    #[test]
    fn movable_map_takes_the_highest_movable_voxel() {
        // columns of 16 levels take the vector path: the same answer as the plain search
        let mut rng = 12345u32;
        let vol: Vec<u8> = (0..16 * 500)
            .map(|_| {
                rng = rng.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                ((rng >> 16) % 18) as u8
            })
            .collect();
        let fast = movable_map(
            &vol,
            Grid {
                x: 1,
                y: 500,
                z: 16,
            },
        );
        let plain: Vec<u8> = vol.chunks_exact(16).map(highest_movable).collect();
        assert_eq!(fast, plain);
        // columns of 16 with no movable voxel, and one with one at the bottom only
        let mut vol = [
            11u8, 17, 0, 1, 8, 12, 13, 14, 15, 16, 17, 17, 17, 17, 17, 17,
        ]
        .repeat(3);
        vol[16] = 9;
        let grid = Grid { x: 1, y: 3, z: 16 };
        assert_eq!(movable_map(&vol, grid), vec![NONE, 9, NONE]);
        let grid = Grid::new("vol", 1, 3, 4).unwrap_or(Grid { x: 1, y: 3, z: 4 });
        let vol = [11, 4, 4, 17, 11, 17, 17, 17, 11, 7, 10, 17];
        assert_eq!(movable_map(&vol, grid), vec![4, NONE, 10]);
        for label in 0..=255u8 {
            assert_eq!(is_movable(label), MOVABLE.contains(&label), "{label}");
        }
    }
}
