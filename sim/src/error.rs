//! The one error type of the `sim` crate.

use std::path::PathBuf;

/// Everything that can go wrong in the simulator: bad configuration, bad input, I/O.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of its domain; `field` is the TOML path of the key.
    #[error("invalid configuration: `{field}` = {value}: {reason}")]
    Config {
        field: String,
        value: String,
        reason: String,
    },

    /// A TOML document could not be parsed into a configuration (syntax, type, unknown key).
    #[error("could not read configuration {origin}: {message}")]
    ConfigParse { origin: String, message: String },

    /// An action index does not name a row of the action table.
    #[error(
        "action {action} of env {env}, agent {agent} is outside the action table (valid: 0..{table_len})"
    )]
    ActionOutOfRange {
        env: usize,
        agent: usize,
        action: u32,
        table_len: usize,
    },

    /// A caller-provided buffer has the wrong length for the documented layout.
    #[error("buffer `{name}` has {got} elements, the layout needs {expected}")]
    BufferLength {
        name: &'static str,
        expected: usize,
        got: usize,
    },

    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A controller could not decide (a network that failed to run, a solver that failed).
    #[error("controller `{controller}`: {message}")]
    Controller { controller: String, message: String },

    /// Drawing a frame failed.
    #[error("rendering {path}: {message}")]
    Render { path: PathBuf, message: String },
}

/// Result with the crate's error.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shorthand for a [`Error::Config`] naming the key, its value and what is wrong with it.
    pub fn config(
        field: impl Into<String>,
        value: impl std::fmt::Debug,
        reason: impl Into<String>,
    ) -> Self {
        Error::Config {
            field: field.into(),
            value: format!("{value:?}"),
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
