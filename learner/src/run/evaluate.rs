//! What `relform eval` and `relform render` run: seeded episodes under any controller — a trained policy
//! (a run's checkpoint or a shipped model), the MPC or fuzzy baseline, or an RL leader-follower
//! policy — through the one loop [`sim::run_episode`].
//!
//! Every controller drives the same episodes: episode k of a run with seed S is
//! `World::reset(S + k)`, the same spawn, destination and obstacles whatever the controller (the
//! leader-follower task draws nothing more), and the same episode `relform sim --seed S` shows.
//! The scenario is `--config`'s, else the first checkpoint's, else the defaults; `--agents` and
//! `--level` override it. A checkpoint whose observation layout or team does not fit that
//! scenario, or that was trained for the other task, is refused before any episode runs.
//!
//! Per controller the report has E/G (over each whole episode, over its second half, after its
//! last step, and on the approach: over the steps whose team centroid is within one formation
//! span, √G, of the destination — a team that loosens as it arrives shows it there), the
//! formation convergence step (the first step after which E/G stays under
//! [`CONVERGED`] to the episode's end; episodes that end above it have none), the
//! collision-free and arrival rates, the arrival time and the navigation reward (mean progress
//! toward the destination, m/s). `--plot` draws the mean E/G and navigation reward against the
//! step for all controllers on one figure (the paper's Fig. 4); at each step the mean is over
//! the episodes still running.
//!
//! `--scenario adaptation` is the formation-adaptation experiment (paper §IV-C.3, Fig. 5a): 5
//! agents, two of which disconnect (at steps 144 and 263 in `configs/mpe-5-adaptation.toml`, the
//! built-in scenario; `--config` gives another schedule). After each disconnection the ideal
//! formation is the survivors' preset, and the report counts the decision steps of the new team
//! until E/G is back under [`CONVERGED`] and stays there for [`RECOVERY_HOLD`] steps (or until
//! the next disconnection or the episode's end, if sooner): a team that only touches the bar
//! on its way through has not recovered. An event the team does not recover from before the
//! episode ends counts with the steps it had left (a lower bound) in the mean and the 95th
//! percentile, and as not recovered within [`RECOVERY_WINDOW`] steps. Collisions from the first disconnection on are counted apart from
//! those before it, so a collision the reorganization caused shows as one.

use anyhow::{Context, bail};
use serde::Serialize;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use actors::baselines::{FuzzyController, MpcController};
use actors::{Acting, PolicyController};
use sim::config::Task;
use sim::render::{GifRecorder, save_frame};
use sim::trace::TraceWriter;
use sim::{Controller, EpisodeStats, SimConfig, World, WorldParams, run_episode};

use crate::run::checkpoint::Checkpoint;
use crate::run::plot::{ComparisonCurves, plot_adaptation, plot_comparison};
use crate::run::scenario::{gif_timing, load_config};

/// The E/G under which a formation counts as converged.
pub const CONVERGED: f64 = 0.05;
/// Steps within which a team must be back under [`CONVERGED`] after a disconnection.
pub const RECOVERY_WINDOW: usize = 60;
/// Steps a recovered team's E/G stays under [`CONVERGED`].
pub const RECOVERY_HOLD: usize = 10;
/// The adaptation experiment's scenario (`--scenario adaptation`).
const ADAPTATION_SCENARIO: &str = include_str!("../../../configs/mpe-5-adaptation.toml");

/// Which experiment `relform eval` and `relform render` run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Experiment {
    /// Episodes of the scenario as it is.
    Standard,
    /// Formation adaptation: disconnections during the episode, recovery measured.
    Adaptation,
}

/// How a trained policy's action distribution becomes the action taken (`--act`;
/// actors::Acting, whose docs say why sampling is the default).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ActMode {
    /// Draw the action, seeded (`--seed`), as in training.
    #[default]
    Sample,
    /// The most probable action.
    Greedy,
    /// The distribution's mean (speed, turn) command through the error diffusion the MPC and
    /// fuzzy baselines act through: the mix the policy asks for without the draws' noise.
    Dither,
}

impl ActMode {
    /// The acting of a run seeded `seed`.
    pub fn with_seed(self, seed: u64) -> Acting {
        match self {
            ActMode::Sample => Acting::Sample(seed),
            ActMode::Greedy => Acting::Greedy,
            ActMode::Dither => Acting::Dither,
        }
    }
}

/// A controller named on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ControllerSpec {
    /// `policy:RUN_DIR_OR_FILE`: a formation policy trained by `relform train`.
    Policy(PathBuf),
    /// `mpc`: the MPC baseline (global information).
    Mpc,
    /// `fuzzy`: the fuzzy-control baseline (global information).
    Fuzzy,
    /// `leader-follower:RUN_DIR_OR_FILE`: a policy trained on the leader-follower task.
    LeaderFollower(PathBuf),
}

const KNOWN: &str = "policy:RUN_DIR, mpc, fuzzy, leader-follower:RUN_DIR";

impl FromStr for ControllerSpec {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let checkpoint = |rest: &str| {
            if rest.is_empty() {
                Err(format!(
                    "controller `{text}` needs a checkpoint after the colon"
                ))
            } else {
                Ok(PathBuf::from(rest))
            }
        };
        match text.split_once(':') {
            Some(("policy", rest)) => checkpoint(rest).map(ControllerSpec::Policy),
            Some(("leader-follower", rest)) => checkpoint(rest).map(ControllerSpec::LeaderFollower),
            None if text == "mpc" => Ok(ControllerSpec::Mpc),
            None if text == "fuzzy" => Ok(ControllerSpec::Fuzzy),
            _ => Err(format!("unknown controller `{text}`: known are {KNOWN}")),
        }
    }
}

impl fmt::Display for ControllerSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ControllerSpec::Policy(p) => write!(f, "policy:{}", p.display()),
            ControllerSpec::Mpc => f.write_str("mpc"),
            ControllerSpec::Fuzzy => f.write_str("fuzzy"),
            ControllerSpec::LeaderFollower(p) => write!(f, "leader-follower:{}", p.display()),
        }
    }
}

impl ControllerSpec {
    /// A short name for tables and figures: the kind and the checkpoint's file or directory
    /// name (`policy:mpe-4-square`); the JSON keeps the whole spec.
    fn label(&self) -> String {
        let stem = |p: &Path| {
            p.file_stem().map_or_else(
                || p.display().to_string(),
                |s| s.to_string_lossy().into_owned(),
            )
        };
        match self {
            ControllerSpec::Policy(p) => format!("policy:{}", stem(p)),
            ControllerSpec::LeaderFollower(p) => format!("leader-follower:{}", stem(p)),
            other => other.to_string(),
        }
    }

    fn checkpoint(&self) -> Option<&Path> {
        match self {
            ControllerSpec::Policy(p) | ControllerSpec::LeaderFollower(p) => Some(p),
            ControllerSpec::Mpc | ControllerSpec::Fuzzy => None,
        }
    }

    /// The task the controller's world runs.
    fn task(&self) -> Task {
        match self {
            ControllerSpec::LeaderFollower(_) => Task::LeaderFollower,
            _ => Task::Formation,
        }
    }
}

/// A controller ready to run, with the world it runs in.
struct Prepared {
    spec: ControllerSpec,
    /// How a learned controller acts (`None`: MPC and fuzzy, which compute their actions).
    act: Option<ActMode>,
    pub world: World,
    pub controller: Box<dyn Controller>,
}

impl Prepared {
    /// The spec's label, with the acting where a learned controller does not sample
    /// (`policy:mpe-4-square (dither)`).
    fn label(&self) -> String {
        match self.act {
            Some(act) if act != ActMode::Sample => {
                let name = clap::ValueEnum::to_possible_value(&act)
                    .expect("every mode is a possible value");
                format!("{} ({})", self.spec.label(), name.get_name())
            }
            _ => self.spec.label(),
        }
    }
}

/// Each controller's checkpoint, loaded once (`None` for the baselines).
fn load_checkpoints(specs: &[ControllerSpec]) -> anyhow::Result<Vec<Option<Checkpoint>>> {
    specs
        .iter()
        .map(|spec| spec.checkpoint().map(Checkpoint::load).transpose())
        .collect()
}

/// The scenario every controller of a run shares: `config`'s, else the built-in adaptation
/// scenario for that experiment, else the first checkpoint's, else the defaults; then `agents`
/// and `level`.
fn shared_scenario(
    checkpoints: &[Option<Checkpoint>],
    config: Option<&Path>,
    experiment: Experiment,
    agents: Option<usize>,
    level: Option<usize>,
) -> anyhow::Result<SimConfig> {
    let mut sim = match (config, experiment, checkpoints.iter().flatten().next()) {
        (Some(path), _, _) => load_config(Some(path), None)?,
        (None, Experiment::Adaptation, _) => SimConfig::from_toml_str(
            ADAPTATION_SCENARIO,
            "the built-in adaptation scenario (configs/mpe-5-adaptation.toml)",
        )?,
        (None, Experiment::Standard, Some(checkpoint)) => checkpoint.config.sim.clone(),
        (None, Experiment::Standard, None) => SimConfig::default(),
    };
    if let Some(n) = agents {
        sim.agents = n;
        if sim.max_agents.is_some_and(|slots| slots < n) {
            sim.max_agents = Some(n);
        }
    }
    if let Some(l) = level {
        sim.scenario.level = l;
    }
    sim.validate()?;
    if experiment == Experiment::Adaptation && sim.disconnection.schedule.is_empty() {
        bail!(
            "the adaptation experiment needs disconnections: the scenario's [disconnection] schedule is empty"
        );
    }
    Ok(sim)
}

/// Builds `spec`'s controller (from `checkpoint`, loaded by [`load_checkpoints`]) and world in
/// `scenario`. A checkpoint must have been trained for the controller's task, on observations
/// of the scenario's layout.
fn prepare(
    spec: &ControllerSpec,
    checkpoint: Option<Checkpoint>,
    scenario: &SimConfig,
    seed: u64,
    act: ActMode,
) -> anyhow::Result<Prepared> {
    let mut sim = scenario.clone();
    sim.scenario.task = spec.task();
    let controller: Box<dyn Controller> = match (spec, checkpoint) {
        (ControllerSpec::Mpc, _) => Box::new(MpcController::default()),
        (ControllerSpec::Fuzzy, _) => Box::new(FuzzyController::with_defaults(sim.vehicle.dt)),
        (_, None) => bail!("controller `{spec}` needs its checkpoint loaded"),
        (_, Some(ckpt)) => {
            let trained = &ckpt.config.sim;
            if trained.scenario.task != spec.task() {
                bail!(
                    "controller `{spec}`: {} was trained with scenario.task = `{}`; this controller needs `{}`",
                    ckpt.path.display(),
                    trained.scenario.task.name(),
                    spec.task().name()
                );
            }
            // How the policy perceives is the policy's: its leader speed and neighbour order.
            sim.scenario.leader_speed = trained.scenario.leader_speed;
            sim.observation = trained.observation.clone();
            if spec.task() == Task::LeaderFollower {
                // The follower's reward as it was trained: the formation task's forms of the
                // terms, which a scenario may shape, do not apply to tracking (sim/src/reward.rs).
                sim.reward = trained.reward.clone();
            }
            // The scenario's own network shape first, so a mismatch names the tensor too.
            crate::run::checkpoint::network_for(&sim, ckpt.config.mappo.per_agent_policies, 0)
                .and_then(|fresh| ckpt.load_params(&fresh.params))
                .and_then(|()| {
                    if trained.agents != sim.agents {
                        bail!("the checkpoint's team differs");
                    }
                    Ok(())
                })
                .with_context(|| {
                    format!(
                        "controller `{spec}`: the scenario ({}) does not fit {} (trained with {})",
                        crate::run::checkpoint::layout_description(&sim),
                        ckpt.path.display(),
                        crate::run::checkpoint::layout_description(trained)
                    )
                })?;
            let net = ckpt.network()?;
            Box::new(PolicyController::new(
                net,
                act.with_seed(seed),
                &sim.vehicle.actions,
            )?)
        }
    };
    let level = sim.scenario.level;
    let world = World::new(Arc::new(WorldParams::new(sim)?), level, seed)?;
    Ok(Prepared {
        spec: spec.clone(),
        act: spec.checkpoint().map(|_| act),
        world,
        controller,
    })
}

/// One episode's statistics and its E/G and navigation reward at every step (step 0 is the
/// start).
struct EpisodeRecord {
    pub stats: EpisodeStats,
    pub formation_error: Vec<f64>,
    /// Mean r_navi over the active agents per second, m/s.
    pub progress: Vec<f64>,
    /// Agents present.
    pub present: Vec<usize>,
    /// Collisions counted over the active agents.
    pub collisions: Vec<u32>,
    /// The distance of the active agents' centroid from the destination, m.
    pub centroid_distance: Vec<f64>,
    /// √G of the team's ideal formation as the episode starts, m: its largest distance between
    /// two vertices, the radius of "the approach".
    pub approach_radius: f64,
}

impl EpisodeRecord {
    /// The first step after which E/G stays under [`CONVERGED`], if the episode ends so.
    pub fn convergence_step(&self) -> Option<usize> {
        let last_above = self.formation_error.iter().rposition(|&e| e >= CONVERGED);
        match last_above {
            None => Some(0),
            Some(t) if t + 1 < self.formation_error.len() => Some(t + 1),
            Some(_) => None,
        }
    }

    /// E/G averaged over the approach: the steps whose centroid is within
    /// [`Self::approach_radius`] of the destination; `None` if the team never came so near.
    pub fn approach_error(&self) -> Option<f64> {
        let (sum, steps) = self
            .formation_error
            .iter()
            .zip(&self.centroid_distance)
            .filter(|&(_, &d)| d <= self.approach_radius)
            .fold((0.0, 0usize), |(sum, steps), (&e, _)| (sum + e, steps + 1));
        (steps > 0).then(|| sum / steps as f64)
    }

    /// The indices at which the team is smaller than at the one before: its disconnections.
    fn disconnections(&self) -> impl Iterator<Item = usize> + '_ {
        (1..self.present.len()).filter(|&t| self.present[t] < self.present[t - 1])
    }

    /// Every disconnection of the episode and the recovery from it (module docs).
    fn recoveries(&self) -> Vec<Recovery> {
        let last = self.formation_error.len();
        let events: Vec<usize> = self.disconnections().collect();
        events
            .iter()
            .enumerate()
            .map(|(n, &t)| {
                // Index t is the state after t decision steps, the first without the agent (it
                // left after acting at step t − 1); k more indices are k steps of the new team.
                let until = events.get(n + 1).copied().unwrap_or(last);
                let errors = &self.formation_error[t..until];
                let back = (0..errors.len()).find(|&k| {
                    errors[k..(k + RECOVERY_HOLD).min(errors.len())]
                        .iter()
                        .all(|&e| e < CONVERGED)
                });
                Recovery {
                    step: t,
                    agents_after: self.present[t],
                    steps: back.map_or(last - t, |k| k),
                    recovered: back.is_some(),
                }
            })
            .collect()
    }

    /// Whether any collision happened from the first disconnection on (none without one).
    fn collides_after_first_event(&self) -> bool {
        self.disconnections()
            .next()
            .is_some_and(|t| self.collisions[t..].iter().any(|&c| c > 0))
    }
}

/// One disconnection and the team's recovery from it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Recovery {
    /// The decision step at whose start the agent disconnected (as the schedule counts).
    step: usize,
    agents_after: usize,
    /// Decision steps from `step` on until E/G is under [`CONVERGED`] (1: right after the
    /// disconnection's own step), or until the episode ended.
    steps: usize,
    /// Whether E/G got back under [`CONVERGED`] before the episode ended.
    recovered: bool,
}

/// Runs episode `seed` of `prepared`, recording it (and tracing it into `trace`).
fn record_episode(
    prepared: &mut Prepared,
    seed: u64,
    mut trace: Option<&mut TraceWriter>,
) -> anyhow::Result<EpisodeRecord> {
    let world = &mut prepared.world;
    world.reset(seed);
    if let Some(t) = trace.as_deref_mut() {
        t.episode(world)?;
    }
    let dt = world.params().kinematics.dt as f64;
    let approach_radius = world.ideal().map_or(0.0, |q| q.scale().sqrt());
    let (mut formation_error, mut progress, mut present, mut collisions, mut centroid_distance) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let stats = run_episode(world, prepared.controller.as_mut(), |w| {
        if let Some(t) = trace.as_deref_mut() {
            t.step(w)?;
        }
        formation_error.push(w.normalized_formation_error());
        let active: Vec<usize> = (0..w.agents()).filter(|&i| w.is_active(i)).collect();
        let navi: f64 = active.iter().map(|&i| w.reward(i).navi as f64).sum();
        progress.push(navi / active.len().max(1) as f64 / dt);
        present.push(active.len());
        collisions.push(active.iter().map(|&i| w.collisions(i)).sum());
        centroid_distance.push(w.centroid_distance_to_destination() as f64);
        Ok(())
    })?;
    Ok(EpisodeRecord {
        stats,
        formation_error,
        progress,
        present,
        collisions,
        centroid_distance,
        approach_radius,
    })
}

/// What `relform eval --json` prints, one object per controller.
#[derive(Debug, Clone, Default, Serialize)]
pub struct EvalSummary {
    /// The controller as `--controller` named it.
    pub controller: String,
    /// Its short name in tables and figures.
    pub label: String,
    /// How a learned controller acted (`sample`, `greedy`, `dither`); `null` for MPC and fuzzy.
    pub act: Option<ActMode>,
    pub agents: usize,
    pub level: usize,
    pub seed: u64,
    pub episodes: usize,
    /// E/G averaged over the second half of each episode, then over episodes.
    pub mean_formation_error_normalized: f64,
    /// E/G averaged over every step of each episode, then over episodes.
    pub episode_formation_error_normalized: f64,
    /// E/G after each episode's last step, averaged.
    pub final_formation_error_normalized: f64,
    /// E/G on the approach (the steps whose centroid is within √G of the destination),
    /// averaged over each episode's approach, then over the episodes that had one; `null` if
    /// none did.
    pub approach_formation_error_normalized: Option<f64>,
    /// The fraction of episodes whose centroid came within √G of the destination.
    pub approach_rate: f64,
    /// The mean convergence step of the episodes that converged (module docs); `null` if none.
    pub convergence_step_mean: Option<f64>,
    /// The fraction of episodes that converged.
    pub converged_rate: f64,
    pub collision_free_rate: f64,
    pub arrival_rate: f64,
    /// The mean time to arrive of the episodes that arrived, s; `null` if none.
    pub arrival_time_s_mean: Option<f64>,
    pub mean_progress_mps: f64,
    pub mean_return: f64,
    pub mean_collisions: f64,
    pub mean_length: f64,
}

impl EvalSummary {
    fn of(p: &Prepared, seed: u64, all: &[EpisodeRecord]) -> Self {
        let world = &p.world;
        let n = all.len().max(1) as f64;
        let mean =
            |f: &dyn Fn(&EpisodeStats) -> f64| all.iter().map(|r| f(&r.stats)).sum::<f64>() / n;
        let mean_of_some = |values: Vec<f64>| {
            (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
        };
        let converged: Vec<f64> = all
            .iter()
            .filter_map(|r| r.convergence_step().map(|t| t as f64))
            .collect();
        let approaches: Vec<f64> = all
            .iter()
            .filter_map(EpisodeRecord::approach_error)
            .collect();
        let dt = world.params().kinematics.dt as f64;
        let arrivals: Vec<f64> = all
            .iter()
            .filter(|r| r.stats.arrived)
            .map(|r| r.stats.length as f64 * dt)
            .collect();
        EvalSummary {
            controller: p.spec.to_string(),
            label: p.label(),
            act: p.act,
            agents: world.agents(),
            level: world.level(),
            seed,
            episodes: all.len(),
            mean_formation_error_normalized: mean(&|s| s.second_half_formation_error_normalized),
            episode_formation_error_normalized: mean(&|s| s.mean_formation_error_normalized),
            final_formation_error_normalized: mean(&|s| s.final_formation_error_normalized),
            approach_rate: approaches.len() as f64 / n,
            approach_formation_error_normalized: mean_of_some(approaches),
            converged_rate: converged.len() as f64 / n,
            convergence_step_mean: mean_of_some(converged),
            collision_free_rate: mean(&|s| (s.collisions == 0) as u8 as f64),
            arrival_rate: mean(&|s| s.arrived as u8 as f64),
            arrival_time_s_mean: mean_of_some(arrivals),
            mean_progress_mps: mean(&|s| s.mean_progress_mps),
            mean_return: mean(&|s| s.return_total),
            mean_collisions: mean(&|s| s.collisions as f64),
            mean_length: mean(&|s| s.length as f64),
        }
    }
}

/// Seeded episodes under one or more controllers, as `relform eval` runs them.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// Who drives, all on the same episodes (at least one).
    pub controllers: Vec<ControllerSpec>,
    /// Scenario to evaluate in (default: the first checkpoint's, else the built-in one).
    pub config: Option<PathBuf>,
    pub experiment: Experiment,
    /// Number of agents (default: the scenario's).
    pub agents: Option<usize>,
    /// Curriculum level (default: the scenario's).
    pub level: Option<usize>,
    pub episodes: usize,
    /// Episode k uses seed + k.
    pub seed: u64,
    /// How the policies act.
    pub act: ActMode,
    /// One JSON object per controller on stdout instead of tables.
    pub json: bool,
    /// Also write the Markdown table to this file.
    pub markdown: Option<PathBuf>,
    /// A PNG of mean E/G and navigation reward against the step, every controller on it.
    pub plot: Option<PathBuf>,
    /// Every episode as a JSON-lines trace (docs/TRACE.md); one controller only.
    pub trace: Option<PathBuf>,
}

/// One episode under one controller written as a GIF, as `relform render` runs it.
#[derive(Debug, Clone)]
pub struct Rendering {
    pub controller: ControllerSpec,
    pub config: Option<PathBuf>,
    pub experiment: Experiment,
    pub level: Option<usize>,
    /// The episode's seed.
    pub seed: u64,
    pub act: ActMode,
    /// The GIF to write.
    pub output: PathBuf,
    /// Also a single frame (SVG or PNG by extension) of the episode's last step.
    pub frame: Option<PathBuf>,
    /// Draw every k-th step (default: at most 100 frames).
    pub render_every: Option<u32>,
}

/// The policy shipped with the repository, which `relform eval` and `relform render` drive
/// when no controller is named.
pub const DEFAULT_MODEL: &str = "models/mpe-4-square.safetensors";

/// Runs the episodes and reports them (tables, JSON lines, files).
pub fn evaluate(args: &Evaluation) -> anyhow::Result<()> {
    if args.controllers.is_empty() {
        bail!("no controller to evaluate");
    }
    if args.episodes == 0 {
        bail!("--episodes 0: an evaluation needs at least one episode");
    }
    let specs = args.controllers.clone();
    let checkpoints = load_checkpoints(&specs)?;
    let scenario = shared_scenario(
        &checkpoints,
        args.config.as_deref(),
        args.experiment,
        args.agents,
        args.level,
    )?;
    // Every controller is checked before any episode runs.
    let mut prepared: Vec<Prepared> = specs
        .iter()
        .zip(checkpoints)
        .map(|(spec, ckpt)| prepare(spec, ckpt, &scenario, args.seed, args.act))
        .collect::<anyhow::Result<_>>()?;
    let mut trace = match (&args.trace, prepared.len()) {
        (None, _) => None,
        (Some(path), 1) => Some(TraceWriter::create(path)?),
        (Some(_), n) => bail!("--trace records one controller's episodes, not {n} controllers'"),
    };
    let (mut summaries, mut curves, mut adaptations) = (Vec::new(), Vec::new(), Vec::new());
    for p in &mut prepared {
        let records: Vec<EpisodeRecord> = (0..args.episodes as u64)
            .map(|k| record_episode(p, args.seed + k, trace.as_mut()))
            .collect::<anyhow::Result<_>>()?;
        curves.push(ComparisonCurves {
            name: p.label(),
            formation_error: mean_by_step(records.iter().map(|r| &r.formation_error[..])),
            progress: mean_by_step(records.iter().map(|r| &r.progress[..])),
        });
        if args.experiment == Experiment::Adaptation {
            let summary = AdaptationSummary::of(p, &records);
            if args.json {
                println!("{}", serde_json::to_string(&summary)?);
            }
            adaptations.push(summary);
            continue;
        }
        let summary = EvalSummary::of(p, args.seed, &records);
        if args.json {
            println!("{}", serde_json::to_string(&summary)?);
        }
        summaries.push(summary);
    }
    if let Some(t) = trace {
        t.finish()?;
    }
    let table = if args.experiment == Experiment::Adaptation {
        adaptation_table(&adaptations)
    } else {
        markdown_table(&summaries)
    };
    if !args.json {
        print!("{table}");
    }
    if let Some(path) = &args.markdown {
        std::fs::write(path, &table).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.plot {
        match args.experiment {
            Experiment::Standard => plot_comparison(&curves, path)?,
            Experiment::Adaptation => {
                let events: Vec<f64> = scenario
                    .disconnection
                    .schedule
                    .iter()
                    .map(|d| d.step as f64)
                    .collect();
                plot_adaptation(&curves, &events, CONVERGED, path)?
            }
        }
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// What `relform eval --scenario adaptation --json` prints, one object per controller.
#[derive(Debug, Clone, Default, Serialize)]
pub struct AdaptationSummary {
    pub controller: String,
    pub label: String,
    /// As [`EvalSummary::act`].
    pub act: Option<ActMode>,
    pub episodes: usize,
    /// Disconnections over all episodes.
    pub events: usize,
    /// The fraction of events after which E/G was under [`CONVERGED`] within
    /// [`RECOVERY_WINDOW`] steps.
    pub recovered_within_60_rate: f64,
    /// Steps to recover, over all events (module docs for those never recovered).
    pub recovery_steps_mean: f64,
    /// Their 95th percentile (nearest rank).
    pub recovery_steps_p95: f64,
    /// Events after which E/G never got back under [`CONVERGED`].
    pub unrecovered_events: usize,
    pub collision_free_rate: f64,
    /// The fraction of episodes without a collision from their first disconnection on: the
    /// reorganizations' own collisions.
    pub collision_free_after_events_rate: f64,
    /// E/G averaged over the second half of each episode, then over episodes.
    pub mean_formation_error_normalized: f64,
    /// The same figures per team size after the event.
    pub by_team: Vec<TeamRecovery>,
}

/// The recovery into one team size.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TeamRecovery {
    /// Agents left after the disconnection.
    pub agents: usize,
    pub events: usize,
    /// The mean step of the disconnections.
    pub step_mean: f64,
    pub recovered_within_60_rate: f64,
    pub recovery_steps_mean: f64,
    pub recovery_steps_p95: f64,
}

/// (rate within the window, mean, 95th percentile) of recoveries.
fn recovery_figures(events: &[Recovery]) -> (f64, f64, f64) {
    if events.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    let n = events.len() as f64;
    let within = events
        .iter()
        .filter(|e| e.recovered && e.steps <= RECOVERY_WINDOW)
        .count() as f64;
    let mut steps: Vec<usize> = events.iter().map(|e| e.steps).collect();
    steps.sort_unstable();
    let rank = (0.95 * n).ceil() as usize;
    let mean = steps.iter().sum::<usize>() as f64 / n;
    (within / n, mean, steps[rank.max(1) - 1] as f64)
}

impl AdaptationSummary {
    fn of(p: &Prepared, records: &[EpisodeRecord]) -> Self {
        let events: Vec<Recovery> = records.iter().flat_map(|r| r.recoveries()).collect();
        let (rate, mean, p95) = recovery_figures(&events);
        let n = records.len().max(1) as f64;
        let mut teams: Vec<usize> = events.iter().map(|e| e.agents_after).collect();
        teams.sort_unstable_by(|a, b| b.cmp(a));
        teams.dedup();
        let by_team = teams
            .into_iter()
            .map(|agents| {
                let own: Vec<Recovery> = events
                    .iter()
                    .filter(|e| e.agents_after == agents)
                    .copied()
                    .collect();
                let (rate, mean, p95) = recovery_figures(&own);
                TeamRecovery {
                    agents,
                    events: own.len(),
                    step_mean: own.iter().map(|e| e.step as f64).sum::<f64>() / own.len() as f64,
                    recovered_within_60_rate: rate,
                    recovery_steps_mean: mean,
                    recovery_steps_p95: p95,
                }
            })
            .collect();
        AdaptationSummary {
            controller: p.spec.to_string(),
            label: p.label(),
            act: p.act,
            episodes: records.len(),
            events: events.len(),
            recovered_within_60_rate: rate,
            recovery_steps_mean: mean,
            recovery_steps_p95: p95,
            unrecovered_events: events.iter().filter(|e| !e.recovered).count(),
            collision_free_rate: records.iter().filter(|r| r.stats.collisions == 0).count() as f64
                / n,
            collision_free_after_events_rate: records
                .iter()
                .filter(|r| !r.collides_after_first_event())
                .count() as f64
                / n,
            mean_formation_error_normalized: records
                .iter()
                .map(|r| r.stats.second_half_formation_error_normalized)
                .sum::<f64>()
                / n,
            by_team,
        }
    }
}

/// One row per controller and team size after a disconnection.
fn adaptation_table(summaries: &[AdaptationSummary]) -> String {
    let mut out = String::from(
        "| controller | into | events | recovered within 60 steps | recovery steps (mean) | (p95) | collision-free | after the first event |\n|---|---|---|---|---|---|---|---|\n",
    );
    for s in summaries {
        let rows = s
            .by_team
            .iter()
            .map(|t| {
                (
                    format!("{} agents", t.agents),
                    t.events,
                    t.recovered_within_60_rate,
                    t.recovery_steps_mean,
                    t.recovery_steps_p95,
                )
            })
            .chain([(
                "all".to_string(),
                s.events,
                s.recovered_within_60_rate,
                s.recovery_steps_mean,
                s.recovery_steps_p95,
            )]);
        for (into, events, rate, mean, p95) in rows {
            out.push_str(&format!(
                "| {} | {into} | {events} | {:.1} % | {mean:.1} | {p95:.0} | {:.1} % | {:.1} % |\n",
                s.label,
                100.0 * rate,
                100.0 * s.collision_free_rate,
                100.0 * s.collision_free_after_events_rate
            ));
        }
    }
    out
}

/// The mean over series at each index, over the series that reach it.
fn mean_by_step<'a>(series: impl Iterator<Item = &'a [f64]>) -> Vec<f64> {
    let (mut sum, mut count) = (Vec::<f64>::new(), Vec::<usize>::new());
    for s in series {
        if s.len() > sum.len() {
            sum.resize(s.len(), 0.0);
            count.resize(s.len(), 0);
        }
        for (t, &x) in s.iter().enumerate() {
            sum[t] += x;
            count[t] += 1;
        }
    }
    sum.iter().zip(&count).map(|(s, &c)| s / c as f64).collect()
}

/// Which value of a column is best.
#[derive(Clone, Copy)]
enum Best {
    Lowest,
    Highest,
}

/// One row per controller; in each column the best value is bold (several when tied at the
/// printed precision). A column without any value (no episode converged, none arrived) reads —.
pub fn markdown_table(summaries: &[EvalSummary]) -> String {
    type Column = (
        &'static str,
        Best,
        fn(&EvalSummary) -> Option<f64>,
        fn(f64) -> String,
    );
    let percent = |v: f64| format!("{:.0} %", 100.0 * v);
    let columns: [Column; 10] = [
        (
            "E/G, episode",
            Best::Lowest,
            |s| Some(s.episode_formation_error_normalized),
            |v| format!("{v:.4}"),
        ),
        (
            "E/G, second half",
            Best::Lowest,
            |s| Some(s.mean_formation_error_normalized),
            |v| format!("{v:.4}"),
        ),
        (
            "E/G, final",
            Best::Lowest,
            |s| Some(s.final_formation_error_normalized),
            |v| format!("{v:.4}"),
        ),
        (
            "E/G, approach",
            Best::Lowest,
            |s| s.approach_formation_error_normalized,
            |v| format!("{v:.4}"),
        ),
        (
            "convergence step",
            Best::Lowest,
            |s| s.convergence_step_mean,
            |v| format!("{v:.1}"),
        ),
        (
            "converged",
            Best::Highest,
            |s| Some(s.converged_rate),
            percent,
        ),
        (
            "collision-free",
            Best::Highest,
            |s| Some(s.collision_free_rate),
            percent,
        ),
        ("arrived", Best::Highest, |s| Some(s.arrival_rate), percent),
        (
            "arrival time (s)",
            Best::Lowest,
            |s| s.arrival_time_s_mean,
            |v| format!("{v:.1}"),
        ),
        (
            "navigation (m/s)",
            Best::Highest,
            |s| Some(s.mean_progress_mps),
            |v| format!("{v:.3}"),
        ),
    ];
    let mut out = String::from("| controller |");
    for (name, ..) in &columns {
        out += &format!(" {name} |");
    }
    out += "\n|---|";
    out += &"---:|".repeat(columns.len());
    out += "\n";
    for s in summaries {
        out += &format!("| {} |", s.label);
        for &(_, best, value, format) in &columns {
            let shown = |s: &EvalSummary| value(s).map(format);
            let best_shown = summaries
                .iter()
                .filter_map(|o| value(o).map(|v| (v, shown(o))))
                .reduce(|a, b| match best {
                    Best::Lowest if b.0 < a.0 => b,
                    Best::Highest if b.0 > a.0 => b,
                    _ => a,
                })
                .and_then(|(_, text)| text);
            out += &match shown(s) {
                Some(text) if summaries.len() > 1 && Some(&text) == best_shown.as_ref() => {
                    format!(" **{text}** |")
                }
                Some(text) => format!(" {text} |"),
                None => " — |".to_string(),
            };
        }
        out += "\n";
    }
    if let Some(s) = summaries.first() {
        out += &format!(
            "\n{} agents, level {}, {} episodes from seed {}; best of each column in bold.\n",
            s.agents, s.level, s.episodes, s.seed
        );
    }
    out
}

/// Drives the episode and writes the GIF (and the frame); prints the episode's statistics.
pub fn render(args: &Rendering) -> anyhow::Result<()> {
    let spec = args.controller.clone();
    let mut checkpoints = load_checkpoints(std::slice::from_ref(&spec))?;
    let scenario = shared_scenario(
        &checkpoints,
        args.config.as_deref(),
        args.experiment,
        None,
        args.level,
    )?;
    let mut prepared = prepare(
        &spec,
        checkpoints.pop().flatten(),
        &scenario,
        args.seed,
        args.act,
    )?;
    let world = &mut prepared.world;
    world.reset(args.seed);
    let (every, frame_ms) = gif_timing(world, args.render_every);
    if let Some(dir) = args.output.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut gif = GifRecorder::create(&args.output, frame_ms)?;
    let stats = run_episode(world, prepared.controller.as_mut(), |w| {
        if w.t() % every == 0 {
            gif.add_frame(w)?;
        }
        Ok(())
    })?;
    if let Some(frame) = &args.frame {
        save_frame(world, frame)?;
    }
    println!("{}", serde_json::to_string(&stats)?);
    eprintln!("wrote {}", args.output.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use actors::policy::{ActorCritic, log_softmax, zero_state};
    use actors::rollout::{Collector, CollectorSettings};
    use shm_schema::rollout_chunk::{ChunkLayout, carve};
    use sim::controller::ObservationBuffers;

    #[test]
    fn controller_names_parse_and_unknown_ones_list_the_known() {
        assert_eq!("mpc".parse(), Ok(ControllerSpec::Mpc));
        assert_eq!("fuzzy".parse(), Ok(ControllerSpec::Fuzzy));
        assert_eq!(
            "policy:runs/a".parse(),
            Ok(ControllerSpec::Policy("runs/a".into()))
        );
        let lf: ControllerSpec = "leader-follower:models/lf.safetensors".parse().unwrap();
        assert_eq!(lf.label(), "leader-follower:lf");
        assert_eq!(
            "leader-follower:m.safetensors".parse(),
            Ok(ControllerSpec::LeaderFollower("m.safetensors".into()))
        );
        let err = "pid".parse::<ControllerSpec>().unwrap_err();
        assert!(err.contains("`pid`") && err.contains(KNOWN), "{err}");
        assert!(
            "policy:"
                .parse::<ControllerSpec>()
                .unwrap_err()
                .contains("needs a checkpoint")
        );
    }

    /// An episode record with these E/G values and agents present at each step, without
    /// collisions.
    fn record(errors: &[f64], present: &[usize]) -> EpisodeRecord {
        EpisodeRecord {
            stats: sim::EpisodeStats {
                seed: 0,
                level: 0,
                length: 0,
                return_total: 0.0,
                return_form: 0.0,
                return_navi: 0.0,
                return_avoid: 0.0,
                mean_formation_error_normalized: 0.0,
                second_half_formation_error_normalized: 0.0,
                final_formation_error_normalized: 0.0,
                collisions: 0,
                arrived: false,
                mean_progress_mps: 0.0,
                agents_at_end: 0,
            },
            formation_error: errors.to_vec(),
            progress: Vec::new(),
            present: present.to_vec(),
            collisions: vec![0; present.len()],
            centroid_distance: vec![f64::INFINITY; errors.len()],
            approach_radius: 0.0,
        }
    }

    #[test]
    fn the_approach_is_the_steps_within_one_formation_span_of_the_destination() {
        // √G = 2 m: the steps at 2 m and 1 m count, the ones at 5 m and 3 m do not.
        let mut r = record(&[0.01, 0.02, 0.04, 0.08], &[4; 4]);
        r.approach_radius = 2.0;
        r.centroid_distance = vec![5.0, 3.0, 2.0, 1.0];
        assert_eq!(r.approach_error(), Some((0.04 + 0.08) / 2.0));
        r.centroid_distance = vec![5.0, 4.0, 3.0, 2.5];
        assert_eq!(r.approach_error(), None, "never within 2 m");
    }

    #[test]
    fn a_collision_counts_against_the_reorganization_from_the_first_disconnection_on() {
        // The agent leaves at the start of step 1 (index 2 has 3 agents).
        let with_collision_at = |t: usize| {
            let mut r = record(&[0.1; 5], &[4, 4, 3, 3, 3]);
            r.collisions[t] = 2;
            r.collides_after_first_event()
        };
        assert!(
            !with_collision_at(1),
            "before the event: forming, not reorganizing"
        );
        assert!(with_collision_at(2) && with_collision_at(4));
        let mut no_event = record(&[0.1; 3], &[4, 4, 4]);
        no_event.collisions[2] = 1;
        assert!(!no_event.collides_after_first_event());
    }

    #[test]
    fn convergence_is_the_step_after_the_last_one_above_the_bar() {
        let record = |errors: &[f64]| record(errors, &[]);
        assert_eq!(
            record(&[0.5, 0.04, 0.2, 0.01, 0.02]).convergence_step(),
            Some(3)
        );
        assert_eq!(record(&[0.01, 0.02]).convergence_step(), Some(0));
        assert_eq!(record(&[0.01, 0.2]).convergence_step(), None);
        assert_eq!(
            mean_by_step([&[1.0, 2.0, 3.0][..], &[3.0][..]].into_iter()),
            vec![2.0, 2.0, 3.0]
        );
    }

    #[test]
    fn recovery_counts_the_steps_of_the_smaller_team_until_e_over_g_is_under_the_bar() {
        // Index t is after t decision steps: an agent leaves after step 2 (index 3 has 3
        // agents); E/G is under 0.05 again at index 5, after 2 steps of the new team, and stays
        // there until the next event. The second event, at step 6, is never recovered: 2
        // steps were left.
        let r = record(
            &[0.3, 0.02, 0.01, 0.2, 0.1, 0.04, 0.3, 0.4],
            &[4, 4, 4, 3, 3, 3, 2, 2],
        );
        let events = r.recoveries();
        assert_eq!(
            events,
            vec![
                Recovery {
                    step: 3,
                    agents_after: 3,
                    steps: 2,
                    recovered: true
                },
                Recovery {
                    step: 6,
                    agents_after: 2,
                    steps: 2,
                    recovered: false
                },
            ]
        );
        // Within 60 steps: the first only. Mean (2 + 2) / 2; nearest-rank p95 of {2, 2} is 2.
        assert_eq!(recovery_figures(&events), (0.5, 2.0, 2.0));
        let slow: Vec<Recovery> = (1..=100)
            .map(|k| Recovery {
                step: 0,
                agents_after: 3,
                steps: k,
                recovered: true,
            })
            .collect();
        // 60 of 100 within the window; p95 by nearest rank is the 95th value.
        assert_eq!(recovery_figures(&slow), (0.6, 50.5, 95.0));
        assert!(record(&[0.1, 0.1], &[3, 3]).recoveries().is_empty());
    }

    #[test]
    fn a_team_that_only_touches_the_bar_has_not_recovered() {
        // Under the bar for one step at index 2, then out again; back for good from index 5.
        let mut errors = vec![0.3, 0.3, 0.04, 0.3, 0.3];
        errors.extend([0.01; 12]);
        let mut present = vec![4];
        present.extend([3; 16]);
        let events = record(&errors, &present).recoveries();
        assert_eq!(
            events,
            vec![Recovery {
                step: 1,
                agents_after: 3,
                steps: 4,
                recovered: true
            }]
        );
        // Back under the bar only in the last steps, fewer than the hold: held to the end.
        let late = record(&[0.3, 0.3, 0.3, 0.02, 0.02], &[4, 3, 3, 3, 3]).recoveries();
        assert_eq!((late[0].steps, late[0].recovered), (2, true));
    }

    /// The best of each column is bold, whichever way is better; a column without values
    /// reads —.
    #[test]
    fn the_table_marks_the_best_of_each_column() {
        let a = EvalSummary {
            label: "a".into(),
            mean_formation_error_normalized: 0.01,
            collision_free_rate: 0.9,
            mean_progress_mps: 0.5,
            ..Default::default()
        };
        let b = EvalSummary {
            label: "b".into(),
            mean_formation_error_normalized: 0.02,
            collision_free_rate: 1.0,
            mean_progress_mps: 0.8,
            convergence_step_mean: Some(12.0),
            ..Default::default()
        };
        let table = markdown_table(&[a, b]);
        let rows: Vec<&str> = table.lines().collect();
        let cells =
            |row: &str| -> Vec<String> { row.split('|').map(|c| c.trim().to_string()).collect() };
        let (ra, rb) = (cells(rows[2]), cells(rows[3]));
        // Columns: controller, E/G episode, second half, final, approach, convergence, …
        assert_eq!(ra[3], "**0.0100**");
        assert_eq!(rb[3], "0.0200");
        assert_eq!((ra[5].as_str(), rb[5].as_str()), ("—", "—"), "no approach");
        assert_eq!((ra[6].as_str(), rb[6].as_str()), ("—", "**12.0**"));
        assert_eq!((ra[8].as_str(), rb[8].as_str()), ("90 %", "**100 %**"));
        assert_eq!((ra[11].as_str(), rb[11].as_str()), ("0.500", "**0.800**"));
        // A tie is bold on both rows.
        assert_eq!(
            (ra[2].as_str(), rb[2].as_str()),
            ("**0.0000**", "**0.0000**")
        );
    }

    /// Evaluation sees what an actor sees: over one environment's first steps, the actor
    /// network run on the world's observations, as `PolicyController` runs it, computes the
    /// collector's log-probabilities for the collector's actions.
    #[test]
    fn the_evaluation_network_computes_the_collectors_policy() {
        let config = sim::SimConfig::default();
        let settings = CollectorSettings {
            config: config.clone(),
            envs: 1,
            steps: 30,
            max_episodes: 2,
            seed: 5,
            first_env: 0,
            sim_threads: 1,
            rehearsal: 0.0,
            per_agent_policies: false,
            distill: None,
        };
        let mut collector = Collector::new(&settings, 3).unwrap();
        let dims = collector.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        let mut chunk = carve(&mut all[skip..skip + bytes], &dims).unwrap();
        collector.fill(&mut chunk).unwrap();

        // The same network and the same episode, replayed with the collector's actions.
        let params = Arc::new(WorldParams::new(config).unwrap());
        let net = ActorCritic::for_scenario(&params, false, 3).unwrap();
        let mut world = World::new(params, 0, 0).unwrap();
        world.reset(sim::vec_env::episode_seed(5, 0, 0));
        let slots = dims.slots as usize;
        let mut buffers = ObservationBuffers::for_world(&world);
        buffers.observe(&mut world);
        let mut state = zero_state(slots, &net.device).unwrap();
        for t in 0..dims.steps as usize {
            let obs_chunk = &chunk.obs[t * slots * dims.obs_width as usize..]
                [..slots * dims.obs_width as usize];
            assert_eq!(obs_chunk, &buffers.obs[..], "observation at step {t}");
            let mask = net.masks(&vec![t == 0; slots]).unwrap();
            let (logits, h) = net
                .actor_sequence(&net.batch(&buffers.obs, slots).unwrap(), &state, &mask, 1)
                .unwrap();
            state = h.detach();
            let lp = log_softmax(&logits)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let actions = &chunk.actions[t * slots..(t + 1) * slots];
            for (i, &a) in actions.iter().enumerate() {
                let expected = chunk.log_probs[t * slots + i];
                let got = lp[i * dims.actions as usize + a as usize];
                assert!(
                    (expected - got).abs() < 1e-5,
                    "step {t} agent {i}: {got} vs {expected}"
                );
            }
            world.step(&actions[..world.agents()], 0).unwrap();
            buffers.observe(&mut world);
        }
    }
}
