//! Processes and files: what the `relform` commands run, on top of [`crate::algo`].
//!
//! [`train`] and [`distill`] are the two learning loops; both start their actor processes and
//! the receiving [`transport`] through [`launch`], hold their run directory with [`lock`], and
//! record the run in [`config`] (the resolved configuration, `config.toml`), [`metrics`] (and
//! its TensorBoard copy, [`tensorboard`]) and [`checkpoint`]. [`evaluate`] drives trained
//! policies and the baselines on seeded episodes (and renders one), [`simulate`] runs the world
//! under a controller, [`scenario`] loads the scenario a command names, [`plot`] draws a run's
//! curves, [`drive`] runs one real vehicle's policy, and [`bench`] measures throughput.

#[cfg(feature = "remote")]
pub mod actor_host;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod distill;
pub mod drive;
pub mod evaluate;
pub mod launch;
pub mod lock;
pub mod metrics;
pub mod plot;
pub mod remote;
pub mod scenario;
pub mod simulate;
pub mod tensorboard;
pub mod train;
pub mod transport;
