//! The training loop of `relform train` (docs/ARCHITECTURE.md, "One rollout chunk").
//!
//! Each iteration: collect every actor's chunks from shared memory → MAPPO update (`mappo`) →
//! curriculum controller (`curriculum`) → publish the new weights with their level → one
//! metrics line (`metrics`) → every `checkpoint_every` iterations a checkpoint (`checkpoint`).
//! In sync mode (the default) the actors wait for each new policy, so every chunk is on-policy
//! and the update has both cores; in async mode they keep collecting with the newest weights
//! they have.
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
use std::time::Instant;

use shm_schema::control::Mode;
use shm_schema::rollout_chunk::EpisodeRecord;

use crate::algo::curriculum::{Curriculum, LevelFigures, MAX_LEVEL};
use crate::algo::mappo::Mappo;
use crate::run::checkpoint::{self, Checkpoint, TrainerState};
use crate::run::config::{RolloutMode, RunConfig, cores};
use crate::run::launch::{
    ActorLaunch, COLLECT_TIMEOUT, Listen, SHUTDOWN_GRACE, publish_network, run_id,
    set_network_threads, start_actors,
};
use crate::run::lock::RunDirLock;
use crate::run::metrics::{EpisodeMetrics, IterationMetrics, MetricsWriter};
use crate::run::transport::{ActorCounts, Transport, TransportError, TransportStats};

/// The default budget of `relform train`: what the default recipe needs to go through the
/// curriculum and learn its last level, where its learning rate falls to 0 (with 4 M env steps
/// level 4 stayed under the floor's 95 % collision-free on 100-episode sets;
/// docs/experiments/main-job.md).
pub const DEFAULT_TOTAL_ENV_STEPS: u64 = 5_000_000;
/// The default checkpoint cadence, in iterations.
pub const DEFAULT_CHECKPOINT_EVERY: u64 = 10;

/// Where a training session starts.
#[derive(Debug, Clone)]
pub enum TrainStart {
    /// A new run of `config` in `run_dir`, which must not hold a run yet.
    Fresh {
        config: Box<RunConfig>,
        run_dir: PathBuf,
    },
    /// The run in `from` (a run directory or its checkpoint file), with a new budget if given.
    Resume {
        from: PathBuf,
        total_env_steps: Option<u64>,
    },
}

/// A training session: where it starts and how it runs on this machine.
#[derive(Debug, Clone)]
pub struct TrainSession {
    pub start: TrainStart,
    /// Learner threads (default: 2 in sync mode, where the actors are idle during the update,
    /// 1 on a one-core machine; 1 in async mode, where they are not).
    pub threads: Option<usize>,
    pub show_progress: bool,
    /// Where remote actor hosts connect (runs with `rollout.remote_actors`).
    pub listen: Option<Listen>,
}

/// Trains until the budget is spent or Ctrl-C; the checkpoint, `config.toml` and
/// `metrics.jsonl` are in the run directory.
pub fn train(session: TrainSession) -> anyhow::Result<()> {
    let (config, resumed, init, run_dir) = match session.start {
        TrainStart::Resume {
            from,
            total_env_steps,
        } => {
            let ckpt = Checkpoint::load(&from)?;
            ckpt.ensure_resumable()?;
            let mut config = ckpt.config.clone();
            if let Some(total) = total_env_steps {
                config.total_env_steps = total;
                config.validate()?;
            }
            // A run directory, or the checkpoint file inside one.
            let run_dir = if from.is_file() {
                from.parent().unwrap_or(Path::new(".")).to_path_buf()
            } else {
                from
            };
            (config, Some(ckpt), None, run_dir)
        }
        TrainStart::Fresh { config, run_dir } => {
            let config = *config;
            config.validate()?;
            let init = config
                .init_from
                .as_deref()
                .map(|p| Checkpoint::load(Path::new(p)))
                .transpose()?;
            (config, None, init, run_dir)
        }
    };
    set_network_threads(session.threads.unwrap_or(match config.rollout.mode {
        RolloutMode::Sync => cores().min(2),
        RolloutMode::Async => 1,
    }));
    // Every check passes before anything is written, and under the directory's lock.
    let lock = RunDirLock::acquire(&run_dir)?;
    if resumed.is_none() && checkpoint::resolve(&run_dir).is_file() {
        bail!(
            "{} already holds a run (its checkpoint exists): continue it with `relform train --resume {}`, or pick another --run-dir",
            run_dir.display(),
            run_dir.display()
        );
    }
    let trainer = Trainer::new(
        config,
        resumed,
        init,
        run_dir,
        session.show_progress,
        session.listen,
    )?;
    checkpoint::write_atomically(
        &trainer.run_dir.join("config.toml"),
        trainer.config.to_toml()?.as_bytes(),
    )?;
    trainer.train(lock)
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
    /// What each actor slot delivered in earlier sessions of this run.
    actors_before: Vec<ActorCounts>,
    metrics: MetricsWriter,
    progress: ProgressBar,
    interrupted: Arc<AtomicBool>,
    listen: Option<Listen>,
}

impl Trainer {
    fn new(
        config: RunConfig,
        resumed: Option<Checkpoint>,
        init: Option<Checkpoint>,
        run_dir: PathBuf,
        show_progress: bool,
        listen: Option<Listen>,
    ) -> anyhow::Result<Self> {
        let net =
            checkpoint::network_for(&config.sim, config.mappo.per_agent_policies, config.seed)?;
        let mut mappo = Mappo::new(config.mappo.clone(), net)?;
        if let Some(ckpt) = init {
            ckpt.initialize(&mut mappo).with_context(|| {
                format!(
                    "--init-from {}: its network ({}) does not fit this run's ({})",
                    ckpt.path.display(),
                    checkpoint::layout_description(&ckpt.config.sim),
                    checkpoint::layout_description(&config.sim)
                )
            })?;
        }
        if let Some(ckpt) = &resumed {
            ckpt.restore(&mut mappo)?;
            let s = &ckpt.state;
            let levels = config.sim.curriculum.densities.len();
            if s.curriculum.level >= levels || s.curriculum.steps_per_level.len() != MAX_LEVEL + 1 {
                bail!(
                    "checkpoint {}: its curriculum state (level {}) does not fit the run's {levels} levels",
                    ckpt.path.display(),
                    s.curriculum.level
                );
            }
        }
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
            actors_before: Vec::new(),
            metrics: MetricsWriter::open(
                &run_dir.join("metrics.jsonl"),
                resumed.as_ref().map_or(0, |c| c.state.iteration),
            )?,
            progress: progress_bar(config.total_env_steps, show_progress),
            interrupted: Arc::new(AtomicBool::new(false)),
            listen,
            mappo,
            config,
            run_dir,
        };
        if let Some(ckpt) = resumed {
            let s = ckpt.state;
            trainer.chunks_dropped_before = s.chunks_dropped;
            trainer.chunks_rejected_before = s.chunks_rejected;
            trainer.actors_before = s.actors;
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

    fn start_transport(&self) -> anyhow::Result<Transport> {
        let r = &self.config.rollout;
        let dims = self.config.chunk_dims(0);
        let launch = ActorLaunch {
            run_id: run_id(),
            config_toml: toml::to_string(&self.config.sim)?,
            envs: r.envs_per_actor(),
            steps: r.chunk_steps,
            max_episodes: dims.max_episodes as usize,
            // A resumed run must not replay the episodes it already trained on.
            seed: sim::vec_env::episode_seed(self.config.seed, 0, self.iteration),
            sim_threads: r.sim_threads,
            rehearsal: r.rehearsal,
            policy_seed: self.config.seed,
            per_agent_policies: self.config.mappo.per_agent_policies,
            chunks_per_version: (r.mode == RolloutMode::Sync).then_some(r.chunks_per_actor as u64),
            backpressure_timeout_s: COLLECT_TIMEOUT.as_secs_f64(),
            teacher: Vec::new(),
            student_drives: false,
            teacher_temperature: 1.0,
        };
        let max_policy_lag = match r.mode {
            RolloutMode::Sync => 0,
            RolloutMode::Async => 1,
        };
        start_actors(
            &launch,
            r,
            dims,
            &self.mappo.net,
            max_policy_lag,
            self.listen.as_ref(),
        )
    }

    /// Sends the current weights, with the curriculum's level for the episodes they start.
    fn publish(&self, transport: &mut Transport) -> anyhow::Result<()> {
        publish_network(
            transport,
            self.version,
            self.curriculum.level,
            &self.mappo.net,
            &self.mappo.normalizer_section(),
        )
    }

    /// Runs the loop; `_lock` holds the run directory until it returns.
    fn train(mut self, _lock: RunDirLock) -> anyhow::Result<()> {
        let mut transport = self.start_transport()?;
        transport.set_interrupt(Arc::clone(&self.interrupted));
        transport.publish_control(Mode::Train, false)?;
        self.publish(&mut transport)?;
        let r = self.config.rollout.clone();
        let chunks = r.actors * r.chunks_per_actor;
        let per_iteration = r.env_steps_per_iteration();
        match transport.wait_for_remote_hosts() {
            Ok(()) | Err(TransportError::Interrupted) => {}
            Err(e) => return Err(e.into()),
        }
        let agents = self.config.sim.agents as u64;
        let started = Instant::now();
        // Logged before the bar first draws, so the line does not land on it; the bar starts
        // at a resumed run's steps with its rate estimate reset, so its ETA counts only the
        // steps this session trains.
        tracing::info!(
            run_dir = %self.run_dir.display(),
            actors = r.actors,
            env_steps_per_iteration = per_iteration,
            level = self.curriculum.level,
            "training"
        );
        self.progress.set_position(self.env_steps);
        self.progress.reset_eta();
        let outcome = (|| -> anyhow::Result<()> {
            while self.env_steps < self.config.total_env_steps
                && !self.interrupted.load(Ordering::SeqCst)
            {
                let t0 = Instant::now();
                let batch = match transport.collect(chunks, COLLECT_TIMEOUT) {
                    Ok(batch) => batch,
                    // Ctrl-C while waiting: the last whole iteration is checkpointed below.
                    Err(TransportError::Interrupted) => break,
                    Err(e) => return Err(e.into()),
                };
                let collect_s = t0.elapsed().as_secs_f64();
                // Every slot's chunks, unless a remote host was away.
                let env_steps = batch.len() as u64 * r.env_steps_per_chunk();
                let remote_chunks = batch.remote_chunks() as u64;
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
                self.env_steps += env_steps;
                self.agent_steps += env_steps * agents;

                // The curriculum decides before the new weights go out: they carry the level
                // the episodes started under them start at.
                let level = self.curriculum.level;
                let at_level: Vec<EpisodeRecord> = records
                    .iter()
                    .filter(|e| e.level as usize == level)
                    .copied()
                    .collect();
                let at_level = EpisodeMetrics::of(&at_level);
                let figures = at_level.episode_return.map(|episode_return| LevelFigures {
                    episode_return,
                    clearance_kept_rate: at_level.clearance_kept_rate.unwrap_or(0.0),
                    formation_error: at_level
                        .formation_error_second_half
                        .unwrap_or(f64::INFINITY),
                    progress_share: at_level.progress_mps.unwrap_or(0.0)
                        / self.config.sim.vehicle.v_max as f64,
                });
                if let Some(t) =
                    self.curriculum
                        .observe(env_steps, figures, self.env_steps, self.iteration)
                {
                    self.progress.suspend(|| {
                        tracing::info!(
                            from = t.from,
                            to = t.to,
                            env_steps = t.env_steps,
                            iteration = t.iteration,
                            "curriculum level raised"
                        )
                    });
                }
                self.publish(&mut transport)?;
                let stats = transport.stats();
                let wall_s = self.wall_before + started.elapsed().as_secs_f64();
                let episodes = EpisodeMetrics::of(&records);
                let m = IterationMetrics {
                    iteration: self.iteration,
                    env_steps: self.env_steps,
                    agent_steps: self.agent_steps,
                    wall_s,
                    sps: env_steps as f64 / t0.elapsed().as_secs_f64(),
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
                    actors: self.actor_counts(stats),
                    remote_chunks: (r.remote_actors > 0).then_some(remote_chunks),
                    remote_hosts: transport.remote_hosts().into_iter().collect(),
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
                "training stopped at iteration {}; {}",
                self.iteration + 1,
                checkpoint::what_is_left(&self.run_dir)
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

    /// Each actor slot's counts over the run: earlier sessions' and this one's.
    fn actor_counts(&self, stats: &TransportStats) -> Vec<ActorCounts> {
        let slots = stats.actors.len().max(self.actors_before.len());
        (0..slots)
            .map(|k| {
                let before = self.actors_before.get(k).copied().unwrap_or_default();
                let now = stats.actors.get(k).map(|a| a.counts).unwrap_or_default();
                before.plus(now)
            })
            .collect()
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
            actors: self.actor_counts(stats),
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
