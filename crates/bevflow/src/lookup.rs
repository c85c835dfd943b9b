//! The gradient of a table lookup (an embedding, `out[m] = table[index[m]]`): the rows of the
//! output's gradient summed per index. Torch's CPU kernel for it sorts the indices first; a
//! class-embedding table has 18 rows, looked up once per voxel, so one pass that adds each
//! row into its table row does the same work without the sort.

use rayon::prelude::*;

use crate::error::{filled_vec, indices_below, InputError, Result};

/// Gradient rows per task: each task sums into its own copy of the table.
const BLOCK_ROWS: usize = 16_384;

/// `d table`, `(rows, width)`, of the lookup `out[m] = table[indices[m]]` given `d out`,
/// `grad` `(indices.len(), width)`. Every index must lie in `0..rows`. `parallel` spreads
/// blocks of indices over the current rayon pool (their tables summed at the end).
pub fn lookup_grad(
    indices: &[i64],
    grad: &[f32],
    rows: usize,
    width: usize,
    parallel: bool,
) -> Result<Vec<f32>> {
    if Some(grad.len()) != indices.len().checked_mul(width) {
        return Err(InputError::new(
            "grad",
            format!(
                "expected {} x {width} gradient values for {} indices, got {}",
                indices.len(),
                width,
                grad.len()
            ),
        ));
    }
    let targets = indices_below("indices", indices, rows, |index, m| {
        format!("index {index} at position {m} is not a row of 0..{rows}")
    })?;
    let size = rows.checked_mul(width);
    let mut table = filled_vec("table", size, 0.0_f32)?;
    if width == 0 {
        return Ok(table);
    }
    let block = |(t, g): (&[usize], &[f32]), table: &mut [f32]| {
        for (&row, values) in t.iter().zip(g.chunks_exact(width)) {
            let slot = &mut table[row * width..(row + 1) * width];
            for (s, &v) in slot.iter_mut().zip(values) {
                *s += v;
            }
        }
    };
    if parallel && targets.len() > BLOCK_ROWS {
        let len = table.len();
        let partial = targets
            .par_chunks(BLOCK_ROWS)
            .zip(grad.par_chunks(BLOCK_ROWS * width))
            .fold(
                || vec![0.0_f32; len],
                |mut acc, chunk| {
                    block(chunk, &mut acc);
                    acc
                },
            )
            .reduce_with(|mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            });
        if let Some(sum) = partial {
            table = sum;
        }
    } else {
        block((&targets, grad), &mut table);
    }
    Ok(table)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn sums_the_gradient_rows_of_each_index() {
        let indices = [2_i64, 0, 2, 2];
        let grad = [1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0];
        for parallel in [false, true] {
            let table = lookup_grad(&indices, &grad, 3, 2, parallel).unwrap();
            assert_eq!(table, vec![2.0, 20.0, 0.0, 0.0, 8.0, 80.0]);
        }
    }

    #[test]
    fn parallel_blocks_sum_to_the_sequential_table() {
        let n = 3 * BLOCK_ROWS + 5;
        let indices: Vec<i64> = (0..n).map(|m| (m * 7 % 18) as i64).collect();
        let grad: Vec<f32> = (0..n * 4).map(|v| (v % 13) as f32 - 6.0).collect();
        let sequential = lookup_grad(&indices, &grad, 18, 4, false).unwrap();
        let parallel = lookup_grad(&indices, &grad, 18, 4, true).unwrap();
        // small integers: every partial sum is exact, so the two agree bit for bit
        assert_eq!(sequential, parallel);
        let row0: f32 = (0..n)
            .filter(|m| m * 7 % 18 == 0)
            .map(|m| grad[m * 4])
            .sum();
        assert_eq!(sequential[0], row0);
    }

    #[test]
    fn refuses_indices_outside_the_table_and_short_gradients() {
        let err = lookup_grad(&[0, 3], &[0.0; 4], 3, 2, false).unwrap_err();
        assert!(err.to_string().contains("index 3 at position 1"), "{err}");
        assert!(lookup_grad(&[-1], &[0.0; 2], 3, 2, false).is_err());
        let err = lookup_grad(&[0, 1], &[0.0; 3], 3, 2, false).unwrap_err();
        assert!(err.to_string().contains("grad"), "{err}");
        assert_eq!(lookup_grad(&[], &[], 2, 3, true).unwrap(), vec![0.0; 6]);
    }
}
