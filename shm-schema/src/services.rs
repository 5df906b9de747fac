//! Every iceoryx2 service name of a run, in one place. Each is scoped by the run id, so two runs
//! on one machine never see each other's data.

use iceoryx2::prelude::ServiceName;

use crate::error::{Error, Result};

fn name(run_id: u64, what: &str) -> Result<ServiceName> {
    let text = format!("relform/{run_id:016x}/{what}");
    ServiceName::new(&text).map_err(|e| Error::ServiceName {
        name: text,
        reason: format!("{e:?}"),
    })
}

/// Rollout chunks, actors → learner (publish-subscribe, no overflow).
pub fn rollouts(run_id: u64) -> Result<ServiceName> {
    name(run_id, "rollouts")
}

/// "A chunk was sent" wake-ups for the learner (event).
pub fn rollouts_ready(run_id: u64) -> Result<ServiceName> {
    name(run_id, "rollouts-ready")
}

/// Policy weights, learner → actors (publish-subscribe, latest only).
pub fn weights(run_id: u64) -> Result<ServiceName> {
    name(run_id, "weights")
}

/// Control state, learner → actors (publish-subscribe, latest only).
pub fn control(run_id: u64) -> Result<ServiceName> {
    name(run_id, "control")
}

/// "New weights or control" wake-ups for the actors (event).
pub fn actors_wakeup(run_id: u64) -> Result<ServiceName> {
    name(run_id, "actors-wakeup")
}
