//! Configuration of `intersection`: every key highway-env's `intersection-v0` reads, with its
//! defaults (`env.unwrapped.config` of highway-env 1.12.1), plus `preset`.
//!
//! Keys nest as in highway-env: `[observation]` and `[action]` are tables
//! (`--set observation.vehicles_count=10`, `--set action.lateral=true`). A `preset` is applied
//! first and the other keys override it:
//! - `"default"`: intersection-v0 as it is.
//! - `"five-action"`: the tutorial's custom env — actions {0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT,
//!   3 FASTER, 4 SLOWER} (`action.lateral = true`), collision −10, high speed +2, arrived +5,
//!   reward_speed_range [7, 9].
//! - `"tutorial"`: the tutorial's three-action config: duration 13,
//!   initial_vehicle_count 10, spawn_probability 0.6, reward_speed_range [7, 10], arrived +2.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::table::config_error;
use crate::EnvError;

/// The only other-vehicle model ported.
pub const IDM_VEHICLE_TYPE: &str = "highway_env.vehicle.behavior.IDMVehicle";
pub const PRESETS: &[&str] = &["default", "five-action", "tutorial"];

/// One column of the kinematics observation (highway-env `Vehicle.to_dict` keys).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    Presence,
    X,
    Y,
    Vx,
    Vy,
    Heading,
    CosH,
    SinH,
    CosD,
    SinD,
    LongOff,
    LatOff,
    AngOff,
    /// Not in highway-env: the vehicle's acceleration along its heading (m/s²) in the last
    /// simulation step — whether a driver is braking to yield, which one frame's speeds do
    /// not show.
    Acceleration,
    /// Not in highway-env: how far ahead along its heading the intersection's centre lies (m;
    /// negative once past it), −(position · heading direction) in world coordinates whatever
    /// `absolute` says. It is a product of position and heading, which a ReLU network can only
    /// approximate.
    CentreAhead,
    /// Not in highway-env: `centre_ahead` / max(speed, 1 m/s), the seconds to the centre at
    /// the current speed (negative once past it).
    TimeToCentre,
}

impl Feature {
    pub const ALL: [(Feature, &'static str); 16] = [
        (Feature::Presence, "presence"),
        (Feature::X, "x"),
        (Feature::Y, "y"),
        (Feature::Vx, "vx"),
        (Feature::Vy, "vy"),
        (Feature::Heading, "heading"),
        (Feature::CosH, "cos_h"),
        (Feature::SinH, "sin_h"),
        (Feature::CosD, "cos_d"),
        (Feature::SinD, "sin_d"),
        (Feature::LongOff, "long_off"),
        (Feature::LatOff, "lat_off"),
        (Feature::AngOff, "ang_off"),
        (Feature::Acceleration, "acceleration"),
        (Feature::CentreAhead, "centre_ahead"),
        (Feature::TimeToCentre, "time_to_centre"),
    ];

    pub fn from_name(name: &str) -> Option<Feature> {
        Self::ALL.iter().find(|(_, n)| *n == name).map(|(f, _)| *f)
    }

    fn names() -> String {
        Self::ALL
            .iter()
            .map(|(_, n)| format!("{n:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// `observation`: highway-env's `KinematicObservation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// Only "Kinematics" is ported.
    #[serde(rename = "type")]
    pub kind: String,
    /// Rows: the ego, then the closest others (sorted by |lane distance|); unused rows are 0.
    pub vehicles_count: usize,
    /// Columns, from presence, x, y, vx, vy, heading, cos_h, sin_h, cos_d, sin_d, long_off,
    /// lat_off, ang_off, and (not in highway-env) acceleration.
    pub features: Vec<String>,
    /// Per feature `[lo, hi]` mapped onto [−1, 1] (then clipped when `clip`); features not listed
    /// stay raw. Empty: highway-env's fallback (x ±200, y ±4, vx and vy ±80). The features not in
    /// highway-env are always normalised, by their entry here or else `acceleration` by ±6 m/s²
    /// (the IDM's bound), `centre_ahead` by ±100 m and `time_to_centre` by ±13 s.
    pub features_range: BTreeMap<String, [f64; 2]>,
    /// World coordinates for every row; false: x, y, vx, vy of the others relative to the ego.
    pub absolute: bool,
    /// Ignored, as by highway-env's Kinematics observation (the obs is always flat here).
    pub flatten: bool,
    /// When false, cos_d and sin_d read 0.
    pub observe_intentions: bool,
    pub normalize: bool,
    pub clip: bool,
    /// When false, vehicles 10 m or more behind the ego (along its lane) are not observed.
    pub see_behind: bool,
    /// "sorted" or "shuffled" (rows 1.. shuffled with the env's RNG).
    pub order: String,
    /// Accepted for compatibility; there are no obstacles on this road.
    pub include_obstacles: bool,
    /// Not in highway-env: one more column after `features`, the fraction of `duration` still
    /// left, `max(0, duration − time) / duration` (1 at reset, 0 on the step that times out),
    /// in every observed vehicle's row and 0 in the unused rows, so the matrix stays
    /// `vehicles_count × (features + 1)` and zero rows stay zero. Without it the deadline is
    /// invisible and a bootstrapping learner values a task without one (Pardo et al. 2018).
    pub time_feature: bool,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        let range = |lo: f64, hi: f64| [lo, hi];
        Self {
            kind: "Kinematics".into(),
            vehicles_count: 15,
            features: ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"]
                .map(String::from)
                .to_vec(),
            features_range: BTreeMap::from([
                ("x".into(), range(-100.0, 100.0)),
                ("y".into(), range(-100.0, 100.0)),
                ("vx".into(), range(-20.0, 20.0)),
                ("vy".into(), range(-20.0, 20.0)),
            ]),
            absolute: true,
            flatten: false,
            observe_intentions: false,
            normalize: true,
            clip: true,
            see_behind: false,
            order: "sorted".into(),
            include_obstacles: true,
            time_feature: false,
        }
    }
}

/// `action`: highway-env's `DiscreteMetaAction`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionConfig {
    /// Only "DiscreteMetaAction" is ported.
    #[serde(rename = "type")]
    pub kind: String,
    /// SLOWER / FASTER.
    pub longitudinal: bool,
    /// LANE_LEFT / LANE_RIGHT (no-ops on these single-lane roads, but they change the action map).
    pub lateral: bool,
    /// The ego's target speeds (m/s), increasing; FASTER/SLOWER step through them.
    pub target_speeds: Vec<f64>,
}

impl Default for ActionConfig {
    fn default() -> Self {
        Self {
            kind: "DiscreteMetaAction".into(),
            longitudinal: true,
            lateral: false,
            target_speeds: vec![0.0, 4.5, 9.0],
        }
    }
}

/// The `[env]` table of `intersection` (minus `id`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntersectionConfig {
    pub observation: ObservationConfig,
    pub action: ActionConfig,
    /// Simulation frames per second (dt = 1/f).
    pub simulation_frequency: u32,
    /// Policy steps per second: each step runs simulation/policy frames.
    pub policy_frequency: u32,
    /// Only "highway_env.vehicle.behavior.IDMVehicle" is ported.
    pub other_vehicles_type: String,
    /// `shmrl env render`: image size (px), where the ego sits in it (fractions), px per metre.
    pub screen_width: u32,
    pub screen_height: u32,
    pub centering_position: [f64; 2],
    pub scaling: f64,
    /// `shmrl env render`: draw the last 30 positions of every vehicle.
    pub show_trajectories: bool,
    /// `shmrl env render`: draw the ego.
    pub render_agent: bool,
    /// Accepted for compatibility; rendering here is always offscreen.
    pub offscreen_rendering: bool,
    /// Must be false (no keyboard here).
    pub manual_control: bool,
    /// Accepted for compatibility; ignored.
    pub real_time_rendering: bool,
    /// Search the lanes before and after the current one for the front vehicle (v2 behaviour).
    pub neighbour_vehicles_connected_lanes: bool,
    /// Episode length in seconds (policy steps at policy_frequency 1); reaching it truncates.
    pub duration: u32,
    /// The ego's destination node "o0".."o3"; "" or "random": o1..o3 drawn at reset.
    pub destination: String,
    /// Must be 1.
    pub controlled_vehicles: u32,
    /// Spawn tries at reset: n − 1 tries along the access lanes, then the challenger.
    pub initial_vehicle_count: u32,
    /// Chance of one spawn try after every step.
    pub spawn_probability: f64,
    pub collision_reward: f64,
    pub high_speed_reward: f64,
    pub arrived_reward: f64,
    /// Speeds mapped onto [0, 1] for the high-speed reward (then clipped).
    pub reward_speed_range: [f64; 2],
    /// Map the reward from [collision_reward, arrived_reward] onto [0, 1].
    pub normalize_reward: bool,
    /// Leaving the lane terminates the episode.
    pub offroad_terminal: bool,
    /// Not in highway-env 1.12.1: report reaching `duration` as `terminated` (no bootstrap)
    /// rather than `truncated`, the semantics of highway-env before Gymnasium's split (2022).
    /// Then `truncated` is always false.
    pub time_limit_terminal: bool,
}

impl Default for IntersectionConfig {
    fn default() -> Self {
        Self {
            observation: ObservationConfig::default(),
            action: ActionConfig::default(),
            simulation_frequency: 15,
            policy_frequency: 1,
            other_vehicles_type: IDM_VEHICLE_TYPE.into(),
            screen_width: 600,
            screen_height: 600,
            centering_position: [0.5, 0.6],
            scaling: 5.5 * 1.3,
            show_trajectories: false,
            render_agent: true,
            offscreen_rendering: true,
            manual_control: false,
            real_time_rendering: false,
            neighbour_vehicles_connected_lanes: false,
            duration: 13,
            destination: "o1".into(),
            controlled_vehicles: 1,
            initial_vehicle_count: 10,
            spawn_probability: 0.6,
            collision_reward: -5.0,
            high_speed_reward: 1.0,
            arrived_reward: 1.0,
            reward_speed_range: [7.0, 9.0],
            normalize_reward: false,
            offroad_terminal: false,
            time_limit_terminal: false,
        }
    }
}

impl IntersectionConfig {
    /// A named preset (see the module docs).
    pub fn preset(name: &str) -> Result<Self, EnvError> {
        let mut c = Self::default();
        match name {
            "default" => {}
            "five-action" => {
                c.action.lateral = true;
                c.collision_reward = -10.0;
                c.high_speed_reward = 2.0;
                c.arrived_reward = 5.0;
                c.reward_speed_range = [7.0, 9.0];
            }
            "tutorial" => {
                c.duration = 13;
                c.initial_vehicle_count = 10;
                c.spawn_probability = 0.6;
                c.reward_speed_range = [7.0, 10.0];
                c.arrived_reward = 2.0;
            }
            other => {
                return Err(config_error(
                    "preset",
                    format!("{other:?}"),
                    format!("one of {PRESETS:?}"),
                ))
            }
        }
        Ok(c)
    }

    /// Parses and validates an `[env]` table: `preset` first, the other keys over it.
    pub fn from_table(params: &toml::Table) -> Result<Self, EnvError> {
        let preset = match params.get("preset") {
            None => "default",
            Some(toml::Value::String(s)) => s.as_str(),
            Some(v) => {
                return Err(config_error(
                    "preset",
                    v,
                    format!("a string, one of {PRESETS:?}"),
                ))
            }
        };
        let base = Self::preset(preset)?;
        let mut overrides = params.clone();
        overrides.remove("preset");
        let config = parse_over(&base, &overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// Simulation frames per policy step: `simulation_frequency // policy_frequency`.
    pub fn frames_per_step(&self) -> u32 {
        self.simulation_frequency / self.policy_frequency
    }

    /// Road steps between right-of-way checks: highway-env's `int(1 / dt / 2)`.
    pub fn regulation_period(&self) -> u64 {
        let dt = 1.0 / self.simulation_frequency as f64;
        (1.0 / dt / 2.0) as u64
    }

    /// The action map: index → meta-action, as `DiscreteMetaAction` builds it.
    pub fn action_names(&self) -> &'static [&'static str] {
        match (self.action.longitudinal, self.action.lateral) {
            (true, true) => &["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"],
            (true, false) => &["SLOWER", "IDLE", "FASTER"],
            _ => &["LANE_LEFT", "IDLE", "LANE_RIGHT"],
        }
    }

    /// The destination node, or `None` for one drawn at reset.
    pub fn destination_node(&self) -> Option<u8> {
        match self.destination.as_str() {
            "o0" => Some(0),
            "o1" => Some(1),
            "o2" => Some(2),
            "o3" => Some(3),
            _ => None,
        }
    }

    /// The observation columns (validated names).
    pub fn features(&self) -> Vec<Feature> {
        self.observation
            .features
            .iter()
            .filter_map(|n| Feature::from_name(n))
            .collect()
    }

    /// Checks every value, naming the first offending field.
    pub fn validate(&self) -> Result<(), EnvError> {
        self.validate_observation()?;
        self.validate_action()?;
        self.validate_simulation()?;
        self.validate_episode_and_reward()
    }

    /// `observation`: kind, vehicle count, features, their ranges and order.
    fn validate_observation(&self) -> Result<(), EnvError> {
        let o = &self.observation;
        if o.kind != "Kinematics" {
            return Err(config_error(
                "observation.type",
                format!("{:?}", o.kind),
                "\"Kinematics\" (the only observation ported)",
            ));
        }
        if !(1..=256).contains(&o.vehicles_count) {
            return Err(config_error(
                "observation.vehicles_count",
                o.vehicles_count,
                "an integer in 1..=256",
            ));
        }
        if o.features.is_empty() {
            return Err(config_error(
                "observation.features",
                "[]",
                format!("a non-empty list of {}", Feature::names()),
            ));
        }
        for (i, name) in o.features.iter().enumerate() {
            if Feature::from_name(name).is_none() {
                return Err(config_error(
                    "observation.features",
                    format!("{name:?}"),
                    format!("one of {}", Feature::names()),
                ));
            }
            if o.features[..i].contains(name) {
                return Err(config_error(
                    "observation.features",
                    format!("{name:?}"),
                    "each feature at most once",
                ));
            }
        }
        for (name, [lo, hi]) in &o.features_range {
            let field = format!("observation.features_range.{name}");
            if Feature::from_name(name).is_none() {
                return Err(config_error(
                    &field,
                    format!("{name:?}"),
                    format!("a feature name, one of {}", Feature::names()),
                ));
            }
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(config_error(
                    &field,
                    format!("[{lo}, {hi}]"),
                    "[lo, hi], finite, lo < hi",
                ));
            }
        }
        if o.order != "sorted" && o.order != "shuffled" {
            return Err(config_error(
                "observation.order",
                format!("{:?}", o.order),
                "\"sorted\" or \"shuffled\"",
            ));
        }
        Ok(())
    }

    /// `action`: kind, the allowed axes and the target speeds.
    fn validate_action(&self) -> Result<(), EnvError> {
        let a = &self.action;
        if a.kind != "DiscreteMetaAction" {
            return Err(config_error(
                "action.type",
                format!("{:?}", a.kind),
                "\"DiscreteMetaAction\" (the only action type ported)",
            ));
        }
        if !a.longitudinal && !a.lateral {
            return Err(config_error(
                "action.longitudinal",
                false,
                "true, or action.lateral = true (at least one kind of action)",
            ));
        }
        let increasing = a.target_speeds.windows(2).all(|w| w[0] < w[1]);
        if a.target_speeds.len() < 2
            || !increasing
            || a.target_speeds.iter().any(|v| !v.is_finite())
        {
            return Err(config_error(
                "action.target_speeds",
                format!("{:?}", a.target_speeds),
                "at least 2 finite, increasing speeds",
            ));
        }
        Ok(())
    }

    /// Frequencies, the other vehicles' type and the rendering window.
    fn validate_simulation(&self) -> Result<(), EnvError> {
        if !(2..=1000).contains(&self.simulation_frequency) {
            return Err(config_error(
                "simulation_frequency",
                self.simulation_frequency,
                "an integer in 2..=1000",
            ));
        }
        if self.policy_frequency < 1 || self.policy_frequency > self.simulation_frequency {
            return Err(config_error(
                "policy_frequency",
                self.policy_frequency,
                format!(
                    "an integer in 1..={} (simulation_frequency)",
                    self.simulation_frequency
                ),
            ));
        }
        if self.other_vehicles_type != IDM_VEHICLE_TYPE {
            return Err(config_error(
                "other_vehicles_type",
                format!("{:?}", self.other_vehicles_type),
                format!("{IDM_VEHICLE_TYPE:?} (the only model ported)"),
            ));
        }
        if !(16..=4096).contains(&self.screen_width) {
            return Err(config_error(
                "screen_width",
                self.screen_width,
                "an integer in 16..=4096 (px)",
            ));
        }
        if !(16..=4096).contains(&self.screen_height) {
            return Err(config_error(
                "screen_height",
                self.screen_height,
                "an integer in 16..=4096 (px)",
            ));
        }
        if self.centering_position.iter().any(|v| !v.is_finite()) {
            return Err(config_error(
                "centering_position",
                format!("{:?}", self.centering_position),
                "two finite fractions of the image",
            ));
        }
        if !(self.scaling.is_finite() && self.scaling > 0.0) {
            return Err(config_error(
                "scaling",
                self.scaling,
                "a finite number > 0 (px per m)",
            ));
        }
        if self.manual_control {
            return Err(config_error(
                "manual_control",
                true,
                "false (no manual control here)",
            ));
        }
        Ok(())
    }

    /// Duration, destination, traffic and the reward terms.
    fn validate_episode_and_reward(&self) -> Result<(), EnvError> {
        if self.duration < 1 {
            return Err(config_error(
                "duration",
                self.duration,
                "an integer ≥ 1 (policy steps)",
            ));
        }
        if self.destination_node().is_none()
            && !self.destination.is_empty()
            && self.destination != "random"
        {
            return Err(config_error(
                "destination",
                format!("{:?}", self.destination),
                "\"o0\", \"o1\", \"o2\", \"o3\", or \"\"/\"random\" (drawn from o1..o3 at reset)",
            ));
        }
        if self.controlled_vehicles != 1 {
            return Err(config_error(
                "controlled_vehicles",
                self.controlled_vehicles,
                "1 (one ego vehicle)",
            ));
        }
        if self.initial_vehicle_count > 100 {
            return Err(config_error(
                "initial_vehicle_count",
                self.initial_vehicle_count,
                "an integer in 0..=100",
            ));
        }
        if !(0.0..=1.0).contains(&self.spawn_probability) {
            return Err(config_error(
                "spawn_probability",
                self.spawn_probability,
                "a probability in [0, 1]",
            ));
        }
        for (field, v) in [
            ("collision_reward", self.collision_reward),
            ("high_speed_reward", self.high_speed_reward),
            ("arrived_reward", self.arrived_reward),
        ] {
            if !v.is_finite() {
                return Err(config_error(field, v, "a finite number"));
            }
        }
        let [lo, hi] = self.reward_speed_range;
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(config_error(
                "reward_speed_range",
                format!("[{lo}, {hi}]"),
                "[lo, hi] (m/s), finite, lo < hi",
            ));
        }
        if self.normalize_reward && self.collision_reward == self.arrived_reward {
            return Err(config_error(
                "normalize_reward",
                true,
                "false while collision_reward = arrived_reward (nothing to map from)",
            ));
        }
        Ok(())
    }
}

/// `base` with `overrides` merged over it; a failure names the key that fails on its own.
fn parse_over(
    base: &IntersectionConfig,
    overrides: &toml::Table,
) -> Result<IntersectionConfig, EnvError> {
    let base_table = match toml::Value::try_from(base) {
        Ok(toml::Value::Table(t)) => t,
        _ => unreachable!("the config serialises to a table"),
    };
    let parse = |table: toml::Table| {
        toml::Value::Table(table)
            .try_into::<IntersectionConfig>()
            .map_err(|e| e.message().trim().to_string())
    };
    // `features_range` is one value (a table of ranges), not a table of settings.
    let paths = shmrl_dotted::leaves(overrides, &["observation.features_range"]);
    let mut merged = base_table.clone();
    for (path, value) in &paths {
        shmrl_dotted::set(&mut merged, path, value.clone()).map_err(|message| {
            config_error(path, value, format!("a path through tables ({message})"))
        })?;
    }
    let message = match parse(merged) {
        Ok(config) => return Ok(config),
        Err(message) => message,
    };
    for (path, value) in &paths {
        let mut single = base_table.clone();
        shmrl_dotted::set(&mut single, path, value.clone()).expect("it set in the merge");
        if let Err(key_message) = parse(single) {
            let expected = if key_message.contains("unknown field") {
                format!("a known field ({key_message})")
            } else {
                format!("a valid value ({key_message})")
            };
            return Err(config_error(path, value, expected));
        }
    }
    Err(config_error("(env table)", "-", message))
}
