//! The five boundaries where relform reads bytes from outside, as libFuzzer harnesses
//! (`scripts/fuzz.sh` runs them): a rollout chunk in shared memory (`shm_schema::rollout_chunk`),
//! a message off an actor host's network link (`shm_schema::wire`, the join handshake), the
//! scenario and training TOML files, a checkpoint file, and `relform drive`'s message lines.
//! Each harness feeds the bytes through the code the program runs and asserts what that code
//! promises its callers: any input is an answer or an error, never a panic, a hang or an
//! out-of-bounds read. A crash found here becomes a regression test in the crate it is in.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use actors::Acting;
use actors::drive::{self, VehicleRuntime};
use learner::run::checkpoint::Checkpoint;
use learner::run::config::{RunConfig, TrainFile};
use learner::run::remote::{Ack, JoinReply, JoinRequest};
use shm_schema::SCHEMA_VERSION;
use shm_schema::rollout_chunk::{ChunkDims, ChunkHeader, ChunkLayout, flags, validate};
use shm_schema::wire;
use sim::{SimConfig, World, WorldParams};

/// Reads fixed-size values off the fuzzer's bytes; zeros once they run out.
struct Input<'a>(&'a [u8]);

impl Input<'_> {
    fn bytes<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0; N];
        let n = N.min(self.0.len());
        out[..n].copy_from_slice(&self.0[..n]);
        self.0 = &self.0[n..];
        out
    }
    fn u8(&mut self) -> u8 {
        self.bytes::<1>()[0]
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.bytes())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.bytes())
    }
}

/// 64 bytes on a 64-byte boundary: iceoryx2 hands out payloads aligned this way.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

/// Payloads above this are not built (the layout check refuses them before reading).
const MAX_FUZZ_PAYLOAD: usize = 1 << 20;

/// A chunk's header and payload from the fuzzer against fixed expected dimensions. The
/// header is the valid one with every field XORed with input bytes (zeros keep it valid), so the
/// fuzzer reaches the content checks as well as the header's; the payload has the length the
/// header's dimensions imply unless the input asks for another or for a misaligned start.
pub fn rollout_chunk(data: &[u8]) {
    let mut input = Input(data);
    let choice = input.u8();
    let expected = ChunkDims {
        steps: 4,
        envs: 2,
        slots: 3,
        obs_width: 5,
        shared_width: 15,
        actions: 7,
        hidden: 8,
        max_episodes: 2,
        flags: if choice & 1 == 1 {
            flags::TEACHER_PROBS
        } else {
            0
        },
    };
    let e = expected;
    let dims = ChunkDims {
        steps: e.steps ^ input.u32(),
        envs: e.envs ^ input.u32(),
        slots: e.slots ^ input.u32(),
        obs_width: e.obs_width ^ input.u32(),
        shared_width: e.shared_width ^ input.u32(),
        actions: e.actions ^ input.u32(),
        hidden: e.hidden ^ input.u32(),
        max_episodes: e.max_episodes ^ input.u32(),
        flags: e.flags ^ input.u32(),
    };
    let header = ChunkHeader {
        schema_version: SCHEMA_VERSION ^ input.u32(),
        actor_id: input.u32(),
        run_id: input.u64(),
        sequence: input.u64(),
        policy_version: input.u64(),
        level: input.u32(),
        episodes: input.u32(),
        dims,
    };
    let implied = ChunkLayout::of(&dims).map_or(0, |l| l.bytes);
    let len = match choice >> 1 {
        0..=119 => implied,
        n => implied.saturating_sub(n as usize - 119),
    }
    .min(MAX_FUZZ_PAYLOAD);
    let misaligned = usize::from(choice == 255) * 4;
    let mut lines = vec![Line([0; 64]); (len + misaligned).div_ceil(64) + 1];
    // SAFETY: `lines` holds at least `len + misaligned` initialized bytes, contiguous, no padding.
    let buffer = unsafe {
        std::slice::from_raw_parts_mut(lines.as_mut_ptr().cast::<u8>(), len + misaligned)
    };
    let rest = input.0;
    let n = rest.len().min(len);
    buffer[misaligned..misaligned + n].copy_from_slice(&rest[..n]);
    let Ok(view) = validate(&header, &buffer[misaligned..], &expected) else {
        return;
    };
    // What the learner relies on once a chunk is admitted.
    assert_eq!(view.header.dims, expected);
    assert_eq!(view.episodes.len(), header.episodes as usize);
    assert!(view.actions.iter().all(|&a| a < expected.actions));
    assert!(view.dones.iter().all(|&d| d <= 2));
    assert!(view.active.iter().all(|&a| a <= 1));
    for floats in [
        view.obs,
        view.shared_obs,
        view.log_probs,
        view.values,
        view.rewards,
    ] {
        assert!(floats.iter().all(|x| x.is_finite()));
    }
}

/// A message off an actor host's link (docs/DISTRIBUTED.md). The first byte picks the kind; a
/// binary message is framed with its tag and the schema version XORed with input bytes (zeros
/// keep it current), so the fuzzer reaches past the framing. A message that is read back must
/// encode to the same bytes: nothing it carried was dropped or invented. The join handshake's
/// JSON is read as the learner and the bridge read it.
pub fn remote_messages(data: &[u8]) {
    let mut input = Input(data);
    let kind = input.u8() % 6;
    let schema = SCHEMA_VERSION ^ input.u32();
    let body = input.0;
    let framed = |tag: [u8; 4]| [&tag[..], &schema.to_le_bytes(), body].concat();
    match kind {
        0 => {
            let bytes = framed(wire::CHUNK_TAG);
            if let Ok((envelope, header, payload)) = wire::decode_chunk(&bytes) {
                assert_eq!(
                    wire::encode_chunk(&envelope, &header, payload.as_slice()),
                    bytes
                );
            }
        }
        1 => {
            let bytes = framed(wire::WEIGHTS_TAG);
            if let Ok(w) = wire::decode_weights(&bytes) {
                let again =
                    wire::encode_weights(w.policy_version, w.level, &w.params, &w.normalizer);
                assert_eq!(again, bytes);
            }
        }
        2 => {
            let bytes = framed(wire::CONTROL_TAG);
            if let Ok(control) = wire::decode_control(&bytes) {
                assert_eq!(wire::encode_control(&control), bytes);
            }
        }
        3 => {
            let _ = serde_json::from_slice::<JoinRequest>(body);
        }
        4 => {
            let _ = serde_json::from_slice::<JoinReply>(body);
        }
        _ => {
            let _ = serde_json::from_slice::<Ack>(body);
        }
    }
}

/// The scenario file (`--config`), the training file (`--train-config`) and a run's
/// `config.toml` (read on `--resume`) from the same text; a scenario that is accepted must
/// build a world that resets and steps.
pub fn config_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(config) = SimConfig::from_toml_str(text, "fuzz") {
        let level = config.scenario.level;
        let agents = config.agents;
        if let Ok(params) = WorldParams::new(config)
            && let Ok(mut world) = World::new(Arc::new(params), level, 1)
        {
            let actions = vec![0; agents];
            for _ in 0..3 {
                let _ = world.step(&actions, 0);
            }
        }
    }
    if let Ok(file) = toml::from_str::<TrainFile>(text) {
        if let Ok(rollout) = file.rollout.resolve() {
            let _ = file.mappo.validate(rollout.chunk_steps);
        }
        if let Some(plan) = &file.curriculum {
            let _ = plan.validate(5);
        }
    }
    let _ = RunConfig::from_toml(text, "fuzz");
}

/// A checkpoint file's bytes, then the network built from an accepted one.
pub fn checkpoint(data: &[u8]) {
    if let Ok(ckpt) = Checkpoint::from_bytes(data, PathBuf::from("fuzz.safetensors")) {
        let _ = ckpt.network();
    }
}

/// The shipped car policy, which `relform drive` runs in the tests and the examples.
fn car_policy() -> &'static Checkpoint {
    static CHECKPOINT: OnceLock<Checkpoint> = OnceLock::new();
    CHECKPOINT.get_or_init(|| {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mve-3-triangle.safetensors");
        Checkpoint::load(&path).expect("the shipped car policy loads")
    })
}

/// `relform drive`'s stdin: any bytes give command lines, and the runtime reads to the end.
pub fn drive_lines(data: &[u8]) {
    let ckpt = car_policy();
    let net = ckpt.network().expect("the shipped car policy builds");
    let mut runtime = VehicleRuntime::new(net, &ckpt.config.sim, 0, None, Acting::Sample(7))
        .expect("vehicle 0 of 3");
    drive::run_lines(&mut runtime, data, std::io::sink(), std::io::sink())
        .expect("reading from memory and writing to a sink cannot fail");
}
