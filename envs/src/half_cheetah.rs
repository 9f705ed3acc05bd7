//! Gymnasium's HalfCheetah-v5 on MuJoCo 3.17.0 (`"half-cheetah"`), bit-for-bit where Gymnasium
//! is deterministic: the same MJCF (read from the installed gymnasium package), the same
//! `mj_resetData` → `set_state` → `mj_forward` reset, `frame_skip` calls of `mj_step` per env step,
//! and the same reward arithmetic.
//!
//! - Observation: `qpos[1:] ++ qvel` (17), or `qpos ++ qvel` (18) with
//!   `exclude_current_positions_from_observation = false`.
//! - Action: 6 torques in [−1, 1]. MuJoCo clamps `ctrl` to the actuators' ctrlrange; the control
//!   cost is computed on the action as given (unclipped), as Gymnasium does.
//! - Reward: `forward_reward_weight · Δx / dt − ctrl_cost_weight · Σ a²`, `dt = timestep ·
//!   frame_skip` (0.05 s). On the f32 paths ([`Env::step`] of the actors, and
//!   [`Env::step_f32_action`] of `env trace --action-dtype f32`) the control cost is f32
//!   arithmetic, which is what NumPy 2 does with a float32 action; on the f64 path
//!   ([`Env::step_f64`], `env trace`) it is f64, as with a float64 action. Either way the reward
//!   is the f64 forward term minus the (widened) cost, and `env trace` matches Gymnasium's
//!   observations and rewards bit for bit.
//! - Never terminates; truncated after `max_episode_steps` (1000), so every episode end
//!   bootstraps.
//! - Reset: `qpos = qpos0 + U(±reset_noise_scale)`, `qvel = reset_noise_scale · N(0, 1)`, drawn
//!   from the env's own seeded stream (Gymnasium's numpy stream is not reproduced).
//!
//! One [`MjModel`] per MJCF path is shared by every env of the process (see [`shared_model`]);
//! each env owns its `MjData`. MuJoCo's messages go to stderr instead of `MUJOCO_LOG.TXT`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Once, Weak};

use mujoco_rs::prelude::{set_log_handler, MjData, MjLogMessage, MjModel, MjtLogLevel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::Deserialize;

use crate::table::{config_error, non_negative};
use crate::{check_finite, Env, EnvError, Info, Space, Step};

pub const HALF_CHEETAH_ID: &str = "half-cheetah";

/// Environment variable naming the MJCF file when `model_path` is not configured; `deploy/setup`
/// writes it into `deploy/env.sh` (the `half_cheetah.xml` of the installed gymnasium 1.4.0).
pub const MODEL_PATH_VAR: &str = "SHMRL_HALF_CHEETAH_XML";

const ACTION_DIM: usize = 6;

/// Configuration (the `[env]` table of a topology, minus `id`); the keys and defaults of
/// Gymnasium's `HalfCheetah-v5` constructor, plus the model path and the step limit.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HalfCheetahConfig {
    /// The MJCF file; absent → `$SHMRL_HALF_CHEETAH_XML`.
    pub model_path: Option<PathBuf>,
    /// `mj_step` calls per env step.
    pub frame_skip: u32,
    pub forward_reward_weight: f64,
    pub ctrl_cost_weight: f64,
    /// Half-width of the uniform qpos noise and scale of the Gaussian qvel noise at reset.
    pub reset_noise_scale: f64,
    /// Leave the root's x position (`qpos[0]`) out of the observation.
    pub exclude_current_positions_from_observation: bool,
    /// Gymnasium's TimeLimit for HalfCheetah-v5.
    pub max_episode_steps: u32,
}

impl Default for HalfCheetahConfig {
    fn default() -> Self {
        HalfCheetahConfig {
            model_path: None,
            frame_skip: 5,
            forward_reward_weight: 1.0,
            ctrl_cost_weight: 0.1,
            reset_noise_scale: 0.1,
            exclude_current_positions_from_observation: true,
            max_episode_steps: 1000,
        }
    }
}

impl HalfCheetahConfig {
    pub fn from_table(params: &toml::Table) -> Result<Self, EnvError> {
        let config: HalfCheetahConfig = crate::table::parse(params)?;
        if config.frame_skip < 1 {
            return Err(config_error(
                "frame_skip",
                config.frame_skip,
                "an integer ≥ 1",
            ));
        }
        if config.max_episode_steps < 1 {
            return Err(config_error(
                "max_episode_steps",
                config.max_episode_steps,
                "an integer ≥ 1",
            ));
        }
        if !config.forward_reward_weight.is_finite() {
            return Err(config_error(
                "forward_reward_weight",
                config.forward_reward_weight,
                "a finite number",
            ));
        }
        non_negative("ctrl_cost_weight", config.ctrl_cost_weight)?;
        non_negative("reset_noise_scale", config.reset_noise_scale)?;
        Ok(config)
    }

    /// `model_path`, else `$SHMRL_HALF_CHEETAH_XML`, else the file in the project's own
    /// `.venv` (so a fresh shell needs no `deploy/env.sh`); the file must exist.
    pub fn resolved_model_path(&self) -> Result<PathBuf, EnvError> {
        let path = match &self.model_path {
            Some(p) => p.clone(),
            None => match std::env::var_os(MODEL_PATH_VAR) {
                Some(p) if !p.is_empty() => PathBuf::from(p),
                _ if project_venv_model().is_some() => {
                    project_venv_model().expect("checked just above")
                }
                _ => {
                    return Err(config_error(
                        "model_path",
                        "(unset)",
                        format!(
                            "the path of half_cheetah.xml, or ${MODEL_PATH_VAR} set \
                             (deploy/setup writes it into deploy/env.sh)"
                        ),
                    ))
                }
            },
        };
        if !path.is_file() {
            return Err(config_error(
                "model_path",
                path.display(),
                "an existing MJCF file (gymnasium's half_cheetah.xml)",
            ));
        }
        Ok(path)
    }
}

/// gymnasium's `half_cheetah.xml` in the `.venv` that `deploy/setup` makes beside the sources.
fn project_venv_model() -> Option<PathBuf> {
    let lib = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/lib");
    std::fs::read_dir(lib)
        .ok()?
        .flatten()
        .map(|python| {
            python
                .path()
                .join("site-packages/gymnasium/envs/mujoco/assets/half_cheetah.xml")
        })
        .find(|xml| xml.is_file())
}

/// Warnings and errors only: MuJoCo also reports compile timings at info level on every load.
fn mujoco_message_to_stderr(message: &MjLogMessage) {
    if (message.level() as i32) < (MjtLogLevel::mjLOG_WARNING as i32) {
        return;
    }
    eprintln!(
        "mujoco {:?}: {} {}",
        message.level(),
        message.subject(),
        message.body().unwrap_or("")
    );
}

/// Routes MuJoCo's messages to stderr, before the process first loads a model; MuJoCo would
/// otherwise append warnings (HalfCheetah's MJCF raises one) to `MUJOCO_LOG.TXT` in the working
/// directory.
fn route_mujoco_messages() {
    static ONCE: Once = Once::new();
    // SAFETY: runs before this process's first model load (every load goes through
    // `shared_model`, which calls this first), so no other thread is inside MuJoCo yet.
    ONCE.call_once(|| unsafe { set_log_handler(mujoco_message_to_stderr) });
}

/// The process-wide model loaded from `path`: loaded once, shared by every env of the process
/// while any of them is alive.
pub fn shared_model(path: &Path) -> Result<Arc<MjModel>, EnvError> {
    static MODELS: Mutex<Option<HashMap<PathBuf, Weak<MjModel>>>> = Mutex::new(None);
    let mut models = MODELS.lock().unwrap_or_else(|e| e.into_inner());
    let models = models.get_or_insert_with(HashMap::new);
    if let Some(model) = models.get(path).and_then(Weak::upgrade) {
        return Ok(model);
    }
    route_mujoco_messages();
    let model = MjModel::from_xml(path).map_err(|e| {
        config_error(
            "model_path",
            path.display(),
            format!("an MJCF file MuJoCo can load ({e})"),
        )
    })?;
    let model = Arc::new(model);
    models.insert(path.to_path_buf(), Arc::downgrade(&model));
    Ok(model)
}

pub struct HalfCheetah {
    config: HalfCheetahConfig,
    data: MjData<Arc<MjModel>>,
    /// qpos at the model's default pose (Gymnasium's `init_qpos`).
    init_qpos: Vec<f64>,
    nq: usize,
    nv: usize,
    dt: f64,
    steps: u32,
    rng: ChaCha8Rng,
}

impl HalfCheetah {
    pub fn new(config: HalfCheetahConfig) -> Result<Self, EnvError> {
        let path = config.resolved_model_path()?;
        let model = shared_model(&path)?;
        let (nq, nv, nu) = {
            let ffi = model.ffi();
            (ffi.nq as usize, ffi.nv as usize, ffi.nu as usize)
        };
        if nu != ACTION_DIM || nq < 2 {
            return Err(config_error(
                "model_path",
                path.display(),
                format!("a HalfCheetah model with {ACTION_DIM} actuators (this one has {nu})"),
            ));
        }
        let dt = model.ffi().opt.timestep * config.frame_skip as f64;
        let init_qpos = model.qpos0().to_vec();
        let data = MjData::new(model);
        let mut env = HalfCheetah {
            config,
            data,
            init_qpos,
            nq,
            nv,
            dt,
            steps: 0,
            rng: ChaCha8Rng::seed_from_u64(0),
        };
        let mut obs = vec![0.0f32; env.obs_dim()];
        env.reset(Some(0), &mut obs);
        Ok(env)
    }

    fn obs_dim(&self) -> usize {
        let skipped = usize::from(self.config.exclude_current_positions_from_observation);
        self.nq - skipped + self.nv
    }

    /// Time per env step (s): `timestep · frame_skip`.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    fn write_obs<T: Copy>(&self, obs: &mut [T], cast: impl Fn(f64) -> T) {
        assert_eq!(obs.len(), self.obs_dim(), "observation buffer length");
        let skipped = usize::from(self.config.exclude_current_positions_from_observation);
        let qpos = &self.data.qpos()[skipped..];
        let (pos_part, vel_part) = obs.split_at_mut(qpos.len());
        for (o, &q) in pos_part.iter_mut().zip(qpos) {
            *o = cast(q);
        }
        for (o, &v) in vel_part.iter_mut().zip(self.data.qvel()) {
            *o = cast(v);
        }
    }

    /// `mj_resetData`, then qpos/qvel, then `mj_forward`: Gymnasium's reset and `set_state`.
    fn place(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.steps = 0;
    }

    fn check_action_len(&self, len: usize) -> Result<(), EnvError> {
        if len != ACTION_DIM {
            return Err(EnvError::Action(format!(
                "length {len}, expected {ACTION_DIM} torques"
            )));
        }
        Ok(())
    }

    /// A float32 action as Gymnasium steps it: `ctrl` gets the exact f64 widening, and the control
    /// cost stays in f32 as NumPy 2 computes `0.1 * np.sum(np.square(a))` for a float32 `a`
    /// (the squares summed left to right, the Python float weight rounded to f32 by NEP 50).
    fn step_f32(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        self.check_action_len(action.len())?;
        check_finite(action)?;
        let sum_sq: f32 = action.iter().fold(0.0f32, |acc, &a| acc + a * a);
        let ctrl_cost = f64::from(self.config.ctrl_cost_weight as f32 * sum_sq);
        Ok(self.advance(action.iter().map(|&a| f64::from(a)), ctrl_cost))
    }

    /// Applies `ctrl` for `frame_skip` MuJoCo steps and builds the step record; `ctrl_cost` is
    /// computed by the caller in the precision of its action.
    fn advance(&mut self, ctrl: impl Iterator<Item = f64>, ctrl_cost: f64) -> Step {
        for (c, a) in self.data.ctrl_mut().iter_mut().zip(ctrl) {
            *c = a;
        }
        let x_before = self.data.qpos()[0];
        for _ in 0..self.config.frame_skip {
            self.data.step();
        }
        let x_after = self.data.qpos()[0];
        self.steps += 1;
        let x_velocity = (x_after - x_before) / self.dt;
        let reward_forward = self.config.forward_reward_weight * x_velocity;
        let truncated = self.steps >= self.config.max_episode_steps;
        Step {
            reward: reward_forward - ctrl_cost,
            terminated: false,
            truncated,
            info: Info {
                success: false,
                crashed: false,
                time_limit: truncated,
                values: vec![
                    ("x_position", x_after),
                    ("x_velocity", x_velocity),
                    ("reward_forward", reward_forward),
                    ("reward_ctrl", -ctrl_cost),
                ],
            },
        }
    }
}

impl Env for HalfCheetah {
    fn id(&self) -> &'static str {
        HALF_CHEETAH_ID
    }

    fn observation_space(&self) -> Space {
        let n = self.obs_dim();
        Space::Box {
            low: vec![f32::NEG_INFINITY; n],
            high: vec![f32::INFINITY; n],
        }
    }

    fn action_space(&self) -> Space {
        Space::Box {
            low: vec![-1.0; ACTION_DIM],
            high: vec![1.0; ACTION_DIM],
        }
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Info {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let scale = self.config.reset_noise_scale;
        let qpos: Vec<f64> = (0..self.nq)
            .map(|i| self.init_qpos[i] + self.rng.gen_range(-scale..=scale))
            .collect();
        let qvel: Vec<f64> = (0..self.nv)
            .map(|_| scale * self.rng.sample::<f64, _>(StandardNormal))
            .collect();
        self.place(&qpos, &qvel);
        self.write_obs(obs, |x| x as f32);
        Info {
            values: vec![("x_position", self.data.qpos()[0])],
            ..Info::default()
        }
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        let step = self.step_f32(action)?;
        self.write_obs(obs, |x| x as f32);
        Ok(step)
    }

    fn step_f32_action(&mut self, action: &[f32], obs: &mut [f64]) -> Result<Step, EnvError> {
        let step = self.step_f32(action)?;
        self.write_obs(obs, |x| x);
        Ok(step)
    }

    fn step_f64(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Step, EnvError> {
        self.check_action_len(action.len())?;
        if let Some(i) = action.iter().position(|a| !a.is_finite()) {
            return Err(EnvError::Action(format!(
                "element {i} is {}, expected a finite number",
                action[i]
            )));
        }
        let sum_sq: f64 = action.iter().fold(0.0, |acc, &a| acc + a * a);
        let ctrl_cost = self.config.ctrl_cost_weight * sum_sq;
        let step = self.advance(action.iter().copied(), ctrl_cost);
        self.write_obs(obs, |x| x);
        Ok(step)
    }

    /// `qpos ++ qvel` (9 + 9).
    fn state(&self) -> Vec<f64> {
        let mut s = self.data.qpos().to_vec();
        s.extend_from_slice(self.data.qvel());
        s
    }

    /// Takes `qpos ++ qvel` (as `env trace --init {"qpos", "qvel"}` gives it).
    fn set_state(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        let n = self.nq + self.nv;
        if state.len() != n {
            return Err(EnvError::State(format!(
                "length {}, expected {n} (qpos {} ++ qvel {})",
                state.len(),
                self.nq,
                self.nv
            )));
        }
        if let Some(i) = state.iter().position(|x| !x.is_finite()) {
            return Err(EnvError::State(format!(
                "element {i} is {}, expected a finite number",
                state[i]
            )));
        }
        let (qpos, qvel) = state.split_at(self.nq);
        self.place(qpos, qvel);
        self.write_obs(obs, |x| x as f32);
        Ok(())
    }

    fn max_episode_steps(&self) -> u32 {
        self.config.max_episode_steps
    }
}

#[cfg(test)]
mod tests;
