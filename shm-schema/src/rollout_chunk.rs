//! The rollout chunk: T decision steps of E environments × N_max agent slots, written in place by
//! an actor into a loaned iceoryx2 sample and read in place by the learner.
//!
//! The iceoryx2 user header is a [`ChunkHeader`] (who sent it, which policy produced it, every
//! dimension); the payload is one byte slice whose sections start at the offsets computed by
//! [`ChunkLayout::of`] — the only place an offset is computed. Rows are `e·N_max + i` for env e,
//! slot i (the layout `sim::VecEnv` writes), so the simulator can write straight into a section.
//!
//! | section         | element | count                          | meaning |
//! |-----------------|---------|--------------------------------|---------|
//! | `obs`           | f32     | (T+1) · rows · obs_width       | observation before step t; t = T is the bootstrap one |
//! | `shared_obs`    | f32     | (T+1) · rows · shared_width    | the critic's input, likewise |
//! | `actions`       | u32     | T · rows                       | action taken at step t |
//! | `log_probs`     | f32     | T · rows                       | behaviour policy's log π(a_t \| o_t) |
//! | `values`        | f32     | (T+1) · rows                   | critic's value of o_t (un-normalized); t = T bootstraps |
//! | `truncation_values` | f32 | T · rows                       | critic's value of the final observation of an episode truncated after step t (0 elsewhere) |
//! | `rewards`       | f32     | T · rows                       | reward of step t |
//! | `dones`         | u8      | T · E                          | after step t: 0 running, 1 terminated, 2 truncated |
//! | `active`        | u8      | (T+1) · rows                   | at o_t: 1 the agent acts, 2 present without acting (a car frozen where it crashed: its return goes on, no policy trains on it), 0 absent (death mask) |
//! | `actor_hidden`  | f32     | rows · hidden                  | actor GRU state before step 0 |
//! | `critic_hidden` | f32     | rows · hidden                  | critic GRU state before step 0 |
//! | `teacher_probs` | f32     | T · rows · actions, or 0       | teacher's action probabilities (distillation) |
//! | `episodes`      | [`EpisodeRecord`] | max_episodes         | episodes that finished in this chunk; the header says how many |
//!
//! Every section starts on a [`crate::ALIGNMENT`] boundary.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;
use std::mem::size_of;

use crate::error::{Error, Result};
use crate::{ALIGNMENT, check_schema};

/// Flag bits of [`ChunkDims::flags`].
pub mod flags {
    /// The chunk carries the teacher's action probabilities.
    pub const TEACHER_PROBS: u32 = 1;
}

/// Every dimension of a chunk.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("relform::ChunkDims")]
pub struct ChunkDims {
    /// T, decision steps.
    pub steps: u32,
    /// E, environments.
    pub envs: u32,
    /// N_max, agent slots per environment.
    pub slots: u32,
    /// Floats of one observation.
    pub obs_width: u32,
    /// Floats of one shared (critic) observation.
    pub shared_width: u32,
    /// Size of the discrete action space.
    pub actions: u32,
    /// Width of the GRU states.
    pub hidden: u32,
    /// Capacity of the `episodes` section.
    pub max_episodes: u32,
    /// [`flags`] bits; the receiver accepts exactly the flags it expects.
    pub flags: u32,
}

impl ChunkDims {
    /// Every dimension, in field order (how a network message carries them).
    pub fn to_array(&self) -> [u32; 9] {
        [
            self.steps,
            self.envs,
            self.slots,
            self.obs_width,
            self.shared_width,
            self.actions,
            self.hidden,
            self.max_episodes,
            self.flags,
        ]
    }

    /// The dimensions [`ChunkDims::to_array`] wrote.
    pub fn from_array(dims: [u32; 9]) -> Self {
        let [
            steps,
            envs,
            slots,
            obs_width,
            shared_width,
            actions,
            hidden,
            max_episodes,
            flags,
        ] = dims;
        ChunkDims {
            steps,
            envs,
            slots,
            obs_width,
            shared_width,
            actions,
            hidden,
            max_episodes,
            flags,
        }
    }
}

/// The iceoryx2 user header of a rollout chunk.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("relform::ChunkHeader")]
pub struct ChunkHeader {
    /// [`crate::SCHEMA_VERSION`] of the sender.
    pub schema_version: u32,
    /// Which actor process sent it (0-based).
    pub actor_id: u32,
    /// The run it belongs to.
    pub run_id: u64,
    /// Per-actor sequence number, from 0, without gaps.
    pub sequence: u64,
    /// Version of the policy whose actions, log-probs and values it holds.
    pub policy_version: u64,
    /// Curriculum level of the policy version: the level the chunk's new episodes start at (an
    /// episode under way at a rise finishes at its own; each episode record names it).
    pub level: u32,
    /// Entries of the `episodes` section in use.
    pub episodes: u32,
    pub dims: ChunkDims,
}

/// Statistics of one finished episode, as the `episodes` section stores them.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
pub struct EpisodeRecord {
    pub seed: u64,
    pub level: u32,
    pub length: u32,
    pub return_total: f64,
    pub return_form: f64,
    pub return_navi: f64,
    pub return_avoid: f64,
    pub mean_formation_error_normalized: f64,
    pub second_half_formation_error_normalized: f64,
    pub final_formation_error_normalized: f64,
    pub collisions: u64,
    pub mean_progress_mps: f64,
    /// 1 when the team arrived.
    pub arrived: u32,
    pub agents_at_end: u32,
}

/// Where one section lives: byte offset in the payload and length in elements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Section {
    pub offset: usize,
    pub len: usize,
}

/// Byte offsets of every section of a chunk with given dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkLayout {
    pub obs: Section,
    pub shared_obs: Section,
    pub actions: Section,
    pub log_probs: Section,
    pub values: Section,
    pub truncation_values: Section,
    pub rewards: Section,
    pub dones: Section,
    pub active: Section,
    pub actor_hidden: Section,
    pub critic_hidden: Section,
    pub teacher_probs: Section,
    pub episodes: Section,
    /// Payload size in bytes.
    pub bytes: usize,
}

const WHAT: &str = "rollout chunk";

impl ChunkLayout {
    /// The layout of a chunk with dimensions `d` — the one function both sides call. Header
    /// values come from another process, so every product is overflow-checked.
    pub fn of(d: &ChunkDims) -> Result<Self> {
        // Element count of a section: the product of its dimensions, named for the error.
        let count = |factors: &[(u32, &'static str)]| -> Result<usize> {
            factors.iter().try_fold(1usize, |n, &(f, field)| {
                n.checked_mul(f as usize)
                    .ok_or(Error::Overflow { what: WHAT, field })
            })
        };
        let t = (d.steps, "steps");
        let t1 = (
            d.steps.checked_add(1).ok_or(Error::Overflow {
                what: WHAT,
                field: "steps",
            })?,
            "steps",
        );
        let (e, n) = ((d.envs, "envs"), (d.slots, "slots"));
        let teacher = d.flags & flags::TEACHER_PROBS != 0;
        let mut cursor = Cursor::default();
        let obs = cursor.place::<f32>(count(&[t1, e, n, (d.obs_width, "obs_width")])?)?;
        let shared_obs =
            cursor.place::<f32>(count(&[t1, e, n, (d.shared_width, "shared_width")])?)?;
        let actions = cursor.place::<u32>(count(&[t, e, n])?)?;
        let log_probs = cursor.place::<f32>(count(&[t, e, n])?)?;
        let values = cursor.place::<f32>(count(&[t1, e, n])?)?;
        let truncation_values = cursor.place::<f32>(count(&[t, e, n])?)?;
        let rewards = cursor.place::<f32>(count(&[t, e, n])?)?;
        let dones = cursor.place::<u8>(count(&[t, e])?)?;
        let active = cursor.place::<u8>(count(&[t1, e, n])?)?;
        let actor_hidden = cursor.place::<f32>(count(&[e, n, (d.hidden, "hidden")])?)?;
        let critic_hidden = cursor.place::<f32>(count(&[e, n, (d.hidden, "hidden")])?)?;
        let teacher_len = if teacher {
            count(&[t, e, n, (d.actions, "actions")])?
        } else {
            0
        };
        let teacher_probs = cursor.place::<f32>(teacher_len)?;
        let episodes =
            cursor.place::<EpisodeRecord>(count(&[(d.max_episodes, "max_episodes")])?)?;
        Ok(ChunkLayout {
            obs,
            shared_obs,
            actions,
            log_probs,
            values,
            truncation_values,
            rewards,
            dones,
            active,
            actor_hidden,
            critic_hidden,
            teacher_probs,
            episodes,
            bytes: cursor.end,
        })
    }
}

/// Places sections one after another, each on an [`ALIGNMENT`] boundary.
#[derive(Default)]
struct Cursor {
    end: usize,
}

impl Cursor {
    fn place<T>(&mut self, len: usize) -> Result<Section> {
        let overflow = Error::Overflow {
            what: WHAT,
            field: "payload size",
        };
        let offset = self
            .end
            .checked_next_multiple_of(ALIGNMENT)
            .ok_or(overflow.clone())?;
        let bytes = len.checked_mul(size_of::<T>()).ok_or(overflow.clone())?;
        self.end = offset.checked_add(bytes).ok_or(overflow)?;
        Ok(Section { offset, len })
    }
}

/// A received chunk, every section borrowed from the payload in place.
#[derive(Debug)]
pub struct ChunkView<'a> {
    pub header: &'a ChunkHeader,
    pub obs: &'a [f32],
    pub shared_obs: &'a [f32],
    pub actions: &'a [u32],
    pub log_probs: &'a [f32],
    pub values: &'a [f32],
    pub truncation_values: &'a [f32],
    pub rewards: &'a [f32],
    pub dones: &'a [u8],
    pub active: &'a [u8],
    pub actor_hidden: &'a [f32],
    pub critic_hidden: &'a [f32],
    pub teacher_probs: &'a [f32],
    /// The finished episodes (only the entries in use).
    pub episodes: &'a [EpisodeRecord],
}

/// A chunk being written, every section a disjoint mutable slice of the payload.
#[derive(Debug)]
pub struct ChunkViewMut<'a> {
    pub obs: &'a mut [f32],
    pub shared_obs: &'a mut [f32],
    pub actions: &'a mut [u32],
    pub log_probs: &'a mut [f32],
    pub values: &'a mut [f32],
    pub truncation_values: &'a mut [f32],
    pub rewards: &'a mut [f32],
    pub dones: &'a mut [u8],
    pub active: &'a mut [u8],
    pub actor_hidden: &'a mut [f32],
    pub critic_hidden: &'a mut [f32],
    pub teacher_probs: &'a mut [f32],
    /// Every entry of the `episodes` section (the header says how many are in use).
    pub episodes: &'a mut [EpisodeRecord],
}

/// Checks a received chunk against the dimensions the learner expects and borrows its
/// sections. A chunk of another schema, other dimensions, unknown flags, a payload of the wrong
/// length or a misaligned payload is an error naming the field, and so is an element outside its
/// section's domain (an action index out of range, a NaN); nothing is read out of bounds.
pub fn validate<'a>(
    header: &'a ChunkHeader,
    payload: &'a [u8],
    expected: &ChunkDims,
) -> Result<ChunkView<'a>> {
    check_schema(header.schema_version, WHAT)?;
    let d = &header.dims;
    let fields = [
        ("steps", d.steps, expected.steps),
        ("envs", d.envs, expected.envs),
        ("slots", d.slots, expected.slots),
        ("obs_width", d.obs_width, expected.obs_width),
        ("shared_width", d.shared_width, expected.shared_width),
        ("actions", d.actions, expected.actions),
        ("hidden", d.hidden, expected.hidden),
        ("max_episodes", d.max_episodes, expected.max_episodes),
        ("flags", d.flags, expected.flags),
    ];
    for (field, found, want) in fields {
        if found != want {
            return Err(Error::Mismatch {
                what: WHAT,
                field,
                found: found as u64,
                expected: want as u64,
            });
        }
    }
    if header.episodes > d.max_episodes {
        return Err(Error::Invalid {
            what: WHAT,
            field: "episodes",
            value: header.episodes as u64,
        });
    }
    let layout = ChunkLayout::of(d)?;
    check_payload(payload.len(), payload.as_ptr() as usize, &layout)?;
    let f32s = |s: Section| -> &'a [f32] {
        bytemuck::cast_slice(&payload[s.offset..s.offset + s.len * 4])
    };
    let bytes = |s: Section| -> &'a [u8] { &payload[s.offset..s.offset + s.len] };
    let e = layout.episodes;
    let episodes: &'a [EpisodeRecord] =
        bytemuck::cast_slice(&payload[e.offset..e.offset + e.len * size_of::<EpisodeRecord>()]);
    let view = ChunkView {
        header,
        obs: f32s(layout.obs),
        shared_obs: f32s(layout.shared_obs),
        actions: bytemuck::cast_slice(
            &payload[layout.actions.offset..layout.actions.offset + layout.actions.len * 4],
        ),
        log_probs: f32s(layout.log_probs),
        values: f32s(layout.values),
        truncation_values: f32s(layout.truncation_values),
        rewards: f32s(layout.rewards),
        dones: bytes(layout.dones),
        active: bytes(layout.active),
        actor_hidden: f32s(layout.actor_hidden),
        critic_hidden: f32s(layout.critic_hidden),
        teacher_probs: f32s(layout.teacher_probs),
        episodes: &episodes[..header.episodes as usize],
    };
    check_contents(&view)?;
    Ok(view)
}

/// The first element of `values` that is not `ok`, as an error naming its section and index.
fn check_section<T: Copy + std::fmt::Display>(
    field: &'static str,
    values: &[T],
    ok: impl Fn(T) -> bool,
    expected: &'static str,
) -> Result<()> {
    match values.iter().position(|&v| !ok(v)) {
        None => Ok(()),
        Some(index) => Err(Error::Content {
            what: WHAT,
            field,
            index,
            value: values[index].to_string(),
            expected,
        }),
    }
}

/// Every element of a validated chunk inside its section's domain: what the learner indexes
/// with (actions, dones, active) in range, and every float finite, so that a corrupted chunk is
/// refused by name instead of indexing out of range or training on NaN.
fn check_contents(view: &ChunkView<'_>) -> Result<()> {
    let finite = |x: f32| x.is_finite();
    let floats = [
        ("obs", view.obs),
        ("shared_obs", view.shared_obs),
        ("log_probs", view.log_probs),
        ("values", view.values),
        ("truncation_values", view.truncation_values),
        ("rewards", view.rewards),
        ("actor_hidden", view.actor_hidden),
        ("critic_hidden", view.critic_hidden),
    ];
    for (field, values) in floats {
        check_section(field, values, finite, "a finite number")?;
    }
    check_section(
        "teacher_probs",
        view.teacher_probs,
        |p| (0.0..=1.0).contains(&p),
        "a probability in [0, 1]",
    )?;
    let actions = view.header.dims.actions;
    check_section(
        "actions",
        view.actions,
        |a| a < actions,
        "an index below dims.actions",
    )?;
    check_section("dones", view.dones, |d| d <= 2, "0, 1 or 2")?;
    check_section("active", view.active, |a| a <= 2, "0, 1 or 2")?;
    for (index, e) in view.episodes.iter().enumerate() {
        let statistics = [
            e.return_total,
            e.return_form,
            e.return_navi,
            e.return_avoid,
            e.mean_formation_error_normalized,
            e.second_half_formation_error_normalized,
            e.final_formation_error_normalized,
            e.mean_progress_mps,
        ];
        if let Some(bad) = statistics.iter().find(|v| !v.is_finite()) {
            return Err(Error::Content {
                what: WHAT,
                field: "episodes",
                index,
                value: bad.to_string(),
                expected: "finite statistics",
            });
        }
    }
    Ok(())
}

/// Splits a payload being written into its sections (for the sender).
pub fn carve<'a>(payload: &'a mut [u8], dims: &ChunkDims) -> Result<ChunkViewMut<'a>> {
    let layout = ChunkLayout::of(dims)?;
    check_payload(payload.len(), payload.as_ptr() as usize, &layout)?;
    let mut rest = payload;
    let mut at = 0usize;
    // Each section is split off the front in increasing offset order, so the slices are disjoint.
    let mut take = |s: Section, elem: usize| -> &'a mut [u8] {
        let tail = std::mem::take(&mut rest);
        let (_, tail) = tail.split_at_mut(s.offset - at);
        let (section, tail) = tail.split_at_mut(s.len * elem);
        rest = tail;
        at = s.offset + s.len * elem;
        section
    };
    let obs = bytemuck::cast_slice_mut(take(layout.obs, 4));
    let shared_obs = bytemuck::cast_slice_mut(take(layout.shared_obs, 4));
    let actions = bytemuck::cast_slice_mut(take(layout.actions, 4));
    let log_probs = bytemuck::cast_slice_mut(take(layout.log_probs, 4));
    let values = bytemuck::cast_slice_mut(take(layout.values, 4));
    let truncation_values = bytemuck::cast_slice_mut(take(layout.truncation_values, 4));
    let rewards = bytemuck::cast_slice_mut(take(layout.rewards, 4));
    let dones = take(layout.dones, 1);
    let active = take(layout.active, 1);
    let actor_hidden = bytemuck::cast_slice_mut(take(layout.actor_hidden, 4));
    let critic_hidden = bytemuck::cast_slice_mut(take(layout.critic_hidden, 4));
    let teacher_probs = bytemuck::cast_slice_mut(take(layout.teacher_probs, 4));
    let episodes = bytemuck::cast_slice_mut(take(layout.episodes, size_of::<EpisodeRecord>()));
    Ok(ChunkViewMut {
        obs,
        shared_obs,
        actions,
        log_probs,
        values,
        truncation_values,
        rewards,
        dones,
        active,
        actor_hidden,
        critic_hidden,
        teacher_probs,
        episodes,
    })
}

fn check_payload(len: usize, address: usize, layout: &ChunkLayout) -> Result<()> {
    if len != layout.bytes {
        return Err(Error::PayloadLength {
            what: WHAT,
            found: len,
            expected: layout.bytes,
        });
    }
    if !address.is_multiple_of(ALIGNMENT) {
        return Err(Error::Misaligned {
            what: WHAT,
            address,
            alignment: ALIGNMENT,
        });
    }
    Ok(())
}
