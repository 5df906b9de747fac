//! The Zenoh side of remote actor hosts: the sessions' configuration, the learner's
//! [`RemoteActors`], the blocking put both ends use, and the log of refused peers.

use anyhow::{Context, bail};
use std::collections::BTreeMap;
use std::path::Path;
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::sample::{Sample, SampleKind};

use shm_schema::rollout_chunk::{ChunkDims, ChunkHeader};
use shm_schema::wire;

use super::{
    Ack, CONNECT_TRY, Credentials, HostCounts, HostState, JoinReply, JoinRequest, LEASE,
    RemoteChunk, RemoteSettings, SlotEvent, check_host_name, keys,
};

/// Refuses an endpoint this build cannot use.
fn check_endpoint(flag: &str, endpoint: &str) -> anyhow::Result<()> {
    if !endpoint.starts_with("tcp/") || !endpoint[4..].contains(':') {
        bail!(
            "{flag} {endpoint:?}: give a TCP endpoint, tcp/ADDRESS:PORT (the only Zenoh transport relform builds in)"
        );
    }
    Ok(())
}

/// A session's configuration: what every relform session sets — no discovery of other Zenoh
/// nodes (scouting), the lease — then `settings`, each a key and its JSON5 value.
fn session_config(mode: &str, settings: Vec<(&str, String)>) -> anyhow::Result<zenoh::Config> {
    let mut config = zenoh::Config::default();
    let common = [
        ("mode", format!("\"{mode}\"")),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("transport/link/tx/lease", LEASE.as_millis().to_string()),
        ("transport/link/tx/keep_alive", "4".into()),
    ];
    for (key, value) in common.into_iter().chain(settings) {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("Zenoh configuration {key}: {e}"))?;
    }
    Ok(config)
}

/// The settings that log a session in with `credentials`.
fn login(credentials: &Credentials) -> anyhow::Result<[(&'static str, String); 2]> {
    Ok([
        (
            "transport/auth/usrpwd/user",
            serde_json::to_string(&credentials.user)?,
        ),
        (
            "transport/auth/usrpwd/password",
            serde_json::to_string(&credentials.password)?,
        ),
    ])
}

/// The learner's session: listens on `listen` (nowhere else), accepts only peers that log in
/// with the credentials in `credentials`.
pub fn learner_config(listen: &str, credentials: &Path) -> anyhow::Result<zenoh::Config> {
    check_endpoint("--listen", listen)?;
    let mut settings = vec![
        ("listen/endpoints", serde_json::to_string(&[listen])?),
        ("connect/endpoints", "[]".into()),
        (
            "transport/auth/usrpwd/dictionary_file",
            serde_json::to_string(&credentials.display().to_string())?,
        ),
    ];
    settings.extend(login(&Credentials::read(credentials)?)?);
    // A router: the mode Zenoh's clients connect to.
    session_config("router", settings)
}

/// An actor host's session: a client of the learner at `connect`, listening nowhere.
pub fn host_config(connect: &str, credentials: &Credentials) -> anyhow::Result<zenoh::Config> {
    check_endpoint("--connect", connect)?;
    let mut settings = vec![
        ("connect/endpoints", serde_json::to_string(&[connect])?),
        ("listen/endpoints", "[]".into()),
        ("connect/timeout_ms", CONNECT_TRY.as_millis().to_string()),
    ];
    settings.extend(login(credentials)?);
    session_config("client", settings)
}

/// A Zenoh error as one of relform's, naming what was being done.
pub fn zenoh_error(what: &'static str) -> impl FnOnce(zenoh::Error) -> anyhow::Error {
    move |e| anyhow::anyhow!("Zenoh ({what}): {e}")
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
        let joins = session
            .declare_queryable(keys::JOIN)
            .with(FifoChannel::new(64))
            .wait()
            .map_err(zenoh_error("declaring the join queryable"))?;
        // Room for every chunk the hosts may have unacknowledged, so that receiving never
        // blocks Zenoh's session (see the module's notes).
        let capacity = settings.slots * buffer_per_actor + 16;
        let chunks = session
            .declare_subscriber(keys::CHUNKS)
            .with(FifoChannel::new(capacity))
            .wait()
            .map_err(zenoh_error("subscribing to chunks"))?;
        let host_tokens = session
            .liveliness()
            .declare_subscriber(keys::HOSTS)
            .with(FifoChannel::new(256))
            .wait()
            .map_err(zenoh_error("watching the hosts"))?;
        let token = session
            .liveliness()
            .declare_token(keys::LEARNER)
            .wait()
            .map_err(zenoh_error("declaring the learner's token"))?;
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
            dims: dims.to_array(),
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
    pub fn publish_weights(
        &mut self,
        version: u64,
        level: u32,
        params: &[f32],
        normalizer: &[f32],
    ) {
        let bytes = wire::encode_weights(version, level, params, normalizer);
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
        // Zenoh's errors end with where they were raised: " at /path/file.rs:line."
        let message = match message.0.find(" at /") {
            Some(end) => message.0[..end].to_string(),
            None => message.0,
        };
        // The acceptor's side of the user/password step; the bridge's own failures to log in
        // reach it as a failed connection instead.
        if message.contains("UsrPwd extension - Recv InitSyn")
            || message.contains("UsrPwd extension - Recv OpenSyn")
        {
            tracing::warn!(
                "refused a peer that did not log in with this run's credentials (Zenoh: {message})"
            );
        }
    }
}
