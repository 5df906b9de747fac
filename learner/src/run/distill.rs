//! The distillation loop of `relform distill`: one student for every team size, from teachers
//! trained for n = 3, 4, 5 agents (paper §III-B; the loss and update: `algo::distill`).
//!
//! Actor processes collect as in training (the same iceoryx2 transport, started by
//! `run::launch`), each running teacher k mod T's team size and writing, beside the
//! observations and masks, the teacher's action probabilities into the chunk's `teacher_probs`
//! section (`actors::rollout`). By default the teacher drives (the paper); with
//! `distill.student_sampled` the student drives, agents disconnect at random inside episodes,
//! and the teacher of the team size present labels every step. The actors run the student in
//! both modes, in sync with each version.
//!
//! The student's scenario is the largest teacher's with its neighbour slots without gaps
//! (`sim::config::NeighbourOrder::without_gaps`: packed for teachers trained by index, nearest
//! first for teachers trained so), unless another is given: teachers trained for n agents saw
//! the n − 1 neighbours in the first slots, and so a team that lost any agents looks the same
//! to the student (by index, agent 1's departure would leave a gap no teacher saw). A teacher
//! must have seen its neighbours sorted as the student's rows sort them, or none sorted: its
//! labels are of the rows the student sees. The
//! student is the teachers' network shape. Only the actor is trained: the checkpoint's critic
//! stays as initialized, and `relform eval` and `relform render` use the student like any
//! policy. The run's `config.toml` records the teachers and every distillation setting.

use anyhow::{Context, bail};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use actors::policy::ValueScale;
use shm_schema::control::Mode;
use shm_schema::rollout_chunk::{EpisodeRecord, flags};
use sim::{ObsLayout, SimConfig};

use crate::algo::curriculum::{Curriculum, CurriculumPlan};
use crate::algo::distill::{DistillConfig, Distiller, converged};
use crate::algo::mappo::MappoConfig;
use crate::algo::popart::ValueNormalizer;
use crate::run::checkpoint::{self, Checkpoint, TrainerState};
use crate::run::config::{RolloutMode, RolloutTable, RunConfig};
use crate::run::launch::{
    ActorLaunch, COLLECT_TIMEOUT, SHUTDOWN_GRACE, publish_network, run_id, set_network_threads,
    start_actors,
};
use crate::run::lock::RunDirLock;
use crate::run::metrics::EpisodeMetrics;
use crate::run::scenario::load_config;
use crate::run::tensorboard::EventWriter;
use crate::run::transport::{Transport, TransportError};

/// The metrics file of a distillation run.
pub const METRICS_FILE: &str = "distill.jsonl";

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
    let layout = |c: &SimConfig| (c.slots(), ObsLayout::of(c).width(), c.vehicle.actions.len());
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
        // Rows without gaps are the same in the teacher's order and the student's, or the
        // teacher would label rows laid out in an order it never saw.
        let (taught, asked) = (
            teacher.observation.neighbour_order,
            student.observation.neighbour_order,
        );
        if taught.without_gaps() != asked.without_gaps() {
            bail!(
                "teacher {name} was trained with observation.neighbour_order = `{}`, the student's scenario ({origin}) has `{}`: the teacher would label rows in an order it never saw",
                taught.name(),
                asked.name()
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
    /// or with `distill.student_sampled` the student's).
    #[serde(flatten)]
    pub episodes: EpisodeMetrics,
}

/// A distillation session: what to distill, and how it runs on this machine.
#[derive(Debug, Clone)]
pub struct DistillSession {
    /// The teachers: a run directory or checkpoint each, one per team size.
    pub teachers: Vec<PathBuf>,
    /// The student's scenario (default: the largest teacher's, its neighbour slots without
    /// gaps: packed for teachers by index, else the teachers' order).
    pub scenario: Option<PathBuf>,
    /// Where the run writes `config.toml`, `distill.jsonl` and the student's checkpoint.
    pub run_dir: PathBuf,
    pub distill: DistillConfig,
    /// Actor processes per teacher.
    pub actors_per_teacher: usize,
    /// Environments per actor (each teacher's buffer is its actors' environments).
    pub envs_per_actor: usize,
    /// A checkpoint every this many iterations (and at the end).
    pub checkpoint_every: u64,
    /// Seed of the student, the environments and the minibatches.
    pub seed: u64,
    /// Learner threads (default 2).
    pub threads: Option<usize>,
    /// A line per iteration on stderr.
    pub show_progress: bool,
}

/// Distills the teachers into one student until the episode budget is spent, the KL has
/// converged or Ctrl-C.
pub fn distill(session: DistillSession) -> anyhow::Result<()> {
    let run_dir = &session.run_dir;
    let checkpoints: Vec<Checkpoint> = session
        .teachers
        .iter()
        .map(|p| Checkpoint::load(p))
        .collect::<anyhow::Result<_>>()?;
    let largest = checkpoints
        .iter()
        .max_by_key(|c| c.config.sim.agents)
        .context("no --teacher given")?;
    let (mut student, origin) = match &session.scenario {
        Some(path) => (load_config(Some(path), None)?, path.display().to_string()),
        None => {
            let mut sim = largest.config.sim.clone();
            sim.observation.neighbour_order = sim.observation.neighbour_order.without_gaps();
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
    let settings = &session.distill;
    if settings.student_sampled {
        // Agents leave one at a time, down to the smallest team: every size between needs its
        // teacher to label the steps.
        let sizes: Vec<usize> = teachers.iter().map(|t| t.agents).collect();
        let (low, high) = (sizes.iter().min(), sizes.iter().max());
        if let Some(gap) = low
            .zip(high)
            .and_then(|(&low, &high)| (low..=high).find(|n| !sizes.contains(n)))
        {
            bail!(
                "distill.student_sampled: teams shrink one agent at a time through {gap} agents, and no teacher is for {gap} agents (teachers for {sizes:?})"
            );
        }
    }
    if session.actors_per_teacher == 0 {
        bail!("--actors-per-teacher = 0: must be ≥ 1");
    }

    // What the actors collect in: the student's scenario, each with its teacher's team size
    // (set by the actor); agents leave at random when the student drives.
    let mut collect = student.clone();
    collect.disconnection.schedule.clear();
    collect.disconnection.random_rate = if settings.student_sampled {
        settings.disconnect_rate
    } else {
        0.0
    };
    collect.disconnection.min_agents = teachers.iter().map(|t| t.agents).min().unwrap_or(1);
    collect.validate()?;

    let rollout = RolloutTable {
        actors: Some(teachers.len() * session.actors_per_teacher),
        envs_per_actor: Some(session.envs_per_actor),
        mode: Some(RolloutMode::Sync),
        ..RolloutTable::default()
    }
    .resolve()?;
    let config = RunConfig {
        seed: session.seed,
        total_env_steps: u64::MAX,
        checkpoint_every: session.checkpoint_every,
        rollout,
        curriculum: CurriculumPlan::Fixed(vec![(student.scenario.level, u64::MAX)]),
        mappo: MappoConfig::default(),
        sim: student,
        init_from: None,
        teachers: teachers
            .iter()
            .map(|t| t.path.display().to_string())
            .collect(),
        distill: Some(session.distill.clone()),
    };
    config.validate()?;
    set_network_threads(session.threads.unwrap_or(2));
    let lock = RunDirLock::acquire(run_dir)?;
    if checkpoint::resolve(run_dir).is_file() {
        bail!(
            "{} already holds a distillation run (its checkpoint exists): pick another --run-dir",
            run_dir.display()
        );
    }
    checkpoint::write_atomically(&run_dir.join("config.toml"), config.to_toml()?.as_bytes())?;
    Distillation::new(config, collect, teachers, session)?.run(lock)
}

/// A distillation run in progress.
struct Distillation {
    session: DistillSession,
    config: RunConfig,
    /// The actors' scenario.
    collect: SimConfig,
    teachers: Vec<Teacher>,
    distiller: Distiller,
    rng: Pcg64Mcg,
    interrupted: Arc<AtomicBool>,
}

impl Distillation {
    fn new(
        config: RunConfig,
        collect: SimConfig,
        teachers: Vec<Teacher>,
        session: DistillSession,
    ) -> anyhow::Result<Self> {
        let net = checkpoint::network_for(&config.sim, false, config.seed)?;
        let interrupted = Arc::new(AtomicBool::new(false));
        let flag = interrupted.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
            .context("installing the Ctrl-C handler")?;
        Ok(Distillation {
            distiller: Distiller::new(session.distill.clone(), net)?,
            rng: Pcg64Mcg::seed_from_u64(config.seed ^ 0xd157_111e),
            session,
            config,
            collect,
            teachers,
            interrupted,
        })
    }

    fn start_transport(&self) -> anyhow::Result<Transport> {
        let r = &self.config.rollout;
        let net = &self.distiller.net;
        let dims = self.config.chunk_dims(flags::TEACHER_PROBS);
        let launch = ActorLaunch {
            run_id: run_id(),
            config_toml: toml::to_string(&self.collect)?,
            envs: r.envs_per_actor(),
            steps: r.chunk_steps,
            max_episodes: dims.max_episodes as usize,
            seed: self.config.seed,
            sim_threads: r.sim_threads,
            rehearsal: r.rehearsal,
            policy_seed: self.config.seed,
            per_agent_policies: false,
            chunks_per_version: Some(r.chunks_per_actor as u64),
            backpressure_timeout_s: COLLECT_TIMEOUT.as_secs_f64(),
            teacher: self.teachers.iter().map(|t| t.path.clone()).collect(),
            student_drives: self.session.distill.student_sampled,
            teacher_temperature: self.session.distill.temperature,
        };
        start_actors(&launch, r, dims, net, 0, None)
    }

    fn publish(&self, transport: &mut Transport, version: u64) -> anyhow::Result<()> {
        publish_network(
            transport,
            version,
            self.config.sim.scenario.level,
            &self.distiller.net,
            &ValueScale::default().to_normalizer(),
        )
    }

    /// Runs the loop; `_lock` holds the run directory until it returns.
    fn run(mut self, _lock: RunDirLock) -> anyhow::Result<()> {
        let mut transport = self.start_transport()?;
        transport.set_interrupt(Arc::clone(&self.interrupted));
        transport.publish_control(Mode::Distill, false)?;
        self.publish(&mut transport, 0)?;
        let run_dir = self.session.run_dir.clone();
        let metrics_path = run_dir.join(METRICS_FILE);
        let mut metrics = std::io::BufWriter::new(
            std::fs::File::create(&metrics_path)
                .with_context(|| format!("creating {}", metrics_path.display()))?,
        );
        let mut events = EventWriter::create::<DistillMetrics>(&run_dir, &[])?;
        let r = self.config.rollout.clone();
        let per_iteration = r.env_steps_per_iteration();
        let teacher_agents: Vec<usize> = self.teachers.iter().map(|t| t.agents).collect();
        let settings = self.session.distill.clone();
        let started = Instant::now();
        let (mut iteration, mut env_steps, mut episodes_total) = (0u64, 0u64, 0u64);
        let mut kl_history: Vec<f64> = Vec::new();
        tracing::info!(
            run_dir = %run_dir.display(),
            teachers = ?teacher_agents,
            student_sampled = settings.student_sampled,
            "distilling"
        );
        let outcome = (|| -> anyhow::Result<&'static str> {
            loop {
                if self.interrupted.load(Ordering::SeqCst) {
                    return Ok("interrupted");
                }
                if episodes_total >= settings.episodes {
                    return Ok("episode budget reached");
                }
                if converged(&kl_history, settings.convergence_tolerance) {
                    return Ok("KL converged");
                }
                let t0 = Instant::now();
                let batch = match transport.collect(r.actors * r.chunks_per_actor, COLLECT_TIMEOUT)
                {
                    Ok(batch) => batch,
                    Err(TransportError::Interrupted) => return Ok("interrupted"),
                    Err(e) => return Err(e.into()),
                };
                let views = batch.views()?;
                let records: Vec<EpisodeRecord> = views
                    .iter()
                    .flat_map(|v| v.episodes[..v.header.episodes as usize].iter().copied())
                    .collect();
                iteration += 1;
                let update = self.distiller.update(
                    &views,
                    teacher_agents.len(),
                    &mut self.rng,
                    iteration,
                )?;
                drop(views);
                drop(batch);
                env_steps += per_iteration;
                episodes_total += records.len() as u64;
                self.publish(&mut transport, iteration)?;
                kl_history.push(update.kl);
                let line = DistillMetrics {
                    iteration,
                    env_steps,
                    episodes_total,
                    wall_s: started.elapsed().as_secs_f64(),
                    sps: per_iteration as f64 / t0.elapsed().as_secs_f64(),
                    kl: update.kl,
                    kl_by_agents: update.kl_by_agents,
                    grad_norm: update.grad_norm,
                    samples: update.samples,
                    episodes: EpisodeMetrics::of(&records),
                };
                serde_json::to_writer(&mut metrics, &line)?;
                metrics.write_all(b"\n")?;
                metrics.flush()?;
                events.append(&line, env_steps)?;
                if self.session.show_progress {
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
                "distillation stopped at iteration {}; {}",
                iteration + 1,
                checkpoint::what_is_left(&run_dir)
            )
        })?;
        self.checkpoint(iteration, env_steps, wall_s)?;
        transport.shutdown(SHUTDOWN_GRACE)?;
        tracing::info!(
            iteration,
            episodes = episodes_total,
            wall_s = format!("{wall_s:.0}"),
            "{why}: the student is in {}; `relform eval --checkpoint {} --scenario adaptation` evaluates it",
            run_dir.display(),
            run_dir.display()
        );
        Ok(())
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
            adam_steps_actor: self.distiller.adam.steps(),
            adam_steps_critic: 0,
            normalizer_kind: normalizer.kind(),
            normalizer: normalizer.state(),
            curriculum: Curriculum::new(c.curriculum.clone(), c.sim.scenario.level),
            rng: self.rng.clone(),
            wall_s,
            chunks_dropped: 0,
            chunks_rejected: 0,
            actors: Vec::new(),
            config_toml: c.to_toml()?,
        };
        checkpoint::save(
            &self.session.run_dir.join(checkpoint::FILE_NAME),
            &self.distiller.net,
            None,
            &state,
        )
    }
}
