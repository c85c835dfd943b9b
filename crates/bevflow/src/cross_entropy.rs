//! Softmax cross-entropy of score rows, fused: one pass over the rows gives the mean loss and
//! its gradient, the (weighted) softmax less the one-hot label, which is all a training
//! step's backward needs. Rows are contiguous `(M, C)` `f32` scores, as a channels-last
//! logit tensor holds them; the loss is `sum_m w[y_m] (lse(x_m) - x_m[y_m]) / sum_m w[y_m]`,
//! `torch.nn.functional.cross_entropy`'s mean with class weights `w` (1 when not given).

use rayon::prelude::*;

use crate::error::{filled_vec, indices_below, InputError, Result};
use crate::rows::{row_max, row_sum};
use crate::simd::vectorized;
use crate::vmath;

/// Rows per task and per pass: a block of them stays in the first-level cache between the
/// passes (max, exp, normalise).
const BLOCK_ROWS: usize = 256;

/// The mean loss and `d loss / d scores`, `(M, C)` like the scores.
pub struct CrossEntropy {
    pub loss: f64,
    pub grad: Vec<f32>,
}

/// [`CrossEntropy`] of `scores` (`labels.len()` rows of `C` classes) against `labels` (each
/// in `0..C`), with optional class `weights` (`C`). No rows (or a zero total weight) give a
/// NaN loss, as torch does. `parallel` spreads blocks of rows over the current rayon pool.
pub fn softmax_cross_entropy(
    scores: &[f32],
    labels: &[i64],
    weights: Option<&[f32]>,
    parallel: bool,
) -> Result<CrossEntropy> {
    let rows = labels.len();
    let classes = classes_of(scores.len(), rows)?;
    if let Some(w) = weights {
        if w.len() != classes {
            return Err(InputError::new(
                "weight",
                format!("expected one weight per class ({classes}), got {}", w.len()),
            ));
        }
    }
    let targets = targets(labels, classes)?;
    let weight_of = |t: usize| weights.map_or(1.0, |w| f64::from(w[t]));
    let total: f64 = targets.iter().map(|&t| weight_of(t)).sum();
    let mut grad = filled_vec("scores", rows.checked_mul(classes), 0.0_f32)?;
    let scale = 1.0 / total;
    let block = |(out, (x, t)): (&mut [f32], (&[f32], &[usize]))| {
        vectorized(
            #[inline(always)]
            || rows_block(x, t, classes, weights, scale, out),
        )
    };
    let size = BLOCK_ROWS * classes;
    let loss: f64 = if parallel {
        let inputs = scores.par_chunks(size).zip(targets.par_chunks(BLOCK_ROWS));
        grad.par_chunks_mut(size).zip(inputs).map(block).sum()
    } else {
        let inputs = scores.chunks(size).zip(targets.chunks(BLOCK_ROWS));
        grad.chunks_mut(size).zip(inputs).map(block).sum()
    };
    Ok(CrossEntropy {
        loss: loss * scale,
        grad,
    })
}

/// Classes per row of `len` scores over `rows` rows.
fn classes_of(len: usize, rows: usize) -> Result<usize> {
    if rows == 0 {
        return match len {
            0 => Ok(1),
            _ => Err(InputError::new("scores", "scores given for no labels")),
        };
    }
    if len == 0 || !len.is_multiple_of(rows) {
        return Err(InputError::new(
            "scores",
            format!("expected (rows, classes) scores for {rows} labels, got {len} values"),
        ));
    }
    Ok(len / rows)
}

/// The labels as indices, each checked to be a class.
fn targets(labels: &[i64], classes: usize) -> Result<Vec<usize>> {
    indices_below("labels", labels, classes, |label, row| {
        format!("label {label} at row {row} is not a class of 0..{classes}")
    })
}

/// One block of rows: writes the gradient into `out` and returns the block's summed
/// weighted loss (not yet divided by the total weight).
#[inline(always)]
fn rows_block(
    scores: &[f32],
    targets: &[usize],
    classes: usize,
    weights: Option<&[f32]>,
    scale: f64,
    out: &mut [f32],
) -> f64 {
    let mut maxima = [0.0_f32; BLOCK_ROWS];
    let mut sums = [0.0_f32; BLOCK_ROWS];
    let rows = out
        .chunks_exact_mut(classes)
        .zip(scores.chunks_exact(classes));
    for ((o, x), m) in rows.zip(maxima.iter_mut()) {
        *m = row_max(x);
        for (o, &v) in o.iter_mut().zip(x) {
            *o = v - *m;
        }
    }
    for v in out.iter_mut() {
        *v = vmath::exp(*v);
    }
    for (o, s) in out.chunks_exact(classes).zip(sums.iter_mut()) {
        *s = row_sum(o);
    }
    let mut loss = 0.0_f64;
    let rows = out
        .chunks_exact_mut(classes)
        .zip(scores.chunks_exact(classes));
    for ((((o, x), &t), &m), &sum) in rows.zip(targets).zip(&maxima).zip(&sums) {
        let w = weights.map_or(1.0, |w| w[t]);
        let lse = m + sum.ln();
        loss += f64::from(w) * f64::from(lse - x[t]);
        let factor = (f64::from(w) * scale) as f32;
        let row_scale = factor / sum;
        for v in o.iter_mut() {
            *v *= row_scale;
        }
        o[t] -= factor;
    }
    loss
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The loss and gradient in f64, the textbook way: log-softmax, then its gradient.
    fn reference(scores: &[f32], labels: &[i64], weights: Option<&[f32]>) -> (f64, Vec<f64>) {
        let classes = scores.len() / labels.len();
        let w = |t: usize| weights.map_or(1.0, |w| f64::from(w[t]));
        let total: f64 = labels.iter().map(|&t| w(t as usize)).sum();
        let mut loss = 0.0;
        let mut grad = vec![0.0; scores.len()];
        for (row, &label) in labels.iter().enumerate() {
            let x: Vec<f64> = scores[row * classes..(row + 1) * classes]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let t = label as usize;
            let lse = x.iter().map(|v| v.exp()).sum::<f64>().ln();
            loss += w(t) * (lse - x[t]);
            for c in 0..classes {
                let onehot = if c == t { 1.0 } else { 0.0 };
                grad[row * classes + c] = w(t) * ((x[c] - lse).exp() - onehot) / total;
            }
        }
        (loss / total, grad)
    }

    /// Deterministic scores in about [-spread, spread] and labels.
    fn case(rows: usize, classes: usize, spread: f32) -> (Vec<f32>, Vec<i64>) {
        let scores = (0..rows * classes)
            .map(|i| ((i * 7919 % 1013) as f32 / 506.5 - 1.0) * spread)
            .collect();
        let labels = (0..rows).map(|i| (i * 31 % classes) as i64).collect();
        (scores, labels)
    }

    #[test]
    fn loss_and_gradient_match_the_log_softmax_reference() {
        // 600 rows: two full blocks and a partial one; 18 classes as the occupancy labels
        for (classes, spread, weighted) in [(18, 4.0, false), (18, 40.0, true), (5, 1.0, true)] {
            let (scores, labels) = case(600, classes, spread);
            let weights: Vec<f32> = (0..classes).map(|c| 0.5 + c as f32 * 0.25).collect();
            let weights = weighted.then_some(weights.as_slice());
            let (loss, grad) = reference(&scores, &labels, weights);
            for parallel in [false, true] {
                let got = softmax_cross_entropy(&scores, &labels, weights, parallel).unwrap();
                assert!(
                    (got.loss - loss).abs() < 1e-5 * loss.max(1.0),
                    "{} {loss}",
                    got.loss
                );
                for (g, r) in got.grad.iter().zip(&grad) {
                    assert!((f64::from(*g) - r).abs() < 1e-7, "{g} {r}");
                }
            }
        }
    }

    #[test]
    fn huge_scores_neither_overflow_nor_lose_the_label() {
        let scores = [1e4_f32, 0.0, -1e4, 3e4, 3e4 - 1.0, 0.0];
        let got = softmax_cross_entropy(&scores, &[1, 0], None, false).unwrap();
        let (loss, grad) = reference(&[0.0, -1e4, -2e4, 0.0, -1.0, -3e4], &[1, 0], None);
        assert!((got.loss - loss).abs() < 1e-3, "{} {loss}", got.loss);
        assert!((got.loss - (1e4 + 0.313_261_7) / 2.0).abs() < 1e-2);
        for (g, r) in got.grad.iter().zip(&grad) {
            assert!((f64::from(*g) - r).abs() < 1e-6, "{g} {r}");
        }
    }

    #[test]
    fn bad_labels_shapes_and_weights_are_refused() {
        let scores = [0.0_f32; 6];
        let err = softmax_cross_entropy(&scores, &[0, 3], None, false)
            .err()
            .unwrap();
        assert_eq!(
            err.to_string(),
            "labels: label 3 at row 1 is not a class of 0..3"
        );
        let err = softmax_cross_entropy(&scores, &[-1, 0], None, false)
            .err()
            .unwrap();
        assert!(
            err.to_string().starts_with("labels: label -1 at row 0"),
            "{err}"
        );
        let err = softmax_cross_entropy(&scores, &[0; 4], None, false)
            .err()
            .unwrap();
        assert!(
            err.to_string()
                .starts_with("scores: expected (rows, classes)"),
            "{err}"
        );
        let err = softmax_cross_entropy(&scores, &[], None, false)
            .err()
            .unwrap();
        assert_eq!(err.to_string(), "scores: scores given for no labels");
        let err = softmax_cross_entropy(&scores, &[0, 0], Some(&[1.0]), false)
            .err()
            .unwrap();
        assert_eq!(
            err.to_string(),
            "weight: expected one weight per class (3), got 1"
        );
        let empty = softmax_cross_entropy(&[], &[], None, false).unwrap();
        assert!(empty.loss.is_nan() && empty.grad.is_empty());
    }
}
