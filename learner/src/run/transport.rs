//! The learner's receiving side of the zero-copy rollout transport (docs/TRANSPORT.md).
//!
//! [`Transport::start`] cleans up what crashed runs left in shared memory, creates every service
//! of the run (refusing a run id that is already in use), and spawns the actor processes.
//! [`Transport::collect`] blocks on the rollout event (no busy polling) until it holds the asked
//! number of valid chunks, as iceoryx2 samples borrowed straight from shared memory; a
//! [`Batch`] exposes them as slices until it is dropped, which hands the memory back to the
//! actors. While waiting it watches the actors: one that exited is logged, its resources are
//! cleaned up and it is spawned again. A chunk that fails validation is refused with an error
//! naming the field, counted and logged; a chunk too stale for the policy is dropped, counted and
//! logged; nothing is dropped silently. A killed actor's half-written chunk is never seen: a
//! loaned sample becomes visible only when `send` completes.
//!
//! The services' quality of service is stated here, once (the actors only open them): safe
//! overflow off and a bounded buffer per actor for rollouts (backpressure instead of loss);
//! history 1 and latest-only for weights and control, so an actor that starts late, or is
//! respawned, gets the newest.
//!
//! With [`TransportSettings::remote`], actor hosts on other machines hold further slots
//! ([`crate::run::remote`]): their chunks arrive over Zenoh, are admitted through the same
//! validation, and an iteration waits for the slots whose host is live. An actor host's bridge
//! runs a transport of its own for its local actors ([`TransportSettings::first_actor`] gives
//! their slots in the run) and takes their chunks with [`Transport::collect_available`].

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use std::ffi::OsString;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use shm_schema::control::Control;
use shm_schema::rollout_chunk::{ChunkDims, ChunkHeader, ChunkLayout, ChunkView, validate};
use shm_schema::weights::WeightsHeader;
use shm_schema::wire::AlignedBytes;
use shm_schema::{ALIGNMENT, services};

use crate::run::remote::{HostState, RemoteActors, RemoteSettings, SlotEvent};

/// How long [`Transport::collect`] waits on its listener before checking the actors' liveness.
const LIVENESS_POLL: Duration = Duration::from_millis(100);
/// How long it waits there when remote chunks may arrive too (they do not ring the listener).
const REMOTE_POLL: Duration = Duration::from_millis(2);
/// How long [`Transport::collect`] waits without a chunk before it names the actors it waits
/// for (a stopped or stuck process otherwise stalls a run in silence).
const STALL_WARNING: Duration = Duration::from_secs(30);

/// How to start actor k: `program args... --actor-id k`.
#[derive(Debug, Clone)]
pub struct ActorCommand {
    pub program: PathBuf,
    pub args: Vec<OsString>,
}

/// What the transport is built for.
#[derive(Debug, Clone)]
pub struct TransportSettings {
    pub run_id: u64,
    /// Local actor processes.
    pub actors: usize,
    /// The run's slot of the first local actor (0 for the learner; an actor host's bridge runs
    /// the slots the learner gave it).
    pub first_actor: u32,
    /// The dimensions every chunk must have.
    pub dims: ChunkDims,
    /// Floats of network parameters and of normalizer state in a weights message.
    pub params: usize,
    pub normalizer: usize,
    /// Chunks each actor may have queued or borrowed by the learner at once.
    pub buffer_per_actor: usize,
    /// Chunks whose policy is more than this many versions old are dropped (counted, logged).
    pub max_policy_lag: u64,
    pub actor_command: ActorCommand,
    /// Actor hosts on other machines, after the local slots.
    pub remote: Option<RemoteSettings>,
}

/// What one actor slot delivered, over all its incarnations: the counts a run's metrics and
/// checkpoints carry (docs/METRICS.md `actors`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ActorCounts {
    /// Valid chunks received.
    pub chunks: u64,
    /// Chunks missing from its sequence numbers: sent by an incarnation, never received.
    pub lost: u64,
    /// Times its process was started again after it ended.
    pub respawns: u64,
}

impl ActorCounts {
    /// These counts after `later` ones (of the same slot, in a later session of the run).
    pub fn plus(self, later: ActorCounts) -> ActorCounts {
        ActorCounts {
            chunks: self.chunks + later.chunks,
            lost: self.lost + later.lost,
            respawns: self.respawns + later.respawns,
        }
    }
}

/// Per-actor bookkeeping.
#[derive(Debug, Clone, Default)]
pub struct ActorStats {
    pub counts: ActorCounts,
    /// The next sequence number expected from the current incarnation.
    next_sequence: u64,
    /// Incarnations in a row that ended before delivering a chunk.
    failed_starts: u32,
}

/// An actor that ends this many times in a row without delivering a chunk, by itself rather
/// than [`killed_from_outside`], is not started again: it is failing at start-up (a bad
/// configuration, a mismatched build).
const MAX_FAILED_STARTS: u32 = 3;

/// Whether a process ended by a signal that comes from outside it — SIGHUP, SIGINT, SIGQUIT,
/// SIGKILL (also the OOM killer's) or SIGTERM — rather than by exiting or by a fault of its own
/// (SIGSEGV, SIGABRT, …).
fn killed_from_outside(status: std::process::ExitStatus) -> bool {
    use std::os::unix::process::ExitStatusExt;
    matches!(
        status.signal(),
        Some(libc::SIGHUP | libc::SIGINT | libc::SIGQUIT | libc::SIGKILL | libc::SIGTERM)
    )
}

/// Counters over the whole run.
#[derive(Debug, Clone, Default)]
pub struct TransportStats {
    /// Every slot: the local actors', then the remote hosts'.
    pub actors: Vec<ActorStats>,
    /// Chunks refused by validation.
    pub rejected: u64,
    /// Chunks dropped for being too stale.
    pub dropped_stale: u64,
    /// The last refusal, as its error message.
    pub last_rejection: Option<String>,
    /// Policy lag (current version − chunk version) of the last batch, max over its chunks.
    pub last_policy_lag: u64,
}

/// Errors of the transport.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error(
        "run id {run_id:016x} is already in use by a running relform (its rollout service exists); pick another run id or stop that run"
    )]
    RunIdInUse { run_id: u64 },
    #[error("shared memory ({what}): {message}")]
    Ipc { what: &'static str, message: String },
    #[error(transparent)]
    Schema(#[from] shm_schema::Error),
    #[error("starting actor {actor} ({program}): {source}")]
    Spawn {
        actor: usize,
        program: String,
        #[source]
        source: std::io::Error,
    },
    #[error("remote actor hosts: {0:#}")]
    Remote(anyhow::Error),
    #[error("no chunk for {0:?} while waiting for {1} more")]
    Timeout(Duration, usize),
    /// The interrupt flag ([`Transport::set_interrupt`]) was raised while waiting for chunks.
    #[error("interrupted while waiting for chunks")]
    Interrupted,
    #[error(
        "actor {actor} ended {starts} times in a row before delivering a chunk (last: {status}); its stderr says why"
    )]
    ActorKeepsFailing {
        actor: usize,
        starts: u32,
        status: std::process::ExitStatus,
    },
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> TransportError {
    move |e| TransportError::Ipc {
        what,
        message: format!("{e:?}"),
    }
}

type RolloutSample = Sample<ipc::Service, [u8], ChunkHeader>;

/// One chunk of a batch: in shared memory, or copied from a remote host.
enum Held {
    Shared(RolloutSample),
    Remote {
        header: ChunkHeader,
        payload: AlignedBytes,
    },
}

impl Held {
    fn header(&self) -> &ChunkHeader {
        match self {
            Held::Shared(s) => s.user_header(),
            Held::Remote { header, .. } => header,
        }
    }

    fn payload(&self) -> &[u8] {
        match self {
            Held::Shared(s) => s.payload(),
            Held::Remote { payload, .. } => payload.as_slice(),
        }
    }
}

/// Chunks held (in shared memory, until the batch is dropped) for one update.
pub struct Batch {
    samples: Vec<Held>,
    dims: ChunkDims,
}

impl Batch {
    /// Every chunk, its sections borrowed in place.
    pub fn views(&self) -> Result<Vec<ChunkView<'_>>, shm_schema::Error> {
        self.samples
            .iter()
            .map(|s| validate(s.header(), s.payload(), &self.dims))
            .collect()
    }

    /// Every chunk's header and raw payload (what a bridge forwards).
    pub fn raw(&self) -> impl Iterator<Item = (&ChunkHeader, &[u8])> {
        self.samples.iter().map(|s| (s.header(), s.payload()))
    }

    /// Chunks that came from remote hosts.
    pub fn remote_chunks(&self) -> usize {
        self.samples
            .iter()
            .filter(|s| matches!(s, Held::Remote { .. }))
            .count()
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
}

/// Refuses a chunk of another run.
fn check_run(header: &ChunkHeader, run_id: u64) -> Result<(), shm_schema::Error> {
    if header.run_id != run_id {
        return Err(shm_schema::Error::Mismatch {
            what: "rollout chunk",
            field: "run_id",
            found: header.run_id,
            expected: run_id,
        });
    }
    Ok(())
}

/// Removes the global management files of relform's iceoryx2 domain (`shm_schema::domain`) from
/// `/dev/shm` when no node of the domain exists, alive or dead; returns how many it removed.
///
/// iceoryx2 creates them with the first node and never removes them (they are shared by every
/// node of the domain, and deleting them under a live node would break it), so each run would
/// otherwise leave one behind. With no node listed nothing uses them, and the next node simply
/// creates them again. Call it at start-up and after the last node of a process is gone.
pub fn remove_idle_iceoryx2_files() -> usize {
    let Ok(config) = shm_schema::domain::config() else {
        return 0;
    };
    let mut nodes = 0usize;
    let listed = Node::<ipc::Service>::list(config, |_| {
        nodes += 1;
        CallbackProgression::Continue
    });
    if listed.is_err() || nodes > 0 {
        return 0;
    }
    let Ok(objects) = shm_schema::domain::shared_memory_objects() else {
        return 0;
    };
    objects
        .iter()
        .filter(|path| path.to_string_lossy().ends_with(".global_mgmt"))
        .filter(|path| std::fs::remove_file(path).is_ok())
        .count()
}

/// The running transport: services, actor processes, counters.
pub struct Transport {
    settings: TransportSettings,
    node: Node<ipc::Service>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ChunkHeader>,
    ready: iceoryx2::port::listener::Listener<ipc::Service>,
    weights: iceoryx2::port::publisher::Publisher<ipc::Service, [f32], WeightsHeader>,
    control: iceoryx2::port::publisher::Publisher<ipc::Service, Control, ()>,
    wakeup: iceoryx2::port::notifier::Notifier<ipc::Service>,
    children: Vec<Option<Child>>,
    version: u64,
    control_sequence: u64,
    last_control: Control,
    stats: TransportStats,
    interrupt: Option<Arc<AtomicBool>>,
    remote: Option<RemoteActors>,
}

impl Transport {
    /// Creates the run's services and spawns the actors (who then wait for the first weights).
    pub fn start(settings: TransportSettings) -> Result<Self, TransportError> {
        // Only iceoryx2's errors reach the log, unless IOX2_LOG_LEVEL asks for more.
        iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
        remove_idle_iceoryx2_files();
        let node = shm_schema::domain::create_node()?;
        // Stale resources of earlier runs that crashed.
        let cleaned = node.try_cleanup_dead_nodes();
        if cleaned.cleanups > 0 {
            tracing::info!(
                nodes = cleaned.cleanups,
                "cleaned up shared memory of dead processes"
            );
        }
        let run = settings.run_id;
        let a = settings.actors.max(1);
        // Room for one respawn of every actor before the dead incarnation is cleaned up.
        let max_actor_nodes = 2 * a;
        let layout = ChunkLayout::of(&settings.dims)?;
        let rollouts = node
            .service_builder(&services::rollouts(run)?)
            .publish_subscribe::<[u8]>()
            .user_header::<ChunkHeader>()
            .payload_alignment(Alignment::new(ALIGNMENT).expect("a power of two"))
            .enable_safe_overflow(false)
            .history_size(0)
            .max_publishers(max_actor_nodes + 1)
            .max_subscribers(1)
            .subscriber_max_buffer_size(settings.buffer_per_actor)
            .subscriber_max_borrowed_samples(settings.buffer_per_actor * max_actor_nodes + 1)
            .max_nodes(max_actor_nodes + 2)
            .create()
            .map_err(|e| match e {
                iceoryx2::service::builder::publish_subscribe::PublishSubscribeCreateError::AlreadyExists => {
                    TransportError::RunIdInUse { run_id: run }
                }
                other => TransportError::Ipc {
                    what: "creating the rollout service",
                    message: format!("{other:?}"),
                },
            })?;
        let subscriber = rollouts
            .subscriber_builder()
            .buffer_size(settings.buffer_per_actor)
            .create()
            .map_err(ipc("subscribing to rollouts"))?;
        let ready = node
            .service_builder(&services::rollouts_ready(run)?)
            .event()
            .max_notifiers(max_actor_nodes + 1)
            .max_listeners(1)
            .max_nodes(max_actor_nodes + 2)
            .create()
            .map_err(ipc("creating the rollout event"))?
            .listener_builder()
            .create()
            .map_err(ipc("creating the rollout listener"))?;
        let weights = node
            .service_builder(&services::weights(run)?)
            .publish_subscribe::<[f32]>()
            .user_header::<WeightsHeader>()
            .enable_safe_overflow(true)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .max_publishers(1)
            .max_subscribers(max_actor_nodes + 1)
            .max_nodes(max_actor_nodes + 2)
            .create()
            .map_err(ipc("creating the weights service"))?
            .publisher_builder()
            .initial_max_slice_len(settings.params + settings.normalizer)
            .create()
            .map_err(ipc("creating the weights publisher"))?;
        let control = node
            .service_builder(&services::control(run)?)
            .publish_subscribe::<Control>()
            .enable_safe_overflow(true)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .max_publishers(1)
            .max_subscribers(max_actor_nodes + 1)
            .max_nodes(max_actor_nodes + 2)
            .create()
            .map_err(ipc("creating the control service"))?
            .publisher_builder()
            .create()
            .map_err(ipc("creating the control publisher"))?;
        let wakeup = node
            .service_builder(&services::actors_wakeup(run)?)
            .event()
            .max_notifiers(1)
            .max_listeners(max_actor_nodes + 1)
            .max_nodes(max_actor_nodes + 2)
            .create()
            .map_err(ipc("creating the wake-up event"))?
            .notifier_builder()
            .create()
            .map_err(ipc("creating the wake-up notifier"))?;
        tracing::debug!(bytes = layout.bytes, "rollout chunk size");
        let remote = settings
            .remote
            .clone()
            .map(|r| {
                RemoteActors::open(
                    r,
                    settings.first_actor as usize + settings.actors,
                    run,
                    &settings.dims,
                    settings.params,
                    settings.normalizer,
                    settings.buffer_per_actor,
                )
            })
            .transpose()
            .map_err(TransportError::Remote)?;
        let slots = settings.actors + remote.as_ref().map_or(0, RemoteActors::slots);

        let mut transport = Transport {
            stats: TransportStats {
                actors: vec![ActorStats::default(); slots],
                ..Default::default()
            },
            children: (0..settings.actors).map(|_| None).collect(),
            settings,
            node,
            subscriber,
            ready,
            weights,
            control,
            wakeup,
            version: 0,
            control_sequence: 0,
            last_control: Control::default(),
            interrupt: None,
            remote,
        };
        for k in 0..transport.settings.actors {
            transport.spawn(k)?;
        }
        Ok(transport)
    }

    fn spawn(&mut self, actor: usize) -> Result<(), TransportError> {
        let cmd = &self.settings.actor_command;
        let child = Command::new(&cmd.program)
            .envs(actors::actor::PROCESS_ENV.iter().copied())
            .args(&cmd.args)
            .arg("--actor-id")
            .arg((self.settings.first_actor as usize + actor).to_string())
            .stdin(Stdio::null())
            // Its own process group: a Ctrl-C in the terminal reaches the learner alone, which
            // checkpoints and then stops the actors in order.
            .process_group(0)
            .spawn()
            .map_err(|source| TransportError::Spawn {
                actor,
                program: cmd.program.display().to_string(),
                source,
            })?;
        tracing::info!(actor, pid = child.id(), "actor started");
        self.children[actor] = Some(child);
        self.stats.actors[actor].next_sequence = 0;
        Ok(())
    }

    /// The operating-system process id of actor k, while it runs.
    pub fn actor_pid(&self, actor: usize) -> Option<u32> {
        self.children
            .get(actor)
            .and_then(|c| c.as_ref())
            .map(Child::id)
    }

    /// Publishes policy `version` (latest only), whose chunks start their episodes at curriculum
    /// `level`, and wakes the actors.
    pub fn publish_weights(
        &mut self,
        version: u64,
        level: u32,
        params: &[f32],
        normalizer: &[f32],
    ) -> Result<(), TransportError> {
        let n = params.len() + normalizer.len();
        let sample = self
            .weights
            .loan_slice_uninit(n)
            .map_err(ipc("loaning a weights sample"))?;
        let mut sample = sample.write_from_fn(|i| {
            if i < params.len() {
                params[i]
            } else {
                normalizer[i - params.len()]
            }
        });
        *sample.user_header_mut() = WeightsHeader::new(
            self.settings.run_id,
            version,
            level,
            params.len(),
            normalizer.len(),
        );
        sample.send().map_err(ipc("sending weights"))?;
        if let Some(remote) = &mut self.remote {
            remote.publish_weights(version, level, params, normalizer);
        }
        self.version = version;
        self.wake_actors()
    }

    /// Publishes the control state (latest only) and wakes the actors.
    pub fn publish_control(
        &mut self,
        mode: shm_schema::control::Mode,
        stop: bool,
    ) -> Result<(), TransportError> {
        self.control_sequence += 1;
        let message = Control::new(self.control_sequence, mode, stop);
        self.control
            .send_copy(message)
            .map_err(ipc("sending control"))?;
        if let Some(remote) = &mut self.remote {
            remote.publish_control(&message);
        }
        self.last_control = message;
        self.wake_actors()
    }

    /// A subscriber that attached after the last weights or control message gets it (the
    /// service's history) only when the publisher updates its connections; do that while
    /// waiting, and wake the actors so a newly started one sees it.
    fn serve_late_subscribers(&self) -> Result<(), TransportError> {
        self.weights
            .update_connections()
            .map_err(ipc("updating weights connections"))?;
        self.control
            .update_connections()
            .map_err(ipc("updating control connections"))?;
        self.wake_actors()
    }

    fn wake_actors(&self) -> Result<(), TransportError> {
        self.wakeup.notify().map_err(ipc("waking the actors"))?;
        Ok(())
    }

    /// Blocks until `count` valid chunks are held, and one per chunk an actor contributes
    /// (`chunks_per_slot`) from each slot of every live remote host — or `timeout` passes without
    /// any arriving. A host that goes away while the learner waits is no longer waited for.
    pub fn collect(&mut self, count: usize, timeout: Duration) -> Result<Batch, TransportError> {
        let mut samples = Vec::with_capacity(count);
        let mut last_progress = Instant::now();
        let mut warned = false;
        let mut seen = 0;
        loop {
            let target = count + self.remote_expected();
            self.drain_into(&mut samples, target)?;
            if samples.len() > seen {
                seen = samples.len();
                last_progress = Instant::now();
                warned = false;
            }
            if samples.len() >= target {
                break;
            }
            if self.interrupted() {
                return Err(TransportError::Interrupted);
            }
            if last_progress.elapsed() > timeout {
                return Err(TransportError::Timeout(timeout, target - samples.len()));
            }
            if !warned && last_progress.elapsed() > STALL_WARNING {
                warned = true;
                self.warn_silent(&samples, last_progress.elapsed(), timeout);
            }
            self.wait_once(&mut samples, target)?;
        }
        self.stats.last_policy_lag = samples
            .iter()
            .map(|s| self.version.saturating_sub(s.header().policy_version))
            .max()
            .unwrap_or(0);
        // In the actors' order, not the order they happened to arrive in: the update (its
        // minibatches are drawn over the batch's environments in this order) is then the same
        // on every run of a seed, and the same with one actor or several (envs are numbered
        // over the run, actor k holding the k-th share).
        samples.sort_by_key(|s| (s.header().actor_id, s.header().sequence));
        Ok(Batch {
            samples,
            dims: self.settings.dims,
        })
    }

    /// The chunks that have arrived, at most `max`, waiting up to `wait` for the first; keeps the
    /// actors alive as [`Transport::collect`] does. An actor host's bridge forwards them.
    pub fn collect_available(
        &mut self,
        max: usize,
        wait: Duration,
    ) -> Result<Batch, TransportError> {
        let mut samples = Vec::new();
        self.drain_into(&mut samples, max)?;
        if samples.is_empty() && max > 0 {
            match self.ready.timed_wait(|_| {}, wait) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(ipc("waiting for rollouts")(e)),
            }
        }
        self.drain_into(&mut samples, max)?;
        self.check_actors()?;
        self.serve_late_subscribers()?;
        Ok(Batch {
            samples,
            dims: self.settings.dims,
        })
    }

    fn interrupted(&self) -> bool {
        self.interrupt
            .as_ref()
            .is_some_and(|flag| flag.load(Ordering::SeqCst))
    }

    /// Chunks of an iteration the live remote hosts owe.
    fn remote_expected(&self) -> usize {
        self.settings
            .remote
            .as_ref()
            .zip(self.remote.as_ref())
            .map_or(0, |(s, r)| s.chunks_per_slot * r.live_slots())
    }

    /// One wait for chunks (a signal — Ctrl-C, which the trainer turns into a checkpoint — ends
    /// it early, a wake-up like any other), then the actors' and the remote hosts' upkeep.
    fn wait_once(&mut self, samples: &mut Vec<Held>, target: usize) -> Result<(), TransportError> {
        let poll = if self.remote.is_some() {
            REMOTE_POLL
        } else {
            LIVENESS_POLL
        };
        match self.ready.timed_wait(|_| {}, poll) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => return Err(ipc("waiting for rollouts")(e)),
        }
        // What an actor sent before it ended is received before its resources are cleaned up.
        self.drain_into(samples, target)?;
        self.check_actors()?;
        self.serve_late_subscribers()?;
        if let Some(remote) = &mut self.remote {
            remote.serve();
        }
        Ok(())
    }

    /// Names the slots that sent nothing for a while (a stopped or stuck process, a silent host).
    fn warn_silent(&self, samples: &[Held], waited: Duration, timeout: Duration) {
        let silent: Vec<String> = (0..self.stats.actors.len())
            .filter(|&k| {
                !samples
                    .iter()
                    .any(|s| s.header().actor_id as usize == self.slot(k))
            })
            .map(|k| match self.actor_pid(k) {
                Some(pid) => format!("actor {} (pid {pid})", self.slot(k)),
                None => format!("actor {}", self.slot(k)),
            })
            .collect();
        tracing::warn!(
            waited_s = waited.as_secs(),
            "no chunk for {} s from {}: a stopped (SIGSTOP) or stuck process, or a silent host? The run waits up to {} s",
            waited.as_secs(),
            silent.join(", "),
            timeout.as_secs()
        );
    }

    /// The run's slot of local index `k`.
    fn slot(&self, k: usize) -> usize {
        self.settings.first_actor as usize + k
    }

    /// Blocks until every remote slot has a host (each host gets the newest weights and control
    /// state as it joins), or the interrupt flag is raised. Without remote hosts it returns at
    /// once.
    pub fn wait_for_remote_hosts(&mut self) -> Result<(), TransportError> {
        let mut last_log = Instant::now();
        loop {
            let Some(remote) = &mut self.remote else {
                return Ok(());
            };
            remote.serve();
            if remote.claimed_slots() >= remote.slots() {
                return Ok(());
            }
            if last_log.elapsed() > Duration::from_secs(10) {
                last_log = Instant::now();
                tracing::info!(
                    joined = remote.claimed_slots(),
                    of = remote.slots(),
                    "still waiting for remote actor hosts"
                );
            }
            if self.interrupted() {
                return Err(TransportError::Interrupted);
            }
            std::thread::sleep(Duration::from_millis(20));
            self.check_actors()?;
            self.serve_late_subscribers()?;
        }
    }

    /// Every remote host's state, by name (empty without remote hosts).
    pub fn remote_hosts(&self) -> Vec<(String, HostState)> {
        self.remote.as_ref().map_or(Vec::new(), |r| {
            r.hosts()
                .iter()
                .map(|(name, state)| (name.clone(), state.clone()))
                .collect()
        })
    }

    fn drain_into(&mut self, samples: &mut Vec<Held>, count: usize) -> Result<(), TransportError> {
        while samples.len() < count {
            let Some(sample) = self
                .subscriber
                .receive()
                .map_err(ipc("receiving a rollout"))?
            else {
                break;
            };
            let header = *sample.user_header();
            let verdict = self.admit(&header, sample.payload());
            if let Err(e) = verdict {
                tracing::warn!(
                    actor = header.actor_id,
                    sequence = header.sequence,
                    "refused a rollout chunk: {e}"
                );
                self.stats.rejected += 1;
                self.stats.last_rejection = Some(e.to_string());
                continue;
            }
            // A stale chunk was received, not lost: its sequence number counts as seen.
            let index = (header.actor_id - self.settings.first_actor) as usize;
            let actor = &mut self.stats.actors[index];
            if header.sequence != actor.next_sequence {
                tracing::warn!(
                    actor = header.actor_id,
                    expected = actor.next_sequence,
                    got = header.sequence,
                    "rollout sequence jumped"
                );
            }
            actor.counts.lost += header.sequence.saturating_sub(actor.next_sequence);
            actor.next_sequence = header.sequence + 1;
            let lag = self.version.saturating_sub(header.policy_version);
            if lag > self.settings.max_policy_lag {
                tracing::warn!(
                    actor = header.actor_id,
                    lag,
                    "dropped a rollout chunk: policy too stale"
                );
                self.stats.dropped_stale += 1;
                continue;
            }
            actor.counts.chunks += 1;
            samples.push(Held::Shared(sample));
        }
        let Some(remote) = &mut self.remote else {
            return Ok(());
        };
        let (run_id, dims) = (self.settings.run_id, self.settings.dims);
        let stats = &mut self.stats;
        while samples.len() < count {
            let Some(chunk) = remote.next_chunk(
                self.version,
                self.settings.max_policy_lag,
                |header, payload| {
                    validate(header, payload, &dims)?;
                    check_run(header, run_id)
                },
                |slot, event| match event {
                    SlotEvent::Admitted => stats.actors[slot].counts.chunks += 1,
                    SlotEvent::Skipped(n) => stats.actors[slot].counts.lost += n,
                },
            ) else {
                break;
            };
            samples.push(Held::Remote {
                header: chunk.header,
                payload: chunk.payload,
            });
        }
        Ok(())
    }

    /// Validates a received chunk and checks that it belongs to this run and one of its local
    /// actors.
    fn admit(&self, header: &ChunkHeader, payload: &[u8]) -> Result<(), shm_schema::Error> {
        validate(header, payload, &self.settings.dims)?;
        check_run(header, self.settings.run_id)?;
        let first = self.settings.first_actor;
        if header.actor_id < first || (header.actor_id - first) as usize >= self.settings.actors {
            return Err(shm_schema::Error::Invalid {
                what: "rollout chunk",
                field: "actor_id",
                value: header.actor_id as u64,
            });
        }
        Ok(())
    }

    /// A flag whose raising ends a [`Transport::collect`] wait with
    /// [`TransportError::Interrupted`] (the learner's Ctrl-C).
    pub fn set_interrupt(&mut self, flag: Arc<AtomicBool>) {
        self.interrupt = Some(flag);
    }

    /// Respawns actors whose process ended, after cleaning up their shared-memory resources.
    fn check_actors(&mut self) -> Result<(), TransportError> {
        for k in 0..self.children.len() {
            let exited = match self.children[k].as_mut() {
                Some(child) => child.try_wait().ok().flatten(),
                None => continue,
            };
            if let Some(status) = exited {
                self.children[k] = None;
                let stats = &mut self.stats.actors[k];
                if killed_from_outside(status) {
                    // Someone stopped it (a kill, the OOM killer): not a failure to start.
                    tracing::warn!(actor = k, %status, "actor was killed");
                } else if stats.next_sequence == 0 {
                    stats.failed_starts += 1;
                    if stats.failed_starts >= MAX_FAILED_STARTS {
                        return Err(TransportError::ActorKeepsFailing {
                            actor: k,
                            starts: stats.failed_starts,
                            status,
                        });
                    }
                } else {
                    stats.failed_starts = 0;
                }
                tracing::warn!(actor = k, %status, "actor ended; cleaning up and starting it again");
                let cleaned = self.node.try_cleanup_dead_nodes();
                tracing::info!(nodes = cleaned.cleanups, "dead actor resources cleaned up");
                self.stats.actors[k].counts.respawns += 1;
                self.spawn(k)?;
            }
        }
        Ok(())
    }

    pub fn stats(&self) -> &TransportStats {
        &self.stats
    }

    /// The current policy version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Tells the actors to stop, waits for them (killing any that do not stop within `grace`),
    /// and removes the run's services (and iceoryx2's global files when nothing else uses them).
    pub fn shutdown(mut self, grace: Duration) -> Result<(), TransportError> {
        let mode = self
            .last_control
            .mode()
            .unwrap_or(shm_schema::control::Mode::Train);
        self.publish_control(mode, true)?;
        let deadline = Instant::now() + grace;
        for child in self.children.iter_mut().filter_map(Option::as_mut) {
            // Chunks an actor sends while stopping are released with the subscriber.
            while child.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                while self.subscriber.receive().ok().flatten().is_some() {}
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        // The node goes with `self`; if it was the machine's last, its files go too.
        drop(self);
        remove_idle_iceoryx2_files();
        Ok(())
    }
}

impl Drop for Transport {
    /// No orphans: an actor still running when the transport goes is killed and reaped.
    fn drop(&mut self) {
        for child in self.children.iter_mut().filter_map(Option::as_mut) {
            if child.try_wait().ok().flatten().is_none() {
                let _ = child.kill();
            }
            let _ = child.wait();
        }
    }
}
