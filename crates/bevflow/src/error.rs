//! The one error type of the engine: a bad argument, named, with the form it should have.

use std::fmt;

/// An argument that does not have the expected form.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputError {
    /// Name of the offending argument, as the Python API calls it.
    pub argument: &'static str,
    /// What was expected and what was found.
    pub message: String,
}

impl InputError {
    /// A new error about `argument`.
    pub fn new(argument: &'static str, message: impl Into<String>) -> Self {
        Self {
            argument,
            message: message.into(),
        }
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.argument, self.message)
    }
}

impl std::error::Error for InputError {}

/// Result of every fallible engine function.
pub type Result<T> = std::result::Result<T, InputError>;

/// A vector of `len` copies of `value` (`None`: a size that overflowed), or an error naming
/// `argument` where the memory cannot be had: no input may abort the process.
pub fn filled_vec<T: Clone>(
    argument: &'static str,
    len: Option<usize>,
    value: T,
) -> Result<Vec<T>> {
    let too_large = |len: String| {
        InputError::new(
            argument,
            format!("the result needs {len} elements, more memory than can be allocated"),
        )
    };
    let len = len.ok_or_else(|| too_large("more than usize::MAX".into()))?;
    let mut out = Vec::new();
    out.try_reserve_exact(len)
        .map_err(|_| too_large(len.to_string()))?;
    out.resize(len, value);
    Ok(out)
}

/// `values` as indices, each checked to lie in `0..bound`; the first that does not gives an
/// error naming `argument`, with the message `explain(value, position)`.
pub fn indices_below(
    argument: &'static str,
    values: &[i64],
    bound: usize,
    explain: impl Fn(i64, usize) -> String,
) -> Result<Vec<usize>> {
    values
        .iter()
        .enumerate()
        .map(|(position, &value)| match usize::try_from(value) {
            Ok(index) if index < bound => Ok(index),
            _ => Err(InputError::new(argument, explain(value, position))),
        })
        .collect()
}

/// Checks the shapes of an array call on rows of class values: `argument` (`"scores"`,
/// `"probs"`) `(M, C)` with `C >= 1`, `labels` `(M,)`.
pub fn check_rows_and_labels(
    argument: &'static str,
    rows: &[usize],
    labels: &[usize],
) -> Result<()> {
    let count = match *rows {
        [count, classes] if classes >= 1 => count,
        _ => {
            return Err(InputError::new(
                argument,
                format!("expected (M, C) {argument} with C >= 1, got shape {rows:?}"),
            ))
        }
    };
    match *labels {
        [n] if n == count => Ok(()),
        [_] => Err(InputError::new(
            "labels",
            format!("expected one label per row of {argument} {rows:?}, got shape {labels:?}"),
        )),
        _ => Err(InputError::new(
            "labels",
            format!("expected a (M,) array, got shape {labels:?}"),
        )),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn an_impossible_buffer_is_an_error_not_an_abort() {
        let e = filled_vec("shape", Some(usize::MAX / 2), 0u8).unwrap_err();
        assert_eq!(e.argument, "shape");
        assert!(filled_vec("shape", None, 0u8).is_err());
        assert_eq!(filled_vec("shape", Some(3), 7u8).unwrap(), vec![7, 7, 7]);
    }

    #[test]
    fn message_names_the_argument() {
        let e = InputError::new("vol", "expected labels 0..=17, found 20");
        assert_eq!(e.to_string(), "vol: expected labels 0..=17, found 20");
    }

    #[test]
    fn array_shapes_are_checked() {
        assert!(check_rows_and_labels("scores", &[4, 18], &[4]).is_ok());
        let err = check_rows_and_labels("scores", &[4, 18], &[5])
            .err()
            .unwrap();
        assert!(
            err.to_string()
                .starts_with("labels: expected one label per row"),
            "{err}"
        );
        let err = check_rows_and_labels("scores", &[4, 18], &[4, 1])
            .err()
            .unwrap();
        assert!(
            err.to_string().starts_with("labels: expected a (M,) array"),
            "{err}"
        );
        for bad in [&[4, 0][..], &[72][..], &[2, 2, 18][..]] {
            let err = check_rows_and_labels("scores", bad, &[4]).err().unwrap();
            assert!(
                err.to_string().starts_with("scores: expected (M, C)"),
                "{err}"
            );
        }
    }
}
