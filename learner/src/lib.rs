//! Everything in relform that learns, and the `relform` command line on top of it.
//!
//! So far the command line drives the simulator: `relform sim` runs episodes under a controller
//! and writes traces and pictures, `relform bench sim` measures the vectorized simulator's
//! throughput. Training joins it with the MAPPO learner.

pub mod bench;
pub mod cli;
mod simulate;
