//! Height maps: 1 + index of the highest non-free voxel of each column, 0 for empty columns.

use rayon::prelude::*;

use crate::error::Result;
use crate::grid::{check_labels, frame_count, Grid};
use crate::simd::vectorized;
use crate::FREE;

/// Height of one column (`z` contiguous values): scans 16-byte blocks from the top, the
/// highest set bit of `block ^ FREE...` naming the highest non-free voxel.
#[inline]
pub fn column_height(column: &[u8]) -> u8 {
    const ALL_FREE: u128 = u128::from_le_bytes([FREE; 16]);
    if let Ok(block) = <[u8; 16]>::try_from(column) {
        let occupied = u128::from_le_bytes(block) ^ ALL_FREE;
        return if occupied == 0 {
            0
        } else {
            ((127 - occupied.leading_zeros()) / 8 + 1) as u8
        };
    }
    let mut end = column.len();
    while end > 0 {
        let start = end.saturating_sub(16);
        let mut block = [FREE; 16];
        block[..end - start].copy_from_slice(&column[start..end]);
        let occupied = u128::from_le_bytes(block) ^ ALL_FREE;
        if occupied != 0 {
            let top = (127 - occupied.leading_zeros()) / 8;
            // Grid::new caps Z at 255, so the height always fits.
            return (start + top as usize + 1) as u8;
        }
        end = start;
    }
    0
}

/// Height of a column of 16 levels from the highest byte differing from `FREE`, without a
/// branch: `leading_zeros` is 128 for an empty column, giving 0.
#[inline(always)]
fn column_height16(column: &[u8; 16]) -> u8 {
    const ALL_FREE: u128 = u128::from_le_bytes([FREE; 16]);
    let occupied = u128::from_le_bytes(*column) ^ ALL_FREE;
    ((135 - occupied.leading_zeros()) / 8) as u8
}

/// Height map `(X, Y)` of one frame whose labels are already validated.
pub fn height_map_unchecked(vol: &[u8], grid: Grid) -> Vec<u8> {
    if grid.z == 16 {
        let (columns, _) = vol.as_chunks::<16>();
        return vectorized(
            #[inline(always)]
            || columns.iter().map(column_height16).collect(),
        );
    }
    vol.chunks_exact(grid.z).map(column_height).collect()
}

/// Height map of one frame checked on the way, in one pass over the voxels: `None` when a
/// label exceeds [`FREE`] (`check_labels` then names it).
pub fn height_map_checked(vol: &[u8], grid: Grid) -> Option<Vec<u8>> {
    if grid.z != 16 {
        return (vol.iter().all(|&l| l <= FREE)).then(|| height_map_unchecked(vol, grid));
    }
    let (columns, _) = vol.as_chunks::<16>();
    let mut map = vec![0u8; columns.len()];
    let largest = vectorized(
        #[inline(always)]
        || {
            // the largest label of each level, a local kept in one vector register
            let mut largest = [0u8; 16];
            for (height, column) in map.iter_mut().zip(columns) {
                for (top, &label) in largest.iter_mut().zip(column) {
                    *top = (*top).max(label);
                }
                *height = column_height16(column);
            }
            largest
        },
    );
    largest.iter().all(|&l| l <= FREE).then_some(map)
}

/// Height maps of a batch of frames `(N, X, Y, Z)` -> `(N, X, Y)`, frames in parallel.
pub fn height_maps(vols: &[u8], grid: Grid) -> Result<Vec<u8>> {
    let frames = frame_count("vol", vols, grid)?;
    check_labels("vol", vols)?;
    let mut out = crate::error::filled_vec("vol", Some(frames * grid.cells()), 0u8)?;
    out.par_chunks_mut(grid.cells().max(1))
        .zip(vols.par_chunks(grid.voxels().max(1)))
        .for_each(|(map, vol)| map.copy_from_slice(&height_map_unchecked(vol, grid)));
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn hand_made_columns() {
        let f = FREE;
        // A 1 x 4 x 3 frame: empty, ground only, floating roof over a gap, full column.
        let vol = [f, f, f, 11, f, f, f, f, 15, 4, 4, 4];
        let grid = Grid::new("vol", 1, 4, 3).unwrap();
        assert_eq!(height_maps(&vol, grid).unwrap(), vec![0, 1, 3, 3]);
    }

    #[test]
    fn tall_columns_match_a_plain_scan() {
        let f = FREE;
        for z in [1usize, 5, 16, 17, 40] {
            for top in 0..=z {
                let mut column = vec![f; z];
                if top > 0 {
                    column[top - 1] = 3;
                    column[0] = 11;
                }
                assert_eq!(column_height(&column) as usize, top, "z {z}");
                if let Ok(c16) = <[u8; 16]>::try_from(column.as_slice()) {
                    assert_eq!(column_height16(&c16) as usize, top);
                }
            }
        }
    }

    #[test]
    fn batch_of_two_frames() {
        let f = FREE;
        let vol = [0, f, f, f, 16, f];
        let grid = Grid::new("vol", 1, 1, 3).unwrap();
        assert_eq!(height_maps(&vol, grid).unwrap(), vec![1, 2]);
    }

    #[test]
    fn checked_maps_agree_and_catch_every_bad_label() {
        for z in [3usize, 16] {
            let grid = Grid::new("vol", 2, 3, z).unwrap();
            let mut vol: Vec<u8> = (0..grid.voxels()).map(|i| (i * 7 % 18) as u8).collect();
            for (level, (checked, unchecked)) in crate::simd::tests::every_level(|| {
                (
                    height_map_checked(&vol, grid),
                    height_map_unchecked(&vol, grid),
                )
            }) {
                let plain: Vec<u8> = vol.chunks_exact(z).map(column_height).collect();
                assert_eq!(checked.as_ref(), Some(&plain), "{level}");
                assert_eq!(unchecked, plain, "{level}");
            }
            for bad in [18u8, 0x7f, 0x80, 0xff] {
                for i in [0, grid.voxels() / 2, grid.voxels() - 1] {
                    let old = vol[i];
                    vol[i] = bad;
                    for (level, map) in
                        crate::simd::tests::every_level(|| height_map_checked(&vol, grid))
                    {
                        assert_eq!(map, None, "z {z} label {bad} {level}");
                    }
                    vol[i] = old;
                }
            }
        }
    }

    #[test]
    fn rejects_bad_labels_and_sizes() {
        let grid = Grid::new("vol", 1, 1, 2).unwrap();
        assert!(height_maps(&[18, 0], grid).is_err());
        assert!(height_maps(&[1, 0, 3], grid).is_err());
    }
}
