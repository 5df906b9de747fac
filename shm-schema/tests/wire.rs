//! The network form of the messages: what is written is read back, field for field, and a
//! damaged message is refused by name.

use shm_schema::control::{Control, Mode};
use shm_schema::rollout_chunk::{ChunkDims, ChunkHeader};
use shm_schema::wire::{
    ChunkEnvelope, RemoteWeights, decode_chunk, decode_control, decode_weights, encode_chunk,
    encode_control, encode_weights,
};
use shm_schema::{ALIGNMENT, Error, SCHEMA_VERSION};

fn header() -> ChunkHeader {
    ChunkHeader {
        schema_version: SCHEMA_VERSION,
        actor_id: 3,
        run_id: 0xfeed_beef_0000_0001,
        sequence: 41,
        policy_version: 17,
        level: 2,
        episodes: 5,
        dims: ChunkDims {
            steps: 10,
            envs: 4,
            slots: 5,
            obs_width: 31,
            shared_width: 155,
            actions: 7,
            hidden: 64,
            max_episodes: 8,
            flags: 1,
        },
    }
}

#[test]
fn a_chunk_reads_back_with_its_envelope_header_and_an_aligned_payload() {
    let envelope = ChunkEnvelope {
        incarnation: u64::MAX - 3,
        slot: 3,
        link_sequence: 1 << 40,
    };
    let payload: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 251) as u8).collect();
    let bytes = encode_chunk(&envelope, &header(), &payload);
    let (e, h, p) = decode_chunk(&bytes).unwrap();
    assert_eq!(e, envelope);
    assert_eq!(h, header());
    assert_eq!(p.as_slice(), &payload[..]);
    assert_eq!(p.as_slice().as_ptr() as usize % ALIGNMENT, 0);
}

#[test]
fn damaged_messages_are_refused_naming_what_is_wrong() {
    let envelope = ChunkEnvelope {
        incarnation: 1,
        slot: 0,
        link_sequence: 0,
    };
    let bytes = encode_chunk(&envelope, &header(), &[1, 2, 3]);
    // Cut inside the header: tag, version, envelope (28 bytes), schema, actor id, then the run id.
    assert!(matches!(
        decode_chunk(&bytes[..40]),
        Err(Error::Invalid {
            field: "run_id",
            ..
        })
    ));
    // Another schema.
    let mut other = bytes.clone();
    other[4] ^= 0xff;
    assert!(matches!(
        decode_chunk(&other),
        Err(Error::SchemaVersion { .. })
    ));
    // Another message kind.
    assert!(matches!(
        decode_chunk(&encode_control(&Control::new(1, Mode::Train, false))),
        Err(Error::Invalid { field: "tag", .. })
    ));
    // Weights whose counts do not match their floats.
    let mut weights = encode_weights(3, 1, &[1.0, 2.0], &[0.5]);
    weights.truncate(weights.len() - 4);
    assert!(matches!(
        decode_weights(&weights),
        Err(Error::PayloadLength { .. })
    ));
    // A control state with bytes after its last field.
    let mut longer = encode_control(&Control::new(1, Mode::Train, false));
    longer.push(0);
    assert!(matches!(
        decode_control(&longer),
        Err(Error::PayloadLength {
            found: 25,
            expected: 24,
            ..
        })
    ));
    // A control state with an unknown mode.
    let mut control = encode_control(&Control::new(1, Mode::Train, false));
    let mode_at = 8 + 8;
    control[mode_at] = 9;
    assert!(matches!(
        decode_control(&control),
        Err(Error::Invalid { field: "mode", .. })
    ));
}

#[test]
fn weights_and_control_read_back() {
    let params: Vec<f32> = (0..100).map(|i| i as f32 * 0.25 - 3.0).collect();
    let weights = RemoteWeights {
        policy_version: 9,
        level: 4,
        params,
        normalizer: vec![1.5, -2.0],
    };
    let bytes = encode_weights(
        weights.policy_version,
        weights.level,
        &weights.params,
        &weights.normalizer,
    );
    assert_eq!(decode_weights(&bytes).unwrap(), weights);
    let c = Control::new(12, Mode::Distill, true);
    assert_eq!(decode_control(&encode_control(&c)).unwrap(), c);
}
