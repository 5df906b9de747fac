//! `relform plot`: a run's training curves as PNG files, or groups of runs in one figure.

use anyhow::{Context, bail};
use clap::Args;
use std::path::PathBuf;

use crate::run::plot::{RunGroup, plot_groups, plot_run};

/// Options of `relform plot`.
#[derive(Args, Debug, Clone)]
pub struct PlotArgs {
    /// The run directory (its metrics.jsonl).
    #[arg(required_unless_present = "group", conflicts_with = "group")]
    pub run_dir: Option<PathBuf>,
    /// Instead of one run, groups of runs in one PNG (`--out`), each group's mean and range
    /// over its runs: `NAME=RUN_DIR,RUN_DIR,...`, once per group (at most 4), e.g.
    /// `--group curriculum=runs/c0,runs/c1 --group "level 4=runs/d0,runs/d1"`.
    #[arg(long, value_name = "NAME=RUN_DIR,...", requires = "out")]
    pub group: Vec<String>,
    /// Where to write the PNGs (default: RUN_DIR/plots); with `--group`, the PNG file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `relform plot`: prints the path of every PNG it wrote.
pub fn run(args: PlotArgs) -> anyhow::Result<()> {
    if let Some(run_dir) = args.run_dir {
        let out = args.out.unwrap_or_else(|| run_dir.join("plots"));
        for path in plot_run(&run_dir.join("metrics.jsonl"), &out)? {
            println!("{}", path.display());
        }
        return Ok(());
    }
    let groups = args
        .group
        .iter()
        .map(|spec| parse_group(spec).with_context(|| format!("--group {spec:?}")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let out = args.out.context("--group needs --out, the PNG to write")?;
    plot_groups(&groups, &out)?;
    println!("{}", out.display());
    Ok(())
}

/// `NAME=RUN_DIR,RUN_DIR,...` as a group.
fn parse_group(spec: &str) -> anyhow::Result<RunGroup> {
    let Some((name, dirs)) = spec.split_once('=') else {
        bail!("expected NAME=RUN_DIR,RUN_DIR,...");
    };
    if name.trim().is_empty() {
        bail!("the group has no name before '='");
    }
    let run_dirs: Vec<PathBuf> = dirs
        .split(',')
        .filter(|d| !d.trim().is_empty())
        .map(PathBuf::from)
        .collect();
    if run_dirs.is_empty() {
        bail!("group {name:?} names no run directory after '='");
    }
    Ok(RunGroup {
        name: name.to_string(),
        run_dirs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_group_is_a_name_and_its_run_dirs() {
        let group = parse_group("level 4=runs/d0,runs/d1").expect("group");
        assert_eq!(group.name, "level 4");
        assert_eq!(
            group.run_dirs,
            [PathBuf::from("runs/d0"), PathBuf::from("runs/d1")]
        );
        for (bad, says) in [
            ("runs/d0", "NAME=RUN_DIR"),
            ("=runs/d0", "no name"),
            ("direct=", "names no run directory"),
        ] {
            let message = format!("{:#}", parse_group(bad).expect_err(bad));
            assert!(message.contains(says), "{bad}: {message}");
        }
    }
}
