//! Checkpoints: one safetensors file that holds everything a run needs to go on, or an
//! evaluation needs to run the policy.
//!
//! Tensors: `params.<name>` for every network parameter (`actors::policy` names), and
//! `adam.first.<name>` / `adam.second.<name>` for the optimizer's moments. The safetensors
//! metadata key `relform` holds a JSON [`TrainerState`]: counters, Adam step counts, value
//! normalizer, curriculum, the learner's RNG, and the resolved run configuration as TOML — so a
//! checkpoint file alone (such as the shipped `models/*.safetensors`) rebuilds its network.
//!
//! Writes are atomic: the file is written and synced under a temporary name in the same
//! directory, then renamed over the old one, and the directory is synced; a process killed at
//! any point leaves either the old checkpoint or the new one, never half of one.

use anyhow::{Context, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use actors::policy::{ActorCritic, ParamSet};
use actors::rollout::TeacherPolicy;
use candle_core::Tensor;

use crate::algo::curriculum::Curriculum;
use crate::algo::mappo::{Mappo, MappoConfig};
use crate::algo::optim::Adam;
use crate::algo::popart::{NormalizerState, ValueNormalization};
use crate::run::config::RunConfig;
use crate::run::transport::ActorCounts;

/// Version of the checkpoint format. Formats 2 to 5 changed no layout, only the run
/// configuration: format 1 was written while the reward's defaults were the paper's and MAPPO's
/// the reference's, and by versions that left out keys added since, so its configuration is
/// read with those defaults where it is silent ([`read_format_1_config`]); formats 1 and 2 name
/// the cruise speed in m/s, `reward.cruise_speed`, which format 3 states as a fraction of
/// `vehicle.v_max`, `reward.cruise_fraction` ([`with_cruise_as_fraction`]); formats 1 to 3 were
/// written while observations had no team's destination block by default, so a configuration
/// of theirs that does not name `observation.team_destination` is read without it
/// ([`without_unnamed_team_destination`]); formats 1 to 4 were written while r_avoid paid for
/// collisions only, so one that does not name `reward.clearance.agent_obstacle` is read with a
/// clearance of 0 ([`without_unnamed_clearance`]); formats 1 to 5 were written while the
/// neighbours sat in index order by default, so one that does not name
/// `observation.neighbour_order` is read in that order ([`in_unnamed_index_order`]).
pub const FORMAT: u32 = 6;
/// The checkpoint's file name in a run directory.
pub const FILE_NAME: &str = "checkpoint.safetensors";
const METADATA_KEY: &str = "relform";

/// Everything besides tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainerState {
    pub format: u32,
    /// Iterations completed.
    pub iteration: u64,
    pub env_steps: u64,
    pub agent_steps: u64,
    /// Version of the policy the parameters are.
    pub policy_version: u64,
    pub adam_steps_actor: u64,
    pub adam_steps_critic: u64,
    pub normalizer_kind: ValueNormalization,
    pub normalizer: NormalizerState,
    pub curriculum: Curriculum,
    pub rng: rand_pcg::Pcg64Mcg,
    /// Wall-clock seconds of training before this checkpoint (over all resumptions).
    pub wall_s: f64,
    /// Chunks dropped for staleness and refused by validation, over the run so far (absent,
    /// and so 0, in checkpoints written before relform counted them across resumptions).
    #[serde(default)]
    pub chunks_dropped: u64,
    #[serde(default)]
    pub chunks_rejected: u64,
    /// What each actor slot delivered, over the run so far (empty in earlier checkpoints).
    #[serde(default)]
    pub actors: Vec<ActorCounts>,
    /// The run's resolved configuration (`config.toml`).
    pub config_toml: String,
}

/// What a run stopped by an error leaves in `run_dir`, for the error's last words: its last
/// checkpoint, or that it wrote none.
pub fn what_is_left(run_dir: &Path) -> String {
    let file = resolve(run_dir);
    if file.is_file() {
        format!("the last checkpoint, {}, is intact", file.display())
    } else {
        format!("{} holds no checkpoint yet", run_dir.display())
    }
}

/// The path of the checkpoint `path` names: a run directory or a file.
pub fn resolve(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join(FILE_NAME)
    } else {
        path.to_path_buf()
    }
}

/// Writes `net` and `state` to `path`, atomically, with the optimizers' moments for a run's
/// checkpoint (`optimizers` = the actor's and the critic's Adam), or without them for a policy
/// export (`relform export`, a third of the size).
pub fn save(
    path: &Path,
    net: &ActorCritic,
    optimizers: Option<(&Adam, &Adam)>,
    state: &TrainerState,
) -> anyhow::Result<()> {
    let mut tensors: Vec<(String, Vec<f32>, Vec<usize>)> = Vec::new();
    let params = &net.params;
    for (name, var) in params.names().iter().zip(params.vars()) {
        tensors.push((
            format!("params.{name}"),
            values(var.as_tensor())?,
            var.dims().to_vec(),
        ));
    }
    if let Some((actor, critic)) = optimizers {
        // The actor's optimizer holds the actor's parameters and the critic's the rest, in the
        // networks' order, which is the order of `names`.
        let (actor, critic) = (actor.moments(), critic.moments());
        for (which, actor_m, critic_m) in
            [("first", actor.0, critic.0), ("second", actor.1, critic.1)]
        {
            for (name, m) in params.names().iter().zip(actor_m.iter().chain(critic_m)) {
                tensors.push((
                    format!("adam.{which}.{name}"),
                    values(m)?,
                    m.dims().to_vec(),
                ));
            }
        }
    }
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, v, _)| bytemuck::cast_slice::<f32, u8>(v).to_vec())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, _, shape), data)| {
            Ok((
                name.clone(),
                TensorView::new(Dtype::F32, shape.clone(), data)?,
            ))
        })
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    let metadata = HashMap::from([(METADATA_KEY.to_string(), serde_json::to_string(state)?)]);
    let file = safetensors::serialize(views, Some(metadata))?;
    write_atomically(path, &file)
}

fn values(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// Writes `bytes` to `path` through a synced temporary file and a rename.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let name = path.file_name().context("a checkpoint path names a file")?;
    let temp = dir.join(format!(".{}.partial", name.to_string_lossy()));
    let written = (|| -> anyhow::Result<()> {
        let mut file =
            std::fs::File::create(&temp).with_context(|| format!("creating {}", temp.display()))?;
        file.write_all(bytes)
            .with_context(|| format!("writing {}", temp.display()))?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&temp, path)
            .with_context(|| format!("renaming {} to {}", temp.display(), path.display()))
    })();
    if written.is_err() {
        // A full disk leaves the old file as it was, and no half-written one beside it.
        let _ = std::fs::remove_file(&temp);
    }
    written?;
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// A format-1 checkpoint's run configuration, read with the defaults of its time where it is
/// silent: the paper's reward ([`sim::config::RewardConfig::paper`]) and the MAPPO reference's
/// updates ([`MappoConfig::reference`]).
fn read_format_1_config(config_toml: &str, origin: &str) -> anyhow::Result<RunConfig> {
    let named: Named = toml::from_str(config_toml).context(origin.to_string())?;
    let mut config: RunConfig = toml::from_str(config_toml).context(origin.to_string())?;
    config.sim.reward = with_unnamed_keys_from(
        &config.sim.reward,
        &sim::config::RewardConfig::paper(),
        named.table(&["sim", "reward"]),
    )?;
    config.mappo = with_unnamed_keys_from(
        &config.mappo,
        &MappoConfig::reference(),
        named.table(&["mappo"]),
    )?;
    config.validate().context(origin.to_string())?;
    Ok(config)
}

/// A format-1 or -2 configuration with its cruise speed, `reward.cruise_speed = v_c` in m/s,
/// rewritten as format 3's `reward.cruise_fraction = v_c / vehicle.v_max` — or `inf` where v_c
/// was beyond v_max, which paid progress alike at every reachable speed. A line-wise rewrite
/// of the one line that names it, because a `toml::Table` could not hold every configuration
/// (see [`Named`]); the trainer wrote these files with `toml`, one key a line.
fn with_cruise_as_fraction(config_toml: &str) -> anyhow::Result<String> {
    #[derive(Deserialize, Default)]
    #[serde(default)]
    struct Document {
        sim: Sim,
    }
    #[derive(Deserialize, Default)]
    #[serde(default)]
    struct Sim {
        vehicle: Vehicle,
        reward: Reward,
    }
    #[derive(Deserialize, Default)]
    #[serde(default)]
    struct Vehicle {
        v_max: Option<f32>,
    }
    #[derive(Deserialize, Default)]
    #[serde(default)]
    struct Reward {
        cruise_speed: Option<f32>,
    }
    let document: Document = toml::from_str(config_toml)?;
    let Some(cruise_speed) = document.sim.reward.cruise_speed else {
        return Ok(config_toml.to_string());
    };
    let v_max = document
        .sim
        .vehicle
        .v_max
        .unwrap_or(sim::config::VehicleConfig::default().v_max);
    let fraction = match cruise_speed / v_max {
        beyond_reach if beyond_reach > 1.0 => f32::INFINITY,
        fraction => fraction,
    };
    Ok(config_toml
        .lines()
        .map(
            |line| match line.trim_start().strip_prefix("cruise_speed") {
                Some(rest) if rest.trim_start().starts_with('=') => {
                    format!("cruise_fraction = {fraction}\n")
                }
                _ => format!("{line}\n"),
            },
        )
        .collect())
}

/// A format-1 to -3 configuration as it was trained: without the team's destination block,
/// the default since format 4, unless it names `observation.team_destination` (a
/// leader-follower run must not be read with the block it refuses).
fn without_unnamed_team_destination(config_toml: &str) -> anyhow::Result<String> {
    with_unnamed_key_as(
        config_toml,
        &["sim", "observation"],
        "team_destination",
        "false",
    )
}

/// A format-1 to -4 configuration as it was trained: r_avoid paying for collisions only, without
/// the 0.1 m obstacle clearance that is the default since format 5, unless it names
/// `reward.clearance.agent_obstacle`.
fn without_unnamed_clearance(config_toml: &str) -> anyhow::Result<String> {
    with_unnamed_key_as(
        config_toml,
        &["sim", "reward", "clearance"],
        "agent_obstacle",
        "0.0",
    )
}

/// A format-1 to -5 configuration as it was trained: its neighbours in index order, the default
/// before format 6's nearest first, unless it names `observation.neighbour_order`.
fn in_unnamed_index_order(config_toml: &str) -> anyhow::Result<String> {
    with_unnamed_key_as(
        config_toml,
        &["sim", "observation"],
        "neighbour_order",
        "\"by_index\"",
    )
}

/// `config_toml` with `key = value` in its table `table` unless the table names `key`: a
/// key added since the file was written, read as the file's run had it rather than at today's
/// default. Rewritten as text before the configuration is read and validated, as
/// [`with_cruise_as_fraction`] is; the table is appended where the file has none.
fn with_unnamed_key_as(
    config_toml: &str,
    table: &[&str],
    key: &str,
    value: &str,
) -> anyhow::Result<String> {
    let header = format!("[{}]", table.join("."));
    let line = format!("{key} = {value}");
    let named: Named = toml::from_str(config_toml)?;
    let keys = named.table(table);
    if keys.is_some_and(|keys| keys.contains_key(key)) {
        return Ok(config_toml.to_string());
    }
    if keys.is_none() {
        return Ok(format!("{config_toml}\n{header}\n{line}\n"));
    }
    Ok(config_toml
        .lines()
        .map(|text| {
            if text.trim() == header {
                format!("{text}\n{line}\n")
            } else {
                format!("{text}\n")
            }
        })
        .collect())
}

/// The keys a TOML document names, nested. Values other than tables are skipped unread: a
/// `toml::Table` could not hold the u64 step counts beyond i64::MAX a configuration may carry.
#[derive(Deserialize)]
#[serde(untagged)]
enum Named {
    Table(HashMap<String, Named>),
    Value(serde::de::IgnoredAny),
}

impl Named {
    fn table(&self, path: &[&str]) -> Option<&HashMap<String, Named>> {
        path.iter()
            .try_fold(self, |node, key| match node {
                Named::Table(keys) => keys.get(*key),
                Named::Value(_) => None,
            })
            .and_then(|node| match node {
                Named::Table(keys) => Some(keys),
                Named::Value(_) => None,
            })
    }
}

/// `read` with every key that the file did not name (`named`, nested) taken from `then`.
fn with_unnamed_keys_from<T: Serialize + serde::de::DeserializeOwned>(
    read: &T,
    then: &T,
    named: Option<&HashMap<String, Named>>,
) -> anyhow::Result<T> {
    fn overwrite(
        read: &mut toml::Table,
        then: &toml::Table,
        named: Option<&HashMap<String, Named>>,
    ) {
        for (key, old) in then {
            match (named.and_then(|n| n.get(key)), read.get_mut(key), old) {
                (
                    Some(Named::Table(inner_named)),
                    Some(toml::Value::Table(inner)),
                    toml::Value::Table(inner_old),
                ) => overwrite(inner, inner_old, Some(inner_named)),
                (Some(_), _, _) => {}
                (None, _, _) => {
                    read.insert(key.clone(), old.clone());
                }
            }
        }
    }
    let mut table = toml::Table::try_from(read)?;
    overwrite(&mut table, &toml::Table::try_from(then)?, named);
    Ok(table.try_into()?)
}

/// A checkpoint read back.
pub struct Checkpoint {
    pub path: PathBuf,
    pub state: TrainerState,
    pub config: RunConfig,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Checkpoint {
    /// Reads the checkpoint at `path` (a run directory or a file).
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let path = resolve(path);
        let bytes = std::fs::read(&path)
            .with_context(|| format!("reading checkpoint {}", path.display()))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses and checks a checkpoint's bytes; `path` names it in errors. Any bytes give a
    /// checkpoint or an error, never a panic (fuzzed: `fuzz/`).
    pub fn from_bytes(bytes: &[u8], path: PathBuf) -> anyhow::Result<Self> {
        let what = || format!("checkpoint {}", path.display());
        let file = SafeTensors::deserialize(bytes).with_context(what)?;
        let (_, header) = SafeTensors::read_metadata(bytes).with_context(what)?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(METADATA_KEY))
            .with_context(|| {
                format!(
                    "{}: no `{METADATA_KEY}` metadata (not a relform checkpoint)",
                    what()
                )
            })?;
        let state: TrainerState = serde_json::from_str(json).with_context(what)?;
        let origin = format!("{} (its configuration)", what());
        if !(1..=FORMAT).contains(&state.format) {
            bail!(
                "{}: format {}, this relform reads formats 1 to {FORMAT}",
                what(),
                state.format
            );
        }
        let mut config_toml = state.config_toml.clone();
        if state.format <= 5 {
            config_toml = in_unnamed_index_order(&config_toml)?;
        }
        if state.format <= 4 {
            config_toml = without_unnamed_clearance(&config_toml)?;
        }
        if state.format <= 3 {
            config_toml = without_unnamed_team_destination(&config_toml)?;
        }
        if state.format <= 2 {
            config_toml = with_cruise_as_fraction(&config_toml)?;
        }
        let config = match state.format {
            1 => read_format_1_config(&config_toml, &origin)?,
            _ => RunConfig::from_toml(&config_toml, &origin)?,
        };
        let mut tensors = HashMap::new();
        for (name, view) in file.tensors() {
            if view.dtype() != Dtype::F32 {
                bail!(
                    "{}: tensor `{name}` is {:?}, expected F32",
                    what(),
                    view.dtype()
                );
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if name.starts_with("params.") && !data.iter().all(|x| x.is_finite()) {
                bail!(
                    "{}: tensor `{name}` holds a value that is not finite (NaN or infinite): the run that wrote it diverged, and its policy cannot act",
                    what()
                );
            }
            tensors.insert(name, (view.shape().to_vec(), data));
        }
        Ok(Checkpoint {
            path,
            state,
            config,
            tensors,
        })
    }

    /// A network holding the checkpoint's parameters, built for the scenario it was trained in
    /// (its shape and input scales come from there).
    pub fn network(&self) -> anyhow::Result<ActorCritic> {
        let net = network_for(&self.config.sim, self.config.mappo.per_agent_policies, 0)?;
        self.load_params(&net.params)?;
        Ok(net)
    }

    /// The actors' copy of this checkpoint as a distillation teacher.
    pub fn teacher_policy(&self) -> anyhow::Result<TeacherPolicy> {
        let net = self.network()?;
        let mut params = vec![0.0; net.params.len()];
        net.params.write_flat(&mut params)?;
        Ok(TeacherPolicy {
            agents: self.config.sim.agents,
            config: self.config.sim.clone(),
            per_agent_policies: self.config.mappo.per_agent_policies,
            params,
        })
    }

    /// Copies the parameters into `params`; a missing or differently shaped tensor is an error
    /// naming it.
    pub fn load_params(&self, params: &ParamSet) -> anyhow::Result<()> {
        for (name, var) in params.names().iter().zip(params.vars()) {
            var.set(&self.tensor(&format!("params.{name}"), var.dims())?)?;
        }
        Ok(())
    }

    fn tensor(&self, name: &str, dims: &[usize]) -> anyhow::Result<Tensor> {
        let (shape, data) = self.tensors.get(name).with_context(|| {
            format!(
                "checkpoint {} has no tensor `{name}`: it was made for another network",
                self.path.display()
            )
        })?;
        if shape != dims {
            bail!(
                "checkpoint {}: tensor `{name}` has shape {shape:?}, the network has {dims:?} (a different scenario or network shape)",
                self.path.display()
            );
        }
        Ok(Tensor::from_slice(data, dims, &candle_core::Device::Cpu)?)
    }

    /// Refuses a checkpoint training cannot go on from: a policy export, without optimizer
    /// state.
    pub fn ensure_resumable(&self) -> anyhow::Result<()> {
        if !self.tensors.keys().any(|k| k.starts_with("adam.")) {
            bail!(
                "{} is a policy export without optimizer state: it can be evaluated and rendered; training resumes from a run's checkpoint",
                self.path.display()
            );
        }
        Ok(())
    }

    /// Starts a fresh run's `mappo` from this checkpoint (`--init-from`, fine-tuning): its
    /// parameters, and its value normalizer's statistics when both normalize the same way — the
    /// critic's head predicts values in the normalizer's units, so a critic without its (μ, σ)
    /// would start off by their scale. Optimizers and counters start fresh.
    pub fn initialize(&self, mappo: &mut Mappo) -> anyhow::Result<()> {
        self.load_params(&mappo.net.params)?;
        if mappo.normalizer.kind() == self.state.normalizer_kind {
            mappo.normalizer.restore(self.state.normalizer);
        } else {
            tracing::info!(
                "--init-from {}: its value normalization is {:?}, this run's {:?}: the normalizer starts fresh",
                self.path.display(),
                self.state.normalizer_kind,
                mappo.normalizer.kind()
            );
        }
        Ok(())
    }

    /// Restores networks, optimizers and normalizer into `mappo`.
    pub fn restore(&self, mappo: &mut Mappo) -> anyhow::Result<()> {
        self.ensure_resumable()?;
        self.load_params(&mappo.net.params)?;
        let names: Vec<String> = mappo.net.params.names().to_vec();
        let dims: Vec<Vec<usize>> = mappo
            .net
            .params
            .vars()
            .iter()
            .map(|v| v.dims().to_vec())
            .collect();
        let moments = |which: &str, range: std::ops::Range<usize>| -> anyhow::Result<Vec<Tensor>> {
            range
                .map(|k| self.tensor(&format!("adam.{which}.{}", names[k]), &dims[k]))
                .collect()
        };
        let actors = names.iter().take_while(|n| n.starts_with("actor.")).count();
        let s = &self.state;
        mappo.actor_adam.restore(
            moments("first", 0..actors)?,
            moments("second", 0..actors)?,
            s.adam_steps_actor,
        )?;
        mappo.critic_adam.restore(
            moments("first", actors..names.len())?,
            moments("second", actors..names.len())?,
            s.adam_steps_critic,
        )?;
        if mappo.normalizer.kind() != s.normalizer_kind {
            bail!(
                "checkpoint {}: value normalization {:?}, the run is configured for {:?}",
                self.path.display(),
                s.normalizer_kind,
                mappo.normalizer.kind()
            );
        }
        mappo.normalizer.restore(s.normalizer);
        Ok(())
    }
}

/// Writes the policy of the checkpoint at `from` (a run directory or file) to `to`, without the
/// optimizer state: what `models/` ships.
pub fn export(from: &Path, to: &Path) -> anyhow::Result<()> {
    let ckpt = Checkpoint::load(from)?;
    save(to, &ckpt.network()?, None, &ckpt.state)
}

/// What a policy's network shape depends on in a scenario, for errors about a mismatch:
/// "4 agents, 4 observation slots of 21 floats, 7 actions".
pub fn layout_description(config: &sim::SimConfig) -> String {
    format!(
        "{} agents, {} observation slots of {} floats, {} actions",
        config.agents,
        config.slots(),
        sim::ObsLayout::of(config).width(),
        config.vehicle.actions.len()
    )
}

/// A freshly initialized network for a scenario.
pub fn network_for(
    config: &sim::SimConfig,
    per_agent_policies: bool,
    seed: u64,
) -> anyhow::Result<ActorCritic> {
    let params = sim::WorldParams::new(config.clone())?;
    Ok(ActorCritic::for_scenario(
        &params,
        per_agent_policies,
        seed,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::curriculum::CurriculumPlan;
    use crate::algo::mappo::MappoConfig;
    use crate::run::config::RolloutConfig;
    use rand::SeedableRng;

    fn run_config(sim: sim::SimConfig) -> RunConfig {
        RunConfig {
            seed: 3,
            total_env_steps: 1000,
            checkpoint_every: 1,
            rollout: RolloutConfig::default(),
            curriculum: CurriculumPlan::default(),
            mappo: MappoConfig::default(),
            sim,
            init_from: None,
            teachers: Vec::new(),
            distill: None,
        }
    }

    fn mappo(sim: &sim::SimConfig, seed: u64) -> Mappo {
        Mappo::new(
            MappoConfig::default(),
            network_for(sim, false, seed).unwrap(),
        )
        .unwrap()
    }

    fn state(config: &RunConfig, m: &Mappo) -> TrainerState {
        TrainerState {
            format: FORMAT,
            iteration: 7,
            env_steps: 22_400,
            agent_steps: 89_600,
            policy_version: 7,
            adam_steps_actor: m.actor_adam.steps(),
            adam_steps_critic: m.critic_adam.steps(),
            normalizer_kind: m.normalizer.kind(),
            normalizer: m.normalizer.state(),
            curriculum: Curriculum::new(config.curriculum.clone(), 2),
            rng: rand_pcg::Pcg64Mcg::seed_from_u64(11),
            wall_s: 12.5,
            chunks_dropped: 1,
            chunks_rejected: 0,
            actors: vec![ActorCounts {
                chunks: 4,
                lost: 0,
                respawns: 1,
            }],
            config_toml: config.to_toml().unwrap(),
        }
    }

    /// A fresh network and optimizers saved as a run's checkpoint in a new directory.
    fn saved_run(sim: &sim::SimConfig, name: &str) -> (Mappo, PathBuf) {
        let saved = mappo(sim, 1);
        let dir = temp_dir(name);
        let optimizers = Some((&saved.actor_adam, &saved.critic_adam));
        let state = state(&run_config(sim.clone()), &saved);
        save(&dir.join(FILE_NAME), &saved.net, optimizers, &state).unwrap();
        (saved, dir)
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("relform-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn all_values(ts: &[Tensor]) -> Vec<Vec<f32>> {
        ts.iter().map(|t| values(t).unwrap()).collect()
    }

    #[test]
    fn a_checkpoint_restores_networks_moments_normalizer_and_counters() {
        let sim = sim::SimConfig::default();
        let config = run_config(sim.clone());
        let mut saved = mappo(&sim, 1);
        // Moments and normalizer that are not their initial values.
        let (first, second): (Vec<Tensor>, Vec<Tensor>) = saved
            .net
            .params
            .vars()
            .iter()
            .map(|v| {
                (
                    v.as_tensor().affine(0.5, 0.1).unwrap(),
                    v.as_tensor().sqr().unwrap(),
                )
            })
            .unzip();
        let actors = saved
            .net
            .params
            .names()
            .iter()
            .filter(|n| n.starts_with("actor."))
            .count();
        saved
            .actor_adam
            .restore(first[..actors].to_vec(), second[..actors].to_vec(), 5)
            .unwrap();
        saved
            .critic_adam
            .restore(first[actors..].to_vec(), second[actors..].to_vec(), 6)
            .unwrap();
        let head = (
            saved.net.params.var("critic.head.weight").unwrap().clone(),
            saved.net.params.var("critic.head.bias").unwrap().clone(),
        );
        saved
            .normalizer
            .update(&[3.0, 9.0, -4.0], &[(&head.0, &head.1)])
            .unwrap();
        let dir = temp_dir("roundtrip");
        let path = dir.join(FILE_NAME);
        let written = state(&config, &saved);
        save(
            &path,
            &saved.net,
            Some((&saved.actor_adam, &saved.critic_adam)),
            &written,
        )
        .unwrap();
        assert!(!dir.join(format!(".{FILE_NAME}.partial")).exists());

        let ckpt = Checkpoint::load(&dir).unwrap();
        let mut restored = mappo(&sim, 2);
        ckpt.restore(&mut restored).unwrap();
        let flat = |m: &Mappo| {
            let mut v = vec![0.0; m.net.params.len()];
            m.net.params.write_flat(&mut v).unwrap();
            v
        };
        assert_eq!(flat(&saved), flat(&restored));
        for (a, b) in [
            (&saved.actor_adam, &restored.actor_adam),
            (&saved.critic_adam, &restored.critic_adam),
        ] {
            assert_eq!(all_values(a.moments().0), all_values(b.moments().0));
            assert_eq!(all_values(a.moments().1), all_values(b.moments().1));
            assert_eq!(a.steps(), b.steps());
        }
        assert_eq!(saved.normalizer.state(), restored.normalizer.state());
        assert_eq!(ckpt.state.env_steps, 22_400);
        assert_eq!(ckpt.state.curriculum.level, 2);
        assert_eq!(ckpt.config, config);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_fine_tuning_run_starts_from_the_parameters_and_the_value_normalizer() {
        let sim = sim::SimConfig::default();
        let mut saved = mappo(&sim, 1);
        saved.normalizer.restore(NormalizerState {
            mean: -40.0,
            mean_sq: 2000.0,
            debias: 0.9,
        });
        let dir = temp_dir("init-from");
        let state = state(&run_config(sim.clone()), &saved);
        save(&dir.join(FILE_NAME), &saved.net, None, &state).unwrap();
        let mut fresh = mappo(&sim, 2);
        Checkpoint::load(&dir)
            .unwrap()
            .initialize(&mut fresh)
            .unwrap();
        assert_eq!(fresh.normalizer.stats(), saved.normalizer.stats());
        assert_eq!(
            all_values(
                &fresh
                    .net
                    .params
                    .vars()
                    .iter()
                    .map(|v| v.as_tensor().clone())
                    .collect::<Vec<_>>()
            ),
            all_values(
                &saved
                    .net
                    .params
                    .vars()
                    .iter()
                    .map(|v| v.as_tensor().clone())
                    .collect::<Vec<_>>()
            )
        );
        assert_eq!(fresh.actor_adam.steps(), 0, "the optimizer starts fresh");
    }

    #[test]
    fn a_checkpoint_with_a_non_finite_weight_is_refused_naming_the_tensor() {
        let sim = sim::SimConfig::default();
        let saved = mappo(&sim, 1);
        let (name, var) = (&saved.net.params.names()[0], &saved.net.params.vars()[0]);
        let poisoned = var.as_tensor().affine(0.0, f64::NAN).unwrap();
        var.set(&poisoned).unwrap();
        let dir = temp_dir("nan");
        let state = state(&run_config(sim.clone()), &saved);
        save(&dir.join(FILE_NAME), &saved.net, None, &state).unwrap();
        let err = format!("{:#}", Checkpoint::load(&dir).err().expect("refused"));
        assert!(
            err.contains(&format!("params.{name}")) && err.contains("not finite"),
            "{err}"
        );
    }

    #[test]
    fn a_checkpoint_of_another_network_shape_is_refused_naming_the_tensor() {
        let sim = sim::SimConfig::default();
        let (_, dir) = saved_run(&sim, "mismatch");
        let mut other_sim = sim.clone();
        other_sim.agents = 5;
        let err = Checkpoint::load(&dir)
            .unwrap()
            .restore(&mut mappo(&other_sim, 1))
            .unwrap_err();
        let text = format!("{err:#}");
        assert!(
            text.contains("actor.input_norm.weight") && text.contains("shape"),
            "{text}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_policy_export_evaluates_but_does_not_resume() {
        let sim = sim::SimConfig::default();
        let (saved, dir) = saved_run(&sim, "export");
        let model = dir.join("model.safetensors");
        export(&dir, &model).unwrap();
        let (run_bytes, model_bytes) = (
            std::fs::metadata(dir.join(FILE_NAME)).unwrap().len(),
            std::fs::metadata(&model).unwrap().len(),
        );
        assert!(2 * model_bytes < run_bytes, "{model_bytes} vs {run_bytes}");
        let exported = Checkpoint::load(&model).unwrap();
        let mut a = vec![0.0; saved.net.params.len()];
        let mut b = a.clone();
        saved.net.params.write_flat(&mut a).unwrap();
        exported
            .network()
            .unwrap()
            .params
            .write_flat(&mut b)
            .unwrap();
        assert_eq!(a, b);
        let err = exported
            .restore(&mut mappo(&sim, 2))
            .unwrap_err()
            .to_string();
        assert!(err.contains("policy export"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Writes `saved` as a checkpoint of `format` whose configuration is `config_toml`.
    fn saved_as(saved: &Mappo, format: u32, config_toml: String, name: &str) -> PathBuf {
        let sim = sim::SimConfig::default();
        let mut state = state(&run_config(sim), saved);
        state.format = format;
        state.config_toml = config_toml;
        let path = temp_dir(name).join(FILE_NAME);
        save(&path, &saved.net, None, &state).unwrap();
        path
    }

    #[test]
    fn a_format_1_checkpoint_reads_the_keys_it_omits_as_the_defaults_of_its_time() {
        // As the shipped models were written: the reward and MAPPO tables hold only some keys.
        let saved = mappo(&sim::SimConfig::default(), 1);
        let mut config: toml::Table =
            toml::from_str(&run_config(sim::SimConfig::default()).to_toml().unwrap()).unwrap();
        let reward = config["sim"]["reward"].as_table().unwrap().clone();
        config["sim"].as_table_mut().unwrap().insert(
            "reward".into(),
            toml::toml! { alpha = 1.0 shared = false }.into(),
        );
        config["mappo"]
            .as_table_mut()
            .unwrap()
            .remove("linear_lr_decay");
        config["mappo"]
            .as_table_mut()
            .unwrap()
            .remove("minibatches");
        config["mappo"].as_table_mut().unwrap().remove("adam");
        assert!(reward.len() > 2, "the full table has more keys: {reward:?}");
        let sparse = toml::to_string(&config).unwrap();

        let path = saved_as(&saved, 1, sparse.clone(), "format1");
        let loaded = Checkpoint::load(&path).unwrap().config;
        let paper = sim::config::RewardConfig::paper();
        let expected = sim::config::RewardConfig {
            alpha: 1.0,
            shared: false,
            ..paper
        };
        assert_eq!(loaded.sim.reward, expected);
        assert_eq!(loaded.mappo, MappoConfig::reference());
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();

        // Format 2 means today's defaults where it is silent; other formats are refused.
        let path = saved_as(&saved, 2, sparse.clone(), "format2");
        let loaded = Checkpoint::load(&path).unwrap().config;
        assert_eq!(
            loaded.sim.reward.cruise_fraction,
            sim::config::RewardConfig::default().cruise_fraction
        );
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        let path = saved_as(&saved, FORMAT + 1, sparse, "format3");
        let err = format!("{:#}", Checkpoint::load(&path).err().unwrap());
        assert!(err.contains(&format!("format {}", FORMAT + 1)), "{err}");
        std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
    }

    #[test]
    fn a_cruise_speed_in_m_per_s_of_formats_1_and_2_reads_as_a_fraction_of_v_max() {
        // A 0.2 m/s cruise under v_max = 0.4 m/s is half of it; the paper's inf stays inf, and
        // so does a cruise beyond v_max (the old default's 0.9 m/s for a car), which paid alike
        // at every reachable speed.
        let saved = mappo(&sim::SimConfig::default(), 1);
        for (format, cruise_speed, fraction) in [
            (1, "0.2", 0.5),
            (2, "0.2", 0.5),
            (2, "inf", f32::INFINITY),
            (2, "0.9", f32::INFINITY),
        ] {
            let mut config: toml::Table =
                toml::from_str(&run_config(sim::SimConfig::default()).to_toml().unwrap()).unwrap();
            let sim = config["sim"].as_table_mut().unwrap();
            sim["vehicle"]
                .as_table_mut()
                .unwrap()
                .insert("v_max".into(), 0.4.into());
            let reward = sim["reward"].as_table_mut().unwrap();
            reward.remove("cruise_fraction");
            let written = toml::to_string(&config).unwrap().replace(
                "[sim.reward]\n",
                &format!("[sim.reward]\ncruise_speed = {cruise_speed}\n"),
            );
            let path = saved_as(
                &saved,
                format,
                written,
                &format!("cruise{format}{cruise_speed}"),
            );
            let loaded = Checkpoint::load(&path).unwrap().config;
            assert_eq!(
                loaded.sim.reward.cruise_fraction, fraction,
                "format {format}, {cruise_speed} m/s"
            );
            std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        }
    }

    /// `sim`'s run configuration as TOML with `key` of the table at `path` set to `value`, or
    /// left out: a file as a version that had or lacked the key wrote it.
    fn written_with(
        sim: sim::SimConfig,
        path: &[&str],
        key: &str,
        value: Option<impl Into<toml::Value>>,
    ) -> String {
        let mut config: toml::Table = toml::from_str(&run_config(sim).to_toml().unwrap()).unwrap();
        let table = path.iter().fold(&mut config, |table, name| {
            table[*name].as_table_mut().unwrap()
        });
        match value {
            Some(value) => table.insert(key.into(), value.into()),
            None => table.remove(key),
        };
        toml::to_string(&config).unwrap()
    }

    #[test]
    fn formats_1_to_3_read_without_the_team_destination_unless_they_name_it() {
        let saved = mappo(&sim::SimConfig::default(), 1);
        let written = |sim: sim::SimConfig, observation: Option<toml::Table>| {
            written_with(sim, &["sim"], "observation", observation)
        };
        let order_only = toml::toml! { neighbour_order = "by_index" };
        let naming_it = toml::toml! { team_destination = true };
        let leader_follower = sim::SimConfig::from_toml_str(
            include_str!("../../../configs/leader-follower.toml"),
            "configs/leader-follower.toml",
        )
        .unwrap();
        for (format, sim, observation, expected) in [
            (
                1,
                sim::SimConfig::default(),
                Some(order_only.clone()),
                false,
            ),
            (2, sim::SimConfig::default(), None, false),
            (
                3,
                sim::SimConfig::default(),
                Some(order_only.clone()),
                false,
            ),
            (3, sim::SimConfig::default(), None, false),
            (3, sim::SimConfig::default(), Some(naming_it), true),
            // A leader-follower run of before is read, not refused for a block it never had.
            (3, leader_follower, Some(order_only.clone()), false),
            (
                FORMAT,
                sim::SimConfig::default(),
                Some(order_only.clone()),
                true,
            ),
        ] {
            let text = written(sim, observation.clone());
            let path = saved_as(&saved, format, text, &format!("teamdest{format}"));
            let loaded = Checkpoint::load(&path)
                .unwrap_or_else(|e| panic!("format {format}, {observation:?}: {e:#}"))
                .config;
            assert_eq!(
                loaded.sim.observation.team_destination, expected,
                "format {format}, [sim.observation] {observation:?}"
            );
            std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        }
    }

    #[test]
    fn formats_1_to_5_read_in_index_order_unless_they_name_the_order() {
        use sim::config::NeighbourOrder;
        let saved = mappo(&sim::SimConfig::default(), 1);
        let written = |order: Option<&str>| {
            written_with(
                sim::SimConfig::default(),
                &["sim", "observation"],
                "neighbour_order",
                order,
            )
        };
        for (format, order, expected) in [
            (4, None, NeighbourOrder::ByIndex),
            (5, None, NeighbourOrder::ByIndex),
            (5, Some("packed"), NeighbourOrder::Packed),
            (FORMAT, None, NeighbourOrder::default()),
            (FORMAT, Some("by_index"), NeighbourOrder::ByIndex),
        ] {
            let path = saved_as(&saved, format, written(order), &format!("order{format}"));
            let loaded = Checkpoint::load(&path)
                .unwrap_or_else(|e| panic!("format {format}, {order:?}: {e:#}"))
                .config;
            assert_eq!(
                loaded.sim.observation.neighbour_order, expected,
                "format {format}, neighbour_order {order:?}"
            );
            std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        }
        assert_eq!(NeighbourOrder::default(), NeighbourOrder::ByRange);
    }

    #[test]
    fn formats_1_to_4_read_without_the_obstacle_clearance_unless_they_name_it() {
        let saved = mappo(&sim::SimConfig::default(), 1);
        let written = |clearance: Option<toml::Table>| {
            written_with(
                sim::SimConfig::default(),
                &["sim", "reward"],
                "clearance",
                clearance,
            )
        };
        let agents_only = toml::toml! { agent_agent = 0.05 };
        let naming_it = toml::toml! { agent_obstacle = 0.2 };
        let default = sim::config::Clearances::default().agent_obstacle;
        for (format, clearance, expected) in [
            (1, None, 0.0),
            (3, None, 0.0),
            (4, None, 0.0),
            (4, Some(agents_only.clone()), 0.0),
            (4, Some(naming_it.clone()), 0.2),
            (FORMAT, None, default),
            (FORMAT, Some(agents_only), default),
            (FORMAT, Some(naming_it), 0.2),
        ] {
            let path = saved_as(
                &saved,
                format,
                written(clearance.clone()),
                &format!("clearance{format}"),
            );
            let loaded = Checkpoint::load(&path)
                .unwrap_or_else(|e| panic!("format {format}, {clearance:?}: {e:#}"))
                .config;
            assert_eq!(
                loaded.sim.reward.clearance.agent_obstacle, expected,
                "format {format}, [sim.reward.clearance] {clearance:?}"
            );
            std::fs::remove_dir_all(path.parent().unwrap()).unwrap();
        }
    }

    #[test]
    fn garbage_and_missing_files_are_clear_errors() {
        let dir = temp_dir("garbage");
        let path = dir.join(FILE_NAME);
        std::fs::write(&path, b"not a checkpoint").unwrap();
        let text = format!("{:#}", Checkpoint::load(&path).err().unwrap());
        assert!(text.contains(&path.display().to_string()), "{text}");
        let text = format!("{:#}", Checkpoint::load(&dir.join("none")).err().unwrap());
        assert!(text.contains("reading checkpoint"), "{text}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
