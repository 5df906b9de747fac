//! Everything that decides an action from what a vehicle sees: the policy network (the one
//! definition the learner trains), the actor process that runs it over a `VecEnv` and streams
//! rollout chunks through shared memory, the classic baselines (MPC, fuzzy control) and the
//! random controller, all behind one contract (`sim::Controller`); and the runtime of one real
//! vehicle deciding alone ([`drive`]).

pub mod actor;
pub mod baselines;
mod cpu_storage;
mod dense;
pub mod drive;
mod error;
mod gru;
mod layer_norm;
mod matrix;
#[cfg(test)]
mod op_checks;
pub mod policy;
mod policy_controller;
mod random;
pub mod rollout;
mod vector_math;

pub use error::{Error, Result};
pub use policy_controller::{PolicyController, slot_seed};
pub use random::RandomController;
