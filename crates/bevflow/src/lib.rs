//! Coarse BEV-flow forecasting (FSF-Net, Appendix A): height maps of label volumes, robust
//! homographies between consecutive height maps, nearest-neighbour column warping.
//!
//! Volumes are `u8` labels laid out `(N, X, Y, Z)` (columns contiguous along `z`), label 17
//! is free. A homography maps a pixel `(u, v, 1)` of one frame to the next, `u` being the
//! axis-1 index and `v` the axis-0 index, as OpenCV does for an image whose rows are axis 0.
//!
//! Every public entry point checks its arguments, once, and fails with an [`InputError`]
//! naming the argument as the Python API calls it; the steps it runs take them as checked.
//! Arrays that come with a shape (from numpy) are read by [`Grid::of_volumes`],
//! [`HistoryShape::of`], [`EgoMotion::from_array`], [`homography::from_array`],
//! [`ransac::points`], [`estimate::map_size`], [`scan::ScanShape::of_inputs`],
//! [`fusion::FusionShape::of_arrays`] and [`error::check_rows_and_labels`], which check the
//! shape; the Python binding (feature `python`) only borrows the arrays, calls these and
//! the engine without the GIL, and turns the errors into Python exceptions.

pub mod components;
pub mod cross_entropy;
pub mod direct;
pub mod dlt;
pub mod error;
pub mod estimate;
pub mod features;
pub mod forecast;
pub mod fusion;
pub mod grid;
pub mod heightmap;
pub mod homography;
pub mod image;
pub mod instances;
pub mod lookup;
pub mod lovasz;
pub mod matching;
pub mod ransac;
pub mod refine;
pub mod rows;
pub mod scan;
pub mod simd;
pub mod threads;
mod tracking;
pub mod vmath;
pub mod warp;

#[cfg(feature = "python")]
mod python;

pub use error::{InputError, Result};
pub use estimate::{estimate_homography, EstimateParams};
pub use forecast::{forecast, EgoMotion, Forecast, ForecastParams, HistoryShape, Motion};
pub use grid::Grid;
pub use heightmap::height_maps;
pub use homography::Homography;
pub use ransac::{find_homography, Fit, RansacParams};
pub use warp::{flow, warp, Edge};

/// Label of a free voxel.
pub const FREE: u8 = 17;
