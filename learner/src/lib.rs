//! Everything in relform that learns, and the `relform` command line on top of it.
//!
//! [`train`] runs the loop: [`transport`] receives rollout chunks from the actor processes in
//! shared memory, [`mappo`] updates the networks ([`gae`], [`popart`], [`optim`]),
//! [`curriculum`] raises the obstacle level, [`metrics`] and [`checkpoint`] record the run
//! ([`run_config`] is what it is made of). [`distill`] trains one student from teachers for
//! several team sizes. [`evaluate`] drives trained policies and the
//! baselines, [`plot`] draws a run's curves, [`drive`] runs one real vehicle's policy (and the
//! simulator standing in for the cars); `relform sim` and `relform bench` drive the simulator
//! and measure throughput.

/// mimalloc instead of glibc's allocator in every program built on this crate (`relform` and
/// the test binary alike): the learner's tensors are larger than glibc's mmap threshold, so
/// glibc maps and page-faults fresh memory for nearly every op of an update. The `mimalloc`
/// feature (on by default) selects it; docs/BENCHMARKS.md has the two side by side.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod curriculum;
pub mod distill;
pub mod drive;
pub mod evaluate;
pub mod gae;
pub mod mappo;
pub mod metrics;
pub mod optim;
pub mod plot;
pub mod popart;
pub mod run_config;
mod sequences;
mod simulate;
pub mod train;
pub mod transport;
