//! The actor process: connects to its run's iceoryx2 services, receives weights, and streams
//! rollout chunks written in place into loaned shared-memory samples (docs/ARCHITECTURE.md).
//!
//! The learner creates every service before it spawns the actors; an actor only opens them, so
//! the quality-of-service settings are stated once, on the learner's side. What the actor does
//! about iceoryx2's traps for a stream that must not lose samples:
//!
//! - no silent overflow (iceoryx2's default, safe overflow, overwrites the oldest sample
//!   unannounced): the learner's service has safe overflow off, and the publisher retries
//!   while the learner's buffer is full (backpressure: the actor waits), sleeping between tries
//!   rather than spinning on the two cores;
//! - no endless hang on a dead learner (a publisher blocked on a full buffer whose subscriber
//!   died waits forever): the backpressure handler gives up (the send fails, the actor exits
//!   with an error) when the learner process is gone or after a timeout;
//! - no sample sent into the void at start-up (`send()` can reach 0 subscribers while the
//!   subscriber's side is not attached yet): the actor waits for the first weights (proof the
//!   learner is up) and for the learner's subscriber; its first chunk is sent again until the
//!   subscriber has connected to the new publisher; a later send that reaches nobody is an
//!   error, not a lost chunk;
//! - no busy polling (a subscriber cannot block by itself, and polling processes on two cores
//!   collapse throughput): waits block on event listeners.

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

use shm_schema::control::Control;
use shm_schema::rollout_chunk::{ChunkHeader, ChunkLayout, carve};
use shm_schema::weights::WeightsHeader;
use shm_schema::{SCHEMA_VERSION, services};

use crate::error::{Error, Result, ipc};
use crate::policy::ValueScale;
use crate::rollout::{Collector, CollectorSettings};

/// How long an actor waits on its listener before checking that the learner still lives.
const LIVENESS_POLL: Duration = Duration::from_millis(200);
/// Pause between two tries of a send blocked by a full learner buffer.
const BACKPRESSURE_PAUSE: Duration = Duration::from_micros(500);

/// Everything an actor process needs.
#[derive(Debug, Clone)]
pub struct ActorSettings {
    pub run_id: u64,
    pub actor_id: u32,
    pub collector: CollectorSettings,
    /// Seed of the initial network (replaced by the first weights).
    pub policy_seed: u64,
    /// Sync mode: after this many chunks of one policy version, wait for a newer one. `None`:
    /// async, keep collecting with the newest weights received.
    pub chunks_per_version: Option<u64>,
    /// Give up a blocked send (and exit) after this long.
    pub backpressure_timeout: Duration,
}

/// Environment variables an actor process starts with (candle reads them once, at its first
/// op): its CPU thread pool down to one thread. Its barrier pool yields in a loop while it
/// waits, which takes the second core from the simulator and the learner, and at an actor's
/// batch sizes a second thread does not pay (median of 3 runs of `bench transport`'s rollout:
/// 80 k agent-steps/s with the default pool, 115 k with one thread).
pub const PROCESS_ENV: &[(&str, &str)] = &[("CANDLE_NUM_THREADS", "1"), ("RAYON_NUM_THREADS", "1")];

/// Runs the actor until the learner says stop (Ok) or goes away (Err).
pub fn run(settings: &ActorSettings) -> Result<()> {
    // candle runs on the global pool: one thread, so the tiny matmuls of inference do not wake
    // a pool (the environments step on their own pool).
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global();
    let learner_pid = std::os::unix::process::parent_id();
    let learner_alive = move || std::os::unix::process::parent_id() == learner_pid;

    // Only iceoryx2's errors reach the log, unless IOX2_LOG_LEVEL asks for more.
    set_log_level_from_env_or(LogLevel::Error);
    let run = settings.run_id;
    let node = shm_schema::domain::create_node()?;
    let rollouts = node
        .service_builder(&services::rollouts(run)?)
        .publish_subscribe::<[u8]>()
        .user_header::<ChunkHeader>()
        .open()
        .map_err(ipc("opening the rollout service"))?;
    let ready = node
        .service_builder(&services::rollouts_ready(run)?)
        .event()
        .open()
        .map_err(ipc("opening the rollout event"))?
        .notifier_builder()
        .create()
        .map_err(ipc("creating the rollout notifier"))?;
    let weights = node
        .service_builder(&services::weights(run)?)
        .publish_subscribe::<[f32]>()
        .user_header::<WeightsHeader>()
        .open()
        .map_err(ipc("opening the weights service"))?
        .subscriber_builder()
        .create()
        .map_err(ipc("subscribing to weights"))?;
    let control = node
        .service_builder(&services::control(run)?)
        .publish_subscribe::<Control>()
        .open()
        .map_err(ipc("opening the control service"))?
        .subscriber_builder()
        .create()
        .map_err(ipc("subscribing to control"))?;
    let wakeup = node
        .service_builder(&services::actors_wakeup(run)?)
        .event()
        .open()
        .map_err(ipc("opening the wake-up event"))?
        .listener_builder()
        .create()
        .map_err(ipc("creating the wake-up listener"))?;

    let mut collector = Collector::new(&settings.collector, settings.policy_seed)?;
    let dims = collector.dims();
    let layout = ChunkLayout::of(&dims)?;
    let timeout = settings.backpressure_timeout;
    let publisher = rollouts
        .publisher_builder()
        .initial_max_slice_len(layout.bytes)
        .max_loaned_samples(1)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(move |info: &BackpressureInfo| {
            if info.elapsed_time > timeout || !learner_alive() {
                BackpressureAction::DiscardDataAndFail
            } else {
                std::thread::sleep(BACKPRESSURE_PAUSE);
                BackpressureAction::Retry
            }
        })
        .create()
        .map_err(ipc("creating the rollout publisher"))?;

    let params_len = collector.policy().params.len();
    let mut version = None;
    let mut stop = false;
    // Block for the first weights: they prove the learner is up and ready to receive.
    while version.is_none() && !stop {
        wait(&wakeup, &learner_alive)?;
        version = take_weights(&weights, &mut collector, params_len, settings.run_id)?.or(version);
        stop = stop_requested(&control)?;
    }
    // The learner's subscriber must be attached before the first sample, or send() reaches nobody.
    let started = Instant::now();
    while rollouts.dynamic_config().number_of_subscribers() == 0 {
        if started.elapsed() > timeout || !learner_alive() {
            return Err(Error::LearnerGone(
                "its rollout subscriber never appeared".into(),
            ));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    publisher
        .update_connections()
        .map_err(ipc("connecting to the learner"))?;
    tracing::debug!(actor = settings.actor_id, version = ?version, "streaming rollouts");

    let mut sequence = 0u64;
    let mut sent_at_version = 0u64;
    while !stop {
        let current = version.expect("weights received before the loop");
        let sample = publisher
            .loan_slice_uninit(layout.bytes)
            .map_err(ipc("loaning a rollout sample"))?;
        // SAFETY: the payload is a mapping of a tmpfs file, which the kernel zero-fills and which
        // earlier chunks overwrote: its bytes are always initialized. `carve` then hands every
        // section to the collector, which writes every element (tests fill buffers with NaN to
        // check that), so no stale byte of an earlier chunk is ever read as data.
        let mut sample = unsafe { sample.assume_init() };
        let mut chunk = carve(sample.payload_mut(), &dims)?;
        let episodes = collector.fill(&mut chunk)?;
        *sample.user_header_mut() = ChunkHeader {
            schema_version: SCHEMA_VERSION,
            actor_id: settings.actor_id,
            run_id: run,
            sequence,
            policy_version: current,
            level: collector.level() as u32,
            episodes: episodes as u32,
            dims,
        };
        // Until the learner's subscriber has seen this new publisher (it does so when it next
        // receives), a send reaches nobody. Keep the first chunk until it is delivered.
        let first_chunk =
            (sequence == 0).then(|| (*sample.user_header(), sample.payload().to_vec()));
        let mut delivered = sample
            .send()
            .map_err(|e| Error::LearnerGone(format!("sending chunk {sequence}: {e:?}")))?;
        let started = Instant::now();
        while delivered == 0 {
            let Some((header, payload)) = &first_chunk else {
                return Err(Error::LearnerGone(format!(
                    "chunk {sequence} reached no subscriber"
                )));
            };
            if started.elapsed() > timeout || !learner_alive() {
                return Err(Error::LearnerGone(
                    "the learner never connected to this actor".into(),
                ));
            }
            std::thread::sleep(Duration::from_millis(2));
            let retry = publisher
                .loan_slice_uninit(payload.len())
                .map_err(ipc("loaning a rollout sample"))?;
            let mut retry = retry.write_from_fn(|i| payload[i]);
            *retry.user_header_mut() = *header;
            delivered = retry
                .send()
                .map_err(|e| Error::LearnerGone(format!("sending chunk {sequence}: {e:?}")))?;
        }
        ready.notify().map_err(ipc("notifying the learner"))?;
        tracing::debug!(
            actor = settings.actor_id,
            sequence,
            delivered,
            level = collector.level(),
            "chunk sent"
        );
        sequence += 1;
        sent_at_version += 1;

        // Newest control and weights; in sync mode, once this policy version's share is sent,
        // wait until the learner publishes the next one.
        loop {
            stop = stop_requested(&control)?;
            if let Some(v) = take_weights(&weights, &mut collector, params_len, run)? {
                if v != current {
                    sent_at_version = 0;
                }
                version = Some(v);
            }
            let share_sent = settings
                .chunks_per_version
                .is_some_and(|k| sent_at_version >= k);
            if stop || !share_sent {
                break;
            }
            wait(&wakeup, &learner_alive)?;
        }
    }
    Ok(())
}

/// Waits for a wake-up (or a liveness poll), failing when the learner is gone.
fn wait(
    listener: &iceoryx2::port::listener::Listener<ipc::Service>,
    learner_alive: &impl Fn() -> bool,
) -> Result<()> {
    // A signal that interrupts the wait (SIGCONT after a SIGSTOP, say) is a wake-up like any
    // other: the actor looks again and goes on.
    match listener.timed_wait(|_| {}, LIVENESS_POLL) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
        Err(e) => return Err(ipc("waiting for the learner")(e)),
    }
    if learner_alive() {
        Ok(())
    } else {
        Err(Error::LearnerGone("its process ended".into()))
    }
}

/// Loads the newest weights if any arrived, and the curriculum level they start episodes at;
/// returns their version.
fn take_weights(
    subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Service, [f32], WeightsHeader>,
    collector: &mut Collector,
    params_len: usize,
    run_id: u64,
) -> Result<Option<u64>> {
    let mut newest = None;
    while let Some(sample) = subscriber.receive().map_err(ipc("receiving weights"))? {
        newest = Some(sample);
    }
    let Some(sample) = newest else {
        return Ok(None);
    };
    let header = sample.user_header();
    if header.run_id != run_id {
        return Err(shm_schema::Error::Mismatch {
            what: "weights",
            field: "run_id",
            found: header.run_id,
            expected: run_id,
        }
        .into());
    }
    let (params, normalizer) = header.split(sample.payload(), params_len)?;
    let scale = ValueScale::from_normalizer(normalizer).map_err(Error::BadWeights)?;
    collector.policy().params.read_flat(params)?;
    collector.set_value_scale(scale);
    collector.set_level(header.level as usize)?;
    Ok(Some(header.policy_version))
}

/// Reads the newest control message; returns whether to stop.
fn stop_requested(
    subscriber: &iceoryx2::port::subscriber::Subscriber<ipc::Service, Control, ()>,
) -> Result<bool> {
    let mut newest = None;
    while let Some(sample) = subscriber.receive().map_err(ipc("receiving control"))? {
        newest = Some(*sample.payload());
    }
    let Some(c) = newest else { return Ok(false) };
    c.mode()?;
    Ok(c.stop != 0)
}
