//! Binding of the table lookup's gradient: int64 indices and the float32 output gradient in,
//! the table's gradient out, the core run without the GIL on the thread count torch uses.

use numpy::PyArrayDyn;
use pyo3::prelude::*;

use super::{detached, input_error, to_py, Array};
use crate::lookup::lookup_grad as core;
use crate::threads::check_threads;

/// `d table` `(rows, W)` of `out = table[indices]` given `grad = d out`, `(..., W)` for
/// `indices` `(...)`.
#[pyfunction]
#[pyo3(signature = (indices, grad, rows, threads=None))]
pub(crate) fn lookup_grad<'py>(
    py: Python<'py>,
    indices: &Bound<'py, PyAny>,
    grad: &Bound<'py, PyAny>,
    rows: usize,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let indices = Array::<i64>::read(indices, "indices", "an int64 array")?;
    let grad = Array::<f32>::read(grad, "grad", "a float32 array of shape (*indices.shape, W)")?;
    let Some((&width, _)) = grad
        .shape()
        .split_last()
        .filter(|(_, lead)| *lead == indices.shape())
    else {
        return Err(input_error(
            "grad",
            format!(
                "expected the indices' shape {:?} and one more axis (W), got {:?}",
                indices.shape(),
                grad.shape()
            ),
        ));
    };
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let (i, g) = (indices.data(), grad.data());
    let table = detached(py, threads.filter(|_| parallel), || {
        core(i, g, rows, width, parallel)
    })?;
    to_py(py, &[rows, width], table)
}
