//! What the paper trains, and nothing about processes or files: every function here takes
//! rollout chunks as slices and networks as candle variables, so a test can call it directly.
//!
//! [`mappo`] is one update top to bottom ([`gae`] → [`popart`] → [`sequences`] → epochs of
//! PPO with [`optim`]'s Adam); [`curriculum`] decides when the obstacle level rises;
//! [`distill`] trains one student from teachers for several team sizes; [`error`] names a
//! setting that is out of its domain.

pub mod curriculum;
pub mod distill;
pub mod error;
pub mod gae;
pub mod mappo;
pub mod optim;
pub mod popart;
pub mod sequences;
