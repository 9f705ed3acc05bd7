//! Environments for shmrl, with Gymnasium semantics: seeded resets, `terminated` kept apart from
//! `truncated`, and observation/action spaces. Observations go into caller-owned buffers so that a
//! step does not allocate an observation.
//!
//! Env ids: see [`env_ids`]; build one with [`make`].

pub mod half_cheetah;
pub mod intersection;
pub mod quadrotor;
mod table;

/// An observation or action space.
#[derive(Debug, Clone, PartialEq)]
pub enum Space {
    /// A box of `f32`s, one `[low, high]` interval per element (bounds may be infinite).
    Box { low: Vec<f32>, high: Vec<f32> },
    /// One integer in `0..n`.
    Discrete(usize),
}

impl Space {
    /// Number of `f32`s a value of this space occupies: a box's length; 1 for a discrete space.
    pub fn dim(&self) -> usize {
        match self {
            Space::Box { low, .. } => low.len(),
            Space::Discrete(_) => 1,
        }
    }
}

/// What an env reports besides the reward.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Info {
    /// Reached the goal (quadrotor: entered the target box).
    pub success: bool,
    /// A failure termination (quadrotor: any failure condition).
    pub crashed: bool,
    /// The episode reached its time limit at this step, whether the env reports that as
    /// truncated or, with a terminal time-out (intersection's `time_limit_terminal`), as
    /// terminated: evaluation counts time-outs from it, not from the flags.
    pub time_limit: bool,
    /// Env-specific named scalars, e.g. `("distance_m", ..)`.
    pub values: Vec<(&'static str, f64)>,
}

/// The outcome of one [`Env::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub reward: f64,
    /// The episode ended in a terminal state of the MDP (success or failure).
    pub terminated: bool,
    /// The episode was cut by the step limit; the state is not terminal (bootstrap from it).
    pub truncated: bool,
    pub info: Info,
}

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown env id {0:?}; expected one of {1}")]
    UnknownEnv(String, String),
    #[error("env config field `{field}`: value {value}, expected {expected}")]
    Config {
        field: String,
        value: String,
        expected: String,
    },
    #[error("action: {0}")]
    Action(String),
    #[error("state: {0}")]
    State(String),
}

/// Gymnasium semantics. Observations are written into caller-owned buffers (no allocation per step).
///
/// `obs` buffers must have length `observation_space().dim()`; a wrong length is a programming
/// error and panics.
pub trait Env: Send {
    fn id(&self) -> &'static str;
    fn observation_space(&self) -> Space;
    fn action_space(&self) -> Space;
    /// Some(seed) re-seeds the env's RNG (reproducible: same seed → same start); None continues the stream.
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Info;
    /// Refuses a wrong-length or non-finite action with EnvError::Action and leaves the state unchanged.
    /// Finite actions outside the Box bounds are clipped to the bounds.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError>;
    /// [`Env::step`] with an f64 action and an f64 observation: the path of `env trace`, for
    /// parity with Gymnasium, which takes float64 actions and returns float64 observations.
    /// The default goes through the f32 path; envs whose state is f64 override it.
    fn step_f64(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Step, EnvError> {
        let action: Vec<f32> = action.iter().map(|&a| a as f32).collect();
        let mut obs32 = vec![0.0f32; obs.len()];
        let step = self.step(&action, &mut obs32)?;
        for (o, x) in obs.iter_mut().zip(obs32) {
            *o = f64::from(x);
        }
        Ok(step)
    }
    /// [`Env::step`] (an f32 action, with the env's f32 arithmetic on it) writing an f64
    /// observation: the path of `env trace --action-dtype f32`, for parity with Gymnasium given a
    /// float32 action (its observations stay float64). The default widens the f32 observation;
    /// envs whose state is f64 override it.
    fn step_f32_action(&mut self, action: &[f32], obs: &mut [f64]) -> Result<Step, EnvError> {
        let mut obs32 = vec![0.0f32; obs.len()];
        let step = self.step(action, &mut obs32)?;
        for (o, x) in obs.iter_mut().zip(obs32) {
            *o = f64::from(x);
        }
        Ok(step)
    }
    /// The full simulator state as f64s (quadrotor: the 9-vector `[y,z,φ,ẏ,ż,φ̇,y_t,z_t,φ_t]`).
    fn state(&self) -> Vec<f64>;
    /// Sets the full simulator state (used by `env trace`); also resets the step counter to 0
    /// and writes the resulting obs.
    fn set_state(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError>;
    /// Episode step limit (truncation), for statistics.
    fn max_episode_steps(&self) -> u32;
    /// Names of the discrete actions by index (e.g. `["SLOWER", "IDLE", "FASTER"]`); empty for
    /// continuous actions.
    fn action_names(&self) -> &'static [&'static str] {
        &[]
    }
}

const ENV_IDS: &[&str] = &[
    quadrotor::QUADROTOR_ID,
    quadrotor::QUADROTOR_LQR_ID,
    half_cheetah::HALF_CHEETAH_ID,
    intersection::INTERSECTION_ID,
];

/// Whether episodes of env `id` can succeed (reach a goal): the quadrotor's box and the
/// intersection's exit do; HalfCheetah only runs, so its rates are always 0 and its returns
/// are what to watch.
pub fn defines_success(id: &str) -> bool {
    id != half_cheetah::HALF_CHEETAH_ID
}

/// Every env id this crate knows: `["quadrotor", "quadrotor-lqr", "half-cheetah", "intersection"]`.
pub fn env_ids() -> &'static [&'static str] {
    ENV_IDS
}

/// Builds an env from its id and its config table (the `[env]` section of a topology TOML minus `id`).
/// Unknown keys and out-of-range values → [`EnvError::Config`] naming the field, the value and
/// the expectation. The env comes back already reset with seed 0.
pub fn make(id: &str, params: &toml::Table) -> Result<Box<dyn Env>, EnvError> {
    match id {
        quadrotor::QUADROTOR_ID => {
            let config = quadrotor::QuadrotorConfig::from_table(params)?;
            Ok(Box::new(quadrotor::Quadrotor::new(config)?))
        }
        quadrotor::QUADROTOR_LQR_ID => {
            let config = quadrotor::QuadrotorConfig::lqr_from_table(params)?;
            Ok(Box::new(quadrotor::QuadrotorLqr::new(config)?))
        }
        half_cheetah::HALF_CHEETAH_ID => {
            let config = half_cheetah::HalfCheetahConfig::from_table(params)?;
            Ok(Box::new(half_cheetah::HalfCheetah::new(config)?))
        }
        intersection::INTERSECTION_ID => {
            Ok(Box::new(intersection::Intersection::from_table(params)?))
        }
        _ => Err(EnvError::UnknownEnv(
            id.to_string(),
            ENV_IDS
                .iter()
                .map(|s| format!("{s:?}"))
                .collect::<Vec<_>>()
                .join(", "),
        )),
    }
}

/// Refuses an action whose elements are not all finite, naming the first offending element.
pub(crate) fn check_finite(action: &[f32]) -> Result<(), EnvError> {
    match action.iter().position(|a| !a.is_finite()) {
        None => Ok(()),
        Some(i) => Err(EnvError::Action(format!(
            "element {i} is {}, expected a finite number",
            action[i]
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> toml::Table {
        text.parse().unwrap()
    }

    #[test]
    fn make_builds_every_quadrotor_id() {
        for id in env_ids() {
            let env = make(id, &toml::Table::new()).unwrap();
            assert_eq!(env.id(), *id);
            let (obs_dim, action_dim, max_steps) = match *id {
                half_cheetah::HALF_CHEETAH_ID => (17, 6, 1000),
                quadrotor::QUADROTOR_LQR_ID => (9, 1, 500),
                intersection::INTERSECTION_ID => (105, 1, 13),
                _ => (9, 2, 500),
            };
            assert_eq!(env.observation_space().dim(), obs_dim, "{id}");
            assert_eq!(env.action_space().dim(), action_dim, "{id}");
            assert_eq!(env.max_episode_steps(), max_steps, "{id}");
        }
    }

    #[test]
    fn make_unknown_key_names_it() {
        let err = make("quadrotor", &table("mass = 20")).err().unwrap();
        assert!(matches!(err, EnvError::Config { .. }));
        let text = err.to_string();
        assert!(text.contains("`mass`"), "{text}");
    }

    #[test]
    fn make_out_of_range_names_field_and_value() {
        for id in env_ids() {
            let text = make(id, &table("mass_kg = -1")).err().unwrap().to_string();
            assert!(text.contains("mass_kg") && text.contains("-1"), "{text}");
        }
        let text = make("quadrotor", &table("dt_s = 0.0"))
            .err()
            .unwrap()
            .to_string();
        assert!(text.contains("dt_s") && text.contains('0'), "{text}");
        let text = make("quadrotor", &table("max_steps = 0"))
            .err()
            .unwrap()
            .to_string();
        assert!(text.contains("max_steps"), "{text}");
    }

    #[test]
    fn make_wrong_type_is_a_config_error() {
        let err = make("quadrotor", &table("mass_kg = \"heavy\""))
            .err()
            .unwrap();
        assert!(matches!(err, EnvError::Config { .. }), "{err}");
        assert!(err.to_string().contains("`mass_kg`"), "{err}");
        let err = make("quadrotor", &table("dt_s = 0.01\nreward = \"sparse\""))
            .err()
            .unwrap();
        let text = err.to_string();
        assert!(
            text.contains("`reward`") && text.contains("sparse"),
            "{text}"
        );
    }

    #[test]
    fn make_unknown_id_lists_known_ids() {
        let text = make("cartpole", &toml::Table::new())
            .err()
            .unwrap()
            .to_string();
        assert!(text.contains("cartpole"), "{text}");
        assert!(
            text.contains("\"quadrotor\"") && text.contains("\"quadrotor-lqr\""),
            "{text}"
        );
    }

    #[test]
    fn space_dims() {
        let b = Space::Box {
            low: vec![0.0; 3],
            high: vec![1.0; 3],
        };
        assert_eq!(b.dim(), 3);
        assert_eq!(Space::Discrete(5).dim(), 1);
    }
}
