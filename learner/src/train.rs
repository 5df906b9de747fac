//! `relform train`: the training loop (DESIGN.md "Data flow").
//!
//! Each iteration: collect every actor's chunks from shared memory → MAPPO update (`mappo`) →
//! publish the new weights → curriculum controller (`curriculum`) → one metrics line
//! (`metrics`) → every `checkpoint_every` iterations a checkpoint (`checkpoint`). In sync mode
//! (the default) the actors wait for each new policy, so every chunk is on-policy and the
//! update has both cores; in async mode they keep collecting with the newest weights they have.
//!
//! Ctrl-C (or SIGTERM) lets the current iteration finish, writes a checkpoint and stops the
//! actors; the actors run in their own process group, so the terminal's signal reaches only
//! the learner. A learner killed outright leaves its last checkpoint intact (written
//! atomically) and its actors exit on their own when they see their parent gone; the next run
//! cleans the shared memory they leave behind. `--resume` continues from the checkpoint with
//! the same configuration, counters, optimizer, normalizer, curriculum and RNG.

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use actors::policy::HIDDEN;
use shm_schema::control::Mode;
use shm_schema::rollout_chunk::{ChunkDims, EpisodeRecord};

use crate::checkpoint::{self, Checkpoint, TrainerState};
use crate::cli::{ActorLaunch, TrainArgs};
use crate::curriculum::{Curriculum, CurriculumPlan, MAX_LEVEL};
use crate::mappo::{Mappo, MappoConfig};
use crate::metrics::{EpisodeMetrics, IterationMetrics, MetricsWriter};
use crate::run_config::{RolloutConfig, RolloutMode, RunConfig, TrainFile, cores};
use crate::simulate::load_config;
use crate::transport::{ActorCommand, Transport, TransportSettings};

/// The default budget of `relform train`.
pub const DEFAULT_TOTAL_ENV_STEPS: u64 = 10_000_000;
/// The default checkpoint cadence, in iterations.
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 10;
/// How long an iteration may wait for chunks without any arriving.
const COLLECT_TIMEOUT: Duration = Duration::from_secs(300);
/// How long stopping actors get before they are killed.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Runs `relform train`.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let (config, resumed, run_dir) = match &args.resume {
        Some(dir) => {
            let ckpt = Checkpoint::load(dir)?;
            let mut config = ckpt.config.clone();
            if let Some(total) = args.total_env_steps {
                config.total_env_steps = total;
            }
            // A run directory, or the checkpoint file inside one.
            let run_dir = if dir.is_file() {
                dir.parent().unwrap_or(Path::new(".")).to_path_buf()
            } else {
                dir.clone()
            };
            (config, Some(ckpt), run_dir)
        }
        None => {
            let run_dir = args.run_dir.clone();
            if checkpoint::resolve(&run_dir).is_file() {
                bail!(
                    "{} already holds a run (its checkpoint exists): continue it with `relform train --resume {}`, or pick another --run-dir",
                    run_dir.display(),
                    run_dir.display()
                );
            }
            (fresh_config(args)?, None, run_dir)
        }
    };
    let init = args
        .init_from
        .as_deref()
        .map(Checkpoint::load)
        .transpose()?;
    set_network_threads(args.threads.unwrap_or(match config.rollout.mode {
        RolloutMode::Sync => cores().min(2),
        RolloutMode::Async => 1,
    }));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    std::fs::write(run_dir.join("config.toml"), config.to_toml()?)?;
    Trainer::new(config, resumed, init, run_dir, !args.no_progress)?.train()
}

/// The learner's threads: rayon's pool, in which the actor's and the critic's halves of each
/// minibatch step run side by side (`mappo`). candle's own pools stay at one thread, so the two
/// halves do not oversubscribe the cores. Both pools read these at first use: set them before.
pub(crate) fn set_network_threads(threads: usize) {
    // SAFETY: called before this process starts any thread (loading configurations and
    // checkpoints starts none).
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", threads.max(1).to_string());
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// The run configuration of a new run: defaults, then the files, then the flags.
fn fresh_config(args: &TrainArgs) -> anyhow::Result<RunConfig> {
    let mut sim = load_config(args.config.as_deref(), args.level)?;
    let file = match &args.train_config {
        Some(p) => TrainFile::from_file(p)?,
        None => TrainFile::default(),
    };
    let mut rollout: RolloutConfig = file.rollout;
    if let Some(a) = args.actors {
        rollout.actors = a;
    }
    if let Some(e) = args.envs_per_actor {
        rollout.envs_per_actor = e;
    }
    if args.r#async {
        rollout.mode = RolloutMode::Async;
    }
    let curriculum = match (&args.curriculum, file.curriculum) {
        (Some(text), _) => CurriculumPlan::parse(text).map_err(anyhow::Error::msg)?,
        (None, Some(plan)) => plan,
        (None, None) => CurriculumPlan::default(),
    };
    if let CurriculumPlan::Fixed(schedule) = &curriculum {
        sim.scenario.level = schedule[0].0;
    }
    let mut mappo: MappoConfig = file.mappo;
    mappo.per_agent_policies |= args.per_agent_policies;
    let config = RunConfig {
        seed: args.seed,
        total_env_steps: args.total_env_steps.unwrap_or(DEFAULT_TOTAL_ENV_STEPS),
        checkpoint_every: args.checkpoint_every,
        rollout,
        curriculum,
        mappo,
        sim,
        init_from: args
            .init_from
            .as_ref()
            .map(|p| checkpoint::resolve(p).display().to_string()),
    };
    config.validate()?;
    Ok(config)
}

/// A training run in progress.
struct Trainer {
    config: RunConfig,
    run_dir: PathBuf,
    mappo: Mappo,
    curriculum: Curriculum,
    rng: Pcg64Mcg,
    iteration: u64,
    env_steps: u64,
    agent_steps: u64,
    version: u64,
    wall_before: f64,
    /// Chunks dropped and refused by the transports of earlier sessions of this run.
    chunks_dropped_before: u64,
    chunks_rejected_before: u64,
    metrics: MetricsWriter,
    progress: ProgressBar,
    interrupted: Arc<AtomicBool>,
}

impl Trainer {
    fn new(
        config: RunConfig,
        resumed: Option<Checkpoint>,
        init: Option<Checkpoint>,
        run_dir: PathBuf,
        show_progress: bool,
    ) -> anyhow::Result<Self> {
        let net =
            checkpoint::network_for(&config.sim, config.mappo.per_agent_policies, config.seed)?;
        if let Some(ckpt) = init {
            ckpt.load_params(&net.params).with_context(|| {
                format!(
                    "--init-from {}: its network ({}) does not fit this run's ({})",
                    ckpt.path.display(),
                    checkpoint::layout_description(&ckpt.config.sim),
                    checkpoint::layout_description(&config.sim)
                )
            })?;
        }
        let mut mappo = Mappo::new(config.mappo.clone(), net)?;
        let mut trainer = Trainer {
            curriculum: Curriculum::new(config.curriculum.clone(), config.sim.scenario.level),
            rng: Pcg64Mcg::seed_from_u64(config.seed ^ 0x1ea7_0e72),
            iteration: 0,
            env_steps: 0,
            agent_steps: 0,
            version: 0,
            wall_before: 0.0,
            chunks_dropped_before: 0,
            chunks_rejected_before: 0,
            metrics: MetricsWriter::open(
                &run_dir.join("metrics.jsonl"),
                resumed.as_ref().map_or(0, |c| c.state.iteration),
            )?,
            progress: progress_bar(config.total_env_steps, show_progress),
            interrupted: Arc::new(AtomicBool::new(false)),
            mappo: {
                if let Some(ckpt) = &resumed {
                    ckpt.restore(&mut mappo)?;
                }
                mappo
            },
            config,
            run_dir,
        };
        if let Some(ckpt) = resumed {
            let s = ckpt.state;
            let levels = trainer.config.sim.curriculum.densities.len();
            if s.curriculum.level >= levels || s.curriculum.steps_per_level.len() != MAX_LEVEL + 1 {
                bail!(
                    "checkpoint {}: its curriculum state (level {}) does not fit the run's {levels} levels",
                    ckpt.path.display(),
                    s.curriculum.level
                );
            }
            trainer.chunks_dropped_before = s.chunks_dropped;
            trainer.chunks_rejected_before = s.chunks_rejected;
            trainer.curriculum = s.curriculum;
            trainer.rng = s.rng;
            trainer.iteration = s.iteration;
            trainer.env_steps = s.env_steps;
            trainer.agent_steps = s.agent_steps;
            trainer.version = s.policy_version;
            trainer.wall_before = s.wall_s;
            tracing::info!(
                iteration = s.iteration,
                env_steps = s.env_steps,
                level = trainer.curriculum.level,
                "resuming from {}",
                ckpt.path.display()
            );
        }
        let flag = trainer.interrupted.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
        Ok(trainer)
    }

    fn dims(&self) -> ChunkDims {
        let shape = self.mappo.net.shape;
        let r = &self.config.rollout;
        let slots = self.config.sim.slots();
        ChunkDims {
            steps: r.chunk_steps as u32,
            envs: r.envs_per_actor as u32,
            slots: slots as u32,
            obs_width: shape.obs_width as u32,
            shared_width: shape.shared_width as u32,
            actions: shape.actions as u32,
            hidden: HIDDEN as u32,
            max_episodes: max_episodes(r) as u32,
            flags: 0,
        }
    }

    fn start_transport(&self) -> anyhow::Result<Transport> {
        let r = &self.config.rollout;
        let launch = ActorLaunch {
            run_id: run_id(),
            config_toml: toml::to_string(&self.config.sim)?,
            envs: r.envs_per_actor,
            steps: r.chunk_steps,
            max_episodes: max_episodes(r),
            // A resumed run must not replay the episodes it already trained on.
            seed: sim::vec_env::episode_seed(self.config.seed, 0, self.iteration),
            sim_threads: r.sim_threads,
            policy_seed: self.config.seed,
            per_agent_policies: self.config.mappo.per_agent_policies,
            chunks_per_version: (r.mode == RolloutMode::Sync).then_some(r.chunks_per_actor as u64),
            backpressure_timeout_s: COLLECT_TIMEOUT.as_secs_f64(),
            teacher: Vec::new(),
            student_drives: false,
            teacher_temperature: 1.0,
        };
        let transport = Transport::start(TransportSettings {
            run_id: launch.run_id,
            actors: r.actors,
            dims: self.dims(),
            params: self.mappo.net.params.len(),
            normalizer: actors::policy::ValueScale::FLOATS,
            buffer_per_actor: r.chunks_per_actor + 1,
            max_policy_lag: match r.mode {
                RolloutMode::Sync => 0,
                RolloutMode::Async => 1,
            },
            actor_command: ActorCommand {
                program: std::env::current_exe()?,
                args: launch.to_args(),
            },
        })?;
        Ok(transport)
    }

    fn publish(&self, transport: &mut Transport) -> anyhow::Result<()> {
        let mut params = vec![0.0; self.mappo.net.params.len()];
        self.mappo.net.params.write_flat(&mut params)?;
        transport.publish_weights(self.version, &params, &self.mappo.normalizer_section())?;
        Ok(())
    }

    fn train(mut self) -> anyhow::Result<()> {
        let mut transport = self.start_transport()?;
        transport.publish_control(self.curriculum.level as u32, Mode::Train, false)?;
        self.publish(&mut transport)?;
        let r = self.config.rollout.clone();
        let chunks = r.actors * r.chunks_per_actor;
        let per_iteration = r.env_steps_per_iteration();
        let agents = self.config.sim.agents as u64;
        let started = Instant::now();
        self.progress.set_position(self.env_steps);
        tracing::info!(
            run_dir = %self.run_dir.display(),
            actors = r.actors,
            env_steps_per_iteration = per_iteration,
            level = self.curriculum.level,
            "training"
        );
        let outcome = (|| -> anyhow::Result<()> {
            while self.env_steps < self.config.total_env_steps
                && !self.interrupted.load(Ordering::SeqCst)
            {
                let t0 = Instant::now();
                let batch = transport.collect(chunks, COLLECT_TIMEOUT)?;
                let collect_s = t0.elapsed().as_secs_f64();
                let views = batch.views()?;
                let records: Vec<EpisodeRecord> = views
                    .iter()
                    .flat_map(|v| v.episodes[..v.header.episodes as usize].iter().copied())
                    .collect();
                let oldest = views
                    .iter()
                    .map(|v| v.header.policy_version)
                    .min()
                    .unwrap_or(0);
                let learning_rate = self.mappo.schedule_learning_rate(
                    self.env_steps as f64 / self.config.total_env_steps as f64,
                );
                let t1 = Instant::now();
                let update = self
                    .mappo
                    .update(&views, &mut self.rng, self.iteration + 1)?;
                let update_s = t1.elapsed().as_secs_f64();
                drop(views);
                drop(batch);
                self.iteration += 1;
                self.version += 1;
                self.env_steps += per_iteration;
                self.agent_steps += per_iteration * agents;
                self.publish(&mut transport)?;

                let level = self.curriculum.level;
                let at_level: Vec<EpisodeRecord> = records
                    .iter()
                    .filter(|e| e.level as usize == level)
                    .copied()
                    .collect();
                let at_level_return = EpisodeMetrics::of(&at_level).episode_return;
                if let Some(t) = self.curriculum.observe(
                    per_iteration,
                    at_level_return,
                    self.env_steps,
                    self.iteration,
                ) {
                    self.progress.suspend(|| {
                        tracing::info!(
                            from = t.from,
                            to = t.to,
                            env_steps = t.env_steps,
                            iteration = t.iteration,
                            "curriculum level raised"
                        )
                    });
                    transport.publish_control(t.to as u32, Mode::Train, false)?;
                }
                let stats = transport.stats();
                let wall_s = self.wall_before + started.elapsed().as_secs_f64();
                let episodes = EpisodeMetrics::of(&records);
                let m = IterationMetrics {
                    iteration: self.iteration,
                    env_steps: self.env_steps,
                    agent_steps: self.agent_steps,
                    wall_s,
                    sps: per_iteration as f64 / t0.elapsed().as_secs_f64(),
                    level,
                    policy_version: self.version,
                    episodes,
                    policy_loss: update.policy_loss,
                    value_loss: update.value_loss,
                    entropy: update.entropy,
                    approx_kl: update.approx_kl,
                    clip_fraction: update.clip_fraction,
                    explained_variance: update.explained_variance,
                    learning_rate,
                    grad_norm_actor: update.grad_norm_actor,
                    grad_norm_critic: update.grad_norm_critic,
                    popart_mean: update.popart_mean,
                    popart_std: update.popart_std,
                    policy_lag: (self.version - 1).saturating_sub(oldest),
                    chunks_dropped: self.chunks_dropped_before + stats.dropped_stale,
                    chunks_rejected: self.chunks_rejected_before + stats.rejected,
                    collect_s,
                    update_s,
                    learner_samples_per_s: (update.samples * self.mappo.config.epochs) as f64
                        / update.timing.passes_s,
                    timing: update.timing,
                };
                self.metrics.write(&m)?;
                self.report(&m);
                if self.iteration.is_multiple_of(self.config.checkpoint_every) {
                    self.checkpoint(wall_s, &transport)?;
                }
            }
            Ok(())
        })();
        let wall_s = self.wall_before + started.elapsed().as_secs_f64();
        self.progress.finish_and_clear();
        match outcome {
            Ok(()) => {
                self.checkpoint(wall_s, &transport)?;
                transport.shutdown(SHUTDOWN_GRACE)?;
                let why = if self.interrupted.load(Ordering::SeqCst) {
                    "interrupted"
                } else {
                    "done"
                };
                tracing::info!(
                    iteration = self.iteration,
                    env_steps = self.env_steps,
                    level = self.curriculum.level,
                    wall_s = format!("{wall_s:.0}"),
                    "{why}: checkpoint in {}; `relform train --resume {}` continues, `relform eval --checkpoint {}` evaluates",
                    self.run_dir.display(),
                    self.run_dir.display(),
                    self.run_dir.display(),
                );
                Ok(())
            }
            // The last good checkpoint stays as it is; the actors are stopped by the drop.
            Err(e) => Err(e.context(format!(
                "training stopped at iteration {}; the last checkpoint in {} is intact",
                self.iteration + 1,
                self.run_dir.display()
            ))),
        }
    }

    fn report(&self, m: &IterationMetrics) {
        self.progress.set_position(m.env_steps);
        let eg = m
            .episodes
            .formation_error_mean
            .map_or("–".to_string(), |x| format!("{x:.3}"));
        self.progress.set_message(format!(
            "{:.0} SPS · E/G {eg} · level {} · it {}",
            m.sps, m.level, m.iteration
        ));
        tracing::debug!(
            iteration = m.iteration,
            env_steps = m.env_steps,
            sps = format!("{:.0}", m.sps),
            formation_error = ?m.episodes.formation_error_mean,
            episode_return = ?m.episodes.episode_return,
            level = m.level,
            "iteration"
        );
    }

    fn checkpoint(&self, wall_s: f64, transport: &Transport) -> anyhow::Result<()> {
        let stats = transport.stats();
        let state = TrainerState {
            format: checkpoint::FORMAT,
            iteration: self.iteration,
            env_steps: self.env_steps,
            agent_steps: self.agent_steps,
            policy_version: self.version,
            adam_steps_actor: self.mappo.actor_adam.steps(),
            adam_steps_critic: self.mappo.critic_adam.steps(),
            normalizer_kind: self.mappo.normalizer.kind(),
            normalizer: self.mappo.normalizer.state(),
            curriculum: self.curriculum.clone(),
            rng: self.rng.clone(),
            wall_s,
            chunks_dropped: self.chunks_dropped_before + stats.dropped_stale,
            chunks_rejected: self.chunks_rejected_before + stats.rejected,
            config_toml: self.config.to_toml()?,
        };
        checkpoint::save(
            &self.run_dir.join(checkpoint::FILE_NAME),
            &self.mappo.net,
            Some((&self.mappo.actor_adam, &self.mappo.critic_adam)),
            &state,
        )
    }
}

/// Episode records a chunk can carry: two per environment (an episode lasts at least a step,
/// and records beyond this wait for the next chunk, so none is lost).
fn max_episodes(r: &RolloutConfig) -> usize {
    2 * r.envs_per_actor
}

/// A run id no other run on this machine is using (the transport refuses one in use).
pub(crate) fn run_id() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    sim::vec_env::episode_seed(nanos, std::process::id() as usize, 0)
}

fn progress_bar(total: u64, show: bool) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(
        Some(total),
        if show {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        },
    );
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} env steps · {msg} · ETA {eta}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar
}
