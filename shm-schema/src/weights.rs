//! Policy weights, learner → actors: a version, the curriculum level the episodes started under
//! it start at, and the parameters as one flat f32 blob, latest only (the service keeps a
//! history of 1, so an actor that starts late still gets the newest).
//!
//! The level travels with the weights, not in a message of its own, so that a version and its
//! level cannot part: sent apart (the level in the control message), an actor woken by the
//! weights after a level change collected its next chunk at the old level or the new one as
//! the two messages raced, and training among obstacles was not reproducible bit for bit.
//!
//! The payload is `params` floats of network parameters, in the order the network definition
//! documents (`actors::policy`), followed by `normalizer` floats of whatever inference needs
//! besides the parameters (the value normalizer's mean and std, `actors::policy::ValueScale`).

use iceoryx2::prelude::ZeroCopySend;

use crate::check_schema;
use crate::error::{Error, Result};

/// The iceoryx2 user header of a weights message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("relform::WeightsHeader")]
pub struct WeightsHeader {
    pub schema_version: u32,
    /// Curriculum level of the episodes that chunks collected with these weights start.
    pub level: u32,
    pub run_id: u64,
    /// Policy version v: chunks collected with these weights report v (and `level`).
    pub policy_version: u64,
    /// Floats of network parameters at the start of the payload.
    pub params: u64,
    /// Floats of normalizer state after them.
    pub normalizer: u64,
}

const WHAT: &str = "weights";

impl WeightsHeader {
    pub fn new(
        run_id: u64,
        policy_version: u64,
        level: u32,
        params: usize,
        normalizer: usize,
    ) -> Self {
        WeightsHeader {
            schema_version: crate::SCHEMA_VERSION,
            level,
            run_id,
            policy_version,
            params: params as u64,
            normalizer: normalizer as u64,
        }
    }

    /// Checks the header against the payload and the receiver's parameter count, and splits the
    /// payload into (parameters, normalizer state).
    pub fn split<'a>(
        &self,
        payload: &'a [f32],
        expected_params: usize,
    ) -> Result<(&'a [f32], &'a [f32])> {
        check_schema(self.schema_version, WHAT)?;
        if self.params != expected_params as u64 {
            return Err(Error::Mismatch {
                what: WHAT,
                field: "params",
                found: self.params,
                expected: expected_params as u64,
            });
        }
        let total = self
            .params
            .checked_add(self.normalizer)
            .ok_or(Error::Overflow {
                what: WHAT,
                field: "normalizer",
            })?;
        if payload.len() as u64 != total {
            return Err(Error::PayloadLength {
                what: WHAT,
                found: payload.len() * 4,
                expected: total as usize * 4,
            });
        }
        Ok(payload.split_at(self.params as usize))
    }
}
