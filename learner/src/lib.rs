//! Everything in relform that learns, and the `relform` command line on top of it.
//!
//! So far the command line drives the simulator: `relform sim` runs episodes under a controller
//! and writes traces and pictures, `relform bench sim` measures the vectorized simulator's
//! throughput. [`transport`] is the learner's receiving side of the shared-memory rollouts; the
//! MAPPO learner trains on what it receives.

pub mod bench;
pub mod cli;
mod simulate;
pub mod transport;
