//! Bindings of the losses with their gradients: the fused softmax cross-entropy and the
//! Lovasz-softmax; float32 rows and int64 labels in, the loss and its gradient out, the core
//! run without the GIL on the thread count torch uses.

use numpy::PyArrayDyn;
use pyo3::prelude::*;

use super::{detached, to_py, Array};
use crate::cross_entropy::softmax_cross_entropy as core;
use crate::error::check_rows_and_labels;
use crate::lovasz::lovasz_softmax as lovasz_core;
use crate::threads::check_threads;

/// The mean softmax cross-entropy of `scores` `(M, C)` against `labels` `(M,)` (optional class
/// `weight` `(C,)`), and its gradient `(M, C)`.
#[pyfunction]
#[pyo3(signature = (scores, labels, weight=None, threads=None))]
pub(crate) fn softmax_cross_entropy<'py>(
    py: Python<'py>,
    scores: &Bound<'py, PyAny>,
    labels: &Bound<'py, PyAny>,
    weight: Option<&Bound<'py, PyAny>>,
    threads: Option<usize>,
) -> PyResult<(f64, Bound<'py, PyArrayDyn<f32>>)> {
    let scores = Array::<f32>::read(scores, "scores", "a (M, C) float32 array")?;
    let labels = Array::<i64>::read(labels, "labels", "an (M,) int64 array")?;
    let weight = Array::<f32>::optional(weight, "weight", "a (C,) float32 array")?;
    check_rows_and_labels("scores", scores.shape(), labels.shape())?;
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let (x, t, w) = (
        scores.data(),
        labels.data(),
        weight.as_ref().map(Array::data),
    );
    let result = detached(py, threads.filter(|_| parallel), || core(x, t, w, parallel))?;
    Ok((result.loss, to_py(py, scores.shape(), result.grad)?))
}

/// The Lovasz-softmax loss of `probs` `(M, C)` (rows of class probabilities) against `labels`
/// `(M,)`, averaged over the classes present (`all_classes`: over every class), and its
/// gradient `(M, C)`.
#[pyfunction]
#[pyo3(signature = (probs, labels, all_classes=false, threads=None))]
pub(crate) fn lovasz_softmax<'py>(
    py: Python<'py>,
    probs: &Bound<'py, PyAny>,
    labels: &Bound<'py, PyAny>,
    all_classes: bool,
    threads: Option<usize>,
) -> PyResult<(f64, Bound<'py, PyArrayDyn<f32>>)> {
    let probs = Array::<f32>::read(probs, "probs", "a (M, C) float32 array")?;
    let labels = Array::<i64>::read(labels, "labels", "an (M,) int64 array")?;
    check_rows_and_labels("probs", probs.shape(), labels.shape())?;
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let (p, t) = (probs.data(), labels.data());
    let result = detached(py, threads.filter(|_| parallel), || {
        lovasz_core(p, t, all_classes, parallel)
    })?;
    Ok((result.loss, to_py(py, probs.shape(), result.grad)?))
}
