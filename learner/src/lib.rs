//! Everything in relform that learns, and the `relform` command line on top of it, on three
//! levels that only ever look down:
//!
//! - [`algo`]: what the paper trains, with no processes and no files — recurrent MAPPO
//!   ([`algo::mappo`]) with GAE, PopArt and Adam, the recurrent training sequences, the
//!   curriculum rule, and the distillation of teachers into one student ([`algo::distill`]).
//! - [`run`]: processes and files — the training and distillation loops, the receiving side of
//!   the rollout transport and the actor launch, checkpoints, the resolved run configuration,
//!   metrics; and the evaluation, rendering, plotting, simulation, one-vehicle runtime and
//!   benchmarks that the commands run.
//! - [`cli`]: the `relform` commands, one file each: argument structs that resolve into
//!   [`run`]'s and [`algo`]'s configuration types, and the dispatch.
//!
//! docs/ARCHITECTURE.md follows one rollout chunk through them.

/// mimalloc instead of glibc's allocator in every program built on this crate (`relform` and
/// the test binary alike): the learner's tensors are larger than glibc's mmap threshold, so
/// glibc maps and page-faults fresh memory for nearly every op of an update. The `mimalloc`
/// feature (on by default) selects it; docs/BENCHMARKS.md has the two side by side.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

pub mod algo;
pub mod cli;
pub mod run;
