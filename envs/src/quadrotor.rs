//! The planar (2-D) quadrotor of the DDPG notebook (reference/quadrotor.md).
//!
//! Two envs share the state, start distribution, terminal conditions and reward:
//! - [`Quadrotor`] (`"quadrotor"`): the task the notebook's prose describes — the agent commands
//!   total thrust and roll torque of a nonlinear planar airframe.
//! - [`QuadrotorLqr`] (`"quadrotor-lqr"`): the notebook's own step function — a fixed LQR
//!   closed loop on the linearised model whose gain is scaled by the action.
//!
//! State (and observation): `[y, z, φ, ẏ, ż, φ̇, y_t, z_t, φ_t]` in m, rad, m/s, rad/s; the last
//! three are the target.
//!
//! Each step, after the update, in this order:
//! 1. success: `|y − y_t| ≤ eps` and `|z − z_t| ≤ eps` → terminated, `info.success`. Success wins
//!    when a failure condition holds at the same time (the drone is inside the box).
//! 2. failure: distance to target > `fly_off_m`, `z ≤ 0`, `|φ| > max_tilt_rad`, or the velocity
//!    check → terminated, `info.crashed`.
//! 3. otherwise, the step count reaching `max_steps` → truncated (terminated = false).
//!
//! Stepping on after an episode ended continues the simulation; callers reset instead.

use nalgebra::{SMatrix, SVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

use crate::table::{config_error, non_negative, positive};
use crate::{check_finite, Env, EnvError, Info, Space, Step};

pub const QUADROTOR_ID: &str = "quadrotor";
pub const QUADROTOR_LQR_ID: &str = "quadrotor-lqr";

/// Length of the state and observation vector.
pub const STATE_DIM: usize = 9;

// the notebook's airframe mass (reference/quadrotor.md), the default of `quadrotor-lqr`
const NOTEBOOK_MASS_KG: f64 = 20.0;
// the notebook's reward divides the distance by 100 m (reference/quadrotor.md); kept apart from
// fly_off_m so that changing the fly-off limit does not change the reward shape
const REWARD_DISTANCE_SCALE_M: f64 = 100.0;
// notebook reward: exponent of the distance term, per-step penalty off target, failure reward
const REWARD_EXPONENT: f64 = 0.4;
const OFF_TARGET_PENALTY: f64 = 0.25;
const NOTEBOOK_FAILURE_REWARD: f64 = -50.0;
// random-target ranges (shmrl's choice; reference/quadrotor.md welcomes the option)
const RANDOM_TARGET_Y_HALF_WIDTH_M: f64 = 2.0;
const RANDOM_TARGET_Z_RANGE_M: (f64, f64) = (8.0, 12.0);

// notebook LQR gain K0, 2×6 (reference/quadrotor.md)
const LQR_K0: [[f64; 6]; 2] = [
    [-0.1171, -0.147, 1.5507, -0.2707, -0.1263, 0.2099],
    [
        -0.0031e-3, -0.0013e-3, 0.1065e-3, -0.0103e-3, -8.4749e-7, 0.0424e-3,
    ],
];
// the notebook's gain scale a0 bounds; shmrl's 1-D action maps [-1, 1] onto them
const LQR_A0_MIN: f64 = 500.0;
const LQR_A0_MAX: f64 = 1500.0;
/// Length of the notebook's own action vector, accepted by `quadrotor-lqr` for fidelity.
pub const LQR_NOTEBOOK_ACTION_DIM: usize = 12;

/// Reward preset. With `d = ‖(y, z) − (y_t, z_t)‖ / 100` after the update:
///
/// - `notebook`: `r = 1 − d^0.4`, minus 0.25 unless at the target (success), −50 on failure.
/// - `shifted`: the notebook's reward − 1 on every step: `−d^0.4 − 0.25` off target,
///   `−d^0.4` at the target, −51 on failure.
/// - `arrival` (default): `shifted` with a bonus of +50 on the step that enters the box; an
///   optional potential-based shaping term `k·(d_before − γ·d_after)` (distances in m,
///   k = `shaping_per_m`, default 0; γ = `shaping_gamma`, 0.99) on every step that does not fail;
///   optional attitude costs `−k_φ·φ² − k_ω·φ̇²` (`attitude_penalty`, `angular_rate_penalty`,
///   default 0) on every step that does not fail.
///
/// Why the attitude costs: under the −1 shift every step costs, so the fastest arrival is the
/// best, and the fastest arrival flies at the tilt limit. Measured (TD3, seed 1, error-frame
/// observation, no attitude cost): the greedy policy entered the box at up to 3.1 m/s with
/// |φ| up to 0.78 rad of the 1 rad failure limit, and its crash rate swung between 3 % and
/// 19 % from one evaluation to the next. A cost on φ² and φ̇² moves the optimum away from
/// that edge; the success test itself (the box) is unchanged.
///
/// Why the default is shifted (reference/quadrotor.md, "It rewards hovering, not arriving"):
/// the notebook's reward pays ≈ +0.6–0.7 for every step spent hovering beside the target, while
/// arriving pays ≈ 0.95 once and ends the episode, so under γ = 0.99 hovering (≈ 68) beats
/// arriving (≈ 1) and trained policies learn to hover. Shifting by −1 makes every step cost, so
/// ending the episode at the target is optimal under γ = 0.99 (measured: TD3 ≥ 95 % success at
/// ≈ 80 k env steps). The shift alone leaves a thin margin (arriving ≈ −32 against crashing
/// early ≈ −50, discounted) and a weak signal near the box, where `d^0.4` barely changes; the
/// arrival bonus makes entering the box clearly the best outcome. Measured on the 2-core
/// topology, TD3, seed 2: best greedy success 0.22 after 86 k updates with `shifted`, 1.00 with
/// `arrival` (README, "Results").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardPreset {
    #[default]
    Arrival,
    Shifted,
    Notebook,
}

/// Bonus of the `arrival` preset on entering the target box: it only has to make arriving worth
/// clearly more than any hovering, which under the −1 shift never earns a positive step.
pub const ARRIVAL_BONUS: f64 = 50.0;

/// What the observation holds; both are 9 values.
///
/// - `state` (default): the state as the notebook observes it, `[y, z, φ, ẏ, ż, φ̇, y_t, z_t, φ_t]`.
/// - `error`: the pose relative to the target, `[y − y_t, z − z_t, φ − φ_t, ẏ, ż, φ̇, y_t, z_t, φ_t]`.
///
/// Why `error` exists: the 0.1 m box sits at z ≈ 10 in `state` coordinates, where a freshly
/// initialised ReLU layer (its kinks near 0) is almost linear, so the networks must first move
/// their kinks by ≈ 10 units before they can resolve centimetres around the target. In `error`
/// coordinates the target is the origin from the first update on.
/// - `box-error`: as `error`, with the position error in units of the box half-width
///   (`(y − y_t)/eps, (z − z_t)/eps`): the 0.1 m box is then the unit square of the inputs.
///
/// Why `box-error`: measured (TD3, seed 1, `error`), the greedy policy that had reached 0.96
/// later hovered 0.1–0.3 m from the box until the time limit (timeouts 0.92 of the evaluation),
/// while the critic's mean Q rose: the networks could not tell "just outside" from "inside"
/// at centimetre scale and valued hovering beside the box like arriving.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationFrame {
    #[default]
    State,
    Error,
    BoxError,
}

/// Velocity failure test.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VelocityCheck {
    /// `|ẏ| > max_speed or |ż| > max_speed`.
    #[default]
    Abs,
    /// The notebook's `(ẏ or ż) > 10` bug, for exact reproduction: Python's `or` yields ẏ unless
    /// it is zero, then ż; only that one signed value is compared with `max_speed_m_s`.
    Notebook,
}

/// Configuration of both quadrotor envs (the `[env]` table of a topology, minus `id`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadrotorConfig {
    /// Airframe mass (kg); 0.468 for `quadrotor`, the notebook's 20 for `quadrotor-lqr`.
    pub mass_kg: f64,
    /// Roll moment of inertia (kg·m²).
    pub ixx_kg_m2: f64,
    /// Gravitational acceleration (m/s²).
    pub gravity_m_s2: f64,
    /// Euler time step (s).
    pub dt_s: f64,
    /// Episode step limit; reaching it truncates the episode.
    pub max_steps: u32,
    /// Half-width eps of the target box in y and z (m).
    pub target_box_m: f64,
    /// Failure when the distance to the target exceeds this (m).
    pub fly_off_m: f64,
    /// Failure when a velocity exceeds this (m/s), see `velocity_check`.
    pub max_speed_m_s: f64,
    /// Failure when |φ| exceeds this (rad).
    pub max_tilt_rad: f64,
    /// Thrust at action +1 (N); absent → 2·m·g (action 0 hovers). `quadrotor` only.
    pub thrust_max_n: Option<f64>,
    /// Torque at action ±1 (N·m); absent → 2·0.5·Ixx/0.1² (0.1 s of it rolls 0.5 rad). `quadrotor` only.
    pub torque_max_nm: Option<f64>,
    /// Target `[y_t, z_t, φ_t]` (m, m, rad).
    pub target: [f64; 3],
    /// When true, each reset draws y_t ~ U(−2, 2) and z_t ~ U(8, 12) (φ_t from `target`).
    pub random_target: bool,
    /// Standard deviation of the start y around 0 (m).
    pub start_y_std: f64,
    /// Mean of the start z (m).
    pub start_z_mean: f64,
    /// Standard deviation of the start z (m).
    pub start_z_std: f64,
    /// Standard deviation of the start φ around 0 (rad).
    pub start_phi_std: f64,
    /// Added to the reward of the step that enters the target box (any preset). 0 keeps the
    /// preset as it is; a bonus that no hovering can beat makes arriving sturdier to learn.
    pub success_bonus: f64,
    /// `arrival` preset: k of the shaping potential Φ = −k·distance (per m); 0 (default) is off.
    pub shaping_per_m: f64,
    /// `arrival` preset: the γ of the shaping term (the learner's γ keeps it policy-invariant).
    pub shaping_gamma: f64,
    /// `arrival` preset: cost k_φ·φ² per step (per rad²) of the roll angle after the step; 0
    /// (default) is off. See [`RewardPreset`] for why.
    pub attitude_penalty: f64,
    /// `arrival` preset: cost k_ω·φ̇² per step (per (rad/s)²) of the roll rate; 0 is off.
    pub angular_rate_penalty: f64,
    /// Reward preset: "arrival" (default), "shifted" or "notebook".
    pub reward: RewardPreset,
    /// Velocity failure test: "abs" (default) or "notebook".
    pub velocity_check: VelocityCheck,
    /// Observation frame: "state" (default, the notebook's), "error" (relative to the target) or
    /// "box-error" (relative, positions in box half-widths).
    pub observation: ObservationFrame,
    /// `quadrotor`: physics steps of `dt_s` per env step, the action held throughout (1, the
    /// notebook's, by default). The env step's reward is the sum over them; it ends early on a
    /// terminal state or at `max_steps` physics steps, which still bound the episode's time.
    ///
    /// Why: one action's effect on the return shrinks with the time it is held (an action gap
    /// of order `dt`, Tallec, Blier & Ollivier 2019, "Making Deep Q-learning Methods Robust to
    /// Time Discretization"); at 0.01 s the critic's error is larger than the differences it
    /// must rank, and TD3's greedy policy drifted between hovering beside the box and arriving.
    pub action_repeat: u32,
}

impl Default for QuadrotorConfig {
    fn default() -> Self {
        Self {
            // the airframe that Ixx = 4.856e-3 belongs to (reference/quadrotor.md)
            mass_kg: 0.468,
            // notebook constants (reference/quadrotor.md)
            ixx_kg_m2: 4.856e-3,
            gravity_m_s2: 9.8,
            dt_s: 0.01,
            max_steps: 500,
            target_box_m: 0.1,
            fly_off_m: 100.0,
            max_speed_m_s: 10.0,
            max_tilt_rad: 1.0,
            thrust_max_n: None,
            torque_max_nm: None,
            target: [0.0, 10.0, 0.0],
            random_target: false,
            // notebook start distribution (reference/quadrotor.md)
            start_y_std: 1.0,
            start_z_mean: 10.0,
            start_z_std: 1.0,
            start_phi_std: 0.01,
            success_bonus: 0.0,
            shaping_per_m: 0.0,
            shaping_gamma: 0.99,
            attitude_penalty: 0.0,
            angular_rate_penalty: 0.0,
            reward: RewardPreset::Arrival,
            velocity_check: VelocityCheck::Abs,
            observation: ObservationFrame::State,
            action_repeat: 1,
        }
    }
}

impl QuadrotorConfig {
    /// The default configuration of `quadrotor-lqr`: the notebook's mass of 20 kg.
    pub fn lqr_default() -> Self {
        Self {
            mass_kg: NOTEBOOK_MASS_KG,
            ..Self::default()
        }
    }

    /// Parses and validates a `quadrotor` config table.
    pub fn from_table(params: &toml::Table) -> Result<Self, EnvError> {
        let config = parse_table(params)?;
        config.validate()?;
        Ok(config)
    }

    /// Parses and validates a `quadrotor-lqr` config table: as [`Self::from_table`], but an
    /// absent `mass_kg` means the notebook's 20 kg.
    pub fn lqr_from_table(params: &toml::Table) -> Result<Self, EnvError> {
        let mut config = parse_table(params)?;
        if !params.contains_key("mass_kg") {
            config.mass_kg = NOTEBOOK_MASS_KG;
        }
        config.validate()?;
        Ok(config)
    }

    /// Thrust at action +1 (N): the configured value or 2·m·g.
    pub fn resolved_thrust_max_n(&self) -> f64 {
        self.thrust_max_n
            .unwrap_or(2.0 * self.mass_kg * self.gravity_m_s2)
    }

    /// Torque at action ±1 (N·m): the configured value or 2·0.5·Ixx/0.1² (reference/quadrotor.md).
    pub fn resolved_torque_max_nm(&self) -> f64 {
        self.torque_max_nm
            .unwrap_or(2.0 * 0.5 * self.ixx_kg_m2 / (0.1 * 0.1))
    }

    /// Checks every field's range, naming the first offending field.
    pub fn validate(&self) -> Result<(), EnvError> {
        positive("mass_kg", self.mass_kg)?;
        positive("ixx_kg_m2", self.ixx_kg_m2)?;
        positive("gravity_m_s2", self.gravity_m_s2)?;
        positive("dt_s", self.dt_s)?;
        if self.max_steps < 1 {
            return Err(config_error("max_steps", self.max_steps, "an integer ≥ 1"));
        }
        if !(1..=self.max_steps).contains(&self.action_repeat) {
            return Err(config_error(
                "action_repeat",
                self.action_repeat,
                format!("an integer in 1..={} (max_steps)", self.max_steps),
            ));
        }
        positive("target_box_m", self.target_box_m)?;
        positive("fly_off_m", self.fly_off_m)?;
        positive("max_speed_m_s", self.max_speed_m_s)?;
        positive("max_tilt_rad", self.max_tilt_rad)?;
        if let Some(t) = self.thrust_max_n {
            positive("thrust_max_n", t)?;
        }
        if let Some(t) = self.torque_max_nm {
            positive("torque_max_nm", t)?;
        }
        if let Some(i) = self.target.iter().position(|v| !v.is_finite()) {
            return Err(config_error(
                "target",
                format!("{:?}", self.target),
                format!("three finite numbers (element {i} is not)"),
            ));
        }
        non_negative("start_y_std", self.start_y_std)?;
        if !self.start_z_mean.is_finite() {
            return Err(config_error(
                "start_z_mean",
                self.start_z_mean,
                "a finite number",
            ));
        }
        non_negative("start_z_std", self.start_z_std)?;
        non_negative("start_phi_std", self.start_phi_std)?;
        non_negative("success_bonus", self.success_bonus)?;
        non_negative("shaping_per_m", self.shaping_per_m)?;
        non_negative("attitude_penalty", self.attitude_penalty)?;
        non_negative("angular_rate_penalty", self.angular_rate_penalty)?;
        if !(0.0..=1.0).contains(&self.shaping_gamma) {
            return Err(config_error(
                "shaping_gamma",
                self.shaping_gamma,
                "a discount in [0, 1]",
            ));
        }
        Ok(())
    }
}

/// Deserialises a quadrotor config table (see [`crate::table::parse`]).
fn parse_table(params: &toml::Table) -> Result<QuadrotorConfig, EnvError> {
    crate::table::parse(params)
}

/// What both quadrotor envs share: config, state, step counter and RNG.
#[derive(Debug, Clone)]
struct Core {
    config: QuadrotorConfig,
    state: [f64; STATE_DIM],
    steps: u32,
    rng: ChaCha8Rng,
    /// Distance to the target of the current state, for the shaping term of the next step.
    distance_m: f64,
}

/// The result of the terminal checks and the reward of one step.
struct Outcome {
    step: Step,
    distance_m: f64,
}

impl Core {
    fn new(config: QuadrotorConfig) -> Result<Self, EnvError> {
        config.validate()?;
        let mut core = Self {
            state: [0.0; STATE_DIM],
            steps: 0,
            rng: ChaCha8Rng::seed_from_u64(0),
            distance_m: 0.0,
            config,
        };
        core.state[6..9].copy_from_slice(&core.config.target);
        core.reset(Some(0));
        Ok(core)
    }

    /// Draws a start state. Draw order: target (if random), then y, z, φ.
    fn reset(&mut self, seed: Option<u64>) {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let c = &self.config;
        let mut target = c.target;
        if c.random_target {
            target[0] = self
                .rng
                .gen_range(-RANDOM_TARGET_Y_HALF_WIDTH_M..=RANDOM_TARGET_Y_HALF_WIDTH_M);
            target[1] = self
                .rng
                .gen_range(RANDOM_TARGET_Z_RANGE_M.0..=RANDOM_TARGET_Z_RANGE_M.1);
        }
        // validate() keeps the stds finite and ≥ 0, so Normal::new cannot fail
        let y = Normal::new(0.0, c.start_y_std)
            .unwrap()
            .sample(&mut self.rng);
        let z = Normal::new(c.start_z_mean, c.start_z_std)
            .unwrap()
            .sample(&mut self.rng);
        let phi = Normal::new(0.0, c.start_phi_std)
            .unwrap()
            .sample(&mut self.rng);
        self.state = [y, z, phi, 0.0, 0.0, 0.0, target[0], target[1], target[2]];
        self.steps = 0;
        self.distance_m = self.current_distance_m();
    }

    fn current_distance_m(&self) -> f64 {
        let [y, z, _, _, _, _, y_t, z_t, _] = self.state;
        (y - y_t).hypot(z - z_t)
    }

    fn write_obs(&self, obs: &mut [f32]) {
        assert_eq!(
            obs.len(),
            STATE_DIM,
            "quadrotor obs buffer has length {}, expected {STATE_DIM}",
            obs.len()
        );
        for (o, s) in obs.iter_mut().zip(self.state.iter()) {
            *o = *s as f32;
        }
        let position_unit = match self.config.observation {
            ObservationFrame::State => return,
            ObservationFrame::Error => 1.0,
            ObservationFrame::BoxError => self.config.target_box_m,
        };
        let [y, z, phi, _, _, _, y_t, z_t, phi_t] = self.state;
        obs[0] = ((y - y_t) / position_unit) as f32;
        obs[1] = ((z - z_t) / position_unit) as f32;
        obs[2] = (phi - phi_t) as f32;
    }

    fn set_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        if state.len() != STATE_DIM {
            return Err(EnvError::State(format!(
                "length {}, expected {STATE_DIM} ([y, z, phi, vy, vz, omega, y_t, z_t, phi_t])",
                state.len()
            )));
        }
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(EnvError::State(format!(
                "element {i} is {}, expected a finite number",
                state[i]
            )));
        }
        self.state.copy_from_slice(state);
        self.steps = 0;
        self.distance_m = self.current_distance_m();
        Ok(())
    }

    /// Terminal checks and reward on the updated state; counts the step.
    fn finish_step(&mut self) -> Outcome {
        self.steps = self.steps.saturating_add(1);
        let c = &self.config;
        let [y, z, phi, vy, vz, omega, y_t, z_t, _] = self.state;
        let (dy, dz) = (y - y_t, z - z_t);
        let distance_m = (dy * dy + dz * dz).sqrt();

        let success = dy.abs() <= c.target_box_m && dz.abs() <= c.target_box_m;
        let too_fast = match c.velocity_check {
            VelocityCheck::Abs => vy.abs() > c.max_speed_m_s || vz.abs() > c.max_speed_m_s,
            VelocityCheck::Notebook => {
                let first_nonzero = if vy != 0.0 { vy } else { vz };
                first_nonzero > c.max_speed_m_s
            }
        };
        let failure = !success
            && (distance_m > c.fly_off_m || z <= 0.0 || phi.abs() > c.max_tilt_rad || too_fast);

        let shaped = 1.0 - (distance_m / REWARD_DISTANCE_SCALE_M).powf(REWARD_EXPONENT);
        let notebook_reward = if failure {
            NOTEBOOK_FAILURE_REWARD
        } else if success {
            shaped
        } else {
            shaped - OFF_TARGET_PENALTY
        };
        let reward = match c.reward {
            RewardPreset::Notebook => notebook_reward,
            RewardPreset::Shifted => notebook_reward - 1.0,
            RewardPreset::Arrival if success => {
                notebook_reward - 1.0
                    + ARRIVAL_BONUS
                    + c.shaping_per_m * (self.distance_m - c.shaping_gamma * distance_m)
            }
            // Potential-based shaping with Φ = −k·distance (Ng, Harada & Russell 1999) leaves
            // the optimal policy as it is and rewards every step towards the target.
            RewardPreset::Arrival if failure => notebook_reward - 1.0,
            RewardPreset::Arrival => {
                notebook_reward - 1.0
                    + c.shaping_per_m * (self.distance_m - c.shaping_gamma * distance_m)
                    - c.attitude_penalty * phi * phi
                    - c.angular_rate_penalty * omega * omega
            }
        } + if success { c.success_bonus } else { 0.0 };
        self.distance_m = distance_m;
        let terminated = success || failure;
        let truncated = !terminated && self.steps >= c.max_steps;
        Outcome {
            step: Step {
                reward,
                terminated,
                truncated,
                info: Info {
                    success,
                    crashed: failure,
                    time_limit: truncated,
                    values: Vec::new(),
                },
            },
            distance_m,
        }
    }

    fn reset_info(&self) -> Info {
        let [y, z, _, _, _, _, y_t, z_t, _] = self.state;
        Info {
            success: false,
            crashed: false,
            time_limit: false,
            values: vec![("distance_m", (y - y_t).hypot(z - z_t))],
        }
    }
}

fn unbounded_box(dim: usize) -> Space {
    Space::Box {
        low: vec![f32::NEG_INFINITY; dim],
        high: vec![f32::INFINITY; dim],
    }
}

/// `quadrotor`: the agent commands thrust and roll torque of the nonlinear planar airframe.
///
/// Action `a ∈ [−1, 1]²` (finite values outside are clipped): thrust `T = (a₀ + 1)/2 · T_max`
/// (so `a₀ = 0` hovers at the default `T_max = 2·m·g`), torque `τ = a₁ · τ_max`.
///
/// Dynamics, explicit Euler `x_{k+1} = x_k + dt·f(x_k)`: the accelerations
/// `ÿ = −(T/m)·sin φ`, `z̈ = (T/m)·cos φ − g`, `φ̈ = τ/Ixx` come from the state before the update;
/// positions advance by `dt` times the old velocities, then velocities by `dt` times those
/// accelerations.
///
/// Info values: `distance_m`, `thrust_n`, `torque_nm`.
#[derive(Debug, Clone)]
pub struct Quadrotor {
    core: Core,
    thrust_max_n: f64,
    torque_max_nm: f64,
}

impl Quadrotor {
    /// Validates the config; the env starts reset with seed 0.
    pub fn new(config: QuadrotorConfig) -> Result<Self, EnvError> {
        let thrust_max_n = config.resolved_thrust_max_n();
        let torque_max_nm = config.resolved_torque_max_nm();
        Ok(Self {
            core: Core::new(config)?,
            thrust_max_n,
            torque_max_nm,
        })
    }

    pub fn config(&self) -> &QuadrotorConfig {
        &self.core.config
    }

    /// One explicit Euler step of `dt_s` under this thrust and torque.
    fn integrate(&mut self, thrust_n: f64, torque_nm: f64) {
        let c = &self.core.config;
        let s = &mut self.core.state;
        let [y, z, phi, vy, vz, omega] = [s[0], s[1], s[2], s[3], s[4], s[5]];
        let thrust_per_mass = thrust_n / c.mass_kg;
        let ay = -thrust_per_mass * phi.sin();
        let az = thrust_per_mass * phi.cos() - c.gravity_m_s2;
        let alpha = torque_nm / c.ixx_kg_m2;
        let dt = c.dt_s;
        s[0] = y + dt * vy;
        s[1] = z + dt * vz;
        s[2] = phi + dt * omega;
        s[3] = vy + dt * ay;
        s[4] = vz + dt * az;
        s[5] = omega + dt * alpha;
    }
}

impl Default for Quadrotor {
    fn default() -> Self {
        Self::new(QuadrotorConfig::default()).expect("the default config is valid")
    }
}

impl Env for Quadrotor {
    fn id(&self) -> &'static str {
        QUADROTOR_ID
    }

    fn observation_space(&self) -> Space {
        unbounded_box(STATE_DIM)
    }

    fn action_space(&self) -> Space {
        Space::Box {
            low: vec![-1.0; 2],
            high: vec![1.0; 2],
        }
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Info {
        self.core.reset(seed);
        self.core.write_obs(obs);
        self.core.reset_info()
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        if action.len() != 2 {
            return Err(EnvError::Action(format!(
                "length {}, expected 2",
                action.len()
            )));
        }
        check_finite(action)?;
        let a_thrust = f64::from(action[0]).clamp(-1.0, 1.0);
        let a_torque = f64::from(action[1]).clamp(-1.0, 1.0);
        let thrust_n = (a_thrust + 1.0) / 2.0 * self.thrust_max_n;
        let torque_nm = a_torque * self.torque_max_nm;

        let (mut reward, mut held) = (0.0, 0);
        let mut outcome = loop {
            self.integrate(thrust_n, torque_nm);
            let outcome = self.core.finish_step();
            reward += outcome.step.reward;
            held += 1;
            let ended = outcome.step.terminated || outcome.step.truncated;
            if ended || held == self.core.config.action_repeat {
                break outcome;
            }
        };
        outcome.step.reward = reward;
        self.core.write_obs(obs);
        outcome.step.info.values = vec![
            ("distance_m", outcome.distance_m),
            ("thrust_n", thrust_n),
            ("torque_nm", torque_nm),
        ];
        Ok(outcome.step)
    }

    fn state(&self) -> Vec<f64> {
        self.core.state.to_vec()
    }

    fn set_state(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        self.core.set_state(state)?;
        self.core.write_obs(obs);
        Ok(())
    }

    fn max_episode_steps(&self) -> u32 {
        self.core.config.max_steps
    }
}

type Mat6 = SMatrix<f64, 6, 6>;
type Mat6x2 = SMatrix<f64, 6, 2>;

/// Closed-loop matrices for one gain scale a0.
#[derive(Debug, Clone)]
struct LqrGains {
    a0: f64,
    /// `A_cl = A − B·K` with `K = a0·K0`.
    a_cl: Mat6,
    /// `B·N` with `N = (C·(−A_cl)⁻¹·B)⁻¹`.
    b_n: Mat6x2,
}

impl LqrGains {
    fn new(a0: f64, mass_kg: f64, ixx_kg_m2: f64, gravity_m_s2: f64) -> Result<Self, EnvError> {
        // linearised hover model of the notebook (reference/quadrotor.md)
        let mut a = Mat6::zeros();
        a[(0, 3)] = 1.0;
        a[(1, 4)] = 1.0;
        a[(2, 5)] = 1.0;
        a[(3, 2)] = -gravity_m_s2;
        let mut b = Mat6x2::zeros();
        b[(4, 0)] = -1.0 / mass_kg;
        b[(5, 1)] = 1.0 / ixx_kg_m2;
        let mut c = SMatrix::<f64, 2, 6>::zeros();
        c[(0, 0)] = 1.0;
        c[(1, 1)] = 1.0;
        let k = SMatrix::<f64, 2, 6>::from_fn(|i, j| a0 * LQR_K0[i][j]);

        let a_cl = a - b * k;
        let singular = || {
            EnvError::State(format!(
                "LQR closed loop is singular for a0 = {a0}, mass {mass_kg} kg, Ixx {ixx_kg_m2}"
            ))
        };
        let neg_a_cl_inv = (-a_cl).try_inverse().ok_or_else(singular)?;
        let n = (c * neg_a_cl_inv * b).try_inverse().ok_or_else(singular)?;
        Ok(Self {
            a0,
            a_cl,
            b_n: b * n,
        })
    }
}

/// `quadrotor-lqr`: the notebook's step function — a fixed LQR closed loop on the linearised
/// hover model, whose gain `K = a0·K0` is scaled by the action:
/// `ẋ = A_cl·x + B·N·[y_t, z_t]`, `x += dt·ẋ` on `x = s[0..6]` (reference/quadrotor.md).
///
/// Action: a 1-D `a ∈ [−1, 1]` (clipped) mapped to `a0 = 1000 + 500·a ∈ [500, 1500]`; the
/// notebook's 12-vector is accepted too, its first element used raw as a0 (clipped to
/// [500, 1500]) and the others ignored as in the notebook. `action_space` reports the 1-D box.
/// The config's `thrust_max_n` and `torque_max_nm` do not apply here.
///
/// Info values: `distance_m`, `a0`.
#[derive(Debug, Clone)]
pub struct QuadrotorLqr {
    core: Core,
    // the closed loop of the last a0 used; a policy usually repeats or slowly varies a0
    gains: LqrGains,
}

impl QuadrotorLqr {
    /// Validates the config (see [`QuadrotorConfig::lqr_default`] for the notebook's mass);
    /// the env starts reset with seed 0.
    pub fn new(config: QuadrotorConfig) -> Result<Self, EnvError> {
        let gains = LqrGains::new(
            1000.0,
            config.mass_kg,
            config.ixx_kg_m2,
            config.gravity_m_s2,
        )?;
        Ok(Self {
            core: Core::new(config)?,
            gains,
        })
    }

    pub fn config(&self) -> &QuadrotorConfig {
        &self.core.config
    }

    /// The gain scale a0 an action stands for, or why the action is refused.
    pub fn action_to_a0(action: &[f32]) -> Result<f64, EnvError> {
        let n = action.len();
        if n != 1 && n != LQR_NOTEBOOK_ACTION_DIM {
            return Err(EnvError::Action(format!(
                "length {n}, expected 1 (or {LQR_NOTEBOOK_ACTION_DIM}, the notebook's action)"
            )));
        }
        check_finite(action)?;
        let raw = if n == 1 {
            1000.0 + 500.0 * f64::from(action[0]).clamp(-1.0, 1.0)
        } else {
            f64::from(action[0])
        };
        Ok(raw.clamp(LQR_A0_MIN, LQR_A0_MAX))
    }
}

impl Default for QuadrotorLqr {
    fn default() -> Self {
        Self::new(QuadrotorConfig::lqr_default()).expect("the default config is valid")
    }
}

impl Env for QuadrotorLqr {
    fn id(&self) -> &'static str {
        QUADROTOR_LQR_ID
    }

    fn observation_space(&self) -> Space {
        unbounded_box(STATE_DIM)
    }

    fn action_space(&self) -> Space {
        Space::Box {
            low: vec![-1.0],
            high: vec![1.0],
        }
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Info {
        self.core.reset(seed);
        self.core.write_obs(obs);
        self.core.reset_info()
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        let a0 = Self::action_to_a0(action)?;
        if a0.to_bits() != self.gains.a0.to_bits() {
            let c = &self.core.config;
            self.gains = LqrGains::new(a0, c.mass_kg, c.ixx_kg_m2, c.gravity_m_s2)?;
        }
        let s = &mut self.core.state;
        let x = SVector::<f64, 6>::from_column_slice(&s[0..6]);
        let r = SVector::<f64, 2>::new(s[6], s[7]);
        let x_dot = self.gains.a_cl * x + self.gains.b_n * r;
        let x_next = x + self.core.config.dt_s * x_dot;
        s[0..6].copy_from_slice(x_next.as_slice());

        let mut outcome = self.core.finish_step();
        self.core.write_obs(obs);
        outcome.step.info.values = vec![("distance_m", outcome.distance_m), ("a0", a0)];
        Ok(outcome.step)
    }

    fn state(&self) -> Vec<f64> {
        self.core.state.to_vec()
    }

    fn set_state(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        self.core.set_state(state)?;
        self.core.write_obs(obs);
        Ok(())
    }

    fn max_episode_steps(&self) -> u32 {
        self.core.config.max_steps
    }
}

#[cfg(test)]
mod tests;
