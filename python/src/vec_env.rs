//! `relform.VecEnv`: E environments of the paper's world (`sim::VecEnv`), stepped on whole
//! numpy batches with the interpreter released.
//!
//! The arrays a step returns are the env's own buffers, allocated once: the world writes its
//! observations and rewards straight into them (no copy), and the next `step` or `reset`
//! overwrites them — `.copy()` what is kept. N is the observation slots N_max (the team size
//! unless the scenario sets `max_agents`). An env whose episode ends is reset at once
//! (Gymnasium's same-step autoreset): the step's rewards and done flags belong to the finished
//! episode, its observations to the next one, and the final observations of the ended episodes
//! are in `info` (where the time limit cut one, their value is what it would still have earned).

use std::sync::Arc;

use numpy::{
    AllowTypeChange, PyArray1, PyArray2, PyArray3, PyArrayLike2, PyArrayMethods,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use sim::Presence;
use sim::vec_env::Done;
use sim::{StepBuffers, WorldParams};

use crate::scenario::{resolve, sim_error, to_dict};

/// What `step` returns: obs, rewards, terminated, truncated, info.
type StepResult<'py> = (
    Bound<'py, PyArray3<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
);

/// E environments of one scenario, stepped together.
#[pyclass(module = "relform")]
pub struct VecEnv {
    env: sim::VecEnv,
    seed: u64,
    threads: usize,
    /// Whether the envs stepped since they were made: a first `reset()` starts no new episode.
    stepped: bool,
    out: Buffers,
}

/// What a step hands out (numpy arrays, allocated once) and what it keeps in Rust.
struct Buffers {
    /// (E, N, obs_width), (E, N, shared_obs_width), (E, N).
    obs: Py<PyArray3<f32>>,
    shared_obs: Py<PyArray3<f32>>,
    rewards: Py<PyArray2<f32>>,
    /// (E, N) bool: the agent in the slot is present (not disconnected, not a frozen car).
    active: Py<PyArray2<bool>>,
    /// (E,) bool each.
    terminated: Py<PyArray1<bool>>,
    truncated: Py<PyArray1<bool>>,
    /// (E, N) each: r_form, r_navi, r_avoid of eq. 3, unweighted.
    reward_form: Py<PyArray2<f32>>,
    reward_navi: Py<PyArray2<f32>>,
    reward_avoid: Py<PyArray2<f32>>,
    /// The final observations of the episodes the last step ended (valid in those envs).
    final_obs: Py<PyArray3<f32>>,
    final_shared_obs: Py<PyArray3<f32>>,
    /// The world's own byte masks, turned into the bool arrays after each step.
    active_bytes: Vec<u8>,
    dones: Vec<u8>,
    actions: Vec<u32>,
}

impl Buffers {
    fn new(py: Python<'_>, envs: usize, params: &WorldParams) -> Self {
        let l = params.layout;
        let n = l.slots();
        let rows = |width| PyArray3::<f32>::zeros(py, [envs, n, width], false).unbind();
        let per_slot = || PyArray2::<f32>::zeros(py, [envs, n], false).unbind();
        let flags = || PyArray1::<bool>::zeros(py, envs, false).unbind();
        Buffers {
            obs: rows(l.width()),
            shared_obs: rows(l.shared_width()),
            rewards: per_slot(),
            active: PyArray2::<bool>::zeros(py, [envs, n], false).unbind(),
            terminated: flags(),
            truncated: flags(),
            reward_form: per_slot(),
            reward_navi: per_slot(),
            reward_avoid: per_slot(),
            final_obs: rows(l.width()),
            final_shared_obs: rows(l.shared_width()),
            active_bytes: vec![0; envs * n],
            dones: vec![0; envs],
            actions: vec![0; envs * n],
        }
    }
}

/// A mutable slice of one of the env's arrays; the error says the caller made it unwritable or
/// reshaped it.
macro_rules! writable {
    ($guard:ident = $array:expr, $name:literal) => {
        let mut $guard = $array.try_readwrite().map_err(|e| {
            PyValueError::new_err(format!(
                "the env's `{}` array cannot be written ({e}): it is the env's own buffer, so leave it writable and copy it to keep it",
                $name
            ))
        })?;
        let $guard = $guard.as_slice_mut().map_err(|e| {
            PyValueError::new_err(format!("the env's `{}` array: {e}", $name))
        })?;
    };
}

impl VecEnv {
    fn layout(&self) -> sim::ObsLayout {
        self.env.layout()
    }

    /// Runs `f` on the world with the buffers it writes (the interpreter released), then fills
    /// the arrays the world does not write itself.
    fn fill<'py>(
        &mut self,
        py: Python<'py>,
        f: impl FnOnce(&mut sim::VecEnv, &[u32], StepBuffers<'_>) -> sim::Result<()> + Send,
    ) -> PyResult<()> {
        let out = &mut self.out;
        let (obs, shared, rewards) = (
            out.obs.bind(py),
            out.shared_obs.bind(py),
            out.rewards.bind(py),
        );
        {
            writable!(obs = obs, "obs");
            writable!(shared = shared, "shared_obs");
            writable!(rewards = rewards, "rewards");
            let (env, actions, active, dones) = (
                &mut self.env,
                &out.actions,
                &mut out.active_bytes,
                &mut out.dones,
            );
            py.detach(move || {
                let buffers = StepBuffers {
                    obs,
                    shared_obs: shared,
                    rewards,
                    active,
                    dones,
                };
                f(env, actions, buffers)
            })
            .map_err(sim_error)?;
        }
        writable!(active = out.active.bind(py), "active");
        for (a, &byte) in active.iter_mut().zip(&out.active_bytes) {
            *a = Presence::acts(byte);
        }
        writable!(terminated = out.terminated.bind(py), "terminated");
        writable!(truncated = out.truncated.bind(py), "truncated");
        for ((term, trunc), &done) in terminated.iter_mut().zip(truncated).zip(&out.dones) {
            *term = done == Done::Terminated as u8;
            *trunc = done == Done::Truncated as u8;
        }
        writable!(form = out.reward_form.bind(py), "reward_form");
        writable!(navi = out.reward_navi.bind(py), "reward_navi");
        writable!(avoid = out.reward_avoid.bind(py), "reward_avoid");
        for (k, parts) in self.env.reward_parts().iter().enumerate() {
            (form[k], navi[k], avoid[k]) = (parts.form, parts.navi, parts.avoid);
        }
        let l = self.env.layout();
        writable!(final_obs = out.final_obs.bind(py), "final_obs");
        writable!(
            final_shared = out.final_shared_obs.bind(py),
            "final_shared_obs"
        );
        let (w, sw, n) = (l.width(), l.shared_width(), l.slots());
        for (e, _) in out
            .dones
            .iter()
            .enumerate()
            .filter(|(_, d)| **d != Done::Running as u8)
        {
            let (rows, shared_rows) = (e * n * w..(e + 1) * n * w, e * n * sw..(e + 1) * n * sw);
            final_obs[rows.clone()].copy_from_slice(&self.env.final_obs()[rows]);
            final_shared[shared_rows.clone()]
                .copy_from_slice(&self.env.final_shared_obs()[shared_rows]);
        }
        Ok(())
    }

    /// The `info` dict of a step or reset: the arrays that are not the step's tuple, and the
    /// statistics of the episodes that ended.
    fn info<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let info = PyDict::new(py);
        let out = &self.out;
        info.set_item("shared_obs", out.shared_obs.bind(py))?;
        info.set_item("active", out.active.bind(py))?;
        info.set_item("reward_form", out.reward_form.bind(py))?;
        info.set_item("reward_navi", out.reward_navi.bind(py))?;
        info.set_item("reward_avoid", out.reward_avoid.bind(py))?;
        info.set_item("final_obs", out.final_obs.bind(py))?;
        info.set_item("final_shared_obs", out.final_shared_obs.bind(py))?;
        let episodes = PyList::empty(py);
        for (env, stats) in self.env.drain_finished_by_env() {
            let record = pythonize::pythonize(py, &stats)
                .map_err(|e| PyValueError::new_err(e.to_string()))?
                .cast_into::<PyDict>()?;
            record.set_item("env", env)?;
            episodes.append(record)?;
        }
        info.set_item("episodes", episodes)?;
        Ok(info)
    }
}

#[pymethods]
impl VecEnv {
    /// `config`: None (the default scenario), a path to a scenario TOML file, or a dict of the
    /// same keys; `level`: the curriculum level (default: the scenario's `scenario.level`);
    /// `threads`: threads stepping the envs (1: the caller's).
    #[new]
    #[pyo3(signature = (config = None, num_envs = 1, seed = 0, threads = 1, level = None))]
    fn new(
        py: Python<'_>,
        config: Option<&Bound<'_, PyAny>>,
        num_envs: usize,
        seed: u64,
        threads: usize,
        level: Option<usize>,
    ) -> PyResult<Self> {
        let config = resolve(config, level)?;
        let level = config.scenario.level;
        let params = Arc::new(WorldParams::new(config).map_err(sim_error)?);
        let env = sim::VecEnv::new(Arc::clone(&params), num_envs, level, seed, threads)
            .map_err(sim_error)?;
        Ok(VecEnv {
            out: Buffers::new(py, num_envs, &params),
            env,
            seed,
            threads,
            stepped: false,
        })
    }

    /// Starts a new episode in every env and returns `(obs, info)`. With `seed`, the env
    /// starts over as if created with it (env e's k-th episode has a seed drawn from it and
    /// e, k); without, each env starts the next episode of its sequence (the first reset of a
    /// new env shows its first episodes).
    #[pyo3(signature = (seed = None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<(Bound<'py, PyArray3<f32>>, Bound<'py, PyDict>)> {
        match seed {
            Some(seed) => {
                let (params, envs) = (Arc::clone(self.env.params()), self.env.num_envs());
                let level = self.env.worlds()[0].level();
                self.env =
                    sim::VecEnv::new(params, envs, level, seed, self.threads).map_err(sim_error)?;
                self.seed = seed;
                self.stepped = false;
            }
            None if self.stepped => self.env.restart(),
            None => {}
        }
        self.fill(py, |env, _, out| env.observe(out))?;
        let info = self.info(py)?;
        Ok((self.out.obs.bind(py).clone(), info))
    }

    /// One step of every env with `actions`, an (E, N) integer array of action indices (rows of
    /// `action_table`; absent slots are ignored). Returns `(obs, rewards, terminated,
    /// truncated, info)`: obs (E, N, obs_width), rewards (E, N), terminated and truncated (E,)
    /// bool; info holds `shared_obs`, `active`, the reward components `reward_form`,
    /// `reward_navi`, `reward_avoid`, `final_obs` and `final_shared_obs` (valid where
    /// an episode ended) and `episodes` (a dict per episode that ended, with its env's index).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyArrayLike2<'py, i64, AllowTypeChange>,
    ) -> PyResult<StepResult<'py>> {
        let (envs, slots) = (self.env.num_envs(), self.layout().slots());
        let given = actions.shape();
        if given != [envs, slots] {
            return Err(PyValueError::new_err(format!(
                "actions has shape {given:?}, this env takes ({envs}, {slots}): one action index per env and agent slot"
            )));
        }
        let view = actions.as_array();
        for ((row, &a), out) in view.iter().enumerate().zip(&mut self.out.actions) {
            *out = u32::try_from(a).map_err(|_| {
                PyValueError::new_err(format!(
                    "action {a} of env {}, agent {} is not an action index (valid: 0..{})",
                    row / slots,
                    row % slots,
                    self.env.params().actions.len()
                ))
            })?;
        }
        self.fill(py, |env, actions, out| env.step(actions, out))?;
        self.stepped = true;
        let info = self.info(py)?;
        let out = &self.out;
        Ok((
            out.obs.bind(py).clone(),
            out.rewards.bind(py).clone(),
            out.terminated.bind(py).clone(),
            out.truncated.bind(py).clone(),
            info,
        ))
    }

    /// The curriculum level of the episodes started from now on (0 ..= the scenario's last).
    fn set_level(&mut self, level: usize) -> PyResult<()> {
        self.env.set_level(level).map_err(sim_error)
    }

    /// Env `env`'s current state drawn as an RGB image, a (720, 720, 3) uint8 array.
    #[pyo3(signature = (env = 0))]
    fn render<'py>(&self, py: Python<'py>, env: usize) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let world = self.env.worlds().get(env).ok_or_else(|| {
            PyValueError::new_err(format!(
                "env {env} does not exist: this VecEnv has envs 0..{}",
                self.env.num_envs()
            ))
        })?;
        let pixels = py
            .detach(|| sim::render::frame_rgb(world))
            .map_err(sim_error)?;
        let (w, h) = sim::render::FRAME_SIZE;
        PyArray1::from_vec(py, pixels).reshape([h as usize, w as usize, 3])
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    /// Agents in the team at an episode's start.
    #[getter]
    fn num_agents(&self) -> usize {
        self.env.params().config().agents
    }

    /// Observation slots N (N_max).
    #[getter]
    fn slots(&self) -> usize {
        self.layout().slots()
    }

    #[getter]
    fn obs_width(&self) -> usize {
        self.layout().width()
    }

    #[getter]
    fn shared_obs_width(&self) -> usize {
        self.layout().shared_width()
    }

    #[getter]
    fn num_actions(&self) -> usize {
        self.env.params().actions.len()
    }

    /// Each action's (speed m/s, turn command): the speed and yaw rate (rad/s) of a particle,
    /// the speed and steering angle (rad) of a car.
    #[getter]
    fn action_table(&self) -> PyResult<Vec<(f32, f32)>> {
        let table = &self.env.params().actions;
        (0..table.len() as u32)
            .map(|a| {
                let [v, turn] = table.command(a, 0, 0).map_err(sim_error)?;
                Ok((v, turn))
            })
            .collect()
    }

    /// Decision steps before an episode is truncated.
    #[getter]
    fn episode_length(&self) -> u32 {
        self.env.params().config().scenario.episode_length
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.seed
    }

    /// The resolved scenario as a dict (what `config=` takes back).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        to_dict(py, self.env.params().config())
    }

    fn __repr__(&self) -> String {
        format!(
            "VecEnv(num_envs={}, num_agents={}, slots={}, obs_width={}, num_actions={}, seed={})",
            self.env.num_envs(),
            self.num_agents(),
            self.slots(),
            self.obs_width(),
            self.num_actions(),
            self.seed
        )
    }
}
