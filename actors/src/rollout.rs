//! Collecting rollout chunks: a `VecEnv` and the policy write one chunk's sections in place.
//!
//! [`Collector::fill`] writes T steps into a [`ChunkViewMut`] — in the actor process that is
//! the loaned shared-memory sample itself: `VecEnv::step` writes observations, rewards, dones and
//! masks straight into the chunk's slices, and the policy writes actions, log-probs and values
//! beside them — and, after a step whose time limit cut an episode, the critic's value of that
//! episode's final state (`truncation_values`), from `VecEnv::final_shared_obs`. The only
//! copies are the GRU states at the chunk start and the one observation that ends a chunk and
//! starts the next (o_T of chunk k is o_0 of chunk k + 1), both a 1/(T + 1) fraction of the
//! chunk or less. The same code runs in-process for tests, so a chunk
//! that crossed shared memory can be compared with one made here.
//!
//! **Distillation** (paper §III-B; [`DistillSettings`]): the collector also runs trained
//! teachers, one per team size n, each with its own GRU state, and writes into the chunk's
//! `teacher_probs` section, for every row, the action probabilities of the teacher whose n is the
//! number of agents present in that row's environment at that step — softmax(logits / τ) with
//! the teacher temperature τ. Either that teacher drives (the paper: each teacher in its own
//! n-agent scenario) or the student does and the teachers only label (student-sampled
//! distillation, with disconnections inside episodes). The student runs in both modes, so the
//! chunk stores its GRU state at the chunk start; its critic plays no part (values are 0).

use candle_core::Tensor;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use shm_schema::rollout_chunk::{ChunkDims, ChunkViewMut, EpisodeRecord};
use std::collections::VecDeque;
use std::sync::Arc;

use sim::vec_env::{Done, episode_seed};
use sim::{EpisodeStats, Presence, SimConfig, StepBuffers, VecEnv, WorldParams};

use crate::error::{Error, Result};
use crate::policy::{ActorCritic, HIDDEN, ValueScale, log_softmax, sample_actions, zero_state};

/// The `episode` argument of `episode_seed` whose seed starts an environment's action sampling.
const SAMPLING_STREAM: u64 = u64::MAX - 2;

/// What one actor collects.
#[derive(Debug, Clone)]
pub struct CollectorSettings {
    pub config: SimConfig,
    /// E, environments of this actor.
    pub envs: usize,
    /// T, decision steps per chunk.
    pub steps: usize,
    /// Capacity of a chunk's episode section; more finished episodes wait for the next chunk.
    pub max_episodes: usize,
    /// The run's seed: its environments' episodes (`sim::VecEnv::part_of_run`) and their action
    /// sampling.
    pub seed: u64,
    /// This actor's first environment in the run: it steps envs `first_env..first_env + envs`,
    /// so a run's episodes are the same whatever number of actors shares them.
    pub first_env: usize,
    /// Threads stepping the environments (a private pool, apart from candle's).
    pub sim_threads: usize,
    /// Share of episodes started below the curriculum's level (`sim::World::set_rehearsal`).
    pub rehearsal: f32,
    /// Separated per-agent policies instead of one shared.
    pub per_agent_policies: bool,
    /// Collect for distillation instead of MAPPO (module docs).
    pub distill: Option<DistillSettings>,
}

/// What a distillation actor runs besides the student.
#[derive(Debug, Clone)]
pub struct DistillSettings {
    /// Every teacher of the run, each for another team size.
    pub teachers: Vec<TeacherPolicy>,
    /// Who chooses the actions.
    pub behaviour: Behaviour,
    /// Teacher temperature τ of the labels softmax(logits / τ). (1: the teacher's own policy.)
    pub temperature: f32,
}

/// A trained policy for one team size, in the student's observation layout.
#[derive(Debug, Clone)]
pub struct TeacherPolicy {
    /// Its team size n.
    pub agents: usize,
    /// The scenario it was trained in (its network's input scales come from there).
    pub config: SimConfig,
    pub per_agent_policies: bool,
    /// Its parameters, flat in `ParamSet` order.
    pub params: Vec<f32>,
}

/// Who drives a distillation rollout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Behaviour {
    /// The teacher of the environment's team size samples the actions.
    Teacher,
    /// The student samples them; the teachers only label.
    Student,
}

/// A teacher at work: its network and its GRU state over the collector's rows.
struct Teacher {
    agents: usize,
    net: ActorCritic,
    h: Tensor,
}

/// The collector's distillation state.
struct Distiller {
    teachers: Vec<Teacher>,
    behaviour: Behaviour,
    temperature: f64,
    /// Per environment, the teacher that labelled its last step (None before the first).
    labeller: Vec<Option<usize>>,
}

/// A policy's rollouts over one `VecEnv`, chunk after chunk.
pub struct Collector {
    env: VecEnv,
    policy: ActorCritic,
    value_scale: ValueScale,
    /// One action-sampling stream per environment, seeded by the run's seed and the env's
    /// number in the run: the actions do not depend on how many actors share the envs.
    sampling: Vec<Pcg64Mcg>,
    dims: ChunkDims,
    level: usize,
    actor_h: Tensor,
    critic_h: Tensor,
    /// Rows whose episode starts at the next step (their GRU state is reset).
    starts: Vec<bool>,
    /// o_T of the last chunk, which is o_0 of the next: (obs, shared_obs, active).
    carry: Option<(Vec<f32>, Vec<f32>, Vec<u8>)>,
    pending_episodes: VecDeque<EpisodeStats>,
    distiller: Option<Distiller>,
}

impl Collector {
    /// The environments at their first observation and a policy of the given parameters.
    pub fn new(settings: &CollectorSettings, policy_seed: u64) -> Result<Self> {
        let level = settings.config.scenario.level;
        let params = Arc::new(WorldParams::new(settings.config.clone())?);
        let mut env = VecEnv::part_of_run(
            params,
            settings.first_env..settings.first_env + settings.envs,
            level,
            settings.seed,
            settings.sim_threads,
        )?;
        env.set_rehearsal(settings.rehearsal)?;
        let layout = env.layout();
        let policy =
            ActorCritic::for_scenario(env.params(), settings.per_agent_policies, policy_seed)?;
        let shape = policy.shape;
        let rows = settings.envs * layout.slots();
        let distiller = settings
            .distill
            .as_ref()
            .map(|d| Distiller::new(d, &settings.config, &policy, rows))
            .transpose()?;
        let dims = ChunkDims {
            steps: settings.steps as u32,
            envs: settings.envs as u32,
            slots: layout.slots() as u32,
            obs_width: shape.obs_width as u32,
            shared_width: shape.shared_width as u32,
            actions: shape.actions as u32,
            hidden: HIDDEN as u32,
            max_episodes: settings.max_episodes as u32,
            flags: if distiller.is_some() {
                shm_schema::rollout_chunk::flags::TEACHER_PROBS
            } else {
                0
            },
        };
        Ok(Collector {
            actor_h: zero_state(rows, &policy.device)?,
            critic_h: zero_state(rows, &policy.device)?,
            env,
            policy,
            value_scale: ValueScale::default(),
            sampling: (settings.first_env..settings.first_env + settings.envs)
                .map(|env| {
                    Pcg64Mcg::seed_from_u64(episode_seed(settings.seed, env, SAMPLING_STREAM))
                })
                .collect(),
            dims,
            level,
            starts: vec![true; rows],
            carry: None,
            pending_episodes: VecDeque::new(),
            distiller,
        })
    }

    /// The dimensions of the chunks this collector writes.
    pub fn dims(&self) -> ChunkDims {
        self.dims
    }

    /// The policy (to load weights into).
    pub fn policy(&self) -> &ActorCritic {
        &self.policy
    }

    /// Sets how critic outputs become values (from the weights' normalizer section).
    pub fn set_value_scale(&mut self, scale: ValueScale) {
        self.value_scale = scale;
    }

    /// Sets the curriculum level of the episodes started from now on; before the first chunk,
    /// of the episodes about to start too ([`VecEnv::restart_first_episodes_at`]), so that an
    /// actor built from a configuration at another level (a resumed run's, a respawned one, a
    /// late host's) collects nothing at a level its weights do not name.
    pub fn set_level(&mut self, level: usize) -> Result<()> {
        if level == self.level {
            return Ok(());
        }
        if self.carry.is_none() {
            self.env.restart_first_episodes_at(level)?;
        } else {
            self.env.set_level(level)?;
        }
        self.level = level;
        Ok(())
    }

    pub fn level(&self) -> usize {
        self.level
    }

    /// Writes the next T steps into `chunk`; returns how many episode records it filled.
    pub fn fill(&mut self, chunk: &mut ChunkViewMut<'_>) -> Result<usize> {
        let d = self.dims;
        let (t_max, rows) = (d.steps as usize, (d.envs * d.slots) as usize);
        let (w, sw, e) = (
            d.obs_width as usize,
            d.shared_width as usize,
            d.envs as usize,
        );
        let (slots, width) = (d.slots as usize, d.actions as usize);

        // o_0: the previous chunk's o_T, or the environments' first observation.
        match &self.carry {
            Some((obs, shared, active)) => {
                chunk.obs[..rows * w].copy_from_slice(obs);
                chunk.shared_obs[..rows * sw].copy_from_slice(shared);
                chunk.active[..rows].copy_from_slice(active);
            }
            None => self.env.observe(StepBuffers {
                obs: &mut chunk.obs[..rows * w],
                shared_obs: &mut chunk.shared_obs[..rows * sw],
                rewards: &mut chunk.rewards[..rows],
                active: &mut chunk.active[..rows],
                dones: &mut chunk.dones[..e],
            })?,
        }
        chunk
            .actor_hidden
            .copy_from_slice(&self.masked_state(&self.actor_h)?);
        chunk
            .critic_hidden
            .copy_from_slice(&self.masked_state(&self.critic_h)?);

        for t in 0..t_max {
            let obs_t = &chunk.obs[t * rows * w..(t + 1) * rows * w];
            let shared_t = &chunk.shared_obs[t * rows * sw..(t + 1) * rows * sw];
            let (log_probs, value) = if self.distiller.is_some() {
                let active_t = &chunk.active[t * rows..(t + 1) * rows];
                let labels = &mut chunk.teacher_probs[t * rows * width..(t + 1) * rows * width];
                self.distill_step(obs_t, active_t, rows, labels)?
            } else {
                self.policy_step(obs_t, shared_t, rows)?
            };
            for (env, rng) in self.sampling.iter_mut().enumerate() {
                let span = t * rows + env * slots..t * rows + (env + 1) * slots;
                sample_actions(
                    &log_probs[env * slots * width..(env + 1) * slots * width],
                    width,
                    rng,
                    &mut chunk.actions[span.clone()],
                    &mut chunk.log_probs[span],
                );
            }
            chunk.values[t * rows..(t + 1) * rows].copy_from_slice(&value);

            let next = t + 1;
            let (_, obs_next) = chunk.obs.split_at_mut(next * rows * w);
            let (_, shared_next) = chunk.shared_obs.split_at_mut(next * rows * sw);
            let (_, active_next) = chunk.active.split_at_mut(next * rows);
            self.env.step(
                &chunk.actions[t * rows..(t + 1) * rows],
                StepBuffers {
                    obs: &mut obs_next[..rows * w],
                    shared_obs: &mut shared_next[..rows * sw],
                    rewards: &mut chunk.rewards[t * rows..(t + 1) * rows],
                    active: &mut active_next[..rows],
                    dones: &mut chunk.dones[t * e..(t + 1) * e],
                },
            )?;
            // What a truncated episode would still have earned: the critic's value of its final
            // state, from the state the critic carried into it (before the resets below).
            let truncation_values = &mut chunk.truncation_values[t * rows..(t + 1) * rows];
            truncation_values.fill(0.0);
            let dones = &chunk.dones[t * e..(t + 1) * e];
            if self.distiller.is_none() && dones.contains(&(Done::Truncated as u8)) {
                let mut values = vec![0.0; rows];
                self.bootstrap(self.env.final_shared_obs(), rows, &mut values)?;
                for (env, _) in dones
                    .iter()
                    .enumerate()
                    .filter(|&(_, &done)| done == Done::Truncated as u8)
                {
                    let span = env * slots..(env + 1) * slots;
                    truncation_values[span.clone()].copy_from_slice(&values[span]);
                }
            }
            for (env, &done) in dones.iter().enumerate() {
                self.starts[env * slots..(env + 1) * slots].fill(done != 0);
            }
            self.pending_episodes.extend(self.env.drain_finished());
        }

        // Bootstrap value of o_T; the critic's state is not advanced by it (o_T is o_0 next time).
        // Distillation has no values.
        let bootstrap = &mut chunk.values[t_max * rows..];
        if self.distiller.is_some() {
            bootstrap.fill(0.0);
        } else {
            self.bootstrap(&chunk.shared_obs[t_max * rows * sw..], rows, bootstrap)?;
        }

        self.carry = Some((
            chunk.obs[t_max * rows * w..].to_vec(),
            chunk.shared_obs[t_max * rows * sw..].to_vec(),
            chunk.active[t_max * rows..].to_vec(),
        ));

        let n = self.pending_episodes.len().min(chunk.episodes.len());
        for (slot, stats) in chunk
            .episodes
            .iter_mut()
            .zip(self.pending_episodes.drain(..n))
        {
            *slot = record(&stats);
        }
        chunk.episodes[n..].fill(EpisodeRecord::default());
        Ok(n)
    }

    /// One policy step over all rows: log-probabilities over actions and values; advances the
    /// GRU states.
    fn policy_step(
        &mut self,
        obs: &[f32],
        shared: &[f32],
        rows: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let mask = self.policy.masks(&self.starts)?;
        let (logits, actor_h) =
            self.policy
                .actor_sequence(&self.policy.batch(obs, rows)?, &self.actor_h, &mask, 1)?;
        let (value, critic_h) = self.policy.critic_sequence(
            &self.policy.batch(shared, rows)?,
            &self.critic_h,
            &mask,
            1,
        )?;
        // Detached: the parameters are trainable variables, so every op output records its
        // inputs for backpropagation, and a carried state would chain the whole rollout's graph
        // behind it — memory growing with every step (every allocation a fresh, faulting page).
        self.actor_h = actor_h.detach();
        self.critic_h = critic_h.detach();
        self.starts.fill(false);
        let log_probs = log_softmax(&logits)?.flatten_all()?.to_vec1::<f32>()?;
        let mut values = value.flatten_all()?.to_vec1::<f32>()?;
        self.value_scale.apply(&mut values);
        Ok((log_probs, values))
    }

    /// The critic's values of `shared_obs` into `out`, without advancing its state.
    fn bootstrap(&self, shared_obs: &[f32], rows: usize, out: &mut [f32]) -> Result<()> {
        let mask = self.policy.masks(&self.starts)?;
        let (v, _) = self.policy.critic_sequence(
            &self.policy.batch(shared_obs, rows)?,
            &self.critic_h,
            &mask,
            1,
        )?;
        out.copy_from_slice(&v.flatten_all()?.to_vec1::<f32>()?);
        self.value_scale.apply(out);
        Ok(())
    }

    /// One distillation step over all rows (module docs): writes the labels, returns the
    /// behaviour's log-probabilities and zero values; advances the student's and every
    /// teacher's GRU state.
    fn distill_step(
        &mut self,
        obs: &[f32],
        active: &[u8],
        rows: usize,
        labels: &mut [f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let distiller = self.distiller.as_mut().expect("a distillation collector");
        let mask = self.policy.masks(&self.starts)?;
        let x = self.policy.batch(obs, rows)?;
        let (logits, actor_h) = self.policy.actor_sequence(&x, &self.actor_h, &mask, 1)?;
        self.actor_h = actor_h.detach();
        let starts = std::mem::replace(&mut self.starts, vec![false; rows]);
        let student = log_softmax(&logits)?.flatten_all()?.to_vec1::<f32>()?;

        let actions = self.dims.actions as usize;
        let slots = self.dims.slots as usize;
        // Which teacher labels each environment: the one for the team present. A teacher that
        // takes over an environment (its team just shrank) starts there from a fresh state, as
        // at an episode start: the state it carried was built on a team it was not trained for.
        let mut labellers = Vec::with_capacity(active.len() / slots);
        for (env, present) in active.chunks_exact(slots).enumerate() {
            let n = present.iter().filter(|&&a| Presence::is_present(a)).count();
            let Some(k) = distiller.teachers.iter().position(|t| t.agents == n) else {
                return Err(Error::Distillation(format!(
                    "environment {env} has {n} agents present and no teacher is for {n} agents"
                )));
            };
            labellers.push(k);
        }
        let mut takes_over = vec![starts; distiller.teachers.len()];
        for (env, &k) in labellers.iter().enumerate() {
            if distiller.labeller[env].is_some_and(|before| before != k) {
                takes_over[k][env * slots..(env + 1) * slots].fill(true);
            }
            distiller.labeller[env] = Some(k);
        }
        // Per teacher: the labels softmax(logits / τ), and its own log-probabilities (τ = 1)
        // only where it drives.
        let teacher_drives = distiller.behaviour == Behaviour::Teacher;
        let mut own = Vec::with_capacity(distiller.teachers.len());
        let mut tempered = Vec::with_capacity(distiller.teachers.len());
        for (teacher, resets) in distiller.teachers.iter_mut().zip(&takes_over) {
            let mask = self.policy.masks(resets)?;
            let (logits, h) = teacher.net.actor_sequence(&x, &teacher.h, &mask, 1)?;
            teacher.h = h.detach();
            if teacher_drives {
                own.push(log_softmax(&logits)?.flatten_all()?.to_vec1::<f32>()?);
            }
            let scaled = (logits / distiller.temperature)?;
            tempered.push(
                log_softmax(&scaled)?
                    .exp()?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
        }
        let mut behaviour = student;
        for (env, &k) in labellers.iter().enumerate() {
            let span = env * slots * actions..(env + 1) * slots * actions;
            labels[span.clone()].copy_from_slice(&tempered[k][span.clone()]);
            if teacher_drives {
                behaviour[span.clone()].copy_from_slice(&own[k][span]);
            }
        }
        Ok((behaviour, vec![0.0; rows]))
    }

    /// The GRU state as the learner must replay it: zero where an episode starts.
    fn masked_state(&self, h: &Tensor) -> Result<Vec<f32>> {
        let mask = self.policy.masks(&self.starts)?;
        Ok(h.broadcast_mul(&mask)?.flatten_all()?.to_vec1::<f32>()?)
    }
}

impl Distiller {
    /// The teachers that can label `scenario`'s episodes: the one for its team size, and the
    /// smaller ones if agents can disconnect. Each must share the student's layout.
    fn new(
        settings: &DistillSettings,
        scenario: &SimConfig,
        student: &ActorCritic,
        rows: usize,
    ) -> Result<Self> {
        let d = &scenario.disconnection;
        let can_shrink = !d.schedule.is_empty() || d.random_rate > 0.0;
        let mut teachers = Vec::new();
        for t in &settings.teachers {
            if t.agents > scenario.agents || (t.agents < scenario.agents && !can_shrink) {
                continue;
            }
            let params = WorldParams::new(t.config.clone())?;
            let net = ActorCritic::for_scenario(&params, t.per_agent_policies, 0)?;
            if net.shape != student.shape || params.layout.slots() != scenario.slots() {
                return Err(Error::Distillation(format!(
                    "the teacher for {} agents has {} slots, observations of {} floats and {} actions; the student {} slots, {} floats and {} actions",
                    t.agents,
                    params.layout.slots(),
                    net.shape.obs_width,
                    net.shape.actions,
                    scenario.slots(),
                    student.shape.obs_width,
                    student.shape.actions
                )));
            }
            net.params.read_flat(&t.params)?;
            teachers.push(Teacher {
                agents: t.agents,
                net,
                h: zero_state(rows, &student.device)?,
            });
        }
        if !teachers.iter().any(|t| t.agents == scenario.agents) {
            return Err(Error::Distillation(format!(
                "no teacher is for the scenario's {} agents",
                scenario.agents
            )));
        }
        Ok(Distiller {
            teachers,
            behaviour: settings.behaviour,
            temperature: settings.temperature as f64,
            labeller: vec![None; rows / scenario.slots()],
        })
    }
}

/// The chunk's record of an episode's statistics.
pub fn record(s: &EpisodeStats) -> EpisodeRecord {
    EpisodeRecord {
        seed: s.seed,
        level: s.level as u32,
        length: s.length,
        return_total: s.return_total,
        return_form: s.return_form,
        return_navi: s.return_navi,
        return_avoid: s.return_avoid,
        mean_formation_error_normalized: s.mean_formation_error_normalized,
        second_half_formation_error_normalized: s.second_half_formation_error_normalized,
        final_formation_error_normalized: s.final_formation_error_normalized,
        collisions: s.collisions,
        mean_progress_mps: s.mean_progress_mps,
        arrived: s.arrived as u32,
        agents_at_end: s.agents_at_end as u32,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::rollout_chunk::{ChunkLayout, carve};

    fn teacher(agents: usize, seed: u64) -> TeacherPolicy {
        let config = SimConfig {
            agents,
            max_agents: Some(3),
            ..SimConfig::default()
        };
        let net =
            ActorCritic::for_scenario(&WorldParams::new(config.clone()).unwrap(), false, seed)
                .unwrap();
        let mut params = vec![0.0; net.params.len()];
        net.params.write_flat(&mut params).unwrap();
        TeacherPolicy {
            agents,
            config,
            per_agent_policies: false,
            params,
        }
    }

    /// After agent 0 leaves (absent from observation 3 on), the 2-agent teacher labels the
    /// environment from a fresh state, not from one it built on three agents' observations.
    #[test]
    fn a_teacher_that_takes_over_a_shrunk_team_labels_it_from_a_fresh_state() {
        let mut config = SimConfig {
            agents: 3,
            max_agents: Some(3),
            ..SimConfig::default()
        };
        config.disconnection.schedule =
            vec![sim::config::ScheduledDisconnection { step: 3, agent: 0 }];
        let teachers = vec![teacher(3, 1), teacher(2, 2)];
        let settings = CollectorSettings {
            config,
            envs: 1,
            steps: 6,
            max_episodes: 2,
            seed: 1,
            first_env: 0,
            sim_threads: 1,
            rehearsal: 0.0,
            per_agent_policies: false,
            distill: Some(DistillSettings {
                teachers: teachers.clone(),
                behaviour: Behaviour::Teacher,
                temperature: 1.0,
            }),
        };
        let mut sut = Collector::new(&settings, 1).unwrap();
        let dims = sut.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        let chunk = {
            let mut chunk = carve(&mut all[skip..skip + bytes], &dims).unwrap();
            sut.fill(&mut chunk).unwrap();
            (
                chunk.obs.to_vec(),
                chunk.active.to_vec(),
                chunk.teacher_probs.to_vec(),
            )
        };
        let (obs, active, labels) = chunk;
        let (rows, w, a) = (3, dims.obs_width as usize, dims.actions as usize);
        assert_eq!(&active[3 * rows..4 * rows], &[0, 1, 1]);
        let two = &teachers[1];
        let net =
            ActorCritic::for_scenario(&WorldParams::new(two.config.clone()).unwrap(), false, 0)
                .unwrap();
        net.params.read_flat(&two.params).unwrap();
        let x = net.batch(&obs[3 * rows * w..4 * rows * w], rows).unwrap();
        let fresh = zero_state(rows, &net.device).unwrap();
        let (logits, _) = net
            .actor_sequence(&x, &fresh, &net.masks(&[false; 3]).unwrap(), 1)
            .unwrap();
        let expected: Vec<f32> = log_softmax(&logits)
            .unwrap()
            .exp()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got = &labels[3 * rows * a..4 * rows * a];
        for (g, e) in got.iter().zip(&expected) {
            assert!((g - e).abs() < 1e-5, "{got:?} vs {expected:?}");
        }
    }

    fn particle_settings(level: usize) -> CollectorSettings {
        let mut config = SimConfig::default();
        config.scenario.level = level;
        CollectorSettings {
            config,
            envs: 2,
            steps: 3,
            max_episodes: 2,
            seed: 1,
            first_env: 0,
            sim_threads: 1,
            rehearsal: 0.0,
            per_agent_policies: false,
            distill: None,
        }
    }

    /// Fills one chunk; returns its observations.
    fn fill_chunk(sut: &mut Collector) -> Vec<f32> {
        let dims = sut.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        let mut chunk = carve(&mut all[skip..skip + bytes], &dims).unwrap();
        sut.fill(&mut chunk).unwrap();
        chunk.obs.to_vec()
    }

    #[test]
    fn carried_gru_states_do_not_chain_the_rollouts_graph() {
        let mut sut = Collector::new(&particle_settings(0), 1).unwrap();
        for _ in 0..2 {
            fill_chunk(&mut sut);
        }
        // A state that tracked ops would hold every earlier step's tensors alive.
        assert!(!sut.actor_h.track_op() && !sut.critic_h.track_op());
    }

    /// A resumed run's actor is built from the run's first level and told the curriculum's by
    /// its first weights: its first chunk is the one an actor built at that level collects.
    #[test]
    fn a_level_set_before_the_first_chunk_starts_the_first_episodes_at_it() {
        let obstacles = |c: &Collector| -> Vec<Vec<sim::lidar::Circle>> {
            c.env
                .worlds()
                .iter()
                .map(|w| w.obstacles().to_vec())
                .collect()
        };
        let mut told = Collector::new(&particle_settings(0), 1).unwrap();
        told.set_level(3).unwrap();
        let mut built = Collector::new(&particle_settings(3), 1).unwrap();
        let mut empty_room = Collector::new(&particle_settings(0), 1).unwrap();
        assert_eq!(obstacles(&told), obstacles(&built));
        assert!(obstacles(&told).iter().all(|room| !room.is_empty()));
        assert_eq!(fill_chunk(&mut told), fill_chunk(&mut built));

        // Once it has stepped, the episodes under way keep their empty room.
        fill_chunk(&mut empty_room);
        empty_room.set_level(3).unwrap();
        assert!(obstacles(&empty_room).iter().all(Vec::is_empty));
        assert_eq!(empty_room.level(), 3);
    }
}
