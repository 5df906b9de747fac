//! The same messages as bytes on a network link, for actor hosts on other machines
//! (docs/DISTRIBUTED.md): a rollout chunk with the envelope that identifies it across hosts,
//! policy weights and the control state. Shared memory needs none of this — there the headers
//! are iceoryx2 user headers — but a link carries bytes, so each message is written here, in
//! one place, little-endian, behind a four-byte tag and the schema version.
//!
//! A chunk's payload is copied into a [`AlignedBytes`] on arrival, so the learner reads it with
//! the same [`crate::rollout_chunk::validate`] as a chunk in shared memory.

use crate::control::Control;
use crate::error::{Error, Result};
use crate::rollout_chunk::{ChunkDims, ChunkHeader};
use crate::{ALIGNMENT, check_schema};

/// The four bytes each message starts with, before the schema version.
pub const CHUNK_TAG: [u8; 4] = *b"RFCK";
pub const WEIGHTS_TAG: [u8; 4] = *b"RFWT";
pub const CONTROL_TAG: [u8; 4] = *b"RFCT";

/// Who sent a chunk across hosts: the learner counts gaps and duplicates per (host incarnation,
/// actor slot) by the link sequence, which the host's bridge numbers from 0 without gaps over
/// its whole life (its actors' own sequences restart when an actor is restarted).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkEnvelope {
    /// Chosen by the bridge at its start; a restarted bridge is a new incarnation.
    pub incarnation: u64,
    /// The run's actor slot that collected it (the header's `actor_id` says the same).
    pub slot: u32,
    /// The bridge's sequence number for this slot, from 0.
    pub link_sequence: u64,
}

/// Bytes whose start is [`ALIGNMENT`]-aligned, as a chunk's sections need.
#[derive(Clone)]
pub struct AlignedBytes {
    lines: Vec<Line>,
    len: usize,
}

#[repr(C, align(64))]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Line([u8; ALIGNMENT]);

impl AlignedBytes {
    /// A copy of `bytes`.
    pub fn copy_of(bytes: &[u8]) -> Self {
        let mut lines = vec![Line([0; ALIGNMENT]); bytes.len().div_ceil(ALIGNMENT)];
        bytemuck::cast_slice_mut::<Line, u8>(&mut lines)[..bytes.len()].copy_from_slice(bytes);
        AlignedBytes {
            lines,
            len: bytes.len(),
        }
    }

    pub fn as_slice(&self) -> &[u8] {
        &bytemuck::cast_slice::<Line, u8>(&self.lines)[..self.len]
    }
}

/// A little-endian writer.
struct Writer(Vec<u8>);

impl Writer {
    fn new(tag: [u8; 4], capacity: usize) -> Self {
        let mut bytes = Vec::with_capacity(capacity + 8);
        bytes.extend_from_slice(&tag);
        bytes.extend_from_slice(&crate::SCHEMA_VERSION.to_le_bytes());
        Writer(bytes)
    }
    fn u32(&mut self, x: u32) -> &mut Self {
        self.0.extend_from_slice(&x.to_le_bytes());
        self
    }
    fn u64(&mut self, x: u64) -> &mut Self {
        self.0.extend_from_slice(&x.to_le_bytes());
        self
    }
}

/// A little-endian reader that names the message and the field it runs out at.
struct Reader<'a> {
    what: &'static str,
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    /// Checks the tag and the schema version.
    fn open(what: &'static str, tag: [u8; 4], bytes: &'a [u8]) -> Result<Self> {
        let mut r = Reader { what, bytes };
        let found = r.take(4, "tag")?;
        if found != tag {
            return Err(Error::Invalid {
                what,
                field: "tag",
                value: u32::from_le_bytes(found.try_into().expect("4 bytes")) as u64,
            });
        }
        check_schema(r.u32("schema_version")?, what)?;
        Ok(r)
    }
    /// Refuses bytes after the last field: a longer message is another layout, not this one.
    fn finish(self, expected: usize) -> Result<()> {
        if self.bytes.is_empty() {
            return Ok(());
        }
        Err(Error::PayloadLength {
            what: self.what,
            found: expected + self.bytes.len(),
            expected,
        })
    }
    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8]> {
        if self.bytes.len() < n {
            return Err(Error::Invalid {
                what: self.what,
                field,
                value: self.bytes.len() as u64,
            });
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }
    fn u32(&mut self, field: &'static str) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4, field)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self, field: &'static str) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8, field)?.try_into().expect("8 bytes"),
        ))
    }
}

/// A chunk as one message: envelope, header, payload.
pub fn encode_chunk(envelope: &ChunkEnvelope, header: &ChunkHeader, payload: &[u8]) -> Vec<u8> {
    let mut w = Writer::new(CHUNK_TAG, 128 + payload.len());
    w.u64(envelope.incarnation)
        .u32(envelope.slot)
        .u64(envelope.link_sequence)
        .u32(header.schema_version)
        .u32(header.actor_id)
        .u64(header.run_id)
        .u64(header.sequence)
        .u64(header.policy_version)
        .u32(header.level)
        .u32(header.episodes);
    for x in header.dims.to_array() {
        w.u32(x);
    }
    w.0.extend_from_slice(payload);
    w.0
}

/// A chunk read back from [`encode_chunk`]'s bytes, its payload copied to aligned memory. The
/// header and payload are not checked against the run here: that is
/// [`crate::rollout_chunk::validate`]'s job, as for a chunk in shared memory.
pub fn decode_chunk(bytes: &[u8]) -> Result<(ChunkEnvelope, ChunkHeader, AlignedBytes)> {
    let mut r = Reader::open("remote rollout chunk", CHUNK_TAG, bytes)?;
    let envelope = ChunkEnvelope {
        incarnation: r.u64("incarnation")?,
        slot: r.u32("slot")?,
        link_sequence: r.u64("link_sequence")?,
    };
    let schema_version = r.u32("schema_version")?;
    let actor_id = r.u32("actor_id")?;
    let run_id = r.u64("run_id")?;
    let sequence = r.u64("sequence")?;
    let policy_version = r.u64("policy_version")?;
    let level = r.u32("level")?;
    let episodes = r.u32("episodes")?;
    let mut dims = [0u32; 9];
    for d in &mut dims {
        *d = r.u32("dims")?;
    }
    let dims = ChunkDims::from_array(dims);
    let header = ChunkHeader {
        schema_version,
        actor_id,
        run_id,
        sequence,
        policy_version,
        level,
        episodes,
        dims,
    };
    Ok((envelope, header, AlignedBytes::copy_of(r.bytes)))
}

/// Policy weights as one message: the version, the curriculum level the episodes started under
/// it start at, then the parameters and the normalizer state.
pub fn encode_weights(
    policy_version: u64,
    level: u32,
    params: &[f32],
    normalizer: &[f32],
) -> Vec<u8> {
    let mut w = Writer::new(WEIGHTS_TAG, 28 + 4 * (params.len() + normalizer.len()));
    w.u64(policy_version)
        .u32(level)
        .u64(params.len() as u64)
        .u64(normalizer.len() as u64);
    for x in params.iter().chain(normalizer) {
        w.0.extend_from_slice(&x.to_le_bytes());
    }
    w.0
}

/// A weights message off a link: what `crate::weights::WeightsHeader` says in shared memory,
/// with the payload it heads.
#[derive(Debug, Clone, PartialEq)]
pub struct RemoteWeights {
    pub policy_version: u64,
    /// Curriculum level of the episodes that chunks collected with these weights start.
    pub level: u32,
    pub params: Vec<f32>,
    pub normalizer: Vec<f32>,
}

/// Weights read back from [`encode_weights`]'s bytes.
pub fn decode_weights(bytes: &[u8]) -> Result<RemoteWeights> {
    const WHAT: &str = "remote weights";
    let mut r = Reader::open(WHAT, WEIGHTS_TAG, bytes)?;
    let policy_version = r.u64("policy_version")?;
    let level = r.u32("level")?;
    let params = r.u64("params")?;
    let normalizer = r.u64("normalizer")?;
    let expected = params
        .checked_add(normalizer)
        .and_then(|n| n.checked_mul(4))
        .ok_or(Error::Overflow {
            what: WHAT,
            field: "normalizer",
        })?;
    if r.bytes.len() as u64 != expected {
        return Err(Error::PayloadLength {
            what: WHAT,
            found: r.bytes.len(),
            expected: expected as usize,
        });
    }
    let floats: Vec<f32> = r
        .bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect();
    let (p, n) = floats.split_at(params as usize);
    Ok(RemoteWeights {
        policy_version,
        level,
        params: p.to_vec(),
        normalizer: n.to_vec(),
    })
}

/// Bytes of a control message: tag, schema version, sequence, mode, stop.
const CONTROL_BYTES: usize = 4 + 4 + 8 + 4 + 4;

/// The control state as one message.
pub fn encode_control(control: &Control) -> Vec<u8> {
    let mut w = Writer::new(CONTROL_TAG, CONTROL_BYTES - 8);
    w.u64(control.sequence).u32(control.mode).u32(control.stop);
    w.0
}

/// The control state read back from [`encode_control`]'s bytes, its length and mode checked.
pub fn decode_control(bytes: &[u8]) -> Result<Control> {
    let mut r = Reader::open("remote control", CONTROL_TAG, bytes)?;
    let control = Control {
        schema_version: crate::SCHEMA_VERSION,
        sequence: r.u64("sequence")?,
        mode: r.u32("mode")?,
        stop: r.u32("stop")?,
        _reserved: 0,
    };
    r.finish(CONTROL_BYTES)?;
    control.mode()?;
    Ok(control)
}
