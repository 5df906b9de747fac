//! The chunk layout and its validation: sections disjoint, aligned and sized as documented;
//! mismatched or corrupted chunks are errors naming the field, never panics.

use proptest::prelude::*;
use shm_schema::rollout_chunk::{
    ChunkDims, ChunkHeader, ChunkLayout, EpisodeRecord, carve, flags, validate,
};
use shm_schema::{ALIGNMENT, Error, SCHEMA_VERSION};

fn dims() -> ChunkDims {
    ChunkDims {
        steps: 10,
        envs: 8,
        slots: 4,
        obs_width: 18,
        shared_width: 72,
        actions: 7,
        hidden: 64,
        max_episodes: 8,
        flags: 0,
    }
}

fn header(d: ChunkDims) -> ChunkHeader {
    ChunkHeader {
        schema_version: SCHEMA_VERSION,
        actor_id: 2,
        run_id: 77,
        sequence: 5,
        policy_version: 3,
        level: 1,
        episodes: 0,
        dims: d,
    }
}

/// A 64-byte-aligned buffer (iceoryx2 payloads are aligned this way).
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

struct Aligned {
    lines: Vec<Line>,
    len: usize,
}

impl std::ops::Deref for Aligned {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        // SAFETY: `lines` holds at least `len` initialized bytes, contiguous, without padding.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }
}

impl std::ops::DerefMut for Aligned {
    fn deref_mut(&mut self) -> &mut [u8] {
        // SAFETY: as above, and `self` is borrowed mutably.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

fn aligned(len: usize) -> Aligned {
    Aligned {
        lines: vec![Line([0; 64]); len.div_ceil(64) + 1],
        len,
    }
}

fn sections(l: &ChunkLayout, teacher: bool) -> Vec<(&'static str, usize, usize)> {
    let s = |name, sec: shm_schema::rollout_chunk::Section, elem: usize| {
        (name, sec.offset, sec.len * elem)
    };
    let mut v = vec![
        s("obs", l.obs, 4),
        s("shared_obs", l.shared_obs, 4),
        s("actions", l.actions, 4),
        s("log_probs", l.log_probs, 4),
        s("values", l.values, 4),
        s("truncation_values", l.truncation_values, 4),
        s("rewards", l.rewards, 4),
        s("dones", l.dones, 1),
        s("active", l.active, 1),
        s("actor_hidden", l.actor_hidden, 4),
        s("critic_hidden", l.critic_hidden, 4),
    ];
    if teacher {
        v.push(s("teacher_probs", l.teacher_probs, 4));
    }
    v.push(s(
        "episodes",
        l.episodes,
        std::mem::size_of::<EpisodeRecord>(),
    ));
    v
}

proptest! {
    #[test]
    fn sections_are_aligned_disjoint_and_sized_from_the_dimensions(
        steps in 1u32..40, envs in 1u32..64, slots in 1u32..8, obs in 1u32..40, hidden in 1u32..128,
        actions in 1u32..10, episodes in 0u32..16, teacher in any::<bool>(),
    ) {
        let d = ChunkDims { steps, envs, slots, obs_width: obs, shared_width: obs * slots, actions, hidden,
            max_episodes: episodes, flags: if teacher { flags::TEACHER_PROBS } else { 0 } };
        let l = ChunkLayout::of(&d).unwrap();
        let rows = (envs * slots) as usize;
        let (t, t1) = (steps as usize, steps as usize + 1);
        prop_assert_eq!(l.obs.len, t1 * rows * obs as usize);
        prop_assert_eq!(l.shared_obs.len, t1 * rows * (obs * slots) as usize);
        prop_assert_eq!(l.actions.len, t * rows);
        prop_assert_eq!(l.values.len, t1 * rows);
        prop_assert_eq!(l.truncation_values.len, t * rows);
        prop_assert_eq!(l.dones.len, t * envs as usize);
        prop_assert_eq!(l.active.len, t1 * rows);
        prop_assert_eq!(l.actor_hidden.len, rows * hidden as usize);
        prop_assert_eq!(l.teacher_probs.len, if teacher { t * rows * actions as usize } else { 0 });
        prop_assert_eq!(l.episodes.len, episodes as usize);
        let mut end = 0;
        for (name, offset, bytes) in sections(&l, teacher) {
            prop_assert_eq!(offset % ALIGNMENT, 0, "{} misaligned", name);
            prop_assert!(offset >= end, "{} overlaps the section before it", name);
            end = offset + bytes;
        }
        prop_assert_eq!(end, l.bytes);
    }
}

#[test]
fn what_the_sender_carves_the_receiver_reads_back() {
    let d = ChunkDims {
        flags: flags::TEACHER_PROBS,
        ..dims()
    };
    let l = ChunkLayout::of(&d).unwrap();
    let mut payload = aligned(l.bytes);
    {
        let w = carve(&mut payload, &d).unwrap();
        w.obs
            .iter_mut()
            .enumerate()
            .for_each(|(i, x)| *x = i as f32);
        w.actions
            .iter_mut()
            .enumerate()
            .for_each(|(i, x)| *x = i as u32 % 7);
        w.dones[3] = 2;
        w.teacher_probs.fill(0.25);
        w.episodes[1].seed = 99;
    }
    let mut h = header(d);
    h.episodes = 2;
    let v = validate(&h, &payload, &d).unwrap();
    assert_eq!(v.obs.len(), 11 * 32 * 18);
    assert_eq!(v.obs[1234], 1234.0);
    assert_eq!(v.header.sequence, 5);
    assert_eq!(v.actions[20], 6);
    assert_eq!(v.dones[3], 2);
    assert!(v.teacher_probs.iter().all(|&p| p == 0.25));
    assert_eq!(v.episodes.len(), 2);
    assert_eq!(v.episodes[1].seed, 99);
}

#[test]
fn a_chunk_of_another_schema_version_is_refused_naming_both_versions() {
    let d = dims();
    let payload = aligned(ChunkLayout::of(&d).unwrap().bytes);
    let mut h = header(d);
    h.schema_version = SCHEMA_VERSION + 1;
    let e = validate(&h, &payload, &d).unwrap_err();
    assert!(matches!(e, Error::SchemaVersion { .. }));
    let text = e.to_string();
    assert!(
        text.contains(&format!("{}", SCHEMA_VERSION + 1))
            && text.contains(&format!("{SCHEMA_VERSION}")),
        "{text}"
    );
}

#[test]
fn a_chunk_with_other_dimensions_is_refused_naming_the_field() {
    let d = dims();
    let mut other = d;
    other.obs_width = 22;
    let payload = aligned(ChunkLayout::of(&other).unwrap().bytes);
    let e = validate(&header(other), &payload, &d)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("obs_width") && e.contains("22") && e.contains("18"),
        "{e}"
    );
}

#[test]
fn a_truncated_payload_is_refused_naming_both_lengths() {
    let d = dims();
    let bytes = ChunkLayout::of(&d).unwrap().bytes;
    let payload = aligned(bytes - 100);
    let e = validate(&header(d), &payload, &d).unwrap_err();
    assert_eq!(
        e,
        Error::PayloadLength {
            what: "rollout chunk",
            found: bytes - 100,
            expected: bytes
        }
    );
}

#[test]
fn an_episode_count_beyond_the_capacity_is_refused() {
    let d = dims();
    let payload = aligned(ChunkLayout::of(&d).unwrap().bytes);
    let mut h = header(d);
    h.episodes = 9;
    let e = validate(&h, &payload, &d).unwrap_err().to_string();
    assert!(e.contains("episodes") && e.contains('9'), "{e}");
}

#[test]
fn absurd_dimensions_are_an_overflow_error_not_a_panic() {
    let d = ChunkDims {
        steps: u32::MAX,
        envs: u32::MAX,
        slots: u32::MAX,
        obs_width: u32::MAX,
        ..dims()
    };
    assert!(matches!(ChunkLayout::of(&d), Err(Error::Overflow { .. })));
    let e = validate(&header(d), &[], &d).unwrap_err();
    assert!(matches!(e, Error::Overflow { .. }), "{e}");
}

#[test]
fn a_misaligned_payload_is_refused() {
    let d = dims();
    let bytes = ChunkLayout::of(&d).unwrap().bytes;
    let buffer = aligned(bytes + 4);
    let e = validate(&header(d), &buffer[4..bytes + 4], &d).unwrap_err();
    assert!(matches!(e, Error::Misaligned { .. }), "{e}");
}

/// Writes one bad element into a carved chunk.
type Corruption = fn(&mut shm_schema::rollout_chunk::ChunkViewMut<'_>);

#[test]
fn an_element_outside_its_sections_domain_is_refused_naming_the_section_and_index() {
    let d = ChunkDims {
        flags: flags::TEACHER_PROBS,
        ..dims()
    };
    let h = ChunkHeader {
        episodes: 1,
        ..header(d)
    };
    let corruptions: [(&str, Corruption); 7] = [
        ("`actions`[3] = 7", |w| w.actions[3] = 7),
        ("`dones`[5] = 3", |w| w.dones[5] = 3),
        ("`active`[0] = 3", |w| w.active[0] = 3),
        ("`rewards`[1] = NaN", |w| w.rewards[1] = f32::NAN),
        ("`obs`[8] = inf", |w| w.obs[8] = f32::INFINITY),
        ("`teacher_probs`[2] = 1.5", |w| w.teacher_probs[2] = 1.5),
        ("`episodes`[0] = NaN", |w| {
            w.episodes[0].mean_progress_mps = f64::NAN
        }),
    ];
    let mut payload = aligned(ChunkLayout::of(&d).unwrap().bytes);
    validate(&h, &payload, &d).expect("a zeroed chunk is valid");
    for (named, corrupt) in corruptions {
        payload.fill(0);
        corrupt(&mut carve(&mut payload, &d).unwrap());
        let e = validate(&h, &payload, &d).unwrap_err().to_string();
        assert!(e.contains(named), "{named}: {e}");
    }
}
