//! Bindings of the row operations: float32 scores `(..., C)` in, the core run without the
//! GIL on the thread count torch uses.

use numpy::PyArrayDyn;
use pyo3::prelude::*;

use super::{detached, input_error, to_py, Array};
use crate::rows;
use crate::threads::check_threads;

const SCORES: &str = "a float32 array of shape (..., C)";

/// The scores and their row width `C` (the last axis).
fn read<'py>(scores: &Bound<'py, PyAny>) -> PyResult<(Array<'py, f32>, usize)> {
    let array = Array::<f32>::read(scores, "scores", SCORES)?;
    let classes = *array
        .shape()
        .last()
        .ok_or_else(|| input_error("scores", format!("expected {SCORES}, got a 0-d array")))?;
    Ok((array, classes))
}

/// The softmax over the last axis of `scores`, `(..., C)`.
#[pyfunction]
#[pyo3(signature = (scores, threads=None))]
pub(crate) fn softmax_rows<'py>(
    py: Python<'py>,
    scores: &Bound<'py, PyAny>,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let (scores, classes) = read(scores)?;
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let data = scores.data();
    let out = detached(py, threads.filter(|_| parallel), || {
        rows::softmax_rows(data, classes, parallel)
    })?;
    to_py(py, scores.shape(), out)
}

/// The index of the largest score over the last axis of `scores`, `(...)` int64.
#[pyfunction]
#[pyo3(signature = (scores, threads=None))]
pub(crate) fn argmax_rows<'py>(
    py: Python<'py>,
    scores: &Bound<'py, PyAny>,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<i64>>> {
    let (scores, classes) = read(scores)?;
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let data = scores.data();
    let out = detached(py, threads.filter(|_| parallel), || {
        rows::argmax_rows(data, classes, parallel)
    })?;
    let shape = scores.shape();
    to_py(py, &shape[..shape.len() - 1], out)
}
