//! Argument parsing for `relform` and dispatch to the subcommands.

use clap::{Args, Parser, Subcommand};
use std::ffi::OsString;
use std::path::PathBuf;

use crate::evaluate::{ControllerSpec, Experiment};
use crate::{bench, distill, drive, evaluate, plot, simulate, train};

pub use actor_args::{ActorArgs, ActorLaunch};

/// relform: multi-agent formation and obstacle avoidance with MAPPO, on one workstation.
#[derive(Parser, Debug)]
#[command(name = "relform", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train a formation policy with MAPPO (defaults: 4 agents in a square, MPE kinematics,
    /// adaptive curriculum from level 0).
    Train(TrainArgs),
    /// Distill one student policy for several team sizes from teachers trained for each
    /// (formation adaptation after disconnections, paper §III-B).
    Distill(DistillArgs),
    /// Run seeded episodes under a trained policy or a baseline and print their metrics.
    Eval(EvalArgs),
    /// Write a GIF of one episode driven by a trained policy or a baseline.
    Render(RenderArgs),
    /// Draw a run's training curves as PNG files.
    Plot(PlotArgs),
    /// Write a run's policy without its optimizer state (for models/).
    Export(ExportArgs),
    /// Run episodes under a controller; write a JSON-lines trace and pictures.
    Sim(SimArgs),
    /// Run one vehicle's policy: observation messages in (stdin or UDP), commands out
    /// (docs/DEPLOY.md).
    Drive(DriveArgs),
    /// Measure throughput; prints one JSON object per line.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// One actor process (started by the learner, not by hand).
    #[command(hide = true)]
    Actor(ActorArgs),
}

/// Options of `relform sim`.
#[derive(Args, Debug, Clone)]
pub struct SimArgs {
    /// Scenario configuration (TOML); without it the built-in defaults (4 agents, square of
    /// side 4 m, MPE kinematics).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Curriculum level 0–4 (overrides the configuration's `scenario.level`).
    #[arg(long)]
    pub level: Option<usize>,
    /// Who decides the actions: `random`, `mpc` or `fuzzy`.
    #[arg(long, default_value = "random")]
    pub controller: String,
    /// Number of episodes.
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// Seed of the first episode; episode k uses seed + k.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where to write the JSON-lines trace (docs/TRACE.md).
    #[arg(long, default_value = "runs/sim/trace.jsonl")]
    pub trace: PathBuf,
    /// Animated GIF of the first episode.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Draw every k-th step into the GIF (default: so that an episode has at most 100 frames);
    /// it plays in real time either way.
    #[arg(long)]
    pub render_every: Option<u32>,
    /// A single frame (SVG or PNG by extension) of the first episode's last step.
    #[arg(long)]
    pub frame: Option<PathBuf>,
}

/// Options of `relform train`.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Scenario configuration (TOML, as for `relform sim`); default: the built-in 4-agent square.
    #[arg(long, conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// Training settings (TOML with optional `[rollout]`, `[curriculum]`, `[mappo]` tables;
    /// docs/METRICS.md lists them); flags override it.
    #[arg(long, conflicts_with = "resume")]
    pub train_config: Option<PathBuf>,
    /// Where the run writes config.toml, metrics.jsonl and its checkpoint.
    #[arg(long, default_value = "runs/train", conflicts_with = "resume")]
    pub run_dir: PathBuf,
    /// Stop after this many env steps (default 10 M; with --resume: a new budget for the run).
    #[arg(long, value_parser = parse_steps)]
    pub total_env_steps: Option<u64>,
    /// Curriculum level to start at (0–4).
    #[arg(long, conflicts_with = "resume")]
    pub level: Option<usize>,
    /// Continue the run in this directory from its checkpoint.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Start the networks from this run's or file's parameters (fine-tuning, e.g. an MPE policy
    /// in the MVE setting) instead of a fresh initialization; optimizer, value normalizer and
    /// counters start fresh. Its observation layout must be this scenario's.
    #[arg(long, conflicts_with = "resume")]
    pub init_from: Option<PathBuf>,
    /// Actor processes (default: one per core).
    #[arg(long, conflicts_with = "resume")]
    pub actors: Option<usize>,
    /// Environments per actor (default 16).
    #[arg(long, conflicts_with = "resume")]
    pub envs_per_actor: Option<usize>,
    /// Seed of the networks, environments and shuffling.
    #[arg(long, default_value_t = 0, conflicts_with = "resume")]
    pub seed: u64,
    /// `adaptive` (raise the level when the return has converged) or a fixed schedule
    /// `level:steps,...` such as `0:2M,1:2M,2:2M,3:2M,4:4M`.
    #[arg(long, conflicts_with = "resume")]
    pub curriculum: Option<String>,
    /// Actors keep collecting with the newest weights while the learner trains (policy lag ≤ 1)
    /// instead of waiting for each new policy.
    #[arg(long = "async", conflicts_with = "resume")]
    pub r#async: bool,
    /// One actor and one critic per agent instead of one shared by all (for asymmetric
    /// formations; set `formation.optimal_assignment = false` so each agent keeps its vertex).
    #[arg(long, conflicts_with = "resume")]
    pub per_agent_policies: bool,
    /// A checkpoint every this many iterations (and at the end).
    #[arg(long, default_value_t = train::DEFAULT_CHECKPOINT_EVERY, conflicts_with = "resume")]
    pub checkpoint_every: u64,
    /// Learner threads (the actor's and the critic's updates run side by side on two).
    /// Default: 2 in sync mode, where the actors are idle during the update (1 on a one-core
    /// machine); 1 in async mode, where they are not.
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

fn parse_steps(text: &str) -> Result<u64, String> {
    crate::curriculum::parse_steps(text)
}

/// Options of `relform distill`.
#[derive(Args, Debug, Clone)]
pub struct DistillArgs {
    /// A teacher: a run directory or checkpoint, once per team size (e.g. `--teacher
    /// runs/teachers/3 --teacher runs/teachers/4 --teacher runs/teachers/5`).
    #[arg(long, required = true)]
    pub teacher: Vec<PathBuf>,
    /// The student's scenario (default: the largest teacher's, with packed neighbour slots).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the run writes config.toml, distill.jsonl and the student's checkpoint.
    #[arg(long, default_value = "runs/distill")]
    pub run_dir: PathBuf,
    /// The student drives the rollouts, agents disconnect at random inside episodes, and the
    /// teacher of the team size present labels every step (beyond the paper).
    #[arg(long)]
    pub student_sampled: bool,
    /// With --student-sampled: the probability per step that an agent disconnects (down to the
    /// smallest teacher's team size).
    #[arg(long, default_value_t = 0.004)]
    pub disconnect_rate: f32,
    /// Teacher temperature τ: the labels are softmax(logits / τ).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f32,
    /// Stop after this many finished episodes (the paper's 5000).
    #[arg(long, default_value_t = 5000)]
    pub episodes: u64,
    /// Stop when the KL's mean over the last 20 iterations fell by less than this fraction from
    /// the 20 before (0: never).
    #[arg(long, default_value_t = 0.01)]
    pub convergence_tolerance: f64,
    /// Agent samples per minibatch (the paper's 1000).
    #[arg(long, default_value_t = 1000)]
    pub batch: usize,
    /// Passes over each teacher's buffer per iteration.
    #[arg(long, default_value_t = 1)]
    pub epochs: usize,
    /// Actor processes per teacher.
    #[arg(long, default_value_t = 1)]
    pub actors_per_teacher: usize,
    /// Environments per actor (default 16).
    #[arg(long)]
    pub envs_per_actor: Option<usize>,
    /// A checkpoint every this many iterations (and at the end).
    #[arg(long, default_value_t = train::DEFAULT_CHECKPOINT_EVERY)]
    pub checkpoint_every: u64,
    /// Seed of the student, the environments and the minibatches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Learner threads (default 2).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No line per iteration on stderr.
    #[arg(long)]
    pub no_progress: bool,
}

/// Options of `relform eval`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// The formation policy to evaluate when no `--controller` is given: a run directory or a
    /// checkpoint file (e.g. models/mpe-4-square.safetensors).
    #[arg(long, default_value = DEFAULT_MODEL, conflicts_with = "controller")]
    pub checkpoint: PathBuf,
    /// Who drives, once per controller to compare, all on the same episodes:
    /// `policy:RUN_DIR`, `mpc`, `fuzzy` or `leader-follower:RUN_DIR`.
    #[arg(long)]
    pub controller: Vec<ControllerSpec>,
    /// Scenario to evaluate in (default: the first checkpoint's, else the built-in one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `adaptation`: the formation-adaptation experiment (5 agents, disconnections at steps 144
    /// and 263 unless `--config` says otherwise); reports the recovery after each.
    #[arg(long, value_enum, default_value_t = Experiment::Standard)]
    pub scenario: Experiment,
    /// Number of agents (default: the scenario's).
    #[arg(long)]
    pub agents: Option<usize>,
    /// Curriculum level (default: the scenario's).
    #[arg(long)]
    pub level: Option<usize>,
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Episode k uses seed + k.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Take the most probable action instead of sampling from the policy (seeded).
    #[arg(long)]
    pub greedy: bool,
    /// One JSON object per controller instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Also write the Markdown table to this file (with `--json`, for a record of both).
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// A PNG of mean E/G and navigation reward against the step, every controller on it.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every episode as a JSON-lines trace (docs/TRACE.md); one controller only.
    #[arg(long)]
    pub trace: Option<PathBuf>,
}

/// Options of `relform render`.
#[derive(Args, Debug, Clone)]
pub struct RenderArgs {
    /// The formation policy to drive when no `--controller` is given: a run directory or a
    /// checkpoint file.
    #[arg(long, default_value = DEFAULT_MODEL, conflicts_with = "controller")]
    pub checkpoint: PathBuf,
    /// Who drives: `policy:RUN_DIR`, `mpc`, `fuzzy` or `leader-follower:RUN_DIR`.
    #[arg(long)]
    pub controller: Option<ControllerSpec>,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// `adaptation`: an episode of the formation-adaptation experiment (as `relform eval`).
    #[arg(long, value_enum, default_value_t = Experiment::Standard)]
    pub scenario: Experiment,
    #[arg(long)]
    pub level: Option<usize>,
    /// The episode's seed.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Take the most probable action instead of sampling from the policy (seeded).
    #[arg(long)]
    pub greedy: bool,
    /// The GIF to write.
    #[arg(long, default_value = "runs/render/episode.gif")]
    pub output: PathBuf,
    /// Also a single frame (SVG or PNG by extension) of the episode's last step.
    #[arg(long)]
    pub frame: Option<PathBuf>,
    /// Draw every k-th step (default: at most 100 frames); it plays in real time either way.
    #[arg(long)]
    pub render_every: Option<u32>,
}

/// Options of `relform drive`.
#[derive(Args, Debug, Clone)]
pub struct DriveArgs {
    /// A run directory or a checkpoint file of a formation policy.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// This vehicle's agent slot (0-based), the index the policy was trained with.
    #[arg(long)]
    pub agent: usize,
    /// Seconds between decisions, on the messages' `time` (default: the training scenario's
    /// decision period).
    #[arg(long)]
    pub period_s: Option<f64>,
    /// Seed of the action sampling; the same as `relform eval --seed` gives the same draws.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Take the most probable action instead of sampling.
    #[arg(long)]
    pub greedy: bool,
    /// Read datagrams on this UDP address (e.g. 127.0.0.1:7400) and answer each sender,
    /// instead of stdin and stdout.
    #[arg(long)]
    pub udp: Option<String>,
}

/// Options of `relform plot`.
#[derive(Args, Debug, Clone)]
pub struct PlotArgs {
    /// The run directory (its metrics.jsonl).
    pub run_dir: PathBuf,
    /// Where to write the PNGs (default: RUN_DIR/plots).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Options of `relform export`.
#[derive(Args, Debug, Clone)]
pub struct ExportArgs {
    /// A run directory or a checkpoint file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The policy file to write.
    #[arg(long)]
    pub output: PathBuf,
}

/// The policy shipped with the repository.
pub const DEFAULT_MODEL: &str = "models/mpe-4-square.safetensors";

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Vectorized simulator steps per second.
    Sim(bench::SimBenchArgs),
    /// Rollout-chunk throughput, iceoryx2 zero-copy against a Unix socket, and an actor's share
    /// of time in transport.
    Transport(bench::TransportBenchArgs),
    /// End-to-end training env-steps/s and the learner's agent-samples/s, from real
    /// `relform train` runs at the paper's update settings.
    Train(bench::TrainBenchArgs),
    /// A producer process of `bench transport` (started by it, not by hand).
    #[command(hide = true)]
    TransportProducer(bench::ProducerArgs),
}

/// Parses `args` and runs the subcommand.
pub fn run<I, T>(args: I) -> anyhow::Result<()>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    init_logging();
    let cli = Cli::parse_from(args);
    let result = match cli.command {
        Command::Train(args) => train::run(&args),
        Command::Distill(args) => distill::run(&args),
        Command::Eval(args) => evaluate::eval(&args),
        Command::Render(args) => evaluate::render(&args),
        Command::Plot(args) => {
            let out = args.out.unwrap_or_else(|| args.run_dir.join("plots"));
            for path in plot::plot_run(&args.run_dir.join("metrics.jsonl"), &out)? {
                println!("{}", path.display());
            }
            Ok(())
        }
        Command::Export(args) => crate::checkpoint::export(&args.checkpoint, &args.output),
        Command::Sim(args) => simulate::run(&args),
        Command::Drive(args) => drive::run(&args),
        Command::Bench(BenchCommand::Sim(args)) => bench::sim(&args),
        Command::Bench(BenchCommand::Transport(args)) => bench::transport(&args),
        Command::Bench(BenchCommand::Train(args)) => bench::train(&args),
        Command::Bench(BenchCommand::TransportProducer(args)) => bench::producer(&args),
        Command::Actor(args) => Ok(actors::actor::run(&args.settings()?)?),
    };
    // The last iceoryx2 process of a run leaves /dev/shm as it found it.
    crate::transport::remove_idle_iceoryx2_files();
    result
}

/// Logs to stderr, filtered by `RELFORM_LOG` (e.g. `RELFORM_LOG=debug`; default: info).
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("RELFORM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

mod actor_args {
    //! The arguments of `relform actor`, and their inverse: the learner turns an [`ActorLaunch`]
    //! into the command line of each actor it spawns, and the actor parses it back.

    use clap::Args;
    use std::ffi::OsString;
    use std::time::Duration;

    use actors::actor::{ActorSettings, actor_seed};
    use actors::rollout::{Behaviour, CollectorSettings, DistillSettings};
    use sim::SimConfig;
    use std::path::PathBuf;

    /// What every actor of a run shares.
    #[derive(Args, Debug, Clone, PartialEq)]
    pub struct ActorLaunch {
        /// The run's id (scopes every shared-memory service).
        #[arg(long)]
        pub run_id: u64,
        /// The scenario as TOML text.
        #[arg(long)]
        pub config_toml: String,
        /// Environments per actor.
        #[arg(long)]
        pub envs: usize,
        /// Decision steps per chunk.
        #[arg(long)]
        pub steps: usize,
        /// Episode records per chunk.
        #[arg(long)]
        pub max_episodes: usize,
        /// The run's seed; each actor derives its own from it and its id.
        #[arg(long)]
        pub seed: u64,
        /// Threads stepping an actor's environments.
        #[arg(long, default_value_t = 1)]
        pub sim_threads: usize,
        /// Seed of the initial network.
        #[arg(long)]
        pub policy_seed: u64,
        /// Separated per-agent policies instead of one shared.
        #[arg(long)]
        pub per_agent_policies: bool,
        /// Sync mode: chunks per policy version before waiting for the next one.
        #[arg(long)]
        pub chunks_per_version: Option<u64>,
        /// Seconds a blocked send may wait before the actor gives up.
        #[arg(long, default_value_t = 600.0)]
        pub backpressure_timeout_s: f64,
        /// Distillation: every teacher's checkpoint; actor k collects with the team size of
        /// teacher k mod T (`actors::rollout`).
        #[arg(long)]
        pub teacher: Vec<PathBuf>,
        /// Distillation: the student drives instead of the teacher.
        #[arg(long)]
        pub student_drives: bool,
        /// Distillation: teacher temperature τ.
        #[arg(long, default_value_t = 1.0)]
        pub teacher_temperature: f32,
    }

    /// Options of `relform actor`.
    #[derive(Args, Debug, Clone, PartialEq)]
    pub struct ActorArgs {
        #[command(flatten)]
        pub launch: ActorLaunch,
        /// This actor's index.
        #[arg(long)]
        pub actor_id: u32,
    }

    impl ActorLaunch {
        /// The command line (after the program name) that parses back into `self`, without the
        /// actor id the transport appends.
        pub fn to_args(&self) -> Vec<OsString> {
            let mut args: Vec<String> = vec![
                "actor".into(),
                "--run-id".into(),
                self.run_id.to_string(),
                "--config-toml".into(),
                self.config_toml.clone(),
                "--envs".into(),
                self.envs.to_string(),
                "--steps".into(),
                self.steps.to_string(),
                "--max-episodes".into(),
                self.max_episodes.to_string(),
                "--seed".into(),
                self.seed.to_string(),
                "--sim-threads".into(),
                self.sim_threads.to_string(),
                "--policy-seed".into(),
                self.policy_seed.to_string(),
                "--backpressure-timeout-s".into(),
                self.backpressure_timeout_s.to_string(),
            ];
            if self.per_agent_policies {
                args.push("--per-agent-policies".into());
            }
            if let Some(k) = self.chunks_per_version {
                args.extend(["--chunks-per-version".into(), k.to_string()]);
            }
            let mut args: Vec<OsString> = args.into_iter().map(OsString::from).collect();
            for path in &self.teacher {
                args.extend(["--teacher".into(), path.clone().into_os_string()]);
            }
            if !self.teacher.is_empty() {
                if self.student_drives {
                    args.push("--student-drives".into());
                }
                args.extend([
                    "--teacher-temperature".into(),
                    self.teacher_temperature.to_string().into(),
                ]);
            }
            args
        }

        /// The collector of actor `actor_id`.
        pub fn collector(&self, actor_id: u32) -> anyhow::Result<CollectorSettings> {
            let mut config = SimConfig::from_toml_str(&self.config_toml, "--config-toml")?;
            let distill = if self.teacher.is_empty() {
                None
            } else {
                let teachers = self
                    .teacher
                    .iter()
                    .map(|path| crate::distill::teacher_policy(path))
                    .collect::<anyhow::Result<Vec<_>>>()?;
                config.agents = teachers[actor_id as usize % teachers.len()].agents;
                Some(DistillSettings {
                    teachers,
                    behaviour: if self.student_drives {
                        Behaviour::Student
                    } else {
                        Behaviour::Teacher
                    },
                    temperature: self.teacher_temperature,
                })
            };
            Ok(CollectorSettings {
                config,
                envs: self.envs,
                steps: self.steps,
                max_episodes: self.max_episodes,
                seed: actor_seed(self.seed, actor_id),
                sim_threads: self.sim_threads,
                per_agent_policies: self.per_agent_policies,
                distill,
            })
        }
    }

    impl ActorArgs {
        pub fn settings(&self) -> anyhow::Result<ActorSettings> {
            let l = &self.launch;
            Ok(ActorSettings {
                run_id: l.run_id,
                actor_id: self.actor_id,
                collector: l.collector(self.actor_id)?,
                policy_seed: l.policy_seed,
                chunks_per_version: l.chunks_per_version,
                backpressure_timeout: Duration::from_secs_f64(l.backpressure_timeout_s),
            })
        }
    }
}
