//! `relform actors --connect`: an actor host's bridge (docs/DISTRIBUTED.md).
//!
//! The bridge joins the learner over Zenoh ([`crate::run::remote`]), learns the run's launch
//! and its slots, and runs a [`Transport`] of its own: it creates this host's iceoryx2 services
//! under a run id of its own (two runs on one machine never share a service), spawns the host's
//! actors with the run's slots as their ids, and then forwards every chunk they send to the
//! learner, and the learner's weights and control state to them.
//!
//! Each forwarded chunk is kept until the learner acknowledges it; at most
//! `buffer_per_actor` per slot are unacknowledged, and the bridge takes no further chunk from its
//! actors until the learner catches up (so they wait, as local actors do when the learner is
//! busy). When the learner's liveliness token goes (its session's lease expired, the learner
//! ended), the bridge waits for it; when it is back it joins again: the same learner session
//! gets every unacknowledged chunk again, a new one (a resumed run) gets a fresh start of the
//! host's actors. A stop from the learner (the end of training) ends the bridge.

use anyhow::{Context, bail};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use zenoh::Wait;
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};

use shm_schema::rollout_chunk::ChunkDims;
use shm_schema::wire::{self, ChunkEnvelope};

use crate::run::launch::{ActorLaunch, SHUTDOWN_GRACE, run_id};
use crate::run::remote::{
    self, Ack, CONNECT_TRY, Credentials, JoinReply, JoinRequest, check_host_name, keys, zenoh_error,
};
use crate::run::transport::{ActorCommand, Transport, TransportSettings};

/// How long one turn of the bridge's loop waits for its actors' chunks.
const TURN: Duration = Duration::from_millis(20);

/// An actor host, as `relform actors` configures it.
#[derive(Debug, Clone)]
pub struct HostSession {
    /// The learner's Zenoh endpoint, `tcp/ADDRESS:PORT`.
    pub connect: String,
    /// The run's credentials file.
    pub credentials: PathBuf,
    /// Actor processes on this host.
    pub actors: usize,
    /// What the user expects each actor to step; the learner refuses the host otherwise.
    pub envs_per_actor: Option<usize>,
    /// This host's name in the learner's log and metrics.
    pub host: String,
}

/// Runs the bridge until the learner stops the run (Ok), `interrupted` is raised (Ok), or the
/// learner refuses the host (Err).
pub fn run(session: HostSession, interrupted: Arc<AtomicBool>) -> anyhow::Result<()> {
    check_host_name(&session.host)?;
    if session.actors == 0 {
        bail!("--actors 0: an actor host runs at least one actor");
    }
    let credentials = Credentials::read(&session.credentials)?;
    let config = remote::host_config(&session.connect, &credentials)?;
    let zenoh_session = loop {
        tracing::info!(connect = %session.connect, host = %session.host, "connecting to the learner");
        match zenoh::open(config.clone()).wait() {
            Ok(s) => break s,
            Err(e) => tracing::warn!(
                "no session with the learner at {} within {} s — is it running with --listen there, and are these its run's credentials? Trying again. ({e})",
                session.connect,
                CONNECT_TRY.as_secs()
            ),
        }
        if interrupted.load(Ordering::SeqCst) {
            return Ok(());
        }
        std::thread::sleep(Duration::from_secs(1));
    };
    Bridge::open(session, zenoh_session)?.run(&interrupted)
}

/// The host's side once joined to a learner session.
struct Joined {
    reply: JoinReply,
    transport: Transport,
    /// Per slot of this host, the next link sequence.
    next_link: Vec<u64>,
    /// Chunks sent and not yet acknowledged, by (slot, link sequence), as sent.
    unacked: BTreeMap<(u32, u64), Vec<u8>>,
}

struct Bridge {
    settings: HostSession,
    incarnation: u64,
    session: zenoh::Session,
    _token: LivelinessToken,
    learner: Subscriber<FifoChannelHandler<Sample>>,
    weights: Subscriber<RingChannelHandler<Sample>>,
    control: Subscriber<RingChannelHandler<Sample>>,
    acks: Subscriber<FifoChannelHandler<Sample>>,
    joined: Option<Joined>,
}

impl Bridge {
    fn open(settings: HostSession, session: zenoh::Session) -> anyhow::Result<Bridge> {
        // Latest only: a bridge that was busy needs the newest weights and control, no backlog.
        let weights = session
            .declare_subscriber(keys::WEIGHTS)
            .with(RingChannel::new(1))
            .wait()
            .map_err(zenoh_error("subscribing to weights"))?;
        let control = session
            .declare_subscriber(keys::CONTROL)
            .with(RingChannel::new(1))
            .wait()
            .map_err(zenoh_error("subscribing to control"))?;
        let acks = session
            .declare_subscriber(keys::acks(&settings.host))
            .with(FifoChannel::new(4096))
            .wait()
            .map_err(zenoh_error("subscribing to acknowledgements"))?;
        let learner = session
            .liveliness()
            .declare_subscriber(keys::LEARNER)
            .history(true)
            .with(FifoChannel::new(64))
            .wait()
            .map_err(zenoh_error("watching the learner"))?;
        let token = session
            .liveliness()
            .declare_token(keys::host(&settings.host))
            .wait()
            .map_err(zenoh_error("declaring the host's token"))?;
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        Ok(Bridge {
            incarnation: sim::vec_env::episode_seed(nanos, std::process::id() as usize, 1),
            settings,
            session,
            _token: token,
            learner,
            weights,
            control,
            acks,
            joined: None,
        })
    }

    fn run(mut self, interrupted: &AtomicBool) -> anyhow::Result<()> {
        let mut learner_present = false;
        let mut must_join = false;
        loop {
            if interrupted.load(Ordering::SeqCst) {
                tracing::info!("interrupted: stopping this host's actors");
                return self.stop();
            }
            while let Ok(Some(sample)) = self.learner.try_recv() {
                match sample.kind() {
                    SampleKind::Put => {
                        learner_present = true;
                        must_join = true;
                    }
                    SampleKind::Delete => {
                        learner_present = false;
                        tracing::warn!(
                            unacknowledged = self.joined.as_ref().map_or(0, |j| j.unacked.len()),
                            "the learner is gone (its session ended or the link failed); waiting for it, the chunks it has not acknowledged kept"
                        );
                    }
                }
            }
            if must_join && learner_present {
                let reply = self.join()?;
                must_join = reply.is_none();
                if let Some(reply) = reply {
                    self.adopt(reply)?;
                }
            }
            let Some(joined) = &mut self.joined else {
                std::thread::sleep(TURN);
                continue;
            };
            if let Ok(Some(sample)) = self.control.try_recv() {
                let c = wire::decode_control(&sample.payload().to_bytes())?;
                joined.transport.publish_control(c.mode()?, c.stop != 0)?;
                if c.stop != 0 {
                    tracing::info!("the learner stopped the run");
                    return self.stop();
                }
            }
            if let Ok(Some(sample)) = self.weights.try_recv() {
                let w = wire::decode_weights(&sample.payload().to_bytes())?;
                joined.transport.publish_weights(
                    w.policy_version,
                    w.level,
                    &w.params,
                    &w.normalizer,
                )?;
            }
            while let Ok(Some(sample)) = self.acks.try_recv() {
                let ack: Ack = serde_json::from_slice(&sample.payload().to_bytes())
                    .context("reading an acknowledgement")?;
                if ack.incarnation == self.incarnation {
                    joined.unacked.remove(&(ack.slot, ack.link_sequence));
                }
            }
            let window = self.settings.actors * joined.reply.buffer_per_actor;
            let room = if learner_present {
                window.saturating_sub(joined.unacked.len())
            } else {
                0
            };
            let batch = joined.transport.collect_available(room, TURN)?;
            for (header, payload) in batch.raw() {
                let slot = header.actor_id;
                let index = (slot - joined.reply.first_slot) as usize;
                let envelope = ChunkEnvelope {
                    incarnation: self.incarnation,
                    slot,
                    link_sequence: joined.next_link[index],
                };
                joined.next_link[index] += 1;
                // The run's id, not the one this host's services are scoped by.
                let mut header = *header;
                header.run_id = joined.reply.run_id;
                let bytes = wire::encode_chunk(&envelope, &header, payload);
                remote::put(
                    &self.session,
                    &keys::chunks(&self.settings.host),
                    bytes.clone(),
                );
                joined.unacked.insert((slot, envelope.link_sequence), bytes);
            }
            drop(batch);
            if room == 0 {
                std::thread::sleep(TURN);
            }
        }
    }

    /// Asks the learner for a place in the run: `Ok(None)` when no answer came (it is starting
    /// or gone again: try later), `Err` when it refused the host.
    fn join(&self) -> anyhow::Result<Option<JoinReply>> {
        let request = JoinRequest {
            schema_version: shm_schema::SCHEMA_VERSION,
            host: self.settings.host.clone(),
            incarnation: self.incarnation,
            actors: self.settings.actors,
            envs_per_actor: self.settings.envs_per_actor,
        };
        let replies = self
            .session
            .get(keys::JOIN)
            .payload(serde_json::to_vec(&request)?)
            .timeout(CONNECT_TRY)
            .wait()
            .map_err(zenoh_error("joining"))?;
        let Ok(reply) = replies.recv() else {
            tracing::warn!("the learner did not answer the join; trying again");
            return Ok(None);
        };
        match reply.into_result() {
            Ok(sample) => Ok(Some(
                serde_json::from_slice(&sample.payload().to_bytes())
                    .context("reading the learner's join reply")?,
            )),
            Err(refusal) => bail!(
                "the learner refused this host: {}",
                String::from_utf8_lossy(&refusal.payload().to_bytes())
            ),
        }
    }

    /// Takes part in the learner session `reply` describes: the same one again after a
    /// reconnection (every unacknowledged chunk is sent again), or a new one (the host's actors
    /// start afresh for it).
    fn adopt(&mut self, reply: JoinReply) -> anyhow::Result<()> {
        if let Some(joined) = &mut self.joined
            && joined.reply.run_id == reply.run_id
        {
            tracing::info!(
                resent = joined.unacked.len(),
                "joined the learner again; sending what it had not acknowledged"
            );
            for bytes in joined.unacked.values() {
                remote::put(
                    &self.session,
                    &keys::chunks(&self.settings.host),
                    bytes.clone(),
                );
            }
            return Ok(());
        }
        if let Some(old) = self.joined.take() {
            tracing::info!(
                dropped = old.unacked.len(),
                "a new learner session (the run was resumed): restarting this host's actors for it"
            );
            old.transport.shutdown(SHUTDOWN_GRACE)?;
        }
        let mut launch = ActorLaunch::from_json(&reply.launch_json)
            .context("reading the run's actor launch from the learner")?;
        launch.run_id = run_id();
        let transport = Transport::start(TransportSettings {
            run_id: launch.run_id,
            actors: self.settings.actors,
            first_actor: reply.first_slot,
            dims: ChunkDims::from_array(reply.dims),
            params: reply.params,
            normalizer: reply.normalizer,
            buffer_per_actor: reply.buffer_per_actor,
            // The learner decides what is too stale; the bridge forwards everything.
            max_policy_lag: u64::MAX,
            actor_command: ActorCommand {
                program: std::env::current_exe()?,
                args: launch.to_args()?,
            },
            remote: None,
        })?;
        tracing::info!(
            actors = self.settings.actors,
            first_slot = reply.first_slot,
            envs_per_actor = launch.envs,
            "joined the run; actors started"
        );
        self.joined = Some(Joined {
            next_link: vec![0; self.settings.actors],
            unacked: BTreeMap::new(),
            transport,
            reply,
        });
        Ok(())
    }

    fn stop(self) -> anyhow::Result<()> {
        if let Some(joined) = self.joined {
            joined.transport.shutdown(SHUTDOWN_GRACE)?;
        }
        Ok(())
    }
}
