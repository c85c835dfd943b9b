//! The Lovasz-softmax loss (Berman et al., CVPR 2018) of class probabilities, its value and
//! its gradient in one call. Each class sorts the errors `|fg - p|` of all rows, descending;
//! the loss is the mean over the classes of `sum_k e_(k) g_k`, where `g_k` is the step of the
//! Jaccard loss when the `k`-th largest error joins the mispredicted set. Torch spends most of
//! this in one comparison sort per class; the errors lie in `[0, 1]`, whose bits order like
//! the numbers, so three counting passes over 11-bit digits sort them instead.

use rayon::prelude::*;

use crate::error::{filled_vec, indices_below, InputError, Result};

/// The mean loss and `d loss / d probs`, `(M, C)` like the probabilities.
pub struct Lovasz {
    pub loss: f64,
    pub grad: Vec<f32>,
}

/// [`Lovasz`] of `probs` (`labels.len()` rows of `C` class probabilities) against `labels`
/// (each in `0..C`): the mean over the classes present in `labels`, or with `all_classes` over
/// every class (an absent class then adds its largest probability). No rows, or no class to
/// average, give a loss of 0 and a zero gradient. `parallel` spreads the classes over the
/// current rayon pool; the result does not depend on it.
pub fn lovasz_softmax(
    probs: &[f32],
    labels: &[i64],
    all_classes: bool,
    parallel: bool,
) -> Result<Lovasz> {
    let rows = labels.len();
    if rows == 0 {
        return match probs.len() {
            0 => Ok(Lovasz {
                loss: 0.0,
                grad: Vec::new(),
            }),
            _ => Err(InputError::new(
                "probs",
                "probabilities given for no labels",
            )),
        };
    }
    if probs.is_empty() || !probs.len().is_multiple_of(rows) {
        return Err(InputError::new(
            "probs",
            format!(
                "expected (rows, classes) probabilities for {rows} labels, got {} values",
                probs.len()
            ),
        ));
    }
    if u32::try_from(rows).is_err() {
        return Err(InputError::new(
            "labels",
            format!("at most 2^32 - 1 rows, got {rows}"),
        ));
    }
    let classes = probs.len() / rows;
    let targets = indices_below("labels", labels, classes, |label, row| {
        format!("label {label} at row {row} is not a class of 0..{classes}")
    })?;
    let mut counts = vec![0_usize; classes];
    for &t in &targets {
        counts[t] += 1;
    }
    let chosen: Vec<usize> = (0..classes)
        .filter(|&c| all_classes || counts[c] > 0)
        .collect();
    let term = |&class: &usize| class_term(probs, &targets, classes, class, counts[class]);
    let terms: Vec<(f64, Vec<f32>)> = match parallel {
        true => chosen.par_iter().map(term).collect(),
        false => chosen.iter().map(term).collect(),
    };
    let mut grad = filled_vec("probs", Some(probs.len()), 0.0_f32)?;
    let share = 1.0 / chosen.len().max(1) as f64;
    let mut loss = 0.0;
    for (&class, (value, by_prob)) in chosen.iter().zip(&terms) {
        loss += value;
        for (row, &g) in grad.chunks_exact_mut(classes).zip(by_prob) {
            row[class] = (f64::from(g) * share) as f32;
        }
    }
    Ok(Lovasz {
        loss: loss * share,
        grad,
    })
}

/// One class's term `sum_k e_(k) g_k` and its gradient in the class's probability of every
/// row; `count` rows carry the class.
fn class_term(
    probs: &[f32],
    targets: &[usize],
    classes: usize,
    class: usize,
    count: usize,
) -> (f64, Vec<f32>) {
    // fg - p for every row: its absolute value is the error, its sign the error's slope
    let diffs: Vec<f32> = targets
        .iter()
        .zip(probs.chunks_exact(classes))
        .map(|(&t, row)| f32::from(u8::from(t == class)) - row[class])
        .collect();
    let order = descending(&diffs);
    let truth = count as f64;
    let (mut inside, mut outside, mut previous) = (0.0_f64, 0.0_f64, 0.0_f64);
    let mut value = 0.0_f64;
    let mut grad = vec![0.0_f32; diffs.len()];
    for &row in &order {
        let row = row as usize;
        match targets[row] == class {
            true => inside += 1.0,
            false => outside += 1.0,
        }
        // the Jaccard loss of the mispredicted set so far, and its step
        let jaccard = 1.0 - (truth - inside) / (truth + outside);
        let step = jaccard - previous;
        previous = jaccard;
        let diff = diffs[row];
        value += f64::from(diff.abs()) * step;
        // d |fg - p| / d p = -sign(fg - p), 0 where they are equal (as torch's abs)
        let slope = match diff {
            d if d > 0.0 => -1.0,
            d if d < 0.0 => 1.0,
            _ => 0.0,
        };
        grad[row] = (slope * step) as f32;
    }
    (value, grad)
}

/// Row indices ordered by `|diffs|` from largest to smallest (equal ones in row order; a NaN
/// sorts last): a stable least-significant-digit radix sort of the bits of the absolute
/// values, complemented so that larger sorts first.
fn descending(diffs: &[f32]) -> Vec<u32> {
    const DIGIT: u32 = 11;
    const BUCKETS: usize = 1 << DIGIT;
    let keys: Vec<u32> = diffs
        .iter()
        .map(|d| match d.is_nan() {
            true => u32::MAX,
            false => !d.abs().to_bits(),
        })
        .collect();
    let mut order: Vec<u32> = (0..keys.len() as u32).collect();
    let mut next = vec![0_u32; keys.len()];
    for shift in [0, DIGIT, 2 * DIGIT] {
        let digit = |row: u32| ((keys[row as usize] >> shift) as usize) & (BUCKETS - 1);
        let mut starts = vec![0_usize; BUCKETS];
        for &row in &order {
            starts[digit(row)] += 1;
        }
        let mut total = 0;
        for start in starts.iter_mut() {
            (*start, total) = (total, total + *start);
        }
        for &row in &order {
            let bucket = &mut starts[digit(row)];
            next[*bucket] = row;
            *bucket += 1;
        }
        std::mem::swap(&mut order, &mut next);
    }
    order
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The loss the textbook way, in f64: sort each class's errors, the Jaccard steps, the
    /// dot product; and its gradient by central differences.
    fn reference(probs: &[f32], labels: &[i64], all: bool) -> f64 {
        let classes = probs.len() / labels.len();
        let mut terms = Vec::new();
        for c in 0..classes {
            let fg: Vec<f64> = labels
                .iter()
                .map(|&t| f64::from(u8::from(t as usize == c)))
                .collect();
            let truth: f64 = fg.iter().sum();
            if truth == 0.0 && !all {
                continue;
            }
            let mut pairs: Vec<(f64, f64)> = fg
                .iter()
                .enumerate()
                .map(|(i, &f)| ((f - f64::from(probs[i * classes + c])).abs(), f))
                .collect();
            pairs.sort_by(|a, b| b.0.total_cmp(&a.0));
            let (mut inside, mut outside, mut previous, mut term) = (0.0, 0.0, 0.0, 0.0);
            for (e, f) in pairs {
                inside += f;
                outside += 1.0 - f;
                let jaccard = 1.0 - (truth - inside) / (truth + outside);
                term += e * (jaccard - previous);
                previous = jaccard;
            }
            terms.push(term);
        }
        match terms.len() {
            0 => 0.0,
            n => terms.iter().sum::<f64>() / n as f64,
        }
    }

    /// Rows of probabilities (summing to 1) with distinct errors, and labels.
    fn case(rows: usize, classes: usize, skip: usize) -> (Vec<f32>, Vec<i64>) {
        let mut probs = Vec::new();
        for r in 0..rows {
            let raw: Vec<f32> = (0..classes)
                .map(|c| ((r * 7919 + c * 104_729) % 1009) as f32 / 1009.0 + 0.01)
                .collect();
            let total: f32 = raw.iter().sum();
            probs.extend(raw.iter().map(|v| v / total));
        }
        // class `skip` never occurs
        let labels = (0..rows)
            .map(|r| match (r * 31 + r / 7) % classes {
                c if c == skip => ((c + 1) % classes) as i64,
                c => c as i64,
            })
            .collect();
        (probs, labels)
    }

    #[test]
    fn loss_matches_the_sorted_definition_for_present_and_all_classes() {
        for (rows, classes) in [(300, 18), (7, 3), (1, 2), (2048, 5)] {
            let (probs, labels) = case(rows, classes, 1);
            for all in [false, true] {
                let expected = reference(&probs, &labels, all);
                for parallel in [false, true] {
                    let got = lovasz_softmax(&probs, &labels, all, parallel).unwrap();
                    assert!(
                        (got.loss - expected).abs() < 1e-6,
                        "{} {expected}",
                        got.loss
                    );
                }
            }
        }
    }

    #[test]
    fn gradient_matches_central_differences() {
        let (probs, labels) = case(40, 4, 2);
        for all in [false, true] {
            let got = lovasz_softmax(&probs, &labels, all, false).unwrap();
            let h = 1e-3_f32;
            for i in (0..probs.len()).step_by(3) {
                let (mut up, mut down) = (probs.clone(), probs.clone());
                up[i] += h;
                down[i] -= h;
                let slope = (reference(&up, &labels, all) - reference(&down, &labels, all))
                    / (2.0 * f64::from(h));
                assert!(
                    (f64::from(got.grad[i]) - slope).abs() < 1e-4,
                    "{i}: {} {slope}",
                    got.grad[i]
                );
            }
        }
    }

    #[test]
    fn parallel_gives_the_same_bits_and_ties_the_same_loss() {
        let (probs, labels) = case(500, 18, 3);
        let serial = lovasz_softmax(&probs, &labels, false, false).unwrap();
        let parallel = lovasz_softmax(&probs, &labels, false, true).unwrap();
        assert_eq!((serial.loss, &serial.grad), (parallel.loss, &parallel.grad));
        // every error tied: any order gives the same sum
        let flat = vec![0.5_f32; 8];
        let got = lovasz_softmax(&flat, &[0, 1, 1, 0], false, false).unwrap();
        assert!((got.loss - reference(&flat, &[0, 1, 1, 0], false)).abs() < 1e-12);
    }

    #[test]
    fn the_sort_orders_by_absolute_value_descending_and_is_stable() {
        let diffs = [0.25, -0.5, 0.0, 0.5, 1.0, -0.0, f32::NAN, 0.125];
        assert_eq!(descending(&diffs), vec![4, 1, 3, 0, 7, 2, 5, 6]);
        let many: Vec<f32> = (0..5000)
            .map(|i| ((i * 7919) % 4999) as f32 / 4999.0)
            .collect();
        let order = descending(&many);
        assert!(order
            .windows(2)
            .all(|w| many[w[0] as usize] >= many[w[1] as usize]));
    }

    #[test]
    fn bad_input_is_named() {
        let probs = [0.5_f32; 6];
        let err = lovasz_softmax(&probs, &[0, 3, 1], false, false)
            .err()
            .unwrap();
        assert_eq!(
            err.to_string(),
            "labels: label 3 at row 1 is not a class of 0..2"
        );
        let err = lovasz_softmax(&probs, &[0; 4], false, false).err().unwrap();
        assert!(
            err.to_string()
                .starts_with("probs: expected (rows, classes)"),
            "{err}"
        );
        let err = lovasz_softmax(&probs, &[], false, false).err().unwrap();
        assert_eq!(err.to_string(), "probs: probabilities given for no labels");
        let empty = lovasz_softmax(&[], &[], false, false).unwrap();
        assert!(empty.loss == 0.0 && empty.grad.is_empty());
    }
}
