//! Training metrics: one JSON object per iteration in `RUN_DIR/metrics.jsonl`, with the fixed
//! names documented in `docs/METRICS.md`, and the same numbers as TensorBoard scalars
//! ([`crate::run::tensorboard`]).

use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;

use shm_schema::rollout_chunk::EpisodeRecord;

use crate::algo::mappo::UpdateTiming;
use crate::run::tensorboard::EventWriter;
use crate::run::transport::ActorCounts;

/// Means over the episodes that finished in one iteration (all `None` when none did).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub episodes: u64,
    pub episode_return: Option<f64>,
    pub return_form: Option<f64>,
    pub return_navi: Option<f64>,
    pub return_avoid: Option<f64>,
    pub formation_error_mean: Option<f64>,
    pub formation_error_second_half: Option<f64>,
    pub formation_error_final: Option<f64>,
    pub collisions_per_episode: Option<f64>,
    pub collision_free_rate: Option<f64>,
    /// Share of episodes whose r_avoid paid for nothing: no collision, and no body within
    /// `reward.clearance` either (the collision-free rate where the clearance is 0).
    pub clearance_kept_rate: Option<f64>,
    pub arrival_rate: Option<f64>,
    pub progress_mps: Option<f64>,
    pub episode_length: Option<f64>,
}

impl EpisodeMetrics {
    pub fn of(records: &[EpisodeRecord]) -> Self {
        let n = records.len();
        let mean = |f: &dyn Fn(&EpisodeRecord) -> f64| {
            (n > 0).then(|| records.iter().map(f).sum::<f64>() / n as f64)
        };
        EpisodeMetrics {
            episodes: n as u64,
            episode_return: mean(&|r| r.return_total),
            return_form: mean(&|r| r.return_form),
            return_navi: mean(&|r| r.return_navi),
            return_avoid: mean(&|r| r.return_avoid),
            formation_error_mean: mean(&|r| r.mean_formation_error_normalized),
            formation_error_second_half: mean(&|r| r.second_half_formation_error_normalized),
            formation_error_final: mean(&|r| r.final_formation_error_normalized),
            collisions_per_episode: mean(&|r| r.collisions as f64),
            collision_free_rate: mean(&|r| (r.collisions == 0) as u8 as f64),
            // r_avoid is −(bodies within the clearance) ≤ 0 every step, so its sum is 0
            // exactly when no step paid.
            clearance_kept_rate: mean(&|r| (r.return_avoid == 0.0) as u8 as f64),
            arrival_rate: mean(&|r| r.arrived as f64),
            progress_mps: mean(&|r| r.mean_progress_mps),
            episode_length: mean(&|r| r.length as f64),
        }
    }
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct IterationMetrics {
    pub iteration: u64,
    pub env_steps: u64,
    pub agent_steps: u64,
    pub wall_s: f64,
    /// Env steps per second over this iteration (collection and update).
    pub sps: f64,
    pub level: usize,
    pub policy_version: u64,
    #[serde(flatten)]
    pub episodes: EpisodeMetrics,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub learning_rate: f64,
    pub grad_norm_actor: f64,
    pub grad_norm_critic: f64,
    pub popart_mean: f64,
    pub popart_std: f64,
    /// Newest policy version minus the oldest version in the batch.
    pub policy_lag: u64,
    /// Chunks dropped for staleness, and refused by validation, over the run so far.
    pub chunks_dropped: u64,
    pub chunks_rejected: u64,
    /// What each actor slot delivered over the run so far: chunks received, chunks lost (gaps
    /// in its sequence numbers), restarts.
    #[serde(default)]
    pub actors: Vec<ActorCounts>,
    /// Chunks of this iteration's batch that came from remote hosts (runs with remote hosts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remote_chunks: Option<u64>,
    /// Every remote host of this learner session, by name.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub remote_hosts: std::collections::BTreeMap<String, crate::run::remote::HostState>,
    /// Seconds of this iteration spent waiting for chunks, and in the update.
    pub collect_s: f64,
    pub update_s: f64,
    /// Agent samples per second through one full pass of actor and critic: forward, backward,
    /// gradient clip and Adam (the update's epochs, without its preparation).
    #[serde(default)]
    pub learner_samples_per_s: f64,
    /// The update's time by phase.
    #[serde(flatten)]
    pub timing: UpdateTiming,
}

/// Appends lines to a run's metrics file, and their scalars to the run's event file.
pub struct MetricsWriter {
    file: std::io::BufWriter<std::fs::File>,
    events: EventWriter,
}

impl MetricsWriter {
    /// Opens `path` for appending, first dropping every line after iteration `keep_through`
    /// (those of an interrupted run past its last checkpoint, which the resumed run redoes). The
    /// shortened file replaces the old one atomically; a line that does not parse (the torn last
    /// line of a killed run) is dropped and counted in the log. The event file beside it is
    /// written anew from the kept lines.
    pub fn open(path: &Path, keep_through: u64) -> anyhow::Result<Self> {
        let (mut kept, mut kept_lines, mut unreadable) = (Vec::new(), Vec::new(), Vec::new());
        if let Ok(bytes) = std::fs::read(path) {
            for (k, line) in bytes.split(|&b| b == b'\n').enumerate() {
                if line.iter().all(u8::is_ascii_whitespace) {
                    continue;
                }
                match serde_json::from_slice::<IterationMetrics>(line) {
                    Ok(m) if m.iteration <= keep_through => {
                        kept.extend_from_slice(line);
                        kept.push(b'\n');
                        let (steps, wall) = (m.env_steps, m.wall_s);
                        kept_lines.push((m, steps, wall));
                    }
                    Ok(_) => {}
                    Err(_) => unreadable.push(k + 1),
                }
            }
        }
        if !unreadable.is_empty() {
            tracing::warn!(
                lines = ?unreadable,
                path = %path.display(),
                "dropped unreadable metrics lines; every other line is kept"
            );
        }
        crate::run::checkpoint::write_atomically(path, &kept)?;
        let file = std::fs::OpenOptions::new().append(true).open(path)?;
        let run_dir = path.parent().unwrap_or(Path::new("."));
        Ok(MetricsWriter {
            file: std::io::BufWriter::new(file),
            events: EventWriter::create(run_dir, &kept_lines)?,
        })
    }

    pub fn write(&mut self, m: &IterationMetrics) -> anyhow::Result<()> {
        serde_json::to_writer(&mut self.file, m)?;
        self.file.write_all(b"\n")?;
        self.file.flush()?;
        self.events.append(m, m.env_steps)
    }
}

/// Every line of a metrics file, in order.
pub fn read(path: &Path) -> anyhow::Result<Vec<IterationMetrics>> {
    json_lines(path)
}

/// Every record of a JSON-lines file, in order. The last line may be torn (a run killed while
/// writing it): it is skipped with a warning. Any other line that does not parse is an error
/// naming it.
pub fn json_lines<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    let bytes =
        std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    let lines: Vec<(usize, &[u8])> = bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .filter(|(_, l)| !l.iter().all(u8::is_ascii_whitespace))
        .collect();
    let mut records = Vec::with_capacity(lines.len());
    for (n, &(k, line)) in lines.iter().enumerate() {
        match serde_json::from_slice(line) {
            Ok(record) => records.push(record),
            Err(e) if n + 1 == lines.len() && !bytes.ends_with(b"\n") => {
                tracing::warn!(line = k + 1, path = %path.display(), "skipped a torn last line: {e}");
            }
            Err(e) => anyhow::bail!("{} line {}: {e}", path.display(), k + 1),
        }
    }
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("relform-metrics-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("metrics.jsonl")
    }

    fn line(iteration: u64) -> Vec<u8> {
        let m = IterationMetrics {
            iteration,
            ..IterationMetrics::default()
        };
        let mut bytes = serde_json::to_vec(&m).unwrap();
        bytes.push(b'\n');
        bytes
    }

    #[test]
    fn a_bad_line_in_the_middle_loses_only_itself_on_resume() {
        let path = scratch("resume");
        let mut bytes: Vec<u8> = (1..=8).flat_map(line).collect();
        bytes.extend_from_slice(b"\xff\xfe not json\n");
        bytes.extend((9..=50).flat_map(line));
        std::fs::write(&path, &bytes).unwrap();
        drop(MetricsWriter::open(&path, 50).unwrap());
        let kept = read(&path).unwrap();
        assert_eq!(kept.len(), 50);
        assert_eq!(kept.last().unwrap().iteration, 50);
        // Past the checkpoint's iteration the lines go: the resumed run redoes them.
        drop(MetricsWriter::open(&path, 30).unwrap());
        assert_eq!(read(&path).unwrap().len(), 30);
    }

    #[test]
    fn a_torn_last_line_is_skipped_and_a_bad_middle_line_named() {
        let path = scratch("torn");
        let mut bytes: Vec<u8> = (1..=3).flat_map(line).collect();
        bytes.extend_from_slice(b"{\"iteration\": 4, \"env_st");
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(read(&path).unwrap().len(), 3);
        bytes.extend_from_slice(b"\n");
        bytes.extend(line(5));
        std::fs::write(&path, &bytes).unwrap();
        let err = read(&path).unwrap_err().to_string();
        assert!(err.contains("line 4"), "{err}");
    }
}
