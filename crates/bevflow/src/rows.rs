//! Operations along the rows of contiguous `(M, C)` `f32` scores, as channels-last class
//! scores hold them (`C` = 18 occupancy classes): a row's values are adjacent, so a row is
//! one short loop, where torch's kernels for a reduction over a last axis of 18 run well
//! below memory speed.

use rayon::prelude::*;

use crate::error::{filled_vec, InputError, Result};
use crate::simd::vectorized;
use crate::vmath;

/// Rows per task: enough to amortise a task, few enough to stay in cache between passes.
const BLOCK_ROWS: usize = 256;

/// Independent partial results of [`row_max`] and [`row_sum`]: one chain per row would wait
/// on every operation's latency, four chains keep the unit busy.
const LANES: usize = 4;

/// The largest value of `row` (`-inf` when empty; NaNs are skipped, as `f32::max` does).
#[inline(always)]
pub fn row_max(row: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l = l.max(v);
        }
    }
    let rest = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    lanes.iter().copied().fold(rest, f32::max)
}

/// The sum of `row`, in [`LANES`] partial sums.
#[inline(always)]
pub fn row_sum(row: &[f32]) -> f32 {
    let mut lanes = [0.0_f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l += v;
        }
    }
    let rest: f32 = chunks.remainder().iter().sum();
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]) + rest
}

/// `C` of `len` scores in rows of `classes`, checked.
fn check(len: usize, classes: usize) -> Result<usize> {
    if classes == 0 || !len.is_multiple_of(classes) {
        return Err(InputError::new(
            "scores",
            format!("expected (M, C) scores with C >= 1, got {len} values in rows of {classes}"),
        ));
    }
    Ok(len / classes)
}

/// The softmax of every row of `scores` (rows of `classes`), shifted by the row's maximum.
pub fn softmax_rows(scores: &[f32], classes: usize, parallel: bool) -> Result<Vec<f32>> {
    check(scores.len(), classes)?;
    let mut out = filled_vec("scores", Some(scores.len()), 0.0_f32)?;
    let block = |(o, x): (&mut [f32], &[f32])| {
        vectorized(
            #[inline(always)]
            || softmax_block(x, classes, o),
        )
    };
    let size = BLOCK_ROWS * classes;
    if parallel {
        out.par_chunks_mut(size)
            .zip(scores.par_chunks(size))
            .for_each(block);
    } else {
        out.chunks_mut(size)
            .zip(scores.chunks(size))
            .for_each(block);
    }
    Ok(out)
}

#[inline(always)]
fn softmax_block(scores: &[f32], classes: usize, out: &mut [f32]) {
    let mut maxima = [0.0_f32; BLOCK_ROWS];
    for ((o, x), m) in out
        .chunks_exact_mut(classes)
        .zip(scores.chunks_exact(classes))
        .zip(maxima.iter_mut())
    {
        *m = row_max(x);
        for (o, &v) in o.iter_mut().zip(x) {
            *o = v - *m;
        }
    }
    for v in out.iter_mut() {
        *v = vmath::exp(*v);
    }
    for o in out.chunks_exact_mut(classes) {
        let scale = 1.0 / row_sum(o);
        for v in o.iter_mut() {
            *v *= scale;
        }
    }
}

/// The index of every row's largest score, rows of `classes`: the first of equal ones, and
/// a NaN counts as the largest (as in torch).
pub fn argmax_rows(scores: &[f32], classes: usize, parallel: bool) -> Result<Vec<i64>> {
    let rows = check(scores.len(), classes)?;
    let mut out = filled_vec("scores", Some(rows), 0_i64)?;
    let block = |(o, x): (&mut [i64], &[f32])| {
        for (o, row) in o.iter_mut().zip(x.chunks_exact(classes)) {
            let mut best = 0;
            for (c, &v) in row.iter().enumerate().skip(1) {
                let top = row[best];
                if v > top || (v.is_nan() && !top.is_nan()) {
                    best = c;
                }
            }
            *o = best as i64;
        }
    };
    let size = BLOCK_ROWS * classes;
    if parallel {
        out.par_chunks_mut(BLOCK_ROWS)
            .zip(scores.par_chunks(size))
            .for_each(block);
    } else {
        out.chunks_mut(BLOCK_ROWS)
            .zip(scores.chunks(size))
            .for_each(block);
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn softmax_rows_sum_to_one_and_match_the_definition() {
        let classes = 18;
        let scores: Vec<f32> = (0..600 * classes)
            .map(|i| ((i * 7919 % 1013) as f32 / 50.0) - 10.0)
            .collect();
        for parallel in [false, true] {
            let probs = softmax_rows(&scores, classes, parallel).unwrap();
            for (p, x) in probs.chunks(classes).zip(scores.chunks(classes)) {
                let z: f64 = x.iter().map(|&v| f64::from(v).exp()).sum();
                for (&p, &v) in p.iter().zip(x) {
                    assert!((f64::from(p) - f64::from(v).exp() / z).abs() < 1e-6);
                }
            }
        }
        let huge = softmax_rows(&[1e4, 1e4 - 1.0, -1e4], 3, false).unwrap();
        assert!(
            (huge[0] - 0.731_058_6).abs() < 1e-6 && huge[2] < 1e-30,
            "{huge:?}"
        );
    }

    #[test]
    fn row_reductions_of_any_length() {
        for len in 0..12 {
            let row: Vec<f32> = (0..len).map(|i| (i * 5 % 7) as f32 - 3.0).collect();
            let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert_eq!(row_max(&row), max);
            assert_eq!(row_sum(&row), row.iter().sum::<f32>()); // small integers: exact
        }
    }

    #[test]
    fn argmax_takes_the_first_of_equal_maxima() {
        let scores = [
            1.0,
            3.0,
            3.0,
            0.0,
            -1.0,
            -2.0,
            5.0,
            5.0,
            2.0,
            f32::NAN,
            4.0,
            1.0,
        ];
        assert_eq!(argmax_rows(&scores, 3, false).unwrap(), vec![1, 0, 0, 0]);
        assert_eq!(argmax_rows(&scores, 4, true).unwrap(), vec![1, 2, 1]);
        let err = argmax_rows(&scores, 5, false).err().unwrap();
        assert!(
            err.to_string().starts_with("scores: expected (M, C)"),
            "{err}"
        );
        assert!(softmax_rows(&scores, 0, false).is_err());
    }
}
