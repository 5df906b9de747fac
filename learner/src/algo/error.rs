//! The one error of a learner setting: which field, which value, and what it must be. MAPPO's,
//! the curriculum's, the distillation's and the run's configurations all report through it, so
//! a wrong key in a `--train-config` file or a wrong flag names itself the same way.

/// A setting outside its domain, or text that does not parse as one.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    /// `field = value: requirement`, e.g. `mappo.gamma = 1.5: must be in [0, 1]`.
    #[error("{field} = {value}: {requirement}")]
    OutOfRange {
        field: String,
        value: String,
        requirement: String,
    },
    /// `field: `text` is not expected`, e.g. `--curriculum: `0-2M` is not `level:steps``.
    #[error("{field}: `{text}` is not {expected}")]
    Unparsable {
        field: String,
        text: String,
        expected: String,
    },
}

impl ConfigError {
    /// `field = value: requirement`.
    pub fn out_of_range(
        field: impl Into<String>,
        value: impl ToString,
        requirement: impl Into<String>,
    ) -> Self {
        ConfigError::OutOfRange {
            field: field.into(),
            value: value.to_string(),
            requirement: requirement.into(),
        }
    }

    /// `field: `text` is not expected`.
    pub fn unparsable(
        field: impl Into<String>,
        text: impl Into<String>,
        expected: impl Into<String>,
    ) -> Self {
        ConfigError::Unparsable {
            field: field.into(),
            text: text.into(),
            expected: expected.into(),
        }
    }
}
