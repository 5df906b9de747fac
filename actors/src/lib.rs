//! Everything that decides an action from what a vehicle sees.
//!
//! For now this is the uniformly random controller that `relform sim` drives episodes with; the
//! policy network, the classic baselines (MPC, fuzzy control) and the actor process join it in
//! later issues, all behind the same contract (`sim::Controller`).

mod random;

pub use random::RandomController;
