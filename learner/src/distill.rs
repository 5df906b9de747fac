//! `relform distill`: one student policy for every team size, distilled from teachers trained
//! for n = 3, 4, 5 agents (paper §III-B), so that a team that loses agents reorganizes into the
//! formation of the survivors.
//!
//! Actor processes collect as in training (the same iceoryx2 transport), each running teacher
//! k mod T's team size and writing, beside the observations and masks, the teacher's action
//! probabilities into the chunk's `teacher_probs` section (`actors::rollout`). By default the
//! teacher drives (the paper); with `--student-sampled` the student drives, agents disconnect
//! at random inside episodes, and the teacher of the team size present labels every step.
//!
//! The learner keeps one memory buffer per teacher — the chunks its actors sent this iteration
//! — and trains on one buffer after the other, switching every pass (the paper switches every
//! episode), in minibatches of `--batch` agent samples:
//!
//!   L = Σ_active KL(p_teacher ‖ p_student) / #active,  KL(p ‖ q) = Σ_a p(a) (ln p(a) − ln q(a)),
//!
//! p = softmax(logits_teacher / τ). The student's scenario is the largest teacher's with
//! packed neighbour slots (`sim::config::NeighbourOrder`), unless `--config` gives one: teachers
//! trained for n agents saw the n − 1 neighbours in the first slots, and packed, a team that lost
//! any agents looks the same to the student (by index, agent 1's departure would leave a gap no
//! teacher saw). The student is the teachers' network shape; its GRU runs
//! over sequences of `data_chunk_length` steps from the state it had when collecting (the
//! actors run the student in both modes, in sync with each version), masks resetting it at
//! episode starts, exactly as MAPPO's update (`sequences`). Adam and the gradient clip are
//! MAPPO's (the paper's). Only the actor is trained: the checkpoint's critic stays as
//! initialized, and `relform eval` and `relform render` use the student like any policy.
//!
//! Distillation stops after `--episodes` finished episodes (the paper: 5000) or when the KL has
//! converged: its mean over the last [`CONVERGENCE_WINDOW`] iterations fell by less than
//! `--convergence-tolerance` (relative) from the mean over the window before.

use anyhow::{Context, bail};
use candle_core::{D, Tensor, Var};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use actors::policy::{ActorCritic, HIDDEN, ValueScale, log_softmax};
use actors::rollout::TeacherPolicy;
use shm_schema::control::Mode;
use shm_schema::rollout_chunk::{ChunkDims, ChunkView, EpisodeRecord, flags};
use sim::config::NeighbourOrder;
use sim::{ObsLayout, SimConfig};

use crate::checkpoint::{self, Checkpoint, TrainerState};
use crate::cli::{ActorLaunch, DistillArgs};
use crate::curriculum::{Curriculum, CurriculumPlan};
use crate::mappo::{MappoConfig, finite};
use crate::metrics::EpisodeMetrics;
use crate::optim::{Adam, clip_factor, gradient_norm};
use crate::popart::ValueNormalizer;
use crate::run_config::{RolloutConfig, RolloutMode, RunConfig};
use crate::sequences::{Network, SequenceLayout, episode_masks, start_states};
use crate::simulate::load_config;
use crate::transport::{ActorCommand, Transport, TransportSettings};

/// Iterations over which the KL's mean is compared with the window before (convergence).
pub const CONVERGENCE_WINDOW: usize = 20;
/// The metrics file of a distillation run.
pub const METRICS_FILE: &str = "distill.jsonl";
/// How long an iteration may wait for chunks.
const COLLECT_TIMEOUT: Duration = Duration::from_secs(300);
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// One teacher: its checkpoint and what the actors need of it.
struct Teacher {
    path: PathBuf,
    agents: usize,
}

/// The teachers' checkpoints, checked against the student's scenario (from `origin`): one
/// observation layout (slots, width, actions) for all, each team size at most N_max, none
/// twice. The error names the runs and their widths.
fn check_teachers(
    checkpoints: &[Checkpoint],
    student: &SimConfig,
    origin: &str,
) -> anyhow::Result<()> {
    let layout = |c: &SimConfig| {
        (
            c.slots(),
            ObsLayout::new(c.slots()).width(),
            c.vehicle.actions.len(),
        )
    };
    let mut seen = BTreeMap::new();
    for ckpt in checkpoints {
        let teacher = &ckpt.config.sim;
        let name = ckpt.path.display();
        if teacher.agents > student.slots() {
            bail!(
                "teacher {name} is for {} agents, more than the student's N_max = {} observation slots",
                teacher.agents,
                student.slots()
            );
        }
        if layout(teacher) != layout(student) {
            bail!(
                "teachers' observation layouts differ: {name} has {}; the student's scenario ({origin}) {}",
                checkpoint::layout_description(teacher),
                checkpoint::layout_description(student)
            );
        }
        if ckpt.config.sim.scenario.task != student.scenario.task {
            bail!(
                "teacher {name} was trained for scenario.task = `{}`, the student is for `{}`",
                teacher.scenario.task.name(),
                student.scenario.task.name()
            );
        }
        if let Some(other) = seen.insert(teacher.agents, name.to_string()) {
            bail!(
                "teachers {other} and {name} are both for {} agents: give one teacher per team size",
                teacher.agents
            );
        }
    }
    Ok(())
}

/// The actors' copy of a teacher checkpoint.
pub fn teacher_policy(path: &Path) -> anyhow::Result<TeacherPolicy> {
    let ckpt = Checkpoint::load(path)?;
    let net = ckpt.network()?;
    let mut params = vec![0.0; net.params.len()];
    net.params.write_flat(&mut params)?;
    Ok(TeacherPolicy {
        agents: ckpt.config.sim.agents,
        config: ckpt.config.sim.clone(),
        per_agent_policies: ckpt.config.mappo.per_agent_policies,
        params,
    })
}

/// One iteration's figures, a line of `RUN_DIR/distill.jsonl` (docs/METRICS.md).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct DistillMetrics {
    pub iteration: u64,
    pub env_steps: u64,
    /// Episodes finished so far, over all teachers' actors.
    pub episodes_total: u64,
    pub wall_s: f64,
    pub sps: f64,
    /// Mean KL(p_teacher ‖ p_student) over the iteration's minibatches, every teacher's.
    pub kl: f64,
    /// The same per teacher, keyed by its team size.
    pub kl_by_agents: BTreeMap<usize, f64>,
    pub grad_norm: f64,
    /// Agent samples trained on this iteration.
    pub samples: usize,
    /// The episodes that finished this iteration, under the behaviour policy (the teachers',
    /// or with `--student-sampled` the student's).
    #[serde(flatten)]
    pub episodes: EpisodeMetrics,
}

/// Runs `relform distill`.
pub fn run(args: &DistillArgs) -> anyhow::Result<()> {
    if checkpoint::resolve(&args.run_dir).is_file() {
        bail!(
            "{} already holds a distillation run (its checkpoint exists): pick another --run-dir",
            args.run_dir.display()
        );
    }
    let checkpoints: Vec<Checkpoint> = args
        .teacher
        .iter()
        .map(|p| Checkpoint::load(p))
        .collect::<anyhow::Result<_>>()?;
    let largest = checkpoints
        .iter()
        .max_by_key(|c| c.config.sim.agents)
        .context("no --teacher given")?;
    let (mut student, origin) = match &args.config {
        Some(path) => (load_config(Some(path), None)?, path.display().to_string()),
        None => {
            let mut sim = largest.config.sim.clone();
            sim.observation.neighbour_order = NeighbourOrder::Packed;
            (
                sim,
                format!("the largest teacher's, {}", largest.path.display()),
            )
        }
    };
    check_teachers(&checkpoints, &student, &origin)?;
    student.agents = largest.config.sim.agents;
    student.validate()?;
    let teachers: Vec<Teacher> = checkpoints
        .iter()
        .map(|c| Teacher {
            path: c.path.clone(),
            agents: c.config.sim.agents,
        })
        .collect();
    if args.student_sampled {
        // Agents leave one at a time, down to the smallest team: every size between needs its
        // teacher to label the steps.
        let sizes: Vec<usize> = teachers.iter().map(|t| t.agents).collect();
        let (low, high) = (sizes.iter().min(), sizes.iter().max());
        if let Some(gap) = low
            .zip(high)
            .and_then(|(&low, &high)| (low..=high).find(|n| !sizes.contains(n)))
        {
            bail!(
                "--student-sampled: teams shrink one agent at a time through {gap} agents, and no teacher is for {gap} agents (teachers for {sizes:?})"
            );
        }
    }
    for (field, value) in [
        ("--batch", args.batch),
        ("--epochs", args.epochs),
        ("--actors-per-teacher", args.actors_per_teacher),
    ] {
        if value == 0 {
            bail!("{field} = 0: must be ≥ 1");
        }
    }
    if !(args.temperature.is_finite() && args.temperature > 0.0) {
        bail!(
            "--temperature = {}: must be a positive number",
            args.temperature
        );
    }
    if !(0.0..1.0).contains(&args.disconnect_rate) {
        bail!(
            "--disconnect-rate = {}: must be in [0, 1)",
            args.disconnect_rate
        );
    }

    // What the actors collect in: the student's scenario, each with its teacher's team size
    // (set by the actor); agents leave at random when the student drives.
    let mut collect = student.clone();
    collect.disconnection.schedule.clear();
    collect.disconnection.random_rate = if args.student_sampled {
        args.disconnect_rate
    } else {
        0.0
    };
    collect.disconnection.min_agents = teachers.iter().map(|t| t.agents).min().unwrap_or(1);
    collect.validate()?;

    let mut rollout = RolloutConfig {
        actors: teachers.len() * args.actors_per_teacher,
        mode: RolloutMode::Sync,
        ..RolloutConfig::default()
    };
    if let Some(e) = args.envs_per_actor {
        rollout.envs_per_actor = e;
    }
    rollout.validate().map_err(anyhow::Error::msg)?;
    let config = RunConfig {
        seed: args.seed,
        total_env_steps: u64::MAX,
        checkpoint_every: args.checkpoint_every,
        rollout,
        curriculum: CurriculumPlan::Fixed(vec![(student.scenario.level, u64::MAX)]),
        mappo: MappoConfig::default(),
        sim: student,
        init_from: None,
    };
    config.validate()?;
    crate::train::set_network_threads(args.threads.unwrap_or(2));
    std::fs::create_dir_all(&args.run_dir)
        .with_context(|| format!("creating {}", args.run_dir.display()))?;
    std::fs::write(args.run_dir.join("config.toml"), config.to_toml()?)?;
    Distillation::new(config, collect, teachers, args)?.run()
}

/// A distillation run in progress.
struct Distillation<'a> {
    args: &'a DistillArgs,
    config: RunConfig,
    /// The actors' scenario.
    collect: SimConfig,
    teachers: Vec<Teacher>,
    net: ActorCritic,
    adam: Adam,
    actor_vars: Vec<Var>,
    rng: Pcg64Mcg,
    interrupted: Arc<AtomicBool>,
}

/// A teacher's memory buffer, time-major as MAPPO's batch (`sequences`).
struct Memory {
    /// N_max: the sequences of one environment's slots are consecutive.
    slots: usize,
    steps: usize,
    sequences: usize,
    obs: Tensor,
    teacher_probs: Tensor,
    masks: Tensor,
    active: Tensor,
    h0: Tensor,
}

/// One pass's figures.
struct Pass {
    kl: f64,
    grad_norm: f64,
    samples: usize,
}

impl<'a> Distillation<'a> {
    fn new(
        config: RunConfig,
        collect: SimConfig,
        teachers: Vec<Teacher>,
        args: &'a DistillArgs,
    ) -> anyhow::Result<Self> {
        let net = checkpoint::network_for(&config.sim, false, config.seed)?;
        let actor_vars: Vec<Var> = net
            .params
            .names()
            .iter()
            .zip(net.params.vars())
            .filter(|(n, _)| n.starts_with("actor."))
            .map(|(_, v)| v.clone())
            .collect();
        let interrupted = Arc::new(AtomicBool::new(false));
        let flag = interrupted.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
        Ok(Distillation {
            adam: Adam::new(actor_vars.clone(), config.mappo.adam)?,
            actor_vars,
            rng: Pcg64Mcg::seed_from_u64(config.seed ^ 0xd157_111e),
            args,
            config,
            collect,
            teachers,
            net,
            interrupted,
        })
    }

    fn dims(&self) -> ChunkDims {
        let shape = self.net.shape;
        let r = &self.config.rollout;
        ChunkDims {
            steps: r.chunk_steps as u32,
            envs: r.envs_per_actor as u32,
            slots: self.config.sim.slots() as u32,
            obs_width: shape.obs_width as u32,
            shared_width: shape.shared_width as u32,
            actions: shape.actions as u32,
            hidden: HIDDEN as u32,
            max_episodes: (2 * r.envs_per_actor) as u32,
            flags: flags::TEACHER_PROBS,
        }
    }

    fn start_transport(&self) -> anyhow::Result<Transport> {
        let r = &self.config.rollout;
        let launch = ActorLaunch {
            run_id: crate::train::run_id(),
            config_toml: toml::to_string(&self.collect)?,
            envs: r.envs_per_actor,
            steps: r.chunk_steps,
            max_episodes: self.dims().max_episodes as usize,
            seed: self.config.seed,
            sim_threads: r.sim_threads,
            policy_seed: self.config.seed,
            per_agent_policies: false,
            chunks_per_version: Some(r.chunks_per_actor as u64),
            backpressure_timeout_s: COLLECT_TIMEOUT.as_secs_f64(),
            teacher: self.teachers.iter().map(|t| t.path.clone()).collect(),
            student_drives: self.args.student_sampled,
            teacher_temperature: self.args.temperature,
        };
        Ok(Transport::start(TransportSettings {
            run_id: launch.run_id,
            actors: r.actors,
            dims: self.dims(),
            params: self.net.params.len(),
            normalizer: ValueScale::FLOATS,
            buffer_per_actor: r.chunks_per_actor + 1,
            max_policy_lag: 0,
            actor_command: ActorCommand {
                program: std::env::current_exe()?,
                args: launch.to_args(),
            },
        })?)
    }

    fn publish(&self, transport: &mut Transport, version: u64) -> anyhow::Result<()> {
        let mut params = vec![0.0; self.net.params.len()];
        self.net.params.write_flat(&mut params)?;
        transport.publish_weights(version, &params, &ValueScale::default().to_normalizer())?;
        Ok(())
    }

    fn run(mut self) -> anyhow::Result<()> {
        let mut transport = self.start_transport()?;
        transport.publish_control(self.config.sim.scenario.level as u32, Mode::Train, false)?;
        self.publish(&mut transport, 0)?;
        let metrics_path = self.args.run_dir.join(METRICS_FILE);
        let mut metrics = std::io::BufWriter::new(
            std::fs::File::create(&metrics_path)
                .with_context(|| format!("creating {}", metrics_path.display()))?,
        );
        let r = self.config.rollout.clone();
        let per_iteration = r.env_steps_per_iteration();
        let started = Instant::now();
        let (mut iteration, mut env_steps, mut episodes_total) = (0u64, 0u64, 0u64);
        let mut kl_history: Vec<f64> = Vec::new();
        tracing::info!(
            run_dir = %self.args.run_dir.display(),
            teachers = ?self.teachers.iter().map(|t| t.agents).collect::<Vec<_>>(),
            student_sampled = self.args.student_sampled,
            "distilling"
        );
        let outcome = (|| -> anyhow::Result<&'static str> {
            loop {
                if self.interrupted.load(Ordering::SeqCst) {
                    return Ok("interrupted");
                }
                if episodes_total >= self.args.episodes {
                    return Ok("episode budget reached");
                }
                if converged(&kl_history, self.args.convergence_tolerance) {
                    return Ok("KL converged");
                }
                let t0 = Instant::now();
                let batch = transport.collect(r.actors * r.chunks_per_actor, COLLECT_TIMEOUT)?;
                let views = batch.views()?;
                let records: Vec<EpisodeRecord> = views
                    .iter()
                    .flat_map(|v| v.episodes[..v.header.episodes as usize].iter().copied())
                    .collect();
                iteration += 1;
                let m = self.update(&views, iteration)?;
                drop(views);
                drop(batch);
                env_steps += per_iteration;
                episodes_total += records.len() as u64;
                self.publish(&mut transport, iteration)?;
                kl_history.push(m.kl);
                let line = DistillMetrics {
                    iteration,
                    env_steps,
                    episodes_total,
                    wall_s: started.elapsed().as_secs_f64(),
                    sps: per_iteration as f64 / t0.elapsed().as_secs_f64(),
                    episodes: EpisodeMetrics::of(&records),
                    ..m
                };
                serde_json::to_writer(&mut metrics, &line)?;
                metrics.write_all(b"\n")?;
                metrics.flush()?;
                if !self.args.no_progress {
                    eprintln!(
                        "iteration {iteration}: {episodes_total} episodes, KL {:.4} {:?}, E/G {}",
                        line.kl,
                        line.kl_by_agents,
                        line.episodes
                            .formation_error_second_half
                            .map_or("–".into(), |x| format!("{x:.3}"))
                    );
                }
                if iteration.is_multiple_of(self.config.checkpoint_every) {
                    self.checkpoint(iteration, env_steps, started.elapsed().as_secs_f64())?;
                }
            }
        })();
        let wall_s = started.elapsed().as_secs_f64();
        let why = outcome.with_context(|| {
            format!(
                "distillation stopped at iteration {}; the last checkpoint in {} is intact",
                iteration + 1,
                self.args.run_dir.display()
            )
        })?;
        self.checkpoint(iteration, env_steps, wall_s)?;
        transport.shutdown(SHUTDOWN_GRACE)?;
        tracing::info!(
            iteration,
            episodes = episodes_total,
            wall_s = format!("{wall_s:.0}"),
            "{why}: the student is in {}; `relform eval --checkpoint {} --scenario adaptation` evaluates it",
            self.args.run_dir.display(),
            self.args.run_dir.display()
        );
        Ok(())
    }

    /// One iteration's training: every teacher's buffer in turn, `epochs` passes each.
    fn update(
        &mut self,
        views: &[ChunkView<'_>],
        iteration: u64,
    ) -> anyhow::Result<DistillMetrics> {
        let count = self.teachers.len();
        let mut figures = DistillMetrics::default();
        let (mut kl_sum, mut norm_sum, mut passes) = (0.0, 0.0, 0usize);
        // Rotate which teacher goes first, so no buffer is always the last word.
        for k in (0..count).map(|k| (k + iteration as usize) % count) {
            let own: Vec<&ChunkView<'_>> = views
                .iter()
                .filter(|v| v.header.actor_id as usize % count == k)
                .collect();
            if own.is_empty() {
                continue;
            }
            let memory = self.memory(&own, iteration)?;
            let (mut teacher_kl, mut teacher_passes) = (0.0, 0usize);
            for _ in 0..self.args.epochs {
                for pass in self.epoch(&memory, iteration)? {
                    teacher_kl += pass.kl;
                    norm_sum += pass.grad_norm;
                    figures.samples += pass.samples;
                    teacher_passes += 1;
                }
            }
            kl_sum += teacher_kl;
            passes += teacher_passes;
            figures.kl_by_agents.insert(
                self.teachers[k].agents,
                teacher_kl / teacher_passes.max(1) as f64,
            );
        }
        figures.kl = kl_sum / passes.max(1) as f64;
        figures.grad_norm = norm_sum / passes.max(1) as f64;
        Ok(figures)
    }

    /// A teacher's chunks as training sequences.
    fn memory(&self, chunks: &[&ChunkView<'_>], iteration: u64) -> anyhow::Result<Memory> {
        let device = self.net.device.clone();
        let d = chunks[0].header.dims;
        let (steps, rows) = (d.steps as usize, (d.envs * d.slots) as usize);
        let (w, actions) = (d.obs_width as usize, d.actions as usize);
        let len = self.config.mappo.data_chunk_length;
        let per_chunk = steps / len;
        let sequences = chunks.len() * per_chunk * rows;
        for (what, ok) in [
            ("observations", chunks.iter().all(|k| finite(k.obs))),
            (
                "teacher probabilities",
                chunks.iter().all(|k| finite(k.teacher_probs)),
            ),
        ] {
            if !ok {
                bail!("iteration {iteration}: non-finite {what} in a rollout chunk");
            }
        }
        let masks: Vec<Vec<f32>> = chunks.iter().map(|k| episode_masks(k)).collect();
        let h0 = start_states(
            &self.net,
            Network::Actor,
            chunks.iter().copied().zip(&masks),
            len,
            &device,
        )?;
        let layout = SequenceLayout {
            len,
            per_chunk,
            rows,
        };
        let active: Vec<Vec<f32>> = chunks
            .iter()
            .map(|k| k.active[..steps * rows].iter().map(|&a| a as f32).collect())
            .collect();
        let n = len * sequences;
        Ok(Memory {
            slots: d.slots as usize,
            steps: len,
            sequences,
            obs: Tensor::from_vec(
                layout.time_major(&chunks.iter().map(|k| k.obs).collect::<Vec<_>>(), w),
                (n, w),
                &device,
            )?,
            teacher_probs: Tensor::from_vec(
                layout.time_major(
                    &chunks.iter().map(|k| k.teacher_probs).collect::<Vec<_>>(),
                    actions,
                ),
                (n, actions),
                &device,
            )?,
            masks: Tensor::from_vec(layout.time_major(&borrowed(&masks), 1), (n, 1), &device)?,
            active: Tensor::from_vec(layout.time_major(&borrowed(&active), 1), (n, 1), &device)?,
            h0: Tensor::from_vec(h0, (sequences, HIDDEN), &device)?,
        })
    }

    /// One pass over a buffer in random minibatches of whole environments, each about
    /// `--batch` agent samples; a KL step on each.
    fn epoch(&mut self, memory: &Memory, iteration: u64) -> anyhow::Result<Vec<Pass>> {
        let per_env = memory.slots * memory.steps;
        let envs_per_minibatch = (self.args.batch / per_env).max(1);
        let mut order: Vec<usize> = (0..memory.sequences / memory.slots).collect();
        order.shuffle(&mut self.rng);
        let mut passes = Vec::new();
        for envs in order.chunks(envs_per_minibatch) {
            let group: Vec<u32> = envs
                .iter()
                .flat_map(|&e| (e * memory.slots..(e + 1) * memory.slots).map(|s| s as u32))
                .collect();
            passes.push(self.step(memory, &group, iteration)?);
        }
        Ok(passes)
    }

    /// The KL step on the sequences `group` of `memory`.
    fn step(&mut self, memory: &Memory, group: &[u32], iteration: u64) -> anyhow::Result<Pass> {
        let device = &self.net.device;
        let rows: Vec<u32> = (0..memory.steps as u32)
            .flat_map(|t| group.iter().map(move |&s| t * memory.sequences as u32 + s))
            .collect();
        let rows = Tensor::from_vec(rows, group.len() * memory.steps, device)?;
        let starts = Tensor::from_slice(group, group.len(), device)?;
        let pick = |t: &Tensor| t.index_select(&rows, 0);
        let active = pick(&memory.active)?;
        let count = active.sum_all()?.to_scalar::<f32>()?;
        let (logits, _) = self.net.actor_sequence(
            &pick(&memory.obs)?,
            &memory.h0.index_select(&starts, 0)?,
            &pick(&memory.masks)?,
            memory.steps,
        )?;
        let p = pick(&memory.teacher_probs)?;
        let kl = kl_rows(&p, &log_softmax(&logits)?)?;
        let loss = ((kl * &active)?.sum_all()? / count.max(1.0) as f64)?;
        let value = loss.to_scalar::<f32>()? as f64;
        if !value.is_finite() {
            bail!("iteration {iteration}: the distillation loss is {value}");
        }
        let grads = loss.backward()?;
        let norm = gradient_norm(&grads, &self.actor_vars)?;
        if !norm.is_finite() {
            bail!("iteration {iteration}: the student's gradient norm is {norm}");
        }
        self.adam
            .step(&grads, clip_factor(norm, self.config.mappo.max_grad_norm))?;
        Ok(Pass {
            kl: value,
            grad_norm: norm,
            samples: count as usize,
        })
    }

    /// The student as a checkpoint `relform eval` reads (without optimizer state: a
    /// distillation run is not resumed).
    fn checkpoint(&self, iteration: u64, env_steps: u64, wall_s: f64) -> anyhow::Result<()> {
        let c = &self.config;
        let normalizer = ValueNormalizer::new(c.mappo.value_normalization, c.mappo.normalizer_beta);
        let state = TrainerState {
            format: checkpoint::FORMAT,
            iteration,
            env_steps,
            agent_steps: env_steps * c.sim.agents as u64,
            policy_version: iteration,
            adam_steps_actor: self.adam.steps(),
            adam_steps_critic: 0,
            normalizer_kind: normalizer.kind(),
            normalizer: normalizer.state(),
            curriculum: Curriculum::new(c.curriculum.clone(), c.sim.scenario.level),
            rng: self.rng.clone(),
            wall_s,
            chunks_dropped: 0,
            chunks_rejected: 0,
            config_toml: c.to_toml()?,
        };
        checkpoint::save(
            &self.args.run_dir.join(checkpoint::FILE_NAME),
            &self.net,
            None,
            &state,
        )
    }
}

/// KL(p ‖ q) per row, from probabilities p and log-probabilities ln q, (rows, actions) → (rows, 1).
fn kl_rows(p: &Tensor, log_q: &Tensor) -> candle_core::Result<Tensor> {
    // p ln p is 0 where p is: the clamp only keeps ln finite there.
    let log_p = p.clamp(1e-12f32, 1.0f32)?.log()?;
    (p * (log_p - log_q)?)?.sum_keepdim(D::Minus1)
}

/// Whether the KL's mean over the last window fell by less than `tolerance` (relative) from the
/// window before; never before two windows, and never with a tolerance of 0.
fn converged(history: &[f64], tolerance: f64) -> bool {
    let w = CONVERGENCE_WINDOW;
    if tolerance <= 0.0 || history.len() < 2 * w {
        return false;
    }
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let last = mean(&history[history.len() - w..]);
    let before = mean(&history[history.len() - 2 * w..history.len() - w]);
    before - last < tolerance * before
}

fn borrowed(v: &[Vec<f32>]) -> Vec<&[f32]> {
    v.iter().map(Vec::as_slice).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn kl_matches_the_formula_and_vanishes_for_equal_distributions() {
        let dev = Device::Cpu;
        let p = [0.7f32, 0.2, 0.1, 0.0];
        let q = [0.25f32, 0.25, 0.25, 0.25];
        let expected: f64 = p
            .iter()
            .zip(&q)
            .filter(|(p, _)| **p > 0.0)
            .map(|(&p, &q)| p as f64 * (p as f64 / q as f64).ln())
            .sum();
        let pt = Tensor::from_slice(&p, (1, 4), &dev).unwrap();
        let log_q = Tensor::from_slice(&q, (1, 4), &dev).unwrap().log().unwrap();
        let got = kl_rows(&pt, &log_q).unwrap().to_vec2::<f32>().unwrap()[0][0] as f64;
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
        let log_p = Tensor::from_slice(&[0.7f32, 0.2, 0.1], (1, 3), &dev)
            .unwrap()
            .log()
            .unwrap();
        let same = Tensor::from_slice(&[0.7f32, 0.2, 0.1], (1, 3), &dev).unwrap();
        let zero = kl_rows(&same, &log_p).unwrap().to_vec2::<f32>().unwrap()[0][0];
        assert!(zero.abs() < 1e-7, "{zero}");
    }

    #[test]
    fn convergence_compares_two_windows() {
        let w = CONVERGENCE_WINDOW;
        let falling: Vec<f64> = (0..2 * w).map(|i| 1.0 / (1.0 + i as f64)).collect();
        assert!(!converged(&falling, 0.02));
        let flat = vec![0.1; 2 * w];
        assert!(converged(&flat, 0.02));
        assert!(!converged(&flat, 0.0), "a tolerance of 0 never stops");
        assert!(
            !converged(&flat[..2 * w - 1], 0.02),
            "two windows are needed"
        );
    }
}
