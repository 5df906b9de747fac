//! Control messages, learner → actors, read between chunks: the mode and stop. Each carries the
//! whole desired state, so the latest message is all an actor needs. The curriculum level is
//! not here: it rides with the weights of each policy version (`crate::weights`).

use iceoryx2::prelude::ZeroCopySend;

use crate::check_schema;
use crate::error::{Error, Result};

/// What the actors are collecting for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Mode {
    /// Rollouts of the current policy for MAPPO.
    Train = 0,
    /// Rollouts labelled with teacher probabilities.
    Distill = 1,
    /// Evaluation episodes.
    Eval = 2,
}

/// The latest control state.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("relform::Control")]
pub struct Control {
    pub schema_version: u32,
    /// [`Mode`] as u32: what the run collects for, checked and passed on (an actor's launch
    /// settings, not this field, decide what it computes).
    pub mode: u32,
    /// 1: finish the current chunk and exit.
    pub stop: u32,
    /// Padding, zero: keeps `sequence` 8-aligned with no uninitialised bytes.
    pub(crate) _reserved: u32,
    /// Increases with every message (each names the whole state, so actors read the newest).
    pub sequence: u64,
}

const WHAT: &str = "control";

impl Control {
    pub fn new(sequence: u64, mode: Mode, stop: bool) -> Self {
        Control {
            schema_version: crate::SCHEMA_VERSION,
            mode: mode as u32,
            stop: stop as u32,
            _reserved: 0,
            sequence,
        }
    }

    /// The mode, or an error naming an unknown value.
    pub fn mode(&self) -> Result<Mode> {
        check_schema(self.schema_version, WHAT)?;
        match self.mode {
            0 => Ok(Mode::Train),
            1 => Ok(Mode::Distill),
            2 => Ok(Mode::Eval),
            other => Err(Error::Invalid {
                what: WHAT,
                field: "mode",
                value: other as u64,
            }),
        }
    }
}
