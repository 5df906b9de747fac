//! The zero-copy rollout transport with real processes: one learner (this test process) and
//! actor processes (`relform actor`), over iceoryx2. Every test uses its own run id, so its
//! services are its own.

use std::collections::BTreeMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use actors::rollout::{Collector, CollectorSettings};
use learner::run::launch::ActorLaunch;
use learner::run::transport::{ActorCommand, Transport, TransportError, TransportSettings};
use shm_schema::rollout_chunk::{ChunkDims, ChunkLayout, carve};
use sim::SimConfig;

const TIMEOUT: Duration = Duration::from_secs(60);

fn unique_run_id(test: u64) -> u64 {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    nanos ^ ((std::process::id() as u64) << 32) ^ (test << 56)
}

/// Kills a process as the OOM killer or `kill -9` would.
fn sigkill(pid: u32) {
    let status = std::process::Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "kill -KILL {pid}");
}

/// The curriculum level the actors start at, and the weights keep them at.
const LEVEL: u32 = 1;

fn config() -> SimConfig {
    let mut c = SimConfig::default();
    c.scenario.level = LEVEL as usize;
    c.scenario.episode_length = 25;
    c
}

fn launch(run_id: u64, chunks_per_version: Option<u64>) -> ActorLaunch {
    ActorLaunch {
        run_id,
        config_toml: toml::to_string(&config()).unwrap(),
        envs: 3,
        steps: 10,
        max_episodes: 4,
        seed: 41,
        sim_threads: 1,
        rehearsal: 0.0,
        policy_seed: 9,
        per_agent_policies: false,
        chunks_per_version,
        backpressure_timeout_s: 60.0,
        teacher: Vec::new(),
        student_drives: false,
        teacher_temperature: 1.0,
    }
}

/// The collector actor `k` runs, built here in-process.
fn local_collector(l: &ActorLaunch, actor: u32) -> Collector {
    let settings = CollectorSettings {
        config: config(),
        envs: l.envs,
        steps: l.steps,
        max_episodes: l.max_episodes,
        seed: l.seed,
        first_env: actor as usize * l.envs,
        sim_threads: l.sim_threads,
        rehearsal: l.rehearsal,
        per_agent_policies: l.per_agent_policies,
        distill: None,
    };
    Collector::new(&settings, l.policy_seed).unwrap()
}

fn start(
    run_id: u64,
    actors: usize,
    chunks_per_version: Option<u64>,
) -> (Transport, ActorLaunch, Collector) {
    start_with(launch(run_id, chunks_per_version), actors, 4)
}

fn start_with(
    l: ActorLaunch,
    actors: usize,
    buffer_per_actor: usize,
) -> (Transport, ActorLaunch, Collector) {
    let run_id = l.run_id;
    let reference = local_collector(&l, 0);
    let settings = TransportSettings {
        run_id,
        actors,
        first_actor: 0,
        remote: None,
        dims: reference.dims(),
        params: reference.policy().params.len(),
        normalizer: 0,
        buffer_per_actor,
        max_policy_lag: u64::MAX,
        actor_command: ActorCommand {
            program: env!("CARGO_BIN_EXE_relform-under-test").into(),
            args: l.to_args().unwrap(),
        },
    };
    (Transport::start(settings).unwrap(), l, reference)
}

fn weights_of(c: &Collector) -> Vec<f32> {
    let mut w = vec![0.0; c.policy().params.len()];
    c.policy().params.write_flat(&mut w).unwrap();
    w
}

/// A 64-byte-aligned scratch payload for an in-process chunk.
fn scratch(dims: &ChunkDims) -> Vec<u64> {
    vec![0u64; ChunkLayout::of(dims).unwrap().bytes / 8 + 16]
}

fn aligned_bytes(buf: &mut [u64], len: usize) -> &mut [u8] {
    let bytes: &mut [u8] = bytemuck::cast_slice_mut(buf);
    let skip = bytes.as_ptr().align_offset(shm_schema::ALIGNMENT);
    &mut bytes[skip..skip + len]
}

#[test]
fn three_actors_deliver_chunks_equal_to_a_single_process_run_of_the_same_seeds() {
    let run_id = unique_run_id(1);
    let (mut sut, l, reference) = start(run_id, 3, None);
    let weights = weights_of(&reference);
    sut.publish_weights(0, LEVEL, &weights, &[]).unwrap();

    // At least 20 chunks from each of 3 actors (however the two cores schedule them), compared
    // byte for byte with this process's own collectors.
    let mut received: BTreeMap<(u32, u64), Vec<u8>> = BTreeMap::new();
    let delivered =
        |r: &BTreeMap<(u32, u64), Vec<u8>>, actor: u32| r.range((actor, 0)..(actor + 1, 0)).count();
    while (0..3).any(|actor| delivered(&received, actor) < 20) {
        assert!(
            received.len() < 1000,
            "after {} chunks, some actor has delivered fewer than 20: {:?}",
            received.len(),
            (0..3).map(|a| delivered(&received, a)).collect::<Vec<_>>()
        );
        let batch = sut.collect(10, TIMEOUT).unwrap();
        for v in batch.views().unwrap() {
            assert_eq!(v.header.run_id, run_id);
            assert_eq!(v.header.policy_version, 0);
            let key = (v.header.actor_id, v.header.sequence);
            let bytes = bytes_of(&v);
            received.insert(key, bytes);
        }
    }
    let dims = reference.dims();
    let layout = ChunkLayout::of(&dims).unwrap();
    for actor in 0..3u32 {
        let mut local = local_collector(&l, actor);
        local.policy().params.read_flat(&weights).unwrap();
        let mine: Vec<_> = received.range((actor, 0)..(actor + 1, 0)).collect();
        for (i, ((_, seq), bytes)) in mine.into_iter().enumerate() {
            assert_eq!(
                *seq, i as u64,
                "actor {actor}: sequence numbers have no gaps"
            );
            let mut buf = scratch(&dims);
            let payload = aligned_bytes(&mut buf, layout.bytes);
            let mut view = carve(payload, &dims).unwrap();
            local.fill(&mut view).unwrap();
            assert!(
                payload == bytes.as_slice(),
                "actor {actor}, chunk {seq} differs from the single-process run"
            );
        }
    }
    assert_eq!(sut.stats().rejected, 0);
    sut.shutdown(Duration::from_secs(10)).unwrap();
}

fn bytes_of(v: &shm_schema::rollout_chunk::ChunkView<'_>) -> Vec<u8> {
    // The payload starts at the obs section (offset 0) and the view's sections cover it; rebuild
    // the whole payload from the slices' common start.
    let start = v.obs.as_ptr() as *const u8;
    let layout = ChunkLayout::of(&v.header.dims).unwrap();
    // SAFETY: `obs` is the first section, at offset 0 of a payload of `layout.bytes` bytes that
    // the batch keeps alive while `v` borrows it.
    unsafe { std::slice::from_raw_parts(start, layout.bytes) }.to_vec()
}

#[test]
fn a_killed_actor_is_respawned_and_only_whole_chunks_are_read() {
    let run_id = unique_run_id(2);
    let (mut sut, _l, reference) = start(run_id, 2, None);
    sut.publish_weights(0, LEVEL, &weights_of(&reference), &[])
        .unwrap();
    drop(sut.collect(6, TIMEOUT).unwrap());

    let pid = sut.actor_pid(0).unwrap();
    sigkill(pid);

    // Keep collecting until the respawned actor 0 has delivered chunks again.
    let mut after_respawn = 0;
    for _ in 0..200 {
        let batch = sut.collect(2, TIMEOUT).unwrap();
        for v in batch.views().unwrap() {
            if v.header.actor_id == 0
                && sut.stats().actors[0].counts.respawns == 1
                && v.header.sequence < 3
            {
                after_respawn += 1;
            }
        }
        if after_respawn >= 2 {
            break;
        }
    }
    assert_eq!(
        sut.stats().actors[0].counts.respawns,
        1,
        "the killed actor was started again"
    );
    assert!(after_respawn >= 2, "the new actor 0 delivers");
    assert_eq!(
        sut.stats().rejected,
        0,
        "no partial or corrupt chunk reached the learner"
    );
    sut.shutdown(Duration::from_secs(10)).unwrap();
}

#[test]
fn weights_published_at_a_version_reach_every_actor_and_chunks_report_it() {
    let run_id = unique_run_id(3);
    // Sync mode: two chunks per version, then each actor waits for the next weights.
    let (mut sut, _l, reference) = start(run_id, 3, Some(2));
    let weights = weights_of(&reference);
    sut.publish_weights(0, LEVEL, &weights, &[]).unwrap();
    let first = sut.collect(6, TIMEOUT).unwrap();
    assert!(
        first
            .views()
            .unwrap()
            .iter()
            .all(|v| v.header.policy_version == 0)
    );
    drop(first);

    sut.publish_weights(7, LEVEL, &weights, &[]).unwrap();
    let second = sut.collect(6, TIMEOUT).unwrap();
    let views = second.views().unwrap();
    assert!(
        views.iter().all(|v| v.header.policy_version == 7),
        "every chunk after the update reports v7"
    );
    let mut actors: Vec<u32> = views.iter().map(|v| v.header.actor_id).collect();
    actors.sort();
    actors.dedup();
    assert_eq!(actors, vec![0, 1, 2], "all three actors received v7");
    drop(second);

    // The curriculum level rides with the weights: every chunk of a version reports the level
    // published with it, the level its new episodes start at, so no chunk of v8 can report the
    // level before.
    sut.publish_weights(8, 3, &weights, &[]).unwrap();
    let third = sut.collect(6, TIMEOUT).unwrap();
    assert!(
        third
            .views()
            .unwrap()
            .iter()
            .all(|v| v.header.level == 3 && v.header.policy_version == 8)
    );
    drop(third);
    sut.shutdown(Duration::from_secs(10)).unwrap();
}

#[test]
fn a_slow_learner_makes_the_actor_wait_and_no_chunk_is_lost() {
    let run_id = unique_run_id(6);
    let (mut sut, _l, reference) = start_with(launch(run_id, None), 1, 2);
    sut.publish_weights(0, LEVEL, &weights_of(&reference), &[])
        .unwrap();
    // The learner does not read for a while: the actor fills the 2-chunk buffer and must wait.
    std::thread::sleep(Duration::from_millis(1500));
    let mut sequences = Vec::new();
    while sequences.len() < 20 {
        let batch = sut.collect(1, TIMEOUT).unwrap();
        sequences.extend(batch.views().unwrap().iter().map(|v| v.header.sequence));
    }
    assert_eq!(
        sequences,
        (0..20).collect::<Vec<u64>>(),
        "every chunk arrives, in order"
    );
    assert_eq!(
        sut.stats().actors[0].counts.respawns,
        0,
        "the actor waited rather than failing"
    );
    sut.shutdown(Duration::from_secs(10)).unwrap();
}

#[test]
fn an_actor_blocked_on_a_learner_that_stopped_reading_gives_up_after_its_timeout() {
    let run_id = unique_run_id(7);
    let mut l = launch(run_id, None);
    l.backpressure_timeout_s = 0.5;
    let (mut sut, _l, reference) = start_with(l, 1, 1);
    sut.publish_weights(0, LEVEL, &weights_of(&reference), &[])
        .unwrap();
    drop(sut.collect(1, TIMEOUT).unwrap());
    let pid = sut.actor_pid(0).unwrap();
    // Stop reading: the buffer of 1 fills, the next send blocks; the actor must end instead of
    // hanging there.
    let gone = std::time::Instant::now();
    while std::path::Path::new(&format!("/proc/{pid}")).exists()
        && std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| !s.contains(") Z "))
    {
        assert!(gone.elapsed() < TIMEOUT, "the blocked actor never gave up");
        std::thread::sleep(Duration::from_millis(50));
    }
    // The learner notices, cleans up and starts it again; the chunk the actor had sent before
    // it blocked is still delivered.
    let mut received = 0;
    while sut.stats().actors[0].counts.respawns == 0 || received < 3 {
        received += sut.collect(1, TIMEOUT).unwrap().len();
    }
    // At least once: on a loaded machine the test may read slowly enough that the restarted
    // actor, with its 0.5 s timeout, gives up again.
    assert!(sut.stats().actors[0].counts.respawns >= 1);
    sut.shutdown(Duration::from_secs(10)).unwrap();
}

#[test]
fn an_actor_killed_again_and_again_before_its_first_chunk_is_started_again_each_time() {
    let run_id = unique_run_id(11);
    let (mut sut, _l, reference) = start(run_id, 1, None);
    // No weights yet: the actor waits for them and delivers nothing before it is killed.
    for kill in 1..=4 {
        let pid = sut.actor_pid(0).unwrap();
        sigkill(pid);
        let deadline = std::time::Instant::now() + TIMEOUT;
        while sut.stats().actors[0].counts.respawns < kill {
            assert!(
                std::time::Instant::now() < deadline,
                "kill {kill}: no respawn"
            );
            match sut.collect(1, Duration::from_millis(300)) {
                Err(TransportError::Timeout(..)) => {}
                Err(e) => panic!("kill {kill} ended the run: {e}"),
                Ok(_) => panic!("no chunk can come before the weights"),
            }
        }
    }
    sut.publish_weights(0, LEVEL, &weights_of(&reference), &[])
        .unwrap();
    drop(sut.collect(2, TIMEOUT).unwrap());
    assert_eq!(sut.stats().actors[0].counts.respawns, 4);
    sut.shutdown(Duration::from_secs(10)).unwrap();
}

#[test]
fn an_actor_that_fails_at_every_start_is_reported_not_restarted_forever() {
    let run_id = unique_run_id(8);
    let mut l = launch(run_id, None);
    l.config_toml = "[lidar]\nbeams = 12\n".into();
    let (mut sut, _l, reference) = start_with(l, 1, 2);
    sut.publish_weights(0, LEVEL, &weights_of(&reference), &[])
        .unwrap();
    let err = sut
        .collect(1, TIMEOUT)
        .err()
        .expect("the actor cannot start");
    assert!(
        matches!(
            err,
            TransportError::ActorKeepsFailing {
                actor: 0,
                starts: 3,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn a_second_learner_with_the_same_run_id_is_refused() {
    let run_id = unique_run_id(4);
    let (first, _l, reference) = start(run_id, 0, None);
    let l = launch(run_id, None);
    let settings = TransportSettings {
        run_id,
        actors: 0,
        first_actor: 0,
        remote: None,
        dims: reference.dims(),
        params: reference.policy().params.len(),
        normalizer: 0,
        buffer_per_actor: 4,
        max_policy_lag: u64::MAX,
        actor_command: ActorCommand {
            program: env!("CARGO_BIN_EXE_relform-under-test").into(),
            args: l.to_args().unwrap(),
        },
    };
    let err = Transport::start(settings)
        .err()
        .expect("the run id is taken");
    assert!(matches!(err, TransportError::RunIdInUse { .. }), "{err}");
    assert!(err.to_string().contains("already in use"));
    drop(first);
}

mod bad_chunks {
    //! Chunks forged by this process on the run's rollout service, as an actor of another build
    //! or a corrupted one would send them.

    use super::*;
    use iceoryx2::port::update_connections::UpdateConnections;
    use shm_schema::rollout_chunk::ChunkHeader;

    /// Sends one forged chunk (byte k of its payload is `payload_byte(k)`) from a thread of its own while the learner receives, so the
    /// learner's subscriber can connect to the forger's new publisher. The forger lives until
    /// the learner has judged the chunk (a publisher's unread samples go with it).
    fn forge(
        sut: &mut Transport,
        run_id: u64,
        dims: ChunkDims,
        edit: impl Fn(&mut ChunkHeader) + Send + 'static,
        payload_len: usize,
        payload_byte: impl Fn(usize) -> u8 + Send + 'static,
    ) {
        let (judged, wait_judged) = std::sync::mpsc::channel::<()>();
        let forger = std::thread::spawn(move || {
            let node = shm_schema::domain::create_node().unwrap();
            let service = node
                .service_builder(&shm_schema::services::rollouts(run_id).unwrap())
                .publish_subscribe::<[u8]>()
                .user_header::<ChunkHeader>()
                .open()
                .unwrap();
            let publisher = service
                .publisher_builder()
                .initial_max_slice_len(payload_len.max(1))
                .create()
                .unwrap();
            let mut header = ChunkHeader {
                schema_version: shm_schema::SCHEMA_VERSION,
                actor_id: 0,
                run_id,
                sequence: 0,
                policy_version: 0,
                level: 0,
                episodes: 0,
                dims,
            };
            edit(&mut header);
            for _ in 0..2000 {
                publisher.update_connections().unwrap();
                let sample = publisher.loan_slice_uninit(payload_len).unwrap();
                let mut sample = sample.write_from_fn(&payload_byte);
                *sample.user_header_mut() = header;
                if sample.send().unwrap() == 1 {
                    wait_judged.recv_timeout(TIMEOUT).ok();
                    return;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            panic!("the learner never connected to the forger");
        });
        let rejected = sut.stats().rejected;
        let started = std::time::Instant::now();
        while sut.stats().rejected == rejected && started.elapsed() < TIMEOUT {
            // Nothing valid arrives: every wait times out, and the forged chunk is refused.
            let _ = sut.collect(1, Duration::from_millis(100));
            if forger.is_finished() {
                break;
            }
        }
        judged.send(()).ok();
        forger.join().unwrap();
    }

    #[test]
    fn a_chunk_of_another_schema_version_or_truncated_is_refused_naming_the_field() {
        let run_id = unique_run_id(5);
        let (mut sut, _l, reference) = start(run_id, 0, None);
        let dims = reference.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;

        forge(
            &mut sut,
            run_id,
            dims,
            |h| h.schema_version += 1,
            bytes,
            |_| 0,
        );
        let err = sut.collect(1, Duration::from_millis(300)).err().unwrap();
        assert!(
            matches!(err, TransportError::Timeout(..)),
            "nothing valid was received"
        );
        assert_eq!(sut.stats().rejected, 1);
        let why = sut.stats().last_rejection.clone().unwrap();
        assert!(
            why.contains("schema version")
                && why.contains(&(shm_schema::SCHEMA_VERSION + 1).to_string()),
            "{why}"
        );

        forge(&mut sut, run_id, dims, |_| {}, bytes - 64, |_| 0);
        assert_eq!(sut.stats().rejected, 2);
        let why = sut.stats().last_rejection.clone().unwrap();
        assert!(
            why.contains("payload") && why.contains(&bytes.to_string()),
            "{why}"
        );

        forge(
            &mut sut,
            run_id,
            dims,
            |h| h.dims.obs_width += 1,
            bytes,
            |_| 0,
        );
        let why = sut.stats().last_rejection.clone().unwrap();
        assert!(why.contains("obs_width"), "{why}");
        assert_eq!(
            sut.stats().rejected,
            3,
            "the learner keeps running and counting"
        );
    }

    #[test]
    fn a_chunk_with_an_action_out_of_range_is_refused_naming_the_element() {
        let run_id = unique_run_id(12);
        let (mut sut, _l, reference) = start(run_id, 0, None);
        let dims = reference.dims();
        let layout = ChunkLayout::of(&dims).unwrap();
        // actions[1] = 0xffffffff, every other byte 0 (a valid chunk otherwise).
        let first = layout.actions.offset + 4;
        forge(
            &mut sut,
            run_id,
            dims,
            |_| {},
            layout.bytes,
            move |k| {
                if (first..first + 4).contains(&k) {
                    0xff
                } else {
                    0
                }
            },
        );
        assert_eq!(sut.stats().rejected, 1);
        let why = sut.stats().last_rejection.clone().unwrap();
        assert!(why.contains("`actions`[1] = 4294967295"), "{why}");
    }
}
