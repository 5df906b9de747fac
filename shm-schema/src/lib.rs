//! Shared-memory message layouts exchanged by relform's actor processes and its learner.
//!
//! This crate is deliberately empty until the zero-copy transport lands: it will hold the
//! `#[repr(C)]` rollout-chunk, weights and control messages and the single function that computes
//! a chunk's section offsets from its dimensions (see `../shared/DESIGN.md`, "Data flow").
