//! Actor hosts on other machines, over Zenoh (docs/DISTRIBUTED.md; DESIGN.md "Data flow").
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
//! Zenoh in its handshake; relform logs the refusal ([`RefusalLog`]).

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};

use shm_schema::rollout_chunk::{ChunkDims, ChunkHeader};
use shm_schema::wire::{self, AlignedBytes};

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
    /// owner only); an existing file is not overwritten.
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

/// Refuses an endpoint this build cannot use.
fn check_endpoint(flag: &str, endpoint: &str) -> anyhow::Result<()> {
    if !endpoint.starts_with("tcp/") || !endpoint[4..].contains(':') {
        bail!(
            "{flag} {endpoint:?}: give a TCP endpoint, tcp/ADDRESS:PORT (the only Zenoh transport relform builds in)"
        );
    }
    Ok(())
}

/// What every relform session sets: no discovery of other Zenoh nodes (scouting), and the lease.
fn base_config(mode: &str) -> anyhow::Result<zenoh::Config> {
    let mut config = zenoh::Config::default();
    let lease = LEASE.as_millis().to_string();
    for (key, value) in [
        ("mode", format!("\"{mode}\"")),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("transport/link/tx/lease", lease),
        ("transport/link/tx/keep_alive", "4".into()),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("Zenoh configuration {key} = {value}: {e}"))?;
    }
    Ok(config)
}

/// The learner's session: listens on `listen` (nowhere else), accepts only peers that log in
/// with the credentials in `credentials`.
pub fn learner_config(listen: &str, credentials: &Path) -> anyhow::Result<zenoh::Config> {
    check_endpoint("--listen", listen)?;
    let mine = Credentials::read(credentials)?;
    // A router: the mode Zenoh's clients connect to.
    let mut config = base_config("router")?;
    for (key, value) in [
        ("listen/endpoints", serde_json::to_string(&[listen])?),
        ("connect/endpoints", "[]".into()),
        (
            "transport/auth/usrpwd/dictionary_file",
            serde_json::to_string(&credentials.display().to_string())?,
        ),
        (
            "transport/auth/usrpwd/user",
            serde_json::to_string(&mine.user)?,
        ),
        (
            "transport/auth/usrpwd/password",
            serde_json::to_string(&mine.password)?,
        ),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("Zenoh configuration {key}: {e}"))?;
    }
    Ok(config)
}

/// An actor host's session: a client of the learner at `connect`, listening nowhere.
pub fn host_config(connect: &str, credentials: &Credentials) -> anyhow::Result<zenoh::Config> {
    check_endpoint("--connect", connect)?;
    let mut config = base_config("client")?;
    for (key, value) in [
        ("connect/endpoints", serde_json::to_string(&[connect])?),
        ("listen/endpoints", "[]".into()),
        ("connect/timeout_ms", CONNECT_TRY.as_millis().to_string()),
        (
            "transport/auth/usrpwd/user",
            serde_json::to_string(&credentials.user)?,
        ),
        (
            "transport/auth/usrpwd/password",
            serde_json::to_string(&credentials.password)?,
        ),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("Zenoh configuration {key}: {e}"))?;
    }
    Ok(config)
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
    /// Every chunk dimension, in [`ChunkDims`] field order.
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

pub fn dims_to_array(d: &ChunkDims) -> [u32; 9] {
    [
        d.steps,
        d.envs,
        d.slots,
        d.obs_width,
        d.shared_width,
        d.actions,
        d.hidden,
        d.max_episodes,
        d.flags,
    ]
}

pub fn dims_from_array(a: [u32; 9]) -> ChunkDims {
    let [
        steps,
        envs,
        slots,
        obs_width,
        shared_width,
        actions,
        hidden,
        max_episodes,
        flags,
    ] = a;
    ChunkDims {
        steps,
        envs,
        slots,
        obs_width,
        shared_width,
        actions,
        hidden,
        max_episodes,
        flags,
    }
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

/// The learner's end: a Zenoh session listening for actor hosts.
pub struct RemoteActors {
    settings: RemoteSettings,
    /// The first remote slot (the local actors hold the ones before).
    first_slot: usize,
    reply: JoinReply,
    session: zenoh::Session,
    _token: LivelinessToken,
    joins: Queryable<FifoChannelHandler<Query>>,
    chunks: Subscriber<FifoChannelHandler<Sample>>,
    host_tokens: Subscriber<FifoChannelHandler<Sample>>,
    last_weights: Option<Vec<u8>>,
    last_control: Option<Vec<u8>>,
    hosts: BTreeMap<String, HostState>,
}

impl RemoteActors {
    /// Opens the learner's session on `settings.listen`. Its remote slots are
    /// `first_slot..first_slot + settings.slots`.
    pub fn open(
        settings: RemoteSettings,
        first_slot: usize,
        run_id: u64,
        dims: &ChunkDims,
        params: usize,
        normalizer: usize,
        buffer_per_actor: usize,
    ) -> anyhow::Result<RemoteActors> {
        let config = learner_config(&settings.listen, &settings.credentials)?;
        let session = zenoh::open(config)
            .wait()
            .map_err(|e| anyhow::anyhow!("listening on {}: {e}", settings.listen))?;
        let zenoh =
            |what: &'static str| move |e: zenoh::Error| anyhow::anyhow!("Zenoh ({what}): {e}");
        let joins = session
            .declare_queryable(keys::JOIN)
            .with(FifoChannel::new(64))
            .wait()
            .map_err(zenoh("declaring the join queryable"))?;
        // Room for every chunk the hosts may have unacknowledged, so that receiving never
        // blocks Zenoh's session (see the module's notes).
        let capacity = settings.slots * buffer_per_actor + 16;
        let chunks = session
            .declare_subscriber(keys::CHUNKS)
            .with(FifoChannel::new(capacity))
            .wait()
            .map_err(zenoh("subscribing to chunks"))?;
        let host_tokens = session
            .liveliness()
            .declare_subscriber(keys::HOSTS)
            .with(FifoChannel::new(256))
            .wait()
            .map_err(zenoh("watching the hosts"))?;
        let token = session
            .liveliness()
            .declare_token(keys::LEARNER)
            .wait()
            .map_err(zenoh("declaring the learner's token"))?;
        tracing::info!(
            listen = %settings.listen,
            remote_actors = settings.slots,
            "waiting for actor hosts: `relform actors --connect {} --credentials FILE --actors K` on each",
            settings.listen
        );
        let reply = JoinReply {
            run_id,
            first_slot: 0,
            launch_json: settings.launch_json.clone(),
            dims: dims_to_array(dims),
            params,
            normalizer,
            buffer_per_actor,
        };
        Ok(RemoteActors {
            settings,
            first_slot,
            reply,
            session,
            _token: token,
            joins,
            chunks,
            host_tokens,
            last_weights: None,
            last_control: None,
            hosts: BTreeMap::new(),
        })
    }

    /// Remote slots whose host is live: the chunks an iteration waits for from remote hosts,
    /// per chunk an actor contributes.
    pub fn live_slots(&self) -> usize {
        self.hosts
            .values()
            .filter(|h| h.live)
            .map(|h| h.actors as usize)
            .sum()
    }

    /// Remote slots some host holds, live or not.
    pub fn claimed_slots(&self) -> usize {
        self.hosts.values().map(|h| h.actors as usize).sum()
    }

    pub fn slots(&self) -> usize {
        self.settings.slots
    }

    pub fn hosts(&self) -> &BTreeMap<String, HostState> {
        &self.hosts
    }

    /// Sends weights to every host (and keeps them for hosts that join later).
    pub fn publish_weights(&mut self, version: u64, params: &[f32], normalizer: &[f32]) {
        let bytes = wire::encode_weights(version, params, normalizer);
        self.put(keys::WEIGHTS, bytes.clone());
        self.last_weights = Some(bytes);
    }

    /// Sends the control state to every host (and keeps it for hosts that join later).
    pub fn publish_control(&mut self, control: &shm_schema::control::Control) {
        let bytes = wire::encode_control(control);
        self.put(keys::CONTROL, bytes.clone());
        self.last_control = Some(bytes);
    }

    fn put(&self, key: &str, bytes: Vec<u8>) {
        put(&self.session, key, bytes);
    }

    /// Answers joins and notes hosts that come and go.
    pub fn serve(&mut self) {
        while let Ok(Some(sample)) = self.host_tokens.try_recv() {
            let host = keys::host_of(sample.key_expr().as_str()).to_string();
            let Some(state) = self.hosts.get_mut(&host) else {
                continue;
            };
            match sample.kind() {
                SampleKind::Put => {}
                SampleKind::Delete => {
                    if state.live {
                        state.live = false;
                        state.counts.departures += 1;
                        tracing::warn!(
                            host,
                            "remote host gone (its bridge ended or its link failed); training goes on without its {} actors until it joins again",
                            state.actors
                        );
                    }
                }
            }
        }
        while let Ok(Some(query)) = self.joins.try_recv() {
            let answer = query
                .payload()
                .ok_or_else(|| anyhow::anyhow!("a join without a request"))
                .and_then(|p| {
                    serde_json::from_slice::<JoinRequest>(&p.to_bytes())
                        .context("reading a join request")
                })
                .and_then(|request| self.join(request));
            let sent = match answer {
                Ok(reply) => query
                    .reply(
                        keys::JOIN,
                        serde_json::to_vec(&reply).expect("serializable"),
                    )
                    .wait(),
                Err(e) => {
                    tracing::warn!("refused a host's join: {e:#}");
                    query.reply_err(format!("{e:#}")).wait()
                }
            };
            if let Err(e) = sent {
                tracing::warn!("answering a join: {e}");
            }
            // A host that joined gets the newest weights and control state.
            if let Some(bytes) = self.last_control.clone() {
                self.put(keys::CONTROL, bytes);
            }
            if let Some(bytes) = self.last_weights.clone() {
                self.put(keys::WEIGHTS, bytes);
            }
        }
    }

    fn join(&mut self, request: JoinRequest) -> anyhow::Result<JoinReply> {
        shm_schema::check_schema(request.schema_version, "join request")?;
        check_host_name(&request.host)?;
        let launch = crate::run::launch::ActorLaunch::from_json(&self.settings.launch_json)?;
        if let Some(envs) = request.envs_per_actor
            && envs != launch.envs
        {
            bail!(
                "host {} asks for --envs-per-actor {envs}, but this run splits its environments {} per actor (rollout.envs over every actor, local and remote)",
                request.host,
                launch.envs
            );
        }
        let actors = request.actors as u32;
        let first_slot = match self.hosts.get(&request.host) {
            Some(known) if known.actors == actors => known.first_slot,
            Some(known) => bail!(
                "host {} joined before with {} actors, now with {}: restart the learner, or give the host another --host name",
                request.host,
                known.actors,
                actors
            ),
            None => {
                let free = self.settings.slots - self.claimed_slots();
                if request.actors == 0 || request.actors > free {
                    bail!(
                        "host {} asks for {} actor slots, {free} of the run's {} remote slots are free (relform train --remote-actors)",
                        request.host,
                        request.actors,
                        self.settings.slots
                    );
                }
                (self.first_slot + self.claimed_slots()) as u32
            }
        };
        let state = self
            .hosts
            .entry(request.host.clone())
            .or_insert_with(|| HostState {
                first_slot,
                actors,
                live: false,
                counts: HostCounts::default(),
                incarnation: request.incarnation,
                next_link: vec![0; actors as usize],
            });
        if state.incarnation != request.incarnation {
            if state.live {
                bail!(
                    "host {} is in the run already and live: another bridge runs under that name (give each host its own --host)",
                    request.host
                );
            }
            // A restarted bridge: a new numbering of its chunks.
            state.incarnation = request.incarnation;
            state.next_link = vec![0; actors as usize];
        }
        state.live = true;
        state.counts.joins += 1;
        tracing::info!(
            host = request.host,
            actors,
            first_slot,
            joins = state.counts.joins,
            "remote host joined"
        );
        Ok(JoinReply {
            first_slot,
            ..self.reply.clone()
        })
    }

    /// The next remote chunk that `admit` accepts and whose policy is at most `max_lag` versions
    /// behind `version`, or `None` when none is waiting. Every chunk dealt with is acknowledged;
    /// refused, stale and duplicate chunks are counted and logged. `on_slot` is told of each
    /// admitted chunk and of sequence numbers skipped, by slot.
    pub fn next_chunk(
        &mut self,
        version: u64,
        max_lag: u64,
        admit: impl Fn(&ChunkHeader, &[u8]) -> Result<(), shm_schema::Error>,
        mut on_slot: impl FnMut(usize, SlotEvent),
    ) -> Option<RemoteChunk> {
        while let Ok(Some(sample)) = self.chunks.try_recv() {
            let host = keys::host_of(sample.key_expr().as_str()).to_string();
            let (envelope, header, payload) = match wire::decode_chunk(&sample.payload().to_bytes())
            {
                Ok(decoded) => decoded,
                Err(e) => {
                    tracing::warn!(host, "refused a remote chunk: {e}");
                    if let Some(h) = self.hosts.get_mut(&host) {
                        h.counts.rejected += 1;
                    }
                    continue;
                }
            };
            let Some(state) = self.hosts.get_mut(&host) else {
                tracing::warn!(host, "refused a chunk from a host that has not joined");
                continue;
            };
            if envelope.incarnation != state.incarnation {
                // Sent by an earlier life of the host's bridge: that bridge is gone, and so is
                // its numbering. Nobody waits for its acknowledgement.
                state.counts.rejected += 1;
                tracing::warn!(host, "refused a chunk of the host's previous bridge");
                continue;
            }
            let index = (envelope.slot as usize).wrapping_sub(state.first_slot as usize);
            if index >= state.actors as usize || header.actor_id != envelope.slot {
                state.counts.rejected += 1;
                tracing::warn!(
                    host,
                    slot = envelope.slot,
                    actor_id = header.actor_id,
                    "refused a chunk: slot {} is not one of the host's {}..{}",
                    envelope.slot,
                    state.first_slot,
                    state.first_slot + state.actors
                );
                continue;
            }
            let expected = state.next_link[index];
            let ack = Ack {
                incarnation: envelope.incarnation,
                slot: envelope.slot,
                link_sequence: envelope.link_sequence,
            };
            if envelope.link_sequence < expected {
                state.counts.duplicates += 1;
                tracing::debug!(
                    host,
                    slot = envelope.slot,
                    sequence = envelope.link_sequence,
                    "duplicate chunk dropped"
                );
                acknowledge(&self.session, &host, &ack);
                continue;
            }
            if envelope.link_sequence > expected {
                let skipped = envelope.link_sequence - expected;
                state.counts.gaps += skipped;
                on_slot(envelope.slot as usize, SlotEvent::Skipped(skipped));
                tracing::warn!(
                    host,
                    slot = envelope.slot,
                    expected,
                    got = envelope.link_sequence,
                    "remote chunks missing"
                );
            }
            state.next_link[index] = envelope.link_sequence + 1;
            let verdict = admit(&header, payload.as_slice());
            let lag = version.saturating_sub(header.policy_version);
            let admitted = match verdict {
                Err(e) => {
                    state.counts.rejected += 1;
                    tracing::warn!(host, slot = envelope.slot, "refused a remote chunk: {e}");
                    false
                }
                Ok(()) if lag > max_lag => {
                    state.counts.stale += 1;
                    tracing::warn!(host, lag, "dropped a remote chunk: policy too stale");
                    false
                }
                Ok(()) => {
                    state.counts.chunks += 1;
                    true
                }
            };
            acknowledge(&self.session, &host, &ack);
            if admitted {
                on_slot(envelope.slot as usize, SlotEvent::Admitted);
                return Some(RemoteChunk { header, payload });
            }
        }
        None
    }
}

/// Tells `host` that the learner has dealt with a chunk.
fn acknowledge(session: &zenoh::Session, host: &str, ack: &Ack) {
    put(
        session,
        &keys::acks(host),
        serde_json::to_vec(ack).expect("serializable"),
    );
}

/// A blocking, reliable put. One that fails reaches nobody (no peer is connected, or its session
/// is closing); what it carried is sent again after the peer joins again.
pub fn put(session: &zenoh::Session, key: &str, bytes: Vec<u8>) {
    if let Err(e) = session
        .put(key, bytes)
        .congestion_control(CongestionControl::Block)
        .wait()
    {
        tracing::warn!(key, "Zenoh put failed: {e}");
    }
}

/// Zenoh refuses a peer that does not log in with the run's credentials in its handshake, and
/// reports it only as a debug event of its own (`zenoh_transport`'s, "UsrPwd extension – … Invalid
/// password."); this layer, which sees those events alone, turns each into a warning of relform's.
pub struct RefusalLog;

impl RefusalLog {
    /// The events this layer is to see.
    pub fn filter() -> tracing_subscriber::filter::Targets {
        tracing_subscriber::filter::Targets::new().with_target(
            "zenoh_transport::unicast::establishment",
            tracing::Level::DEBUG,
        )
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for RefusalLog {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        struct Message(String);
        impl tracing::field::Visit for Message {
            fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
                if field.name() == "message" {
                    self.0 = format!("{value:?}");
                }
            }
        }
        let mut message = Message(String::new());
        event.record(&mut message);
        // The acceptor's side of the user/password step; the bridge's own failures to log in
        // reach it as a failed connection instead.
        if message.0.contains("UsrPwd extension - Recv InitSyn")
            || message.0.contains("UsrPwd extension - Recv OpenSyn")
        {
            tracing::warn!(
                "refused a peer that did not log in with this run's credentials (Zenoh: {})",
                message.0
            );
        }
    }
}
