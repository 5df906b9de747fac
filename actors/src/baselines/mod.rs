//! The classic baselines of the paper's comparison (§IV-C.2, Fig. 4): MPC and fuzzy control.
//!
//! Both see the world's global information (positions, headings, obstacles), as the paper's
//! baselines do, and share one priority scheme — avoid, then form, then navigate — with one
//! stream-function path planner ([`guidance`]); they differ in how an agent follows its
//! reference: a receding-horizon QP on the vehicle model ([`mpc`]) or a Mamdani rule base
//! ([`fuzzy`]). Both output continuous commands that [`quantizer`] maps onto the action table
//! the learned policies act through.

pub mod fuzzy;
pub mod guidance;
pub mod mpc;
pub mod quantizer;

pub use fuzzy::FuzzyController;
pub use mpc::{MpcController, MpcSettings};
