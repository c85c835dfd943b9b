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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn message_names_the_argument() {
        let e = InputError::new("vol", "expected labels 0..=17, found 20");
        assert_eq!(e.to_string(), "vol: expected labels 0..=17, found 20");
    }
}
