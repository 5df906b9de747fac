//! `relform bench ...`: whole-system throughput, one JSON object per line, so scripts can
//! compare runs side by side (`scripts/bench-peers.sh`).

mod sim;
mod train;
mod transport;

pub use sim::{SimBenchArgs, sim};
pub use train::{TrainBenchArgs, train};
pub use transport::{ProducerArgs, TransportBenchArgs, producer, transport};

/// Timing windows per measurement; the median window is reported, so a moment of load from
/// elsewhere on the machine does not move the figure.
const WINDOWS: usize = 5;
