//! `relform actors`: an actor host for a learner on another machine (docs/DISTRIBUTED.md).

use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::run::actor_host::{self, HostSession};
use crate::run::config::cores;
use crate::run::remote::machine_host_name;

/// Options of `relform actors`.
#[derive(Args, Debug, Clone)]
pub struct ActorsArgs {
    /// The learner's endpoint (what it gave `relform train --listen`), `tcp/ADDRESS:PORT`.
    #[arg(long)]
    pub connect: String,
    /// The run's credentials file (a copy of the learner's).
    #[arg(long)]
    pub credentials: PathBuf,
    /// Actor processes on this machine (default: one per core).
    #[arg(long)]
    pub actors: Option<usize>,
    /// The environments you expect each actor to step: the learner decides (its run splits
    /// `rollout.envs` over every actor) and refuses this host if it differs.
    #[arg(long)]
    pub envs_per_actor: Option<usize>,
    /// This host's name in the learner's log and metrics (default: the machine's host name);
    /// each host of a run needs its own.
    #[arg(long)]
    pub host: Option<String>,
}

/// Runs `relform actors` until the learner stops the run or Ctrl-C.
pub fn run(args: ActorsArgs) -> anyhow::Result<()> {
    let interrupted = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&interrupted);
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .context("installing the Ctrl-C handler")?;
    actor_host::run(
        HostSession {
            connect: args.connect,
            credentials: args.credentials,
            actors: args.actors.unwrap_or_else(cores),
            envs_per_actor: args.envs_per_actor,
            host: args.host.unwrap_or_else(machine_host_name),
        },
        interrupted,
    )
}
