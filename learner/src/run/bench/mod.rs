//! What `relform bench ...` measures: whole-system throughput, one JSON object per line, so
//! scripts can compare runs side by side (`scripts/bench-peers.sh`).

pub mod sim;
pub mod train;
pub mod transport;

/// Timing windows per measurement; the median window is reported, so a moment of load from
/// elsewhere on the machine does not move the figure.
pub const WINDOWS: usize = 5;
