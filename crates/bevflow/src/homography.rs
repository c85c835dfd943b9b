//! The homography type and its checks. A homography maps a pixel `(u, v, 1)` of one frame to
//! the next, `u` being the axis-1 index and `v` the axis-0 index (OpenCV's `(x, y)`).

use nalgebra::{Matrix3, Vector3};

use crate::error::{InputError, Result};

/// A 3 x 3 homography.
pub type Homography = Matrix3<f64>;

/// Fails unless every entry is finite.
pub fn check_finite(argument: &'static str, h: &Homography) -> Result<()> {
    if h.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(InputError::new(
            argument,
            "expected a (3, 3) homography of finite values, found NaN or inf",
        ))
    }
}

/// The homography of a row-major float64 array of shape `(3, 3)`.
pub fn from_array(argument: &'static str, shape: &[usize], data: &[f64]) -> Result<Homography> {
    if shape != [3, 3] || data.len() != 9 {
        return Err(InputError::new(
            argument,
            format!("expected a (3, 3) float64 homography, got shape {shape:?}"),
        ));
    }
    Ok(Homography::from_row_slice(data))
}

/// `h` scaled so that `h[2, 2] == 1`, or an error when that is impossible.
pub fn normalized(argument: &'static str, h: &Homography) -> Result<Homography> {
    check_finite(argument, h)?;
    let scale = h[(2, 2)];
    if scale.abs() < 1e-12 {
        return Err(InputError::new(
            argument,
            "expected a homography with H[2, 2] != 0",
        ));
    }
    Ok(h / scale)
}

/// The inverse of `h`, normalised, or an error for a singular matrix.
pub fn inverse(argument: &'static str, h: &Homography) -> Result<Homography> {
    normalized(argument, &inverse_unscaled(argument, h)?)
}

/// The inverse of `h` as computed (not rescaled), or an error for a singular matrix.
pub fn inverse_unscaled(argument: &'static str, h: &Homography) -> Result<Homography> {
    check_finite(argument, h)?;
    h.try_inverse()
        .filter(|m| m.iter().all(|x| x.is_finite()))
        .ok_or_else(|| InputError::new(argument, "expected an invertible (3, 3) homography"))
}

/// Image of the pixel `(u, v)`, or `None` where it maps to infinity.
#[inline]
pub fn apply(h: &Homography, u: f64, v: f64) -> Option<(f64, f64)> {
    let p = h * Vector3::new(u, v, 1.0);
    if p.z.abs() < f64::EPSILON {
        None
    } else {
        Some((p.x / p.z, p.y / p.z))
    }
}

/// Mean distance between the images of every grid cell under `a` and `b`: the homography
/// error used by the tests and the benchmark (cells where either is infinite are skipped).
pub fn mean_grid_error(a: &Homography, b: &Homography, rows: usize, cols: usize) -> f64 {
    let mut total = 0.0;
    let mut count = 0usize;
    for v in 0..rows {
        for u in 0..cols {
            if let (Some(p), Some(q)) = (apply(a, u as f64, v as f64), apply(b, u as f64, v as f64))
            {
                total += ((p.0 - q.0).powi(2) + (p.1 - q.1).powi(2)).sqrt();
                count += 1;
            }
        }
    }
    if count == 0 {
        f64::INFINITY
    } else {
        total / count as f64
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn arrays_of_three_by_three_only() {
        let data: Vec<f64> = (0..9).map(f64::from).collect();
        let h = from_array("H", &[3, 3], &data).unwrap();
        assert_eq!(h[(1, 2)], 5.0);
        let e = from_array("H", &[2, 2], &data[..4]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "H: expected a (3, 3) float64 homography, got shape [2, 2]"
        );
        assert!(from_array("H", &[9], &data).is_err());
    }

    #[test]
    fn inverse_of_a_shift() {
        let h = Homography::new(1.0, 0.0, 3.0, 0.0, 1.0, -2.0, 0.0, 0.0, 1.0);
        let inv = inverse("H", &h).unwrap();
        assert_eq!(apply(&inv, 3.0, -2.0), Some((0.0, 0.0)));
    }

    #[test]
    fn rejects_singular_and_nan() {
        assert!(inverse("H", &Homography::zeros()).is_err());
        let mut h = Homography::identity();
        h[(0, 1)] = f64::NAN;
        assert!(check_finite("H", &h).is_err());
    }

    #[test]
    fn grid_error_of_a_shift_is_its_length() {
        let h = Homography::new(1.0, 0.0, 3.0, 0.0, 1.0, 4.0, 0.0, 0.0, 1.0);
        let e = mean_grid_error(&h, &Homography::identity(), 5, 6);
        assert!((e - 5.0).abs() < 1e-12);
    }
}
