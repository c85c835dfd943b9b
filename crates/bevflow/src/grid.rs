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
        Ok(Self { x, y, z })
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
    }

    #[test]
    fn labels_above_free_are_rejected() {
        assert!(check_labels("vol", &[0, 17, 3]).is_ok());
        let e = check_labels("vol", &[0, 18]).unwrap_err();
        assert!(e.message.contains("18"));
    }
}
