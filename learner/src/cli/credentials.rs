//! `relform credentials FILE`: a run's credentials for remote actor hosts.

use clap::Args;
use std::path::PathBuf;

use crate::run::remote::Credentials;

/// Options of `relform credentials`.
#[derive(Args, Debug, Clone)]
pub struct CredentialsArgs {
    /// Where to write them (readable by you alone; an existing file is never overwritten).
    pub file: PathBuf,
}

/// Runs `relform credentials`.
pub fn run(args: CredentialsArgs) -> anyhow::Result<()> {
    let credentials = Credentials::create(&args.file)?;
    println!(
        "{}: user {}. Give it to the learner (relform train --listen tcp/ADDRESS:PORT --credentials {}) and copy it to each actor host (relform actors --connect tcp/ADDRESS:PORT --credentials FILE).",
        args.file.display(),
        credentials.user,
        args.file.display()
    );
    Ok(())
}
