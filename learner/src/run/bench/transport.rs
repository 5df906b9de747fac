//! `relform bench transport`: chunks per second between producer processes and one consumer,
//! over iceoryx2 zero-copy (the producer writes into the loaned sample, the consumer reads it
//! in place) against a Unix domain socket (the producer writes a buffer that the kernel copies,
//! the consumer reads into a buffer of its own: a copy on each side), and over Zenoh as remote
//! actor hosts use it (each producer a client session logged in with a run's credentials,
//! blocking puts over TCP to a listening consumer; across hosts when the producers run in
//! another network namespace). Every producer writes every byte of every chunk and the
//! consumer reads every byte, so the work around the transport is the same. Then, in a real
//! rollout, the share of an actor's time spent in transport and its agent-steps per second with
//! inference included.

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use serde::Serialize;
use std::hint::black_box;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use actors::rollout::{Collector, CollectorSettings};
use shm_schema::rollout_chunk::{ChunkHeader, ChunkLayout, carve};

use crate::run::bench::check_seconds;

/// What is measured by `relform bench transport`.
#[derive(Debug, Clone)]
pub struct TransportBench {
    /// Comma-separated chunk sizes in bytes.
    pub chunk_bytes: Vec<usize>,
    /// Comma-separated numbers of producer processes.
    pub actors: Vec<usize>,
    /// Seconds measured per figure (after a warm-up of a quarter of it).
    pub seconds: f64,
    /// Environments of the rollout measurement's actor (4 agents each, the default scenario).
    pub rollout_envs: usize,
    /// Only the rollout measurement, in this process (how `bench transport` runs it: in a
    /// process started with an actor's environment, `actors::actor::PROCESS_ENV`).
    pub rollout_only: bool,
    /// The transports measured: `iceoryx2`, `uds`, `zenoh`.
    pub transports: Vec<String>,
    /// Where the Zenoh consumer listens.
    pub zenoh_listen: String,
    /// Run the producers in this network namespace (`ip netns exec`), to measure across a link.
    pub producer_netns: Option<String>,
}

/// What is measured by the hidden `relform bench transport-producer`.
#[derive(Debug, Clone)]
pub struct Producer {
    pub transport: String,
    /// iceoryx2 service name, or Unix socket path.
    pub name: String,
    pub bytes: usize,
    /// Seconds to produce for.
    pub seconds: f64,
    /// Zenoh: the run's credentials file.
    pub credentials: Option<PathBuf>,
}

#[derive(Serialize)]
struct Line {
    transport: &'static str,
    chunk_bytes: usize,
    actors: usize,
    chunks_per_s: f64,
    gb_per_s: f64,
    /// The producers' network namespace, when measured across a link.
    #[serde(skip_serializing_if = "Option::is_none")]
    netns: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    transport_fraction: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    agent_steps_per_s: Option<f64>,
}

impl Line {
    fn throughput(
        transport: &'static str,
        chunk_bytes: usize,
        actors: usize,
        chunks: u64,
        seconds: f64,
    ) -> Self {
        let chunks_per_s = chunks as f64 / seconds;
        Line {
            transport,
            chunk_bytes,
            actors,
            chunks_per_s,
            gb_per_s: chunks_per_s * chunk_bytes as f64 / 1e9,
            netns: None,
            transport_fraction: None,
            agent_steps_per_s: None,
        }
    }
}

const BENCH_BUFFER: usize = 4;

pub fn transport(args: &TransportBench) -> anyhow::Result<()> {
    set_log_level_from_env_or(LogLevel::Error);
    check_seconds(args.seconds)?;
    for (flag, values) in [
        ("--chunk-bytes", &args.chunk_bytes),
        ("--actors", &args.actors),
    ] {
        if let Some(zero) = values.iter().find(|&&v| v == 0) {
            anyhow::bail!("{flag} {zero}: every value must be at least 1");
        }
    }
    anyhow::ensure!(
        args.rollout_envs >= 1,
        "--rollout-envs 0: the rollout measurement needs at least one environment"
    );
    if args.rollout_only {
        println!("{}", serde_json::to_string(&rollout(args)?)?);
        return Ok(());
    }
    for name in &args.transports {
        anyhow::ensure!(
            ["iceoryx2", "uds", "zenoh"].contains(&name.as_str()),
            "--transport {name}: measure iceoryx2, uds or zenoh"
        );
    }
    for &bytes in &args.chunk_bytes {
        for &actors in &args.actors {
            for name in &args.transports {
                let line = match name.as_str() {
                    "iceoryx2" => iceoryx2_pair(bytes, actors, args.seconds)?,
                    "uds" => socket_pair(bytes, actors, args.seconds)?,
                    _ => zenoh_pair(bytes, actors, args)?,
                };
                println!("{}", serde_json::to_string(&line)?);
            }
        }
    }
    if !args.transports.iter().any(|t| t == "iceoryx2") {
        return Ok(());
    }
    let status = Command::new(std::env::current_exe()?)
        .envs(actors::actor::PROCESS_ENV.iter().copied())
        .args([
            "bench",
            "transport",
            "--rollout-only",
            "--seconds",
            &args.seconds.to_string(),
        ])
        .args(["--rollout-envs", &args.rollout_envs.to_string()])
        .status()?;
    anyhow::ensure!(status.success(), "the rollout measurement failed: {status}");
    Ok(())
}

fn spawn_producers(
    transport: &str,
    name: &str,
    bytes: usize,
    actors: usize,
    seconds: f64,
) -> anyhow::Result<Vec<Child>> {
    spawn_producers_with(transport, name, bytes, actors, seconds, None, None)
}

/// Producer processes, logged in with `credentials` if given, inside network namespace `netns`
/// if given.
fn spawn_producers_with(
    transport: &str,
    name: &str,
    bytes: usize,
    actors: usize,
    seconds: f64,
    credentials: Option<&std::path::Path>,
    netns: Option<&str>,
) -> anyhow::Result<Vec<Child>> {
    let program = std::env::current_exe()?;
    (0..actors)
        .map(|_| {
            let mut command = match netns {
                Some(ns) => {
                    let mut c = Command::new("ip");
                    c.args(["netns", "exec", ns]).arg(&program);
                    c
                }
                None => Command::new(&program),
            };
            command
                .args([
                    "bench",
                    "transport-producer",
                    "--transport",
                    transport,
                    "--name",
                    name,
                ])
                .args([
                    "--bytes",
                    &bytes.to_string(),
                    "--seconds",
                    &seconds.to_string(),
                ]);
            if let Some(path) = credentials {
                command.arg("--credentials").arg(path);
            }
            Ok(command.spawn()?)
        })
        .collect()
}

/// Reads every byte of a chunk, as a learner consuming it would.
fn consume(payload: &[u8]) -> u64 {
    let words: &[u64] = bytemuck::cast_slice(&payload[..payload.len() / 8 * 8]);
    words.iter().fold(0u64, |a, &w| a.wrapping_add(w))
}

fn bench_name(kind: &str) -> String {
    format!(
        "relform/bench/{kind}/{}-{}",
        std::process::id(),
        Instant::now().elapsed().as_nanos()
    )
}

fn iceoryx2_pair(bytes: usize, actors: usize, seconds: f64) -> anyhow::Result<Line> {
    let node = shm_schema::domain::create_node()?;
    node.try_cleanup_dead_nodes();
    let name = bench_name("iceoryx2");
    let service = node
        .service_builder(&ServiceName::new(&name)?)
        .publish_subscribe::<[u8]>()
        .payload_alignment(Alignment::new(shm_schema::ALIGNMENT).expect("a power of two"))
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(BENCH_BUFFER)
        .subscriber_max_borrowed_samples(BENCH_BUFFER)
        .max_publishers(actors)
        .max_subscribers(1)
        .create()?;
    let subscriber = service.subscriber_builder().create()?;
    // As the learner does: block on an event the producers notify after each send.
    let listener = node
        .service_builder(&ServiceName::new(&format!("{name}/ready"))?)
        .event()
        .create()?
        .listener_builder()
        .create()?;
    let warm_up = seconds / 4.0;
    let mut children = spawn_producers("iceoryx2", &name, bytes, actors, warm_up + seconds + 1.0)?;
    let start = Instant::now();
    let (mut chunks, mut sink) = (0u64, 0u64);
    let window = Duration::from_secs_f64(warm_up)..Duration::from_secs_f64(warm_up + seconds);
    while start.elapsed() < window.end {
        match subscriber.receive()? {
            Some(sample) => {
                sink = sink.wrapping_add(consume(sample.payload()));
                if window.contains(&start.elapsed()) {
                    chunks += 1;
                }
            }
            None => {
                listener.timed_wait(|_| {}, Duration::from_millis(10))?;
            }
        }
    }
    black_box(sink);
    drop(subscriber);
    for c in &mut children {
        c.kill().ok();
        c.wait().ok();
    }
    node.try_cleanup_dead_nodes();
    Ok(Line::throughput("iceoryx2", bytes, actors, chunks, seconds))
}

#[cfg(feature = "remote")]
fn zenoh_pair(bytes: usize, actors: usize, args: &TransportBench) -> anyhow::Result<Line> {
    use zenoh::Wait;
    let seconds = args.seconds;
    let dir = std::env::temp_dir().join(format!("relform-bench-zenoh-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let credentials = dir.join("credentials");
    let _ = std::fs::remove_file(&credentials);
    crate::run::remote::Credentials::create(&credentials)?;
    let session = zenoh::open(crate::run::remote::learner_config(
        &args.zenoh_listen,
        &credentials,
    )?)
    .wait()
    .map_err(|e| anyhow::anyhow!("listening on {}: {e}", args.zenoh_listen))?;
    let subscriber = session
        .declare_subscriber("relform/bench/*")
        .with(zenoh::handlers::FifoChannel::new(BENCH_BUFFER * actors))
        .wait()
        .map_err(crate::run::remote::zenoh_error("subscribing"))?;
    let warm_up = seconds / 4.0;
    // Producers that must first connect get a few seconds more.
    let mut children = spawn_producers_with(
        "zenoh",
        &args.zenoh_listen,
        bytes,
        actors,
        warm_up + seconds + 3.0,
        Some(&credentials),
        args.producer_netns.as_deref(),
    )?;
    // Start the clock at the first chunk: the producers' start-up is not the transport's.
    let first = subscriber
        .recv_timeout(Duration::from_secs(20))
        .map_err(crate::run::remote::zenoh_error("receiving"))?
        .ok_or_else(|| anyhow::anyhow!("no Zenoh producer connected within 20 s"))?;
    let mut sink = consume(&first.payload().to_bytes());
    let start = Instant::now();
    let mut chunks = 0u64;
    let window = Duration::from_secs_f64(warm_up)..Duration::from_secs_f64(warm_up + seconds);
    while start.elapsed() < window.end {
        if let Some(sample) = subscriber
            .recv_timeout(Duration::from_millis(10))
            .map_err(crate::run::remote::zenoh_error("receiving"))?
        {
            sink = sink.wrapping_add(consume(&sample.payload().to_bytes()));
            if window.contains(&start.elapsed()) {
                chunks += 1;
            }
        }
    }
    black_box(sink);
    for c in &mut children {
        c.kill().ok();
        c.wait().ok();
    }
    let _ = std::fs::remove_dir_all(&dir);
    let mut line = Line::throughput("zenoh", bytes, actors, chunks, seconds);
    line.netns = args.producer_netns.clone();
    Ok(line)
}

#[cfg(not(feature = "remote"))]
fn zenoh_pair(_bytes: usize, _actors: usize, _args: &TransportBench) -> anyhow::Result<Line> {
    anyhow::bail!("--transport zenoh: this relform was built without the `remote` feature")
}

fn socket_pair(bytes: usize, actors: usize, seconds: f64) -> anyhow::Result<Line> {
    let path: PathBuf =
        std::env::temp_dir().join(format!("relform-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)?;
    let warm_up = seconds / 4.0;
    let mut children = spawn_producers(
        "uds",
        &path.display().to_string(),
        bytes,
        actors,
        warm_up + seconds + 1.0,
    )?;
    let start = Instant::now();
    let chunks = Arc::new(AtomicU64::new(0));
    let window = Duration::from_secs_f64(warm_up)..Duration::from_secs_f64(warm_up + seconds);
    let readers: Vec<_> = (0..actors)
        .map(|_| {
            let (mut stream, _) = listener.accept()?;
            let (chunks, window) = (Arc::clone(&chunks), window.clone());
            Ok(std::thread::spawn(move || {
                let mut buffer = vec![0u8; bytes];
                let mut sink = 0u64;
                while start.elapsed() < window.end && stream.read_exact(&mut buffer).is_ok() {
                    sink = sink.wrapping_add(consume(&buffer));
                    if window.contains(&start.elapsed()) {
                        chunks.fetch_add(1, Ordering::Relaxed);
                    }
                }
                black_box(sink);
            }))
        })
        .collect::<anyhow::Result<_>>()?;
    for r in readers {
        r.join()
            .map_err(|_| anyhow::anyhow!("a socket reader panicked"))?;
    }
    for c in &mut children {
        c.kill().ok();
        c.wait().ok();
    }
    let _ = std::fs::remove_file(&path);
    Ok(Line::throughput(
        "uds",
        bytes,
        actors,
        chunks.load(Ordering::Relaxed),
        seconds,
    ))
}

/// A producer process: writes every byte of every chunk, as fast as the consumer takes them.
pub fn producer(args: &Producer) -> anyhow::Result<()> {
    set_log_level_from_env_or(LogLevel::Error);
    let deadline = Instant::now() + Duration::from_secs_f64(args.seconds);
    let mut k = 0u8;
    match args.transport.as_str() {
        "iceoryx2" => {
            let node = shm_schema::domain::create_node()?;
            let service = node
                .service_builder(&ServiceName::new(&args.name)?)
                .publish_subscribe::<[u8]>()
                .open()?;
            // Retry on a full buffer, yielding the core to the consumer between tries.
            let publisher = service
                .publisher_builder()
                .initial_max_slice_len(args.bytes)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(|_: &iceoryx2::port::BackpressureInfo| {
                    std::thread::yield_now();
                    iceoryx2::port::BackpressureAction::Retry
                })
                .create()?;
            let notifier = node
                .service_builder(&ServiceName::new(&format!("{}/ready", args.name))?)
                .event()
                .open()?
                .notifier_builder()
                .create()?;
            publisher.update_connections()?;
            while Instant::now() < deadline {
                let sample = publisher.loan_slice_uninit(args.bytes)?;
                // The chunk is written in place; every byte once.
                let sample = sample.write_from_fn(|_| k);
                sample.send()?;
                notifier.notify()?;
                k = k.wrapping_add(1);
            }
        }
        "uds" => {
            let mut stream = UnixStream::connect(&args.name)?;
            let mut buffer = vec![0u8; args.bytes];
            while Instant::now() < deadline {
                buffer.fill(k);
                if stream.write_all(&buffer).is_err() {
                    break;
                }
                k = k.wrapping_add(1);
            }
        }
        #[cfg(feature = "remote")]
        "zenoh" => {
            use zenoh::Wait;
            let credentials = args
                .credentials
                .as_deref()
                .ok_or_else(|| anyhow::anyhow!("a Zenoh producer needs --credentials"))?;
            let credentials = crate::run::remote::Credentials::read(credentials)?;
            let session = zenoh::open(crate::run::remote::host_config(&args.name, &credentials)?)
                .wait()
                .map_err(|e| anyhow::anyhow!("connecting to {}: {e}", args.name))?;
            let key = format!("relform/bench/{}", std::process::id());
            let publisher = session
                .declare_publisher(key)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .map_err(crate::run::remote::zenoh_error("declaring the publisher"))?;
            while Instant::now() < deadline {
                // A fresh buffer per chunk, as the bridge encodes each chunk into one.
                if publisher.put(vec![k; args.bytes]).wait().is_err() {
                    break;
                }
                k = k.wrapping_add(1);
            }
        }
        other => anyhow::bail!("unknown transport `{other}`"),
    }
    Ok(())
}

/// One actor's real rollout loop over iceoryx2 (in this process, the chunk consumed here too):
/// the share of time spent loaning, sending and receiving, and agent-steps per second.
fn rollout(args: &TransportBench) -> anyhow::Result<Line> {
    let settings = CollectorSettings {
        config: sim::SimConfig::default(),
        envs: args.rollout_envs,
        steps: 10,
        max_episodes: 16,
        seed: 1,
        first_env: 0,
        sim_threads: 1,
        rehearsal: 0.0,
        per_agent_policies: false,
        distill: None,
    };
    let mut collector = Collector::new(&settings, 1)?;
    let dims = collector.dims();
    let layout = ChunkLayout::of(&dims)?;
    let node = shm_schema::domain::create_node()?;
    let service = node
        .service_builder(&ServiceName::new(&bench_name("rollout"))?)
        .publish_subscribe::<[u8]>()
        .user_header::<ChunkHeader>()
        .payload_alignment(Alignment::new(shm_schema::ALIGNMENT).expect("a power of two"))
        .enable_safe_overflow(false)
        .create()?;
    let subscriber = service.subscriber_builder().create()?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(layout.bytes)
        .create()?;
    publisher.update_connections()?;
    subscriber.update_connections()?;

    let (mut transport, mut total, mut chunks) = (Duration::ZERO, Duration::ZERO, 0u64);
    let start = Instant::now();
    let warm_up = Duration::from_secs_f64(args.seconds / 4.0);
    while start.elapsed() < warm_up + Duration::from_secs_f64(args.seconds) {
        let t0 = Instant::now();
        let sample = publisher.loan_slice_uninit(layout.bytes)?;
        // SAFETY: as in the actor: shared memory is initialized, and fill writes every section.
        let mut sample = unsafe { sample.assume_init() };
        let t1 = Instant::now();
        collector.fill(&mut carve(sample.payload_mut(), &dims)?)?;
        let t2 = Instant::now();
        sample.send()?;
        let received = subscriber.receive()?;
        black_box(received.map(|s| s.user_header().sequence));
        let t3 = Instant::now();
        if start.elapsed() > warm_up {
            transport += (t1 - t0) + (t3 - t2);
            total += t3 - t0;
            chunks += 1;
        }
    }
    let seconds = total.as_secs_f64();
    let agent_steps = chunks * (dims.steps * dims.envs * dims.slots) as u64;
    let mut line = Line::throughput("iceoryx2", layout.bytes, 1, chunks, seconds);
    line.transport_fraction = Some(transport.as_secs_f64() / seconds);
    line.agent_steps_per_s = Some(agent_steps as f64 / seconds);
    Ok(line)
}
