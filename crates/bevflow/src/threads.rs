//! The thread count a caller may ask for.

use crate::error::{InputError, Result};

/// At most this many threads per core: more only adds switching (and each pool's threads
/// live as long as the pool).
pub const THREADS_PER_CORE: usize = 4;

/// Fails unless `threads`, when given, is 1 to [`THREADS_PER_CORE`] per core.
pub fn check_threads(threads: Option<usize>) -> Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let cap = THREADS_PER_CORE * cores;
    match threads {
        Some(0) => Err(InputError::new(
            "threads",
            "expected None or an integer >= 1, got 0",
        )),
        Some(n) if n > cap => Err(InputError::new(
            "threads",
            format!("expected at most {cap} ({THREADS_PER_CORE} per core of {cores}), got {n}"),
        )),
        _ => Ok(()),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn zero_and_too_many_threads_are_refused() {
        assert!(check_threads(None).is_ok());
        assert!(check_threads(Some(1)).is_ok());
        assert!(check_threads(Some(THREADS_PER_CORE)).is_ok());
        let zero = check_threads(Some(0)).unwrap_err();
        assert_eq!(
            zero.to_string(),
            "threads: expected None or an integer >= 1, got 0"
        );
        let many = check_threads(Some(usize::MAX)).unwrap_err();
        assert!(many.message.starts_with("expected at most"), "{many}");
    }
}
