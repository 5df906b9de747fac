//! The messages relform's actor processes and its learner exchange through iceoryx2 shared
//! memory (docs/TRANSPORT.md), one file per message:
//!
//! - [`rollout_chunk`]: T steps × E envs × N_max agents of trajectory, written in place by an
//!   actor, read in place by the learner; its sections sit at offsets computed by one function,
//!   [`rollout_chunk::ChunkLayout::of`];
//! - [`weights`]: a policy version, its curriculum level and its parameters as one flat f32
//!   blob (latest only);
//! - [`control`]: mode, stop;
//! - [`services`]: every service name, each scoped by the run id;
//! - [`domain`]: where those services' files live, closed to other users;
//! - [`wire`]: the same messages as bytes on a network link, for actor hosts on other machines.
//!
//! This crate knows nothing of the simulator or the networks: only sizes, offsets, names and
//! checks.

pub mod control;
pub mod domain;
mod error;
pub mod rollout_chunk;
pub mod services;
pub mod weights;
pub mod wire;

pub use error::{Error, Result};

/// Version of every layout in this crate. Bump it whenever a header or a section changes, so a
/// process of another build is refused by name instead of misreading memory.
pub const SCHEMA_VERSION: u32 = 4;

/// Alignment of every payload and of every section inside one, in bytes (a cache line, and
/// enough for any element type here).
pub const ALIGNMENT: usize = 64;

/// Refuses a message of another schema version, naming both.
pub fn check_schema(found: u32, what: &'static str) -> Result<()> {
    if found == SCHEMA_VERSION {
        Ok(())
    } else {
        Err(Error::SchemaVersion {
            what,
            found,
            expected: SCHEMA_VERSION,
        })
    }
}
