//! What `relform drive` runs: the one-vehicle runtime of [`actors::drive`] on a trained policy, reading
//! observation messages on stdin (or UDP) and writing commands (docs/DEPLOY.md); and the
//! hardware-in-the-loop stand-in, in which the simulator plays the cars — one `relform drive`
//! process per car, sent that car's observations and obeyed — so that a test can show the
//! deployed runtime is the trained policy: its trajectories equal `relform eval`'s.

use anyhow::{Context, bail};
use std::io::{BufRead, BufReader, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::Arc;

use actors::Acting;
use actors::drive::{self, Message, VehicleRuntime};
use sim::config::Task;
use sim::controller::ObservationBuffers;
use sim::trace::TraceWriter;
use sim::world::StepOutcome;
use sim::{EpisodeStats, SimConfig, World, WorldParams};

use crate::run::checkpoint::Checkpoint;

/// One vehicle's runtime, as `relform drive` runs it.
#[derive(Debug, Clone)]
pub struct Drive {
    /// A run directory or a checkpoint file of a formation policy.
    pub checkpoint: PathBuf,
    /// This vehicle's agent slot (0-based), the index the policy was trained with.
    pub agent: usize,
    /// Seconds between decisions, on the messages' `time` (default: the training scenario's
    /// decision period).
    pub period_s: Option<f64>,
    /// How the policy acts (`relform eval --act`, with its seed).
    pub acting: Acting,
    /// Datagrams on this UDP address instead of stdin and stdout.
    pub udp: Option<String>,
}

/// Runs the vehicle until its input ends.
pub fn drive(args: &Drive) -> anyhow::Result<()> {
    let ckpt = Checkpoint::load(&args.checkpoint)?;
    let task = ckpt.config.sim.scenario.task;
    if task != Task::Formation {
        bail!(
            "{}: trained with scenario.task = `{}`; `relform drive` runs formation policies",
            ckpt.path.display(),
            task.name()
        );
    }
    let mut runtime = VehicleRuntime::new(
        ckpt.network()?,
        &ckpt.config.sim,
        args.agent,
        args.period_s,
        args.acting,
    )?;
    match &args.udp {
        Some(address) => {
            let socket =
                UdpSocket::bind(address).with_context(|| format!("binding UDP {address}"))?;
            eprintln!(
                "relform drive: agent {} listening on {}",
                args.agent,
                socket.local_addr()?
            );
            drive::run_udp(&mut runtime, &socket, std::io::stderr())?;
        }
        None => drive::run_lines(
            &mut runtime,
            std::io::stdin().lock(),
            std::io::stdout().lock(),
            std::io::stderr(),
        )?,
    }
    Ok(())
}

/// One `relform drive` process.
struct Vehicle {
    child: Child,
    input: ChildStdin,
    output: BufReader<ChildStdout>,
}

impl Vehicle {
    fn spawn(relform: &Path, checkpoint: &Path, agent: usize, seed: u64) -> anyhow::Result<Self> {
        let mut child = Command::new(relform)
            .arg("drive")
            .arg("--checkpoint")
            .arg(checkpoint)
            .args(["--agent", &agent.to_string(), "--seed", &seed.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {} drive", relform.display()))?;
        let input = child.stdin.take().context("the drive process's stdin")?;
        let output = BufReader::new(child.stdout.take().context("the drive process's stdout")?);
        Ok(Vehicle {
            child,
            input,
            output,
        })
    }

    /// Sends one message and reads the command it answers.
    fn exchange(&mut self, message: &Message) -> anyhow::Result<drive::Command> {
        writeln!(self.input, "{}", serde_json::to_string(message)?)?;
        self.input.flush()?;
        let mut line = String::new();
        if self.output.read_line(&mut line)? == 0 {
            bail!("the drive process closed its output");
        }
        Ok(serde_json::from_str(&line)?)
    }
}

/// Plays one episode (`World::reset(episode_seed)` of `config`) with one `relform drive` process
/// per agent (`relform` is the binary), each sampling with `sample_seed` as `relform eval --seed`
/// does; writes the episode's trace to `trace` and returns its statistics.
pub fn hardware_in_the_loop(
    relform: &Path,
    checkpoint: &Path,
    config: SimConfig,
    episode_seed: u64,
    sample_seed: u64,
    trace: &Path,
) -> anyhow::Result<EpisodeStats> {
    let level = config.scenario.level;
    let mut world = World::new(Arc::new(WorldParams::new(config)?), level, episode_seed)?;
    let mut vehicles = (0..world.agents())
        .map(|i| Vehicle::spawn(relform, checkpoint, i, sample_seed))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut writer = TraceWriter::create(trace)?;
    let mut buffers = ObservationBuffers::for_world(&world);
    let mut actions = vec![0u32; world.agents()];
    buffers.observe(&mut world);
    writer.episode(&world)?;
    writer.step(&world)?;
    let stats = loop {
        for (i, vehicle) in vehicles.iter_mut().enumerate() {
            if world.is_active(i) {
                let command = vehicle
                    .exchange(&Message::observed(&world, &buffers.obs, i))
                    .with_context(|| format!("agent {i} at step {}", world.t()))?;
                if let Some(error) = command.error {
                    bail!("agent {i} at step {}: {error}", world.t());
                }
                actions[i] = command.action;
            }
        }
        let outcome = world.step(&actions, 0)?;
        buffers.observe(&mut world);
        writer.step(&world)?;
        if outcome != StepOutcome::Running {
            break world.episode_stats();
        }
    };
    writer.finish()?;
    for mut v in vehicles {
        drop(v.input);
        v.child.wait()?;
    }
    Ok(stats)
}

/// Runs `relform eval` (the binary `relform`) on one episode of `checkpoint` — in `scenario`,
/// else the checkpoint's own — with `seed`, writing its trace to `trace`: what
/// [`hardware_in_the_loop`] is compared with.
pub fn eval_trace(
    relform: &Path,
    checkpoint: &Path,
    scenario: Option<&Path>,
    seed: u64,
    trace: &Path,
) -> anyhow::Result<()> {
    let mut eval = Command::new(relform);
    eval.arg("eval")
        .arg("--controller")
        .arg(format!("policy:{}", checkpoint.display()))
        .args([
            "--episodes",
            "1",
            "--seed",
            &seed.to_string(),
            "--json",
            "--trace",
        ])
        .arg(trace)
        .stdout(Stdio::null());
    if let Some(path) = scenario {
        eval.arg("--config").arg(path);
    }
    let out = eval.output().context("running relform eval")?;
    if !out.status.success() {
        bail!(
            "relform eval failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(())
}

/// How far two traces of the same episode lie apart.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TraceDifference {
    /// Step lines compared (the shorter trace's).
    pub steps: usize,
    /// Step lines one trace has and the other has not.
    pub length_difference: usize,
    /// The largest difference of an agent's x, y or θ, m or rad.
    pub max_pose_difference: f64,
    /// (t, agent) pairs whose actions differ.
    pub action_mismatches: usize,
}

/// Compares the step lines of two trace files (docs/TRACE.md).
pub fn compare_traces(a: &Path, b: &Path) -> anyhow::Result<TraceDifference> {
    let steps = |path: &Path| -> anyhow::Result<Vec<serde_json::Value>> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        text.lines()
            .map(serde_json::from_str::<serde_json::Value>)
            .filter(|l| l.as_ref().map_or(true, |v| v["type"] == "step"))
            .collect::<Result<_, _>>()
            .with_context(|| format!("{}: a line is not JSON", path.display()))
    };
    let (a, b) = (steps(a)?, steps(b)?);
    let mut diff = TraceDifference {
        steps: a.len().min(b.len()),
        length_difference: a.len().abs_diff(b.len()),
        max_pose_difference: 0.0,
        action_mismatches: 0,
    };
    for (sa, sb) in a.iter().zip(&b) {
        let agents = |s: &serde_json::Value| s["agents"].as_array().cloned().unwrap_or_default();
        for (x, y) in agents(sa).iter().zip(&agents(sb)) {
            for key in ["x", "y", "theta"] {
                let d = (x[key].as_f64().unwrap_or(f64::NAN) - y[key].as_f64().unwrap_or(f64::NAN))
                    .abs();
                diff.max_pose_difference =
                    diff.max_pose_difference
                        .max(if d.is_nan() { f64::INFINITY } else { d });
            }
            if x["action"] != y["action"] {
                diff.action_mismatches += 1;
            }
        }
    }
    Ok(diff)
}
