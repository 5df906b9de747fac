//! `relform.load_policy`: a trained policy (a run's checkpoint or a `relform export` file, such
//! as the shipped `models/*.safetensors`) deciding on `VecEnv` observations.
//!
//! The actor network alone decides (the critic is a training device), on a one-thread pool of
//! its own (a small network on the global pool spends its time waking threads; STACK-NOTES).
//! Its recurrent state is the caller's, handed in and out as in Stable-Baselines3's recurrent
//! `predict`: zero at each episode start (`episode_start`, or no `state` at all). Actions are
//! sampled as in training, from one generator seeded at load; `deterministic` takes the most
//! probable instead (docs in `actors::PolicyController` on why sampling is the default).

use std::path::PathBuf;

use actors::policy::{ActorCritic, HIDDEN, argmax, log_softmax, sample_actions};
use learner::run::checkpoint::Checkpoint;
use numpy::{
    AllowTypeChange, PyArray2, PyArray3, PyArrayLike1, PyArrayLike3, PyArrayMethods,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use crate::scenario::{sim_error, to_dict};

/// What `predict` returns: the actions and the next recurrent state.
type Prediction<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray3<f32>>);

/// A policy loaded from a checkpoint or policy file.
#[pyclass(module = "relform")]
pub struct Policy {
    net: ActorCritic,
    pool: rayon::ThreadPool,
    rng: Pcg64Mcg,
    /// The scenario the policy was trained in.
    scenario: sim::SimConfig,
    path: PathBuf,
}

/// Loads the policy at `path` (a run directory, its checkpoint file, or a policy export);
/// `seed` seeds the sampling of actions.
#[pyfunction]
#[pyo3(signature = (path, seed = 0))]
pub fn load_policy(path: PathBuf, seed: u64) -> PyResult<Policy> {
    let checkpoint = Checkpoint::load(&path).map_err(|e| {
        let message = format!("{e:#}");
        match e.downcast_ref::<std::io::Error>() {
            Some(_) => PyOSError::new_err(message),
            None => PyValueError::new_err(message),
        }
    })?;
    let net = checkpoint
        .network()
        .map_err(|e| PyValueError::new_err(format!("{e:#}")))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "relform-policy".into())
        .build()
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(Policy {
        net,
        pool,
        rng: Pcg64Mcg::seed_from_u64(seed),
        scenario: checkpoint.config.sim,
        path: checkpoint.path,
    })
}

impl Policy {
    fn slot_count(&self) -> usize {
        self.net.shape.slots()
    }

    /// Log-probabilities (rows, actions) and next states (rows, HIDDEN) of one step.
    fn forward(
        &self,
        obs: &[f32],
        state: &[f32],
        starts: &[bool],
    ) -> candle_core::Result<(Vec<f32>, Vec<f32>)> {
        let net = &self.net;
        let rows = starts.len();
        let h0 = net.batch(state, rows)?;
        let (logits, h) =
            net.actor_sequence(&net.batch(obs, rows)?, &h0, &net.masks(starts)?, 1)?;
        Ok((
            log_softmax(&logits)?.flatten_all()?.to_vec1()?,
            h.flatten_all()?.to_vec1()?,
        ))
    }
}

#[pymethods]
impl Policy {
    /// The zero recurrent state of `num_envs` envs' agents, (E, N, HIDDEN).
    fn initial_state<'py>(&self, py: Python<'py>, num_envs: usize) -> Bound<'py, PyArray3<f32>> {
        PyArray3::zeros(py, [num_envs, self.slot_count(), HIDDEN], false)
    }

    /// Actions for observations `obs` (E, N, obs_width) of the policy's scenario. Returns
    /// `(actions, state)`: actions (E, N) int64, and the recurrent state after this step to
    /// pass back next time. `state` None, or `episode_start[e]` true, starts env e's agents
    /// from the zero state.
    #[pyo3(signature = (obs, state = None, episode_start = None, deterministic = false))]
    fn predict<'py>(
        &mut self,
        py: Python<'py>,
        obs: PyArrayLike3<'py, f32, AllowTypeChange>,
        state: Option<PyArrayLike3<'py, f32, AllowTypeChange>>,
        episode_start: Option<PyArrayLike1<'py, bool, AllowTypeChange>>,
        deterministic: bool,
    ) -> PyResult<Prediction<'py>> {
        let (slots, width) = (self.slot_count(), self.net.shape.obs_width);
        let envs = obs.shape()[0];
        if obs.shape() != [envs, slots, width] {
            return Err(PyValueError::new_err(format!(
                "obs has shape {:?}, this policy decides for (E, {slots}, {width}): {slots} agent slots of {width} features, the observations of the scenario it was trained in (`Policy.scenario`)",
                obs.shape()
            )));
        }
        let rows = envs * slots;
        let state: Vec<f32> = match &state {
            Some(s) if s.shape() != [envs, slots, HIDDEN] => {
                return Err(PyValueError::new_err(format!(
                    "state has shape {:?}, obs needs ({envs}, {slots}, {HIDDEN}): the state `predict` returned for these envs",
                    s.shape()
                )));
            }
            Some(s) => s.as_array().iter().copied().collect(),
            None => vec![0.0; rows * HIDDEN],
        };
        let starts: Vec<bool> = match &episode_start {
            Some(e) if e.shape() != [envs] => {
                return Err(PyValueError::new_err(format!(
                    "episode_start has shape {:?}, obs needs ({envs},): one flag per env",
                    e.shape()
                )));
            }
            Some(e) => e
                .as_array()
                .iter()
                .flat_map(|&start| std::iter::repeat_n(start, slots))
                .collect(),
            None => vec![false; rows],
        };
        let obs: Vec<f32> = obs.as_array().iter().copied().collect();
        let (log_probs, next_state) = py
            .detach(|| self.pool.install(|| self.forward(&obs, &state, &starts)))
            .map_err(|e| PyRuntimeError::new_err(format!("running the policy: {e}")))?;
        let n = self.net.shape.actions;
        let mut actions = vec![0u32; rows];
        if deterministic {
            for (a, row) in actions.iter_mut().zip(log_probs.chunks_exact(n)) {
                *a = argmax(row) as u32;
            }
        } else {
            let mut chosen = vec![0.0; rows];
            sample_actions(&log_probs, n, &mut self.rng, &mut actions, &mut chosen);
        }
        let actions: Vec<i64> = actions.into_iter().map(i64::from).collect();
        Ok((
            numpy::PyArray1::from_vec(py, actions).reshape([envs, slots])?,
            numpy::PyArray1::from_vec(py, next_state).reshape([envs, slots, HIDDEN])?,
        ))
    }

    /// The scenario the policy was trained in, as a dict: `VecEnv(config=policy.scenario)`
    /// makes envs it can decide in.
    #[getter]
    fn scenario<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_dict(py, &self.scenario)
    }

    /// Observation slots N.
    #[getter]
    fn slots(&self) -> usize {
        self.slot_count()
    }

    #[getter]
    fn obs_width(&self) -> usize {
        self.net.shape.obs_width
    }

    /// The fixed per-feature factors the network applies to an observation before its input
    /// LayerNorm (derived from the scenario, not trained).
    #[getter]
    fn input_scale(&self) -> PyResult<Vec<f32>> {
        let params = sim::WorldParams::new(self.scenario.clone()).map_err(sim_error)?;
        Ok(actors::policy::InputScales::of(&params).obs)
    }

    #[getter]
    fn num_actions(&self) -> usize {
        self.net.shape.actions
    }

    fn __repr__(&self) -> String {
        format!(
            "Policy(path={:?}, slots={}, obs_width={}, num_actions={})",
            self.path.display().to_string(),
            self.slot_count(),
            self.net.shape.obs_width,
            self.net.shape.actions
        )
    }
}
