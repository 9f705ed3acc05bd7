//! `shmrl._native`: the shmrl envs (`shmrl_envs::make`) for Python. The Gymnasium classes, the
//! registration and `make_vec` are Python, in `python/shmrl/`; this module holds the envs and
//! steps them.
//!
//! - [`PyEnv`] (`Env(id, config)`): one env, stepped on the calling thread with the GIL held (a
//!   step is microseconds; releasing the GIL would cost more than it gives).
//! - [`PyVecEnv`] (`VecEnv(id, n, config, num_threads)`): n envs stepped in chunks on scoped
//!   threads with the GIL released, numpy arrays in and out, next-step autoreset.
//!
//! A config comes from Python as a dict (the keys of the TOML `[env]` table, nested dicts for
//! sub-tables); a config error, an unknown id and a refused action raise `ValueError` with the
//! env's own message.

use std::sync::{Mutex, PoisonError};

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use shmrl_envs::{Env, EnvError, Info, Space};

fn env_error(err: EnvError) -> PyErr {
    match err {
        EnvError::State(_) => PyRuntimeError::new_err(err.to_string()),
        _ => PyValueError::new_err(err.to_string()),
    }
}

fn config_value_error(path: &str, value: &Bound<'_, PyAny>, expected: &str) -> PyErr {
    let shown = value
        .repr()
        .map(|r| r.to_string())
        .unwrap_or_else(|_| "?".into());
    PyValueError::new_err(format!(
        "env config field `{path}`: value {shown}, expected {expected}"
    ))
}

/// A Python config value as TOML: bool, int, float, str, `os.PathLike`, list/tuple, dict (a
/// sub-table), or anything with `tolist()` (numpy scalars and arrays). `None` is refused here;
/// [`config_table`] drops `None` entries of a dict (the key keeps its default).
fn toml_value(value: &Bound<'_, PyAny>, path: &str) -> PyResult<toml::Value> {
    toml_value_of(value, path, true)
}

/// [`toml_value`]; `convert`: whether `tolist()` / `__fspath__()` may be tried (once per value,
/// so that an object converting to its own kind cannot recurse for ever).
fn toml_value_of(value: &Bound<'_, PyAny>, path: &str, convert: bool) -> PyResult<toml::Value> {
    if let Ok(b) = value.cast::<PyBool>() {
        return Ok(toml::Value::Boolean(b.is_true()));
    }
    if value.is_instance_of::<PyInt>() {
        return value
            .extract::<i64>()
            .map(toml::Value::Integer)
            .map_err(|_| config_value_error(path, value, "an integer that fits in 64 bits"));
    }
    if let Ok(f) = value.cast::<PyFloat>() {
        return Ok(toml::Value::Float(f.value()));
    }
    if let Ok(s) = value.cast::<PyString>() {
        return Ok(toml::Value::String(s.to_str()?.to_owned()));
    }
    if let Ok(dict) = value.cast::<PyDict>() {
        return config_table(dict, path).map(toml::Value::Table);
    }
    if value.is_instance_of::<PyList>() || value.is_instance_of::<PyTuple>() {
        let mut items = Vec::new();
        for (i, item) in value.try_iter()?.enumerate() {
            let item = item?;
            let item_path = format!("{path}[{i}]");
            if item.is_none() {
                return Err(config_value_error(&item_path, &item, "a value (not None)"));
            }
            items.push(toml_value(&item, &item_path)?);
        }
        return Ok(toml::Value::Array(items));
    }
    if convert && value.hasattr("tolist")? {
        let plain = value.call_method0("tolist")?;
        return toml_value_of(&plain, path, false);
    }
    if convert && value.hasattr("__fspath__")? {
        let plain = value.call_method0("__fspath__")?;
        return toml_value_of(&plain, path, false);
    }
    Err(config_value_error(
        path,
        value,
        "a bool, int, float, str, path, list or dict",
    ))
}

/// A dict of config keys (kwargs) as the TOML table `shmrl_envs::make` reads; `None` values are
/// left out (the env's default holds).
fn config_table(dict: &Bound<'_, PyDict>, prefix: &str) -> PyResult<toml::Table> {
    let mut table = toml::Table::new();
    for (key, value) in dict.iter() {
        let key: String = key.extract().map_err(|_| {
            config_value_error(
                if prefix.is_empty() { "(key)" } else { prefix },
                &key,
                "string keys",
            )
        })?;
        let path = if prefix.is_empty() {
            key.clone()
        } else {
            format!("{prefix}.{key}")
        };
        if value.is_none() {
            continue;
        }
        table.insert(key, toml_value(&value, &path)?);
    }
    Ok(table)
}

fn make_env(id: &str, config: Option<&Bound<'_, PyDict>>) -> PyResult<Box<dyn Env>> {
    let table = match config {
        Some(dict) => config_table(dict, "")?,
        None => toml::Table::new(),
    };
    shmrl_envs::make(id, &table).map_err(env_error)
}

/// `("box", low, high)` (float32 arrays) or `("discrete", n)`.
fn space_tuple<'py>(py: Python<'py>, space: &Space) -> PyResult<Bound<'py, PyTuple>> {
    match space {
        Space::Box { low, high } => (
            "box",
            PyArray1::from_slice(py, low),
            PyArray1::from_slice(py, high),
        )
            .into_pyobject(py),
        Space::Discrete(n) => ("discrete", *n).into_pyobject(py),
    }
}

/// The Rust `Info` as a dict: `success`, `crashed`, then the named values.
fn info_dict<'py>(py: Python<'py>, info: &Info) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    dict.set_item("success", info.success)?;
    dict.set_item("crashed", info.crashed)?;
    for (name, value) in &info.values {
        dict.set_item(*name, *value)?;
    }
    Ok(dict)
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(PoisonError::into_inner)
}

/// What `Env.step` returns: `(obs, reward, terminated, truncated, info)`.
type EnvStep<'py> = (
    Bound<'py, PyArray1<f32>>,
    f64,
    bool,
    bool,
    Bound<'py, PyDict>,
);

/// One env (`shmrl._native.Env(id, config=None)`).
///
/// The env sits in a mutex only so that the class is `Sync`; the stepping methods take
/// `&mut self` (PyO3's borrow flag makes them exclusive) and reach it without locking.
#[pyclass(name = "Env", module = "shmrl._native")]
struct PyEnv {
    env: Mutex<Box<dyn Env>>,
    id: &'static str,
    observation_space: Space,
    action_space: Space,
    action_names: &'static [&'static str],
    max_episode_steps: u32,
    obs: Vec<f32>,
}

impl PyEnv {
    fn step_with<'py>(&mut self, py: Python<'py>, action: &[f32]) -> PyResult<EnvStep<'py>> {
        let env = self.env.get_mut().unwrap_or_else(PoisonError::into_inner);
        let step = env.step(action, &mut self.obs).map_err(env_error)?;
        Ok((
            PyArray1::from_slice(py, &self.obs),
            step.reward,
            step.terminated,
            step.truncated,
            info_dict(py, &step.info)?,
        ))
    }
}

#[pymethods]
impl PyEnv {
    #[new]
    #[pyo3(signature = (id, config = None))]
    fn new(id: &str, config: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let env = make_env(id, config)?;
        let observation_space = env.observation_space();
        Ok(PyEnv {
            id: env.id(),
            obs: vec![0.0; observation_space.dim()],
            observation_space,
            action_space: env.action_space(),
            action_names: env.action_names(),
            max_episode_steps: env.max_episode_steps(),
            env: Mutex::new(env),
        })
    }

    /// The Rust env id (`"intersection"`, …).
    #[getter]
    fn id(&self) -> &'static str {
        self.id
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.observation_space.dim()
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.action_space.dim()
    }

    /// The step at which the env truncates itself.
    #[getter]
    fn max_episode_steps(&self) -> u32 {
        self.max_episode_steps
    }

    /// Names of the discrete actions by index; empty for continuous actions.
    #[getter]
    fn action_names(&self) -> Vec<&'static str> {
        self.action_names.to_vec()
    }

    fn observation_space<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        space_tuple(py, &self.observation_space)
    }

    fn action_space<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        space_tuple(py, &self.action_space)
    }

    /// `reset(seed)`: an int re-seeds the env (same seed, same episode); None continues the
    /// env's random stream. Returns `(obs float32, info dict)`.
    #[pyo3(signature = (seed = None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<(Bound<'py, PyArray1<f32>>, Bound<'py, PyDict>)> {
        let env = self.env.get_mut().unwrap_or_else(PoisonError::into_inner);
        let info = env.reset(seed, &mut self.obs);
        Ok((PyArray1::from_slice(py, &self.obs), info_dict(py, &info)?))
    }

    /// `step(action)` with a contiguous float32 action of length `action_dim`. Returns
    /// `(obs, reward, terminated, truncated, info)`.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<EnvStep<'py>> {
        let action = action.as_slice().map_err(|e| {
            PyValueError::new_err(format!("action: {e} (expected a contiguous array)"))
        })?;
        self.step_with(py, action)
    }

    /// `step_discrete(index)`: a discrete action, handed to the env as one integer-valued f32.
    fn step_discrete<'py>(&mut self, py: Python<'py>, action: i64) -> PyResult<EnvStep<'py>> {
        // exact for every index below 2^24, far past any discrete space here
        self.step_with(py, &[action as f32])
    }

    /// The full simulator state as floats (see the Rust `Env::state`).
    fn state(&self) -> Vec<f64> {
        lock(&self.env).state()
    }

    fn __repr__(&self) -> String {
        format!("shmrl._native.Env({:?})", self.id)
    }
}

/// One env of a [`PyVecEnv`] with its autoreset state.
struct Slot {
    env: Box<dyn Env>,
    /// The episode ended on the last step: the next step resets instead (next-step autoreset).
    needs_reset: bool,
}

/// What one env of the batch reported.
#[derive(Default)]
struct Outcome {
    reward: f64,
    terminated: bool,
    truncated: bool,
    info: Info,
    error: Option<EnvError>,
}

/// Runs `job(index, slot, obs row, outcome)` over every env, in `threads` contiguous chunks on
/// scoped threads (inline when one thread).
fn for_each_env<F>(
    slots: &mut [Slot],
    obs: &mut [f32],
    outcomes: &mut [Outcome],
    threads: usize,
    job: F,
) where
    F: Fn(usize, &mut Slot, &mut [f32], &mut Outcome) + Sync,
{
    let n = slots.len();
    if n == 0 {
        return;
    }
    let obs_dim = obs.len() / n;
    let threads = threads.clamp(1, n);
    if threads == 1 {
        for (i, ((slot, row), out)) in slots
            .iter_mut()
            .zip(obs.chunks_mut(obs_dim))
            .zip(outcomes.iter_mut())
            .enumerate()
        {
            job(i, slot, row, out);
        }
        return;
    }
    let per = n.div_ceil(threads);
    let job = &job;
    std::thread::scope(|scope| {
        for (c, ((slots, rows), outs)) in slots
            .chunks_mut(per)
            .zip(obs.chunks_mut(per * obs_dim))
            .zip(outcomes.chunks_mut(per))
            .enumerate()
        {
            scope.spawn(move || {
                for (j, ((slot, row), out)) in slots
                    .iter_mut()
                    .zip(rows.chunks_mut(obs_dim))
                    .zip(outs.iter_mut())
                    .enumerate()
                {
                    job(c * per + j, slot, row, out);
                }
            });
        }
    });
}

/// Gymnasium's vector infos: for each key an array over the envs and `_key`, the mask of the
/// envs that reported it (`success` and `crashed` always; a named value where the env gave it,
/// 0.0 elsewhere).
fn vector_infos<'py>(py: Python<'py>, outcomes: &[Outcome]) -> PyResult<Bound<'py, PyDict>> {
    let n = outcomes.len();
    let dict = PyDict::new(py);
    let all = vec![true; n];
    let success: Vec<bool> = outcomes.iter().map(|o| o.info.success).collect();
    let crashed: Vec<bool> = outcomes.iter().map(|o| o.info.crashed).collect();
    dict.set_item("success", PyArray1::from_vec(py, success))?;
    dict.set_item("_success", PyArray1::from_slice(py, &all))?;
    dict.set_item("crashed", PyArray1::from_vec(py, crashed))?;
    dict.set_item("_crashed", PyArray1::from_slice(py, &all))?;
    let mut names: Vec<&'static str> = Vec::new();
    for out in outcomes {
        for (name, _) in &out.info.values {
            if !names.contains(name) {
                names.push(name);
            }
        }
    }
    for name in names {
        let mut values = vec![0.0f64; n];
        let mut mask = vec![false; n];
        for (i, out) in outcomes.iter().enumerate() {
            if let Some((_, v)) = out.info.values.iter().find(|(k, _)| *k == name) {
                values[i] = *v;
                mask[i] = true;
            }
        }
        dict.set_item(name, PyArray1::from_vec(py, values))?;
        dict.set_item(format!("_{name}"), PyArray1::from_vec(py, mask))?;
    }
    Ok(dict)
}

type VecStep<'py> = (
    Bound<'py, numpy::PyArray2<f32>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
);

/// n envs of one id (`shmrl._native.VecEnv(id, n, config=None, num_threads=None)`), stepped in
/// Rust threads with the GIL released.
///
/// Autoreset is Gymnasium's next-step mode: the step that ends an episode returns its last obs
/// with terminated/truncated set; the next `step` of that env ignores its action, resets it
/// (continuing its random stream) and returns the reset obs with reward 0, terminated and
/// truncated false, and the reset's info.
#[pyclass(name = "VecEnv", module = "shmrl._native")]
struct PyVecEnv {
    slots: Mutex<Vec<Slot>>,
    id: &'static str,
    observation_space: Space,
    action_space: Space,
    max_episode_steps: u32,
    threads: usize,
}

impl PyVecEnv {
    fn batch_obs<'py>(
        &self,
        py: Python<'py>,
        obs: Vec<f32>,
    ) -> PyResult<Bound<'py, numpy::PyArray2<f32>>> {
        let n = obs.len() / self.observation_space.dim();
        let array = Array2::from_shape_vec((n, self.observation_space.dim()), obs)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(array.into_pyarray(py))
    }
}

#[pymethods]
impl PyVecEnv {
    #[new]
    #[pyo3(signature = (id, n, config = None, num_threads = None))]
    fn new(
        id: &str,
        n: usize,
        config: Option<&Bound<'_, PyDict>>,
        num_threads: Option<usize>,
    ) -> PyResult<Self> {
        if n == 0 {
            return Err(PyValueError::new_err("num_envs: value 0, expected ≥ 1"));
        }
        let table = match config {
            Some(dict) => config_table(dict, "")?,
            None => toml::Table::new(),
        };
        let mut slots = Vec::with_capacity(n);
        for _ in 0..n {
            let env = shmrl_envs::make(id, &table).map_err(env_error)?;
            slots.push(Slot {
                env,
                needs_reset: false,
            });
        }
        let first = &slots[0].env;
        let threads = match num_threads {
            Some(0) => return Err(PyValueError::new_err("num_threads: value 0, expected ≥ 1")),
            Some(t) => t,
            None => std::thread::available_parallelism().map_or(1, |p| p.get()),
        }
        .min(n);
        Ok(PyVecEnv {
            id: first.id(),
            observation_space: first.observation_space(),
            action_space: first.action_space(),
            max_episode_steps: first.max_episode_steps(),
            threads,
            slots: Mutex::new(slots),
        })
    }

    #[getter]
    fn id(&self) -> &'static str {
        self.id
    }

    #[getter]
    fn num_envs(&self) -> usize {
        lock(&self.slots).len()
    }

    #[getter]
    fn num_threads(&self) -> usize {
        self.threads
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.observation_space.dim()
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.action_space.dim()
    }

    #[getter]
    fn max_episode_steps(&self) -> u32 {
        self.max_episode_steps
    }

    fn observation_space<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        space_tuple(py, &self.observation_space)
    }

    fn action_space<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        space_tuple(py, &self.action_space)
    }

    /// `reset(seeds)`: one seed (int or None) per env. Returns `(obs (n, dim), infos)`.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<Option<u64>>,
    ) -> PyResult<(Bound<'py, numpy::PyArray2<f32>>, Bound<'py, PyDict>)> {
        let slots = self.slots.get_mut().unwrap_or_else(PoisonError::into_inner);
        let n = slots.len();
        if seeds.len() != n {
            return Err(PyValueError::new_err(format!(
                "seeds: {} given, expected one per env ({n})",
                seeds.len()
            )));
        }
        let mut obs = vec![0.0f32; n * self.observation_space.dim()];
        let mut outcomes: Vec<Outcome> = (0..n).map(|_| Outcome::default()).collect();
        let threads = self.threads;
        let seeds = &seeds;
        py.detach(|| {
            for_each_env(
                slots,
                &mut obs,
                &mut outcomes,
                threads,
                |i, slot, row, out| {
                    out.info = slot.env.reset(seeds[i], row);
                    slot.needs_reset = false;
                },
            )
        });
        Ok((self.batch_obs(py, obs)?, vector_infos(py, &outcomes)?))
    }

    /// `step(actions)`: float32 actions of shape (n, action_dim) (discrete: integer-valued).
    /// Returns `(obs (n, dim) float32, rewards float64, terminated bool, truncated bool, infos)`.
    /// An env refusing its action raises ValueError naming it; the other envs have stepped.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<VecStep<'py>> {
        let slots = self.slots.get_mut().unwrap_or_else(PoisonError::into_inner);
        let n = slots.len();
        let action_dim = self.action_space.dim();
        let shape = actions.shape();
        if shape != [n, action_dim] {
            return Err(PyValueError::new_err(format!(
                "actions: shape {shape:?}, expected ({n}, {action_dim})"
            )));
        }
        let actions: Vec<f32> = match actions.as_slice() {
            Ok(s) => s.to_vec(),
            Err(_) => actions.as_array().iter().copied().collect(),
        };
        let mut obs = vec![0.0f32; n * self.observation_space.dim()];
        let mut outcomes: Vec<Outcome> = (0..n).map(|_| Outcome::default()).collect();
        let threads = self.threads;
        let actions = &actions;
        py.detach(|| {
            for_each_env(
                slots,
                &mut obs,
                &mut outcomes,
                threads,
                |i, slot, row, out| {
                    if slot.needs_reset {
                        out.info = slot.env.reset(None, row);
                        slot.needs_reset = false;
                        return;
                    }
                    let action = &actions[i * action_dim..(i + 1) * action_dim];
                    match slot.env.step(action, row) {
                        Ok(step) => {
                            out.reward = step.reward;
                            out.terminated = step.terminated;
                            out.truncated = step.truncated;
                            out.info = step.info;
                            slot.needs_reset = step.terminated || step.truncated;
                        }
                        Err(e) => out.error = Some(e),
                    }
                },
            )
        });
        if let Some((i, err)) = outcomes
            .iter_mut()
            .enumerate()
            .find_map(|(i, o)| o.error.take().map(|e| (i, e)))
        {
            return Err(PyValueError::new_err(format!("env {i}: {err}")));
        }
        let rewards: Vec<f64> = outcomes.iter().map(|o| o.reward).collect();
        let terminated: Vec<bool> = outcomes.iter().map(|o| o.terminated).collect();
        let truncated: Vec<bool> = outcomes.iter().map(|o| o.truncated).collect();
        Ok((
            self.batch_obs(py, obs)?,
            PyArray1::from_vec(py, rewards),
            PyArray1::from_vec(py, terminated),
            PyArray1::from_vec(py, truncated),
            vector_infos(py, &outcomes)?,
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "shmrl._native.VecEnv({:?}, n={}, threads={})",
            self.id,
            self.num_envs(),
            self.threads
        )
    }
}

/// Every env id `shmrl_envs` knows.
#[pyfunction]
fn env_ids() -> Vec<&'static str> {
    shmrl_envs::env_ids().to_vec()
}

#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(env_ids, m)?)?;
    m.add_class::<PyEnv>()?;
    m.add_class::<PyVecEnv>()?;
    Ok(())
}
