//! `relform actor` (started by the learner, not by hand): one actor process of a run.

use clap::Args;

use crate::run::launch::ActorLaunch;

/// Options of `relform actor`.
#[derive(Args, Debug, Clone, PartialEq)]
pub struct ActorArgs {
    /// What every actor of the run shares, as the JSON the learner wrote
    /// (`run::launch::ActorLaunch`).
    #[arg(long, value_parser = |text: &str| ActorLaunch::from_json(text))]
    pub launch: ActorLaunch,
    /// This actor's index.
    #[arg(long)]
    pub actor_id: u32,
}

/// Runs `relform actor`: collects until the learner stops it or goes away.
pub fn run(args: ActorArgs) -> anyhow::Result<()> {
    Ok(actors::actor::run(
        &args.launch.actor_settings(args.actor_id)?,
    )?)
}
