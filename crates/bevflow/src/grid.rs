//! Grid shapes and the validation of label volumes.

use crate::error::{InputError, Result};
use crate::FREE;

/// Shape `(X, Y, Z)` of one frame; columns are contiguous along `z`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    pub x: usize,
    pub y: usize,
    pub z: usize,
}

impl Grid {
    /// A grid with every side at least 1 and at most 255 height levels (a height map is u8).
    pub fn new(argument: &'static str, x: usize, y: usize, z: usize) -> Result<Self> {
        if x == 0 || y == 0 || z == 0 {
            return Err(InputError::new(
                argument,
                format!("expected a non-empty (X, Y, Z) grid, got ({x}, {y}, {z})"),
            ));
        }
        if z > 255 {
            return Err(InputError::new(
                argument,
                format!("expected at most 255 height levels (Z), got {z}"),
            ));
        }
        if x.checked_mul(y).and_then(|n| n.checked_mul(z)).is_none() {
            return Err(InputError::new(
                argument,
                format!("expected at most usize::MAX voxels, got ({x}, {y}, {z})"),
            ));
        }
        Ok(Self { x, y, z })
    }

    /// The grid of label volumes of shape `(..., X, Y, Z)`: their last three axes.
    pub fn of_volumes(argument: &'static str, shape: &[usize]) -> Result<Self> {
        let [.., x, y, z] = *shape else {
            return Err(InputError::new(
                argument,
                format!(
                    "expected a uint8 label array of shape (..., X, Y, Z), got shape {shape:?}"
                ),
            ));
        };
        Self::new(argument, x, y, z)
    }

    /// Number of voxels of one frame.
    pub fn voxels(&self) -> usize {
        self.x * self.y * self.z
    }

    /// Number of columns (cells of the height map) of one frame.
    pub fn cells(&self) -> usize {
        self.x * self.y
    }
}

/// Fails unless every label is at most [`FREE`].
pub fn check_labels(argument: &'static str, labels: &[u8]) -> Result<()> {
    let max = crate::simd::vectorized(
        #[inline(always)]
        || labels.iter().copied().fold(0u8, u8::max),
    );
    if max > FREE {
        return Err(InputError::new(
            argument,
            format!("expected labels 0..={FREE} (17 = free), found {max}"),
        ));
    }
    Ok(())
}

/// Fails unless `data` holds a whole number of frames of `grid`; returns that number.
pub fn frame_count(argument: &'static str, data: &[u8], grid: Grid) -> Result<usize> {
    if !data.len().is_multiple_of(grid.voxels()) {
        return Err(InputError::new(
            argument,
            format!(
                "expected a multiple of {} voxels, got {}",
                grid.voxels(),
                data.len()
            ),
        ));
    }
    Ok(data.len() / grid.voxels())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn rejects_empty_and_too_tall_grids() {
        assert!(Grid::new("vol", 0, 4, 4).is_err());
        assert!(Grid::new("vol", 4, 4, 256).is_err());
        assert!(Grid::new("vol", 4, 4, 255).is_ok());
        assert!(Grid::new("vol", usize::MAX, 2, 1).is_err());
    }

    #[test]
    fn volumes_take_the_last_three_axes() {
        let grid = Grid::of_volumes("vol", &[2, 3, 5, 7, 4]).unwrap();
        assert_eq!(grid, Grid::new("vol", 5, 7, 4).unwrap());
        let e = Grid::of_volumes("vol", &[8, 4]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "vol: expected a uint8 label array of shape (..., X, Y, Z), got shape [8, 4]"
        );
        assert_eq!(
            Grid::of_volumes("vol", &[2, 0, 3]).unwrap_err().argument,
            "vol"
        );
    }

    #[test]
    fn labels_above_free_are_rejected() {
        assert!(check_labels("vol", &[0, 17, 3]).is_ok());
        let e = check_labels("vol", &[0, 18]).unwrap_err();
        assert!(e.message.contains("18"));
    }
}
