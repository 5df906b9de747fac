//! A build without the `remote` feature: there are no remote actor hosts. [`RemoteActors`] has
//! no value, so every use of it in the transport is code that cannot run; opening one is an
//! error that says why.

use std::collections::BTreeMap;

use shm_schema::control::Control;
use shm_schema::rollout_chunk::{ChunkDims, ChunkHeader};

use super::{HostState, RemoteChunk, RemoteSettings, SlotEvent};

/// Remote actor hosts, which this build does not have.
pub enum RemoteActors {}

impl RemoteActors {
    pub fn open(
        settings: RemoteSettings,
        _first_slot: usize,
        _run_id: u64,
        _dims: &ChunkDims,
        _params: usize,
        _normalizer: usize,
        _buffer_per_actor: usize,
    ) -> anyhow::Result<RemoteActors> {
        anyhow::bail!(
            "--listen {}: this relform was built without remote actor hosts (cargo feature `remote` of the learner crate)",
            settings.listen
        )
    }

    pub fn live_slots(&self) -> usize {
        match *self {}
    }

    pub fn claimed_slots(&self) -> usize {
        match *self {}
    }

    pub fn slots(&self) -> usize {
        match *self {}
    }

    pub fn hosts(&self) -> &BTreeMap<String, HostState> {
        match *self {}
    }

    pub fn publish_weights(
        &mut self,
        _version: u64,
        _level: u32,
        _params: &[f32],
        _normalizer: &[f32],
    ) {
        match *self {}
    }

    pub fn publish_control(&mut self, _control: &Control) {
        match *self {}
    }

    pub fn serve(&mut self) {
        match *self {}
    }

    pub fn next_chunk(
        &mut self,
        _version: u64,
        _max_lag: u64,
        _admit: impl Fn(&ChunkHeader, &[u8]) -> Result<(), shm_schema::Error>,
        _on_slot: impl FnMut(usize, SlotEvent),
    ) -> Option<RemoteChunk> {
        match *self {}
    }
}
