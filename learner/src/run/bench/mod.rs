//! What `relform bench ...` measures: whole-system throughput, one JSON object per line, so
//! scripts can compare runs side by side (`scripts/bench-peers.sh`).

pub mod sim;
pub mod train;
pub mod transport;

/// Timing windows per measurement; the median window is reported, so a moment of load from
/// elsewhere on the machine does not move the figure.
pub const WINDOWS: usize = 5;

/// Refuses a measurement time that is not a positive number of seconds (`--seconds`).
pub fn check_seconds(seconds: f64) -> anyhow::Result<()> {
    anyhow::ensure!(
        seconds.is_finite() && seconds > 0.0,
        "--seconds {seconds}: must be a positive number of seconds"
    );
    Ok(())
}
