//! Actor hosts on other machines, over Zenoh (docs/DISTRIBUTED.md).
//!
//! Inside each host the actors write chunks into that host's iceoryx2 services as always; one
//! bridge process per actor host (`relform actors --connect`, [`crate::run::actor_host`])
//! forwards them to the learner over one authenticated Zenoh session, and the learner's weights
//! and control state back. This module holds what both ends share — the key expressions, the
//! session configuration, the credentials, the join handshake — and the learner's end,
//! [`RemoteActors`], which [`crate::run::transport::Transport`] drains beside shared memory.
//!
//! What keeps a chunk from being lost or doubled across a link that fails:
//!
//! - every chunk carries (host incarnation, slot, link sequence) ([`shm_schema::wire`]); the
//!   learner answers each one it has dealt with — admitted, refused or dropped as stale — with
//!   an acknowledgement, and the bridge keeps a copy of every chunk until it is acknowledged;
//! - after a reconnection the bridge joins again and sends every unacknowledged chunk again; the
//!   learner takes a link sequence it has already dealt with as a duplicate (counted, dropped,
//!   acknowledged again) and counts any skipped one as a gap;
//! - at most [`TransportSettings::buffer_per_actor`](crate::run::transport::TransportSettings)
//!   chunks per slot are unacknowledged, and the learner's receive queue holds all of them, so
//!   Zenoh's blocking congestion control never has to close the session for a learner that is
//!   busy training (Zenoh closes a session whose blocked send waits more than 5 s);
//! - a host is expected in an iteration while its liveliness token lives; Zenoh drops the token
//!   when the session's lease ([`LEASE`]) expires, and the learner then goes on with the others.
//!
//! Authentication is Zenoh's user/password (an HMAC challenge: the password never crosses the
//! link); the traffic itself is not encrypted. A peer that does not authenticate is refused by
//! Zenoh in its handshake; relform logs the refusal (`RefusalLog`).
//!
//! Zenoh is the `remote` cargo feature of this crate, on by default; a build without it (the
//! Python package's) refuses `--listen` by name.

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;

use shm_schema::rollout_chunk::ChunkHeader;
use shm_schema::wire::AlignedBytes;

#[cfg(feature = "remote")]
mod link;
#[cfg(feature = "remote")]
pub use link::{RefusalLog, RemoteActors, host_config, learner_config, put, zenoh_error};
#[cfg(not(feature = "remote"))]
mod unavailable;
#[cfg(not(feature = "remote"))]
pub use unavailable::RemoteActors;

/// A session whose peer has been silent this long is closed (and its host's token dropped).
/// Zenoh's default is 10 s; 3 s lets the learner go on sooner after a link fails.
pub const LEASE: Duration = Duration::from_secs(3);
/// How long a bridge waits for the learner at each try to connect, and for a join's answer.
pub const CONNECT_TRY: Duration = Duration::from_secs(10);

/// The key expressions, all under `relform/`.
pub mod keys {
    /// The learner's liveliness token.
    pub const LEARNER: &str = "relform/learner";
    /// The learner's join queryable.
    pub const JOIN: &str = "relform/join";
    /// Weights, learner → hosts.
    pub const WEIGHTS: &str = "relform/weights";
    /// Control state, learner → hosts.
    pub const CONTROL: &str = "relform/control";
    /// Every host's liveliness token.
    pub const HOSTS: &str = "relform/hosts/*";
    /// Every host's chunks.
    pub const CHUNKS: &str = "relform/chunks/*";

    /// Host `host`'s liveliness token.
    pub fn host(host: &str) -> String {
        format!("relform/hosts/{host}")
    }
    /// Host `host`'s chunks, host → learner.
    pub fn chunks(host: &str) -> String {
        format!("relform/chunks/{host}")
    }
    /// Acknowledgements of host `host`'s chunks, learner → host.
    pub fn acks(host: &str) -> String {
        format!("relform/acks/{host}")
    }
    /// The host named by the last segment of `key`.
    pub fn host_of(key: &str) -> &str {
        key.rsplit('/').next().unwrap_or(key)
    }
}

/// Refuses a host name that cannot be one segment of a key expression.
pub fn check_host_name(host: &str) -> anyhow::Result<()> {
    let ok = !host.is_empty()
        && host.len() <= 64
        && host
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if !ok {
        bail!(
            "--host {host:?}: a host name is 1 to 64 ASCII letters, digits, '-', '_' or '.' (it names the host in the learner's log and metrics)"
        );
    }
    Ok(())
}

/// This machine's host name, as a default `--host`.
pub fn machine_host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| check_host_name(s).is_ok())
        .unwrap_or_else(|| "actor-host".to_string())
}

/// A run's credentials: one user and password, in Zenoh's dictionary format (`user:password`,
/// one line), so the learner hands the same file to Zenoh as its dictionary.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Credentials {
    pub user: String,
    pub password: String,
}

impl Credentials {
    /// New credentials from the kernel's random source, written to `path` (readable by its
    /// owner only; its directory made if missing); an existing file is not overwritten.
    pub fn create(path: &Path) -> anyhow::Result<Credentials> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let hex = |bytes: &[u8]| bytes.iter().map(|b| format!("{b:02x}")).collect::<String>();
        let mut random = [0u8; 36];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut f| f.read_exact(&mut random))
            .context("reading /dev/urandom")?;
        let credentials = Credentials {
            user: format!("relform-{}", hex(&random[..4])),
            password: hex(&random[4..]),
        };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .with_context(|| {
                format!(
                    "creating {} (an existing credentials file is never overwritten)",
                    path.display()
                )
            })?;
        writeln!(file, "{}:{}", credentials.user, credentials.password)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(credentials)
    }

    /// The credentials in `path`.
    pub fn read(path: &Path) -> anyhow::Result<Credentials> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the credentials file {}", path.display()))?;
        let line = text.trim();
        match line.split_once(':') {
            Some((user, password))
                if !user.is_empty() && !password.is_empty() && !line.contains('\n') =>
            {
                Ok(Credentials {
                    user: user.to_string(),
                    password: password.to_string(),
                })
            }
            _ => bail!(
                "{}: not a relform credentials file (one line `user:password`; `relform credentials FILE` makes one)",
                path.display()
            ),
        }
    }
}

/// A host's request to take part in the run.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoinRequest {
    pub schema_version: u32,
    pub host: String,
    /// Chosen by the bridge at its start.
    pub incarnation: u64,
    /// Actor processes it runs.
    pub actors: usize,
    /// What the host's user expects each actor to step (`--envs-per-actor`); the learner refuses
    /// the host if its run splits its environments otherwise.
    pub envs_per_actor: Option<usize>,
}

/// The learner's answer: everything the host's actors need.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JoinReply {
    /// This learner session's run id (a learner that restarts has a new one).
    pub run_id: u64,
    /// The host's actors are the run's slots `first_slot..first_slot + actors`.
    pub first_slot: u32,
    /// The actors' launch ([`crate::run::launch::ActorLaunch`] as JSON).
    pub launch_json: String,
    /// Every chunk dimension ([`shm_schema::rollout_chunk::ChunkDims::to_array`]).
    pub dims: [u32; 9],
    pub params: usize,
    pub normalizer: usize,
    pub buffer_per_actor: usize,
}

/// An acknowledgement: the learner has dealt with this chunk.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ack {
    pub incarnation: u64,
    pub slot: u32,
    pub link_sequence: u64,
}

/// The learner's remote side, as `relform train --listen` configures it.
#[derive(Debug, Clone)]
pub struct RemoteSettings {
    /// The Zenoh endpoint to listen on (`tcp/ADDRESS:PORT`).
    pub listen: String,
    /// The run's credentials file (`relform credentials`).
    pub credentials: PathBuf,
    /// Actor slots held by remote hosts, after the local ones.
    pub slots: usize,
    /// The launch every actor shares, as JSON.
    pub launch_json: String,
    /// Chunks each slot contributes to an iteration.
    pub chunks_per_slot: usize,
}

/// What one remote host delivered, over the run (docs/METRICS.md `remote_hosts`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct HostCounts {
    /// Chunks admitted into a batch.
    pub chunks: u64,
    /// Link sequence numbers skipped: chunks the host sent that never arrived.
    pub gaps: u64,
    /// Chunks that arrived again after a reconnection (dropped, not admitted twice).
    pub duplicates: u64,
    /// Chunks refused by validation.
    pub rejected: u64,
    /// Chunks dropped for a policy too stale.
    pub stale: u64,
    /// Times it joined (the first time and after each reconnection or restart).
    pub joins: u64,
    /// Times it went away (its session's lease expired or its bridge ended).
    pub departures: u64,
}

/// A host's state at the learner (in each metrics line, docs/METRICS.md `remote_hosts`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostState {
    pub first_slot: u32,
    pub actors: u32,
    /// Its liveliness token is there: the learner expects its chunks.
    pub live: bool,
    #[serde(flatten)]
    pub counts: HostCounts,
    #[serde(skip)]
    incarnation: u64,
    /// Per slot, the next link sequence expected.
    #[serde(skip)]
    next_link: Vec<u64>,
}

/// What [`RemoteActors::next_chunk`] tells of a slot.
pub enum SlotEvent {
    /// A chunk of it was admitted.
    Admitted,
    /// This many of its link sequence numbers were skipped.
    Skipped(u64),
}

/// A remote chunk the learner admitted.
pub struct RemoteChunk {
    pub header: ChunkHeader,
    pub payload: AlignedBytes,
}
