//! Actor hosts on other machines (docs/DISTRIBUTED.md), end to end: a learner and an actor host
//! in two network namespaces joined by a veth pair, and the faults a network brings — a link
//! that goes down, a bridge that is killed, a learner that is killed and resumed, peers without
//! the run's credentials. The namespaces need root (CI runs as root); where they cannot be made
//! the test says why and passes without running.

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use common::{RELFORM, scratch};

/// One fault test at a time: each runs a learner and a host, which share the two cores.
static SERIAL: Mutex<()> = Mutex::new(());
static NEXT_PAIR: AtomicU32 = AtomicU32::new(0);

const PORT: u16 = 7447;

/// Two network namespaces, the learner's and the host's, joined by a veth pair; removed on drop.
struct NetPair {
    learner_ns: String,
    host_ns: String,
    host_link: String,
    learner_ip: String,
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl NetPair {
    /// The pair, or why it cannot be made here.
    fn create() -> Result<NetPair, String> {
        let n = std::process::id() % 10_000 * 10 + NEXT_PAIR.fetch_add(1, Ordering::SeqCst);
        let subnet = n % 250 + 1;
        let pair = NetPair {
            learner_ns: format!("rf-l{n}"),
            host_ns: format!("rf-h{n}"),
            host_link: format!("rfh{n}"),
            learner_ip: format!("10.213.{subnet}.1"),
        };
        let learner_link = format!("rfl{n}");
        ip(&["netns", "add", &pair.learner_ns])?;
        ip(&["netns", "add", &pair.host_ns])?;
        ip(&[
            "link",
            "add",
            &learner_link,
            "netns",
            &pair.learner_ns,
            "type",
            "veth",
            "peer",
            "name",
            &pair.host_link,
            "netns",
            &pair.host_ns,
        ])?;
        for (ns, link, address) in [
            (
                &pair.learner_ns,
                &learner_link,
                format!("{}/24", pair.learner_ip),
            ),
            (
                &pair.host_ns,
                &pair.host_link,
                format!("10.213.{subnet}.2/24"),
            ),
        ] {
            ip(&["-n", ns, "addr", "add", &address, "dev", link])?;
            ip(&["-n", ns, "link", "set", link, "up"])?;
            ip(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(pair)
    }

    fn endpoint(&self) -> String {
        format!("tcp/{}:{PORT}", self.learner_ip)
    }

    /// `relform args...` inside namespace `ns`, its output in `log`.
    fn relform(&self, ns: &str, args: &[&str], log: &Path) -> Child {
        let log = std::fs::File::create(log).unwrap();
        Command::new("ip")
            .args(["netns", "exec", ns, RELFORM])
            .args(args)
            .env("RUST_BACKTRACE", "0")
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap()
    }

    fn set_host_link(&self, up: bool) {
        ip(&[
            "-n",
            &self.host_ns,
            "link",
            "set",
            &self.host_link,
            if up { "up" } else { "down" },
        ])
        .unwrap();
    }
}

impl Drop for NetPair {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.host_ns]);
        let _ = ip(&["netns", "del", &self.learner_ns]);
    }
}

/// The pair, or `None` after saying why the test does not run.
fn net_pair(test: &str) -> Option<NetPair> {
    match NetPair::create() {
        Ok(pair) => Some(pair),
        Err(why) => {
            eprintln!("{test}: skipped, network namespaces cannot be made here ({why})");
            None
        }
    }
}

/// A tiny, fast run: 4 environments over one local and one remote actor, 50-step chunks.
fn train_config(dir: &Path) -> PathBuf {
    let path = dir.join("train.toml");
    std::fs::write(
        &path,
        "[rollout]\nenvs = 4\nchunk_steps = 50\n[mappo]\nepochs = 1\n",
    )
    .unwrap();
    path
}

fn credentials(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    let out = common::relform()
        .arg("credentials")
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    path
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The named host's counts in the last metrics line, if it has joined.
fn host_counts(run: &Path, host: &str) -> Option<serde_json::Value> {
    metrics(run).last()?.get("remote_hosts")?.get(host).cloned()
}

fn count(run: &Path, host: &str, field: &str) -> u64 {
    host_counts(run, host)
        .and_then(|h| h[field].as_u64())
        .unwrap_or(0)
}

/// Waits until `done` holds, or fails naming `what` and the logs.
fn wait_until(what: &str, limit: Duration, logs: &[&Path], mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        if start.elapsed() > limit {
            let text: Vec<String> = logs
                .iter()
                .map(|p| {
                    let t = std::fs::read_to_string(p).unwrap_or_default();
                    let tail: Vec<&str> = t.lines().rev().take(25).collect();
                    format!(
                        "--- {} ---\n{}",
                        p.display(),
                        tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                    )
                })
                .collect();
            panic!(
                "{what}: not within {} s\n{}",
                limit.as_secs(),
                text.join("\n")
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Ctrl-C to the learner (it checkpoints and stops the hosts), then its exit.
fn interrupt_and_wait(child: &mut Child) {
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("the learner did not stop within 30 s of Ctrl-C");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits for a process that should end by itself, killing it after `limit`.
fn wait_or_kill(child: &mut Child, limit: Duration) -> bool {
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    true
}

struct Scene {
    dir: PathBuf,
    run: PathBuf,
    credentials: PathBuf,
    learner_log: PathBuf,
    pair: NetPair,
}

impl Scene {
    fn new(test: &str) -> Option<Scene> {
        let pair = net_pair(test)?;
        let dir = scratch(test);
        Some(Scene {
            run: dir.join("run"),
            credentials: credentials(&dir, "credentials"),
            learner_log: dir.join("learner.log"),
            dir,
            pair,
        })
    }

    fn learner(&self, extra: &[&str]) -> Child {
        let endpoint = self.pair.endpoint();
        let run = self.run.display().to_string();
        let credentials = self.credentials.display().to_string();
        let mut args = vec![
            "train",
            "--no-progress",
            "--listen",
            &endpoint,
            "--credentials",
            &credentials,
        ];
        args.extend_from_slice(extra);
        if !extra.contains(&"--resume") {
            args.extend_from_slice(&["--run-dir", &run]);
        }
        self.pair
            .relform(&self.pair.learner_ns, &args, &self.learner_log)
    }

    fn fresh_learner(&self) -> Child {
        let config = train_config(&self.dir).display().to_string();
        self.learner(&[
            "--train-config",
            &config,
            "--actors",
            "1",
            "--remote-actors",
            "1",
            "--total-env-steps",
            "100M",
            "--checkpoint-every",
            "5",
        ])
    }

    /// A fresh learner and the host "far", once the host has delivered `chunks` chunks: (learner,
    /// host, the host's log).
    fn delivering(&self, chunks: u64) -> (Child, Child, PathBuf) {
        let learner = self.fresh_learner();
        let (host, host_log) = self.host("host.log");
        let logs = [self.learner_log.as_path(), host_log.as_path()];
        wait_until("the remote host delivers", LIMIT, &logs, || {
            count(&self.run, "far", "chunks") >= chunks
        });
        (learner, host, host_log)
    }

    fn host(&self, log: &str) -> (Child, PathBuf) {
        let log = self.dir.join(log);
        let endpoint = self.pair.endpoint();
        let credentials = self.credentials.display().to_string();
        let child = self.pair.relform(
            &self.pair.host_ns,
            &[
                "actors",
                "--connect",
                &endpoint,
                "--credentials",
                &credentials,
                "--actors",
                "1",
                "--host",
                "far",
            ],
            &log,
        );
        (child, log)
    }
}

const LIMIT: Duration = Duration::from_secs(90);

#[test]
fn a_link_down_for_5_s_training_goes_on_and_the_host_rejoins_without_gaps() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(scene) = Scene::new("remote-link-down") else {
        return;
    };
    let (mut learner, mut host, host_log) = scene.delivering(5);
    let logs = [scene.learner_log.as_path(), host_log.as_path()];

    let before = metrics(&scene.run).len();
    scene.pair.set_host_link(false);
    std::thread::sleep(Duration::from_secs(5));
    // Down for 5 s, and on until an iteration ends: on a loaded machine 5 s may hold none.
    wait_until("an iteration during the outage", LIMIT, &logs, || {
        metrics(&scene.run).len() > before
    });
    let during: Vec<serde_json::Value> = metrics(&scene.run).split_off(before);
    scene.pair.set_host_link(true);
    let chunks_after_outage = count(&scene.run, "far", "chunks");
    wait_until("the host rejoins and delivers again", LIMIT, &logs, || {
        count(&scene.run, "far", "joins") >= 2
            && count(&scene.run, "far", "chunks") >= chunks_after_outage + 5
    });
    interrupt_and_wait(&mut learner);
    assert!(
        wait_or_kill(&mut host, Duration::from_secs(20)),
        "the host ends when the learner stops the run"
    );

    assert!(
        during
            .iter()
            .any(|m| m["remote_chunks"].as_u64() == Some(0)),
        "training went on with the local actor while the link was down ({} iterations then)",
        during.len()
    );
    let far = host_counts(&scene.run, "far").unwrap();
    assert_eq!(far["gaps"], 0, "{far}");
    assert!(far["departures"].as_u64() >= Some(1), "{far}");
    let last = metrics(&scene.run).pop().unwrap();
    assert_eq!(
        last["actors"][1]["lost"], 0,
        "the remote slot lost nothing: {last}"
    );
    assert!(
        std::fs::read_to_string(&scene.learner_log)
            .unwrap()
            .contains("remote host gone")
    );
}

#[test]
fn a_killed_bridge_is_noted_gone_and_rejoins_when_restarted() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(scene) = Scene::new("remote-bridge-killed") else {
        return;
    };
    let (mut learner, mut host, host_log) = scene.delivering(5);
    let logs = [scene.learner_log.as_path(), host_log.as_path()];
    host.kill().unwrap();
    host.wait().unwrap();
    wait_until("the learner notes the host gone", LIMIT, &logs, || {
        count(&scene.run, "far", "departures") >= 1
    });
    let iterations = metrics(&scene.run).len();
    wait_until("training goes on without it", LIMIT, &logs, || {
        metrics(&scene.run).len() >= iterations + 10
    });

    let (mut host, host_log) = scene.host("host-again.log");
    let logs = [scene.learner_log.as_path(), host_log.as_path()];
    let chunks = count(&scene.run, "far", "chunks");
    wait_until(
        "the restarted bridge rejoins and delivers",
        LIMIT,
        &logs,
        || {
            count(&scene.run, "far", "joins") >= 2
                && count(&scene.run, "far", "chunks") >= chunks + 5
        },
    );
    interrupt_and_wait(&mut learner);
    assert!(wait_or_kill(&mut host, Duration::from_secs(20)));
    let far = host_counts(&scene.run, "far").unwrap();
    assert_eq!(
        far["gaps"], 0,
        "a new bridge numbers its chunks afresh: {far}"
    );
}

#[test]
fn a_killed_learner_is_resumed_and_the_host_rejoins_the_resumed_run() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(scene) = Scene::new("remote-learner-killed") else {
        return;
    };
    let (mut learner, mut host, host_log) = scene.delivering(10);
    let logs = [scene.learner_log.as_path(), host_log.as_path()];
    learner.kill().unwrap();
    learner.wait().unwrap();
    let trained = metrics(&scene.run).len();
    std::thread::sleep(Duration::from_secs(2));
    assert!(
        host.try_wait().unwrap().is_none(),
        "the host waits for the learner"
    );

    let run = scene.run.display().to_string();
    let mut learner = scene.learner(&["--resume", &run]);
    wait_until("the host rejoins the resumed run", LIMIT, &logs, || {
        count(&scene.run, "far", "chunks") >= 5 && metrics(&scene.run).len() > trained
    });
    interrupt_and_wait(&mut learner);
    assert!(wait_or_kill(&mut host, Duration::from_secs(20)));
    let host_text = std::fs::read_to_string(&host_log).unwrap();
    assert!(host_text.contains("a new learner session"), "{host_text}");
}

#[test]
fn peers_without_the_runs_credentials_are_refused() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(scene) = Scene::new("remote-refused") else {
        return;
    };
    let mut learner = scene.fresh_learner();
    // Another run's credentials, through relform.
    let other = credentials(&scene.dir, "other-run");
    let endpoint = scene.pair.endpoint();
    let stranger_log = scene.dir.join("stranger.log");
    let mut stranger = scene.pair.relform(
        &scene.pair.host_ns,
        &[
            "actors",
            "--connect",
            &endpoint,
            "--credentials",
            &other.display().to_string(),
            "--actors",
            "1",
            "--host",
            "stranger",
        ],
        &stranger_log,
    );
    let logs = [scene.learner_log.as_path(), stranger_log.as_path()];
    wait_until("the learner logs the refusal", LIMIT, &logs, || {
        std::fs::read_to_string(&scene.learner_log)
            .unwrap_or_default()
            .contains("refused a peer that did not log in with this run's credentials")
    });
    stranger.kill().unwrap();
    stranger.wait().unwrap();
    let refusals = || {
        std::fs::read_to_string(&scene.learner_log)
            .unwrap_or_default()
            .matches("refused a peer that did not log in")
            .count()
    };
    let after_stranger = refusals();
    // No credentials at all: a bare Zenoh client, from the host's namespace.
    let bare_log = scene.dir.join("bare.log");
    let mut script = std::fs::File::create(scene.dir.join("bare.json5")).unwrap();
    writeln!(
        script,
        r#"{{ mode: "client", connect: {{ endpoints: ["{endpoint}"], timeout_ms: 3000 }}, scouting: {{ multicast: {{ enabled: false }} }} }}"#
    )
    .unwrap();
    let bare = Command::new("ip")
        .args(["netns", "exec", &scene.pair.host_ns])
        .arg(env!("CARGO_BIN_EXE_zenoh-client-probe"))
        .arg(scene.dir.join("bare.json5"))
        .stderr(std::fs::File::create(&bare_log).unwrap())
        .output()
        .unwrap();
    assert!(
        !bare.status.success(),
        "a client without credentials opened a session: {}",
        String::from_utf8_lossy(&bare.stdout)
    );
    wait_until(
        "the learner logs the bare client's refusal",
        LIMIT,
        &logs,
        || refusals() > after_stranger,
    );
    let learner_text = std::fs::read_to_string(&scene.learner_log).unwrap();
    assert!(
        !learner_text.contains("remote host joined"),
        "{learner_text}"
    );
    learner.kill().unwrap();
    learner.wait().unwrap();
}

/// A host that this test plays by hand, to send the learner exactly the chunks a failing link
/// would: one twice, one after a skipped number, one of an earlier bridge.
struct HandHost {
    session: zenoh::Session,
    _token: zenoh::liveliness::LivelinessToken,
    weights: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    acks: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    reply: learner::run::remote::JoinReply,
    collector: actors::rollout::Collector,
    version: u64,
}

impl HandHost {
    fn join(endpoint: &str, credentials: &Path) -> HandHost {
        use learner::run::remote::{self, Credentials, JoinRequest, keys};
        use zenoh::Wait;
        let credentials = Credentials::read(credentials).unwrap();
        let config = remote::host_config(endpoint, &credentials).unwrap();
        let session = zenoh::open(config).wait().unwrap();
        let weights = session
            .declare_subscriber(keys::WEIGHTS)
            .with(zenoh::handlers::FifoChannel::new(64))
            .wait()
            .unwrap();
        let acks = session
            .declare_subscriber(keys::acks("hand"))
            .with(zenoh::handlers::FifoChannel::new(64))
            .wait()
            .unwrap();
        let token = session
            .liveliness()
            .declare_token(keys::host("hand"))
            .wait()
            .unwrap();
        let request = JoinRequest {
            schema_version: shm_schema::SCHEMA_VERSION,
            host: "hand".into(),
            incarnation: 7,
            actors: 1,
            envs_per_actor: None,
        };
        let reply = loop {
            let replies = session
                .get(keys::JOIN)
                .payload(serde_json::to_vec(&request).unwrap())
                .wait()
                .unwrap();
            if let Ok(reply) = replies.recv() {
                let sample = reply.into_result().expect("the learner admits the host");
                break serde_json::from_slice::<remote::JoinReply>(&sample.payload().to_bytes())
                    .unwrap();
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        let launch = learner::run::launch::ActorLaunch::from_json(&reply.launch_json).unwrap();
        let collector =
            actors::rollout::Collector::new(&launch.collector(reply.first_slot).unwrap(), 5)
                .unwrap();
        HandHost {
            session,
            _token: token,
            weights,
            acks,
            reply,
            collector,
            version: 0,
        }
    }

    /// The newest policy version published, waiting until it is at least `at_least`.
    fn wait_for_version(&mut self, at_least: u64) {
        let start = Instant::now();
        while self.version < at_least {
            assert!(start.elapsed() < LIMIT, "no weights of version {at_least}");
            if let Ok(Some(sample)) = self.weights.recv_timeout(Duration::from_millis(100)) {
                let weights =
                    shm_schema::wire::decode_weights(&sample.payload().to_bytes()).unwrap();
                self.version = self.version.max(weights.policy_version);
            }
        }
    }

    /// Sends a freshly collected chunk under (incarnation, link sequence).
    fn send(&mut self, incarnation: u64, link_sequence: u64) {
        use shm_schema::rollout_chunk::{ChunkHeader, ChunkLayout, carve};
        let dims = shm_schema::rollout_chunk::ChunkDims::from_array(self.reply.dims);
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        let payload = &mut all[skip..skip + bytes];
        let episodes = self
            .collector
            .fill(&mut carve(payload, &dims).unwrap())
            .unwrap();
        let header = ChunkHeader {
            schema_version: shm_schema::SCHEMA_VERSION,
            actor_id: self.reply.first_slot,
            run_id: self.reply.run_id,
            sequence: link_sequence,
            policy_version: self.version,
            level: 0,
            episodes: episodes as u32,
            dims,
        };
        let envelope = shm_schema::wire::ChunkEnvelope {
            incarnation,
            slot: self.reply.first_slot,
            link_sequence,
        };
        let message = shm_schema::wire::encode_chunk(&envelope, &header, payload);
        learner::run::remote::put(
            &self.session,
            &learner::run::remote::keys::chunks("hand"),
            message,
        );
    }

    /// Waits for the acknowledgement of `link_sequence`.
    fn wait_for_ack(&self, link_sequence: u64) {
        let start = Instant::now();
        loop {
            assert!(
                start.elapsed() < LIMIT,
                "no acknowledgement of {link_sequence}"
            );
            if let Ok(Some(sample)) = self.acks.recv_timeout(Duration::from_millis(100)) {
                let ack: learner::run::remote::Ack =
                    serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
                if ack.link_sequence == link_sequence {
                    return;
                }
            }
        }
    }
}

#[test]
fn a_duplicate_is_dropped_a_gap_counted_and_an_earlier_bridges_chunk_refused() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("remote-accounting");
    let credentials = credentials(&dir, "credentials");
    let run = dir.join("run");
    let endpoint = format!("tcp/127.0.0.1:{}", 17_000 + std::process::id() % 2_000);
    let log = dir.join("learner.log");
    let mut learner = common::relform()
        .args([
            "train",
            "--no-progress",
            "--listen",
            &endpoint,
            "--credentials",
        ])
        .arg(&credentials)
        .arg("--train-config")
        .arg(train_config(&dir))
        .args([
            "--actors",
            "1",
            "--remote-actors",
            "1",
            "--total-env-steps",
            "100M",
        ])
        .arg("--run-dir")
        .arg(&run)
        .env("RUST_BACKTRACE", "0")
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let mut host = HandHost::join(&endpoint, &credentials);

    host.wait_for_version(0);
    host.send(7, 0);
    host.wait_for_ack(0);
    // The acknowledgement was lost, say: the host sends it again.
    host.send(7, 0);
    host.wait_for_ack(0);
    host.wait_for_version(1);
    // A chunk of an earlier life of the host's bridge, then one after a skipped number.
    host.send(6, 1);
    host.send(7, 2);
    host.wait_for_ack(2);
    wait_until(
        "the second iteration's metrics",
        LIMIT,
        &[log.as_path()],
        || metrics(&run).len() >= 2,
    );
    learner.kill().unwrap();
    learner.wait().unwrap();

    let line = &metrics(&run)[1];
    let hand = &line["remote_hosts"]["hand"];
    assert_eq!(hand["chunks"], 2, "{hand}");
    assert_eq!(hand["duplicates"], 1, "{hand}");
    assert_eq!(hand["gaps"], 1, "{hand}");
    assert_eq!(hand["rejected"], 1, "{hand}");
    assert_eq!(line["remote_chunks"], 1, "{line}");
    assert_eq!(
        line["actors"][1]["lost"], 1,
        "the gap, in the slot's counts: {line}"
    );
}
