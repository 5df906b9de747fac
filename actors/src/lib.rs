//! Everything that decides an action from what a vehicle sees: the policy network (the one
//! definition the learner trains), the actor process that runs it over a `VecEnv` and streams
//! rollout chunks through shared memory, the classic baselines (MPC, fuzzy control) and the
//! random controller, all behind one contract (`sim::Controller`); and the runtime of one real
//! vehicle deciding alone ([`drive`]).

pub mod actor;
pub mod baselines;
pub mod drive;
mod error;
mod ops;
pub mod policy;
mod policy_controller;
mod random;
pub mod rollout;

pub use error::{Error, Result};
pub use policy_controller::{Acting, PolicyController, slot_seed};
pub use random::RandomController;
