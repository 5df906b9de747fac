//! The one error type of the `actors` crate.

/// What can stop an actor.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Sim(#[from] sim::Error),
    #[error(transparent)]
    Schema(#[from] shm_schema::Error),
    #[error("policy network: {0}")]
    Network(#[from] candle_core::Error),
    /// An iceoryx2 call failed; `what` says which.
    #[error("shared memory ({what}): {message}")]
    Ipc { what: &'static str, message: String },
    /// A weights message that cannot be used.
    #[error("weights: {0}")]
    BadWeights(String),
    /// Distillation teachers that cannot label this actor's episodes.
    #[error("distillation: {0}")]
    Distillation(String),
    /// The learner went away (its process ended, or it stopped consuming for too long).
    #[error("the learner is gone: {0}")]
    LearnerGone(String),
}

/// Result with the crate's error.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Maps any iceoryx2 error into [`Error::Ipc`] naming the operation.
pub(crate) fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> Error {
    move |e| Error::Ipc {
        what,
        message: format!("{e:?}"),
    }
}
