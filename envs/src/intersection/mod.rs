//! `intersection`: a Rust port of highway-env 1.12.1's `intersection-v0`
//! (reference/intersection.md): the ego approaches a four-way crossing from the south and turns
//! left (the lowest-priority manoeuvre) through IDM traffic that yields by lane priority.
//!
//! Spaces (default config):
//! - observation: 15 × 7 f32, row-major (`[presence, x, y, vx, vy, cos_h, sin_h]` per vehicle,
//!   row 0 the ego), see [`observation`]; 15 × 8 with `observation.time_feature`, the last
//!   column the fraction of `duration` left (0 in unused rows);
//! - action: `Discrete(3)` {0 SLOWER, 1 IDLE, 2 FASTER}, passed as one integer-valued f32;
//!   `Discrete(5)` {0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER} with
//!   `action.lateral = true` (preset `five-action`).
//!
//! One step = `simulation_frequency / policy_frequency` frames (15 by default), each frame in
//! highway-env's order:
//! 1. on frame 0 only, the ego's meta-action (FASTER/SLOWER move its target speed);
//! 2. every vehicle decides, in list order (ego: speed and steering control; IDM cars: follow
//!    the road, steer, IDM acceleration);
//! 3. the road step counter advances; every `int(sim_freq / 2)` road steps, right of way
//!    ([`regulation`]);
//! 4. every vehicle moves (kinematic bicycle; pending impacts mark it crashed), and its lane is
//!    recomputed;
//! 5. collisions between every pair ([`collision`]).
//!
//! After the frames: observation, reward, terminated/truncated, info; then the cars leaving on
//! an exit lane (s ≥ 80 m) are removed and one spawn is tried (so a new car is first seen in the
//! next observation).
//!
//! Reward (highway-env `_agent_reward`): `collision_reward·crashed + high_speed_reward·
//! clip((v − lo)/(hi − lo), 0, 1) + arrived_reward·arrived`, replaced by `arrived_reward` on
//! arrival, times on_road; optionally mapped from [collision_reward, arrived_reward] onto [0, 1].
//! Arrived = on any `il* → o*` lane with s ≥ 25 m. terminated = crashed or arrived (or off the
//! road with `offroad_terminal`); truncated = `duration` seconds done, i.e. 13 steps at policy
//! frequency 1 (both can hold at once). With `time_limit_terminal` (not in highway-env 1.12.1)
//! the time-out is reported as terminated instead, and truncated stays false.
//!
//! Randomness: one ChaCha8 stream seeded by `reset(Some(seed))`, drawn in highway-env's order
//! (spawn tries: chance, origin and destination, position, speed, then the IDM exponent if the
//! car is kept; then the ego's start). Statistical, not bitwise, parity with numpy.
//!
//! Info values: every step `speed` and the raw reward terms `collision_reward`,
//! `high_speed_reward`, `arrived_reward`, `on_road_reward`; at reset also `others_after_reset`
//! (vehicles besides the ego) and `ego_start_s` (the ego's s on its access lane).
//! `Info.success` = arrived, `Info.crashed` = the ego crashed.

pub mod collision;
pub mod config;
pub mod observation;
pub mod regulation;
pub mod render;
pub mod road;
pub mod vehicle;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

pub use config::IntersectionConfig;
use observation::Observer;
use regulation::Prediction;
use road::{LaneId, Network, LANE_COUNT, MAX_ROUTE_LEN};
use vehicle::{Driver, MetaAction, Route, Vehicle, LENGTH_M};

use crate::{check_finite, Env, EnvError, Info, Space, Step};

pub const INTERSECTION_ID: &str = "intersection";

// IntersectionEnv._spawn_vehicle and _make_vehicles
/// The spawn tries of a reset use the function's default chance, not the config's.
const INITIAL_SPAWN_PROBABILITY: f64 = 0.6;
const INITIAL_SPAWN_SPAN_M: f64 = 80.0;
const WARM_UP_SECONDS: u32 = 3;
const CHALLENGER_S_M: f64 = 60.0;
const SPAWN_OFFSET_M: f64 = 5.0;
const SPAWN_SPEED_M_S: f64 = 8.0;
/// A new car closer than this to any vehicle is not placed.
const SPAWN_CLEARANCE_M: f64 = 15.0;
/// The ego starts at s = 60 + 5·N(1, 1) on (o0, ir0), heading of the lane at 60.
const EGO_START_S_M: f64 = 60.0;
const EGO_START_S_SCALE_M: f64 = 5.0;
/// Cars within this of the ego's start are removed ("prevent early collisions").
const EGO_CLEARANCE_M: f64 = 20.0;
/// `has_arrived(exit_distance=25)`.
const ARRIVED_S_M: f64 = 25.0;
/// `_clear_vehicles`: cars past `length − 4·LENGTH` on an exit lane leave.
const CLEAR_BEFORE_END_M: f64 = 4.0 * LENGTH_M;

/// The info values only a reset reports.
pub const RESET_VALUES: [&str; 2] = ["others_after_reset", "ego_start_s"];

/// Values per vehicle in [`Env::state`].
pub const VEHICLE_STATE_LEN: usize = 17 + MAX_ROUTE_LEN;
/// Values before the vehicles in [`Env::state`].
pub const STATE_HEADER_LEN: usize = 3;

/// The three raw reward terms and on_road of the ego after a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardTerms {
    pub collision: f64,
    pub high_speed: f64,
    pub arrived: f64,
    pub on_road: f64,
}

/// The `intersection` env (see the module docs).
#[derive(Debug, Clone)]
pub struct Intersection {
    config: IntersectionConfig,
    net: Network,
    vehicles: Vec<Vehicle>,
    ego: usize,
    /// highway-env `RegulatedRoad.steps`: frames since the road was made, warm-up included.
    road_steps: u64,
    /// Policy steps since reset.
    steps: u32,
    /// highway-env `env.time`: seconds since reset, 1/policy_frequency per step (accumulated
    /// in floating point as there, which decides the truncation step).
    time_s: f64,
    rng: ChaCha8Rng,
    observer: Observer,
    actions: Vec<MetaAction>,
    dt: f64,
    frames: u32,
    regulation_period: u64,
    predictions: Vec<Prediction>,
    /// Cars spawned after the last observation (the list's last ones): not yet seen.
    spawned_unseen: usize,
    others_after_reset: usize,
    ego_start_s: f64,
}

impl Intersection {
    /// Validates the config; the env starts reset with seed 0.
    pub fn new(config: IntersectionConfig) -> Result<Self, EnvError> {
        config.validate()?;
        let actions = config
            .action_names()
            .iter()
            .map(|n| match *n {
                "LANE_LEFT" => MetaAction::LaneLeft,
                "IDLE" => MetaAction::Idle,
                "LANE_RIGHT" => MetaAction::LaneRight,
                "FASTER" => MetaAction::Faster,
                _ => MetaAction::Slower,
            })
            .collect();
        let mut env = Self {
            net: Network::new(),
            vehicles: Vec::with_capacity(64),
            ego: 0,
            road_steps: 0,
            steps: 0,
            time_s: 0.0,
            rng: ChaCha8Rng::seed_from_u64(0),
            observer: Observer::new(&config),
            actions,
            dt: 1.0 / config.simulation_frequency as f64,
            frames: config.frames_per_step(),
            regulation_period: config.regulation_period(),
            predictions: Vec::with_capacity(64),
            spawned_unseen: 0,
            others_after_reset: 0,
            ego_start_s: 0.0,
            config,
        };
        let mut obs = vec![0.0; env.observer.dim()];
        env.reset(Some(0), &mut obs);
        Ok(env)
    }

    pub fn from_table(params: &toml::Table) -> Result<Self, EnvError> {
        Self::new(IntersectionConfig::from_table(params)?)
    }

    pub fn config(&self) -> &IntersectionConfig {
        &self.config
    }

    pub fn network(&self) -> &Network {
        &self.net
    }

    /// Every vehicle in highway-env's list order (the order of decisions and collision checks).
    pub fn vehicles(&self) -> &[Vehicle] {
        &self.vehicles
    }

    pub fn ego_index(&self) -> usize {
        self.ego
    }

    pub fn ego(&self) -> &Vehicle {
        &self.vehicles[self.ego]
    }

    /// Policy steps since the reset.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// How far the env's random stream has been drawn: two clones that took different actions
    /// and drew the same number of words face the same future spawns.
    pub fn rng_word_pos(&self) -> u128 {
        self.rng.get_word_pos()
    }

    /// Replaces the random stream with one seeded by `seed`: a clone then faces spawns drawn
    /// from the same distribution as the real episode's but not the real ones, which is what a
    /// planner that knows the present and not the future may simulate.
    pub fn redraw_future(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Keeps only the vehicles the ego's last observation could list (the others leave the road:
    /// those out of its sight and those spawned since), each IDM driver's hidden velocity
    /// exponent set to the middle of its range. A planner simulating
    /// this copy knows about what the observation shows, with the env's model of the cars. Its
    /// drivers keep their target speeds and yielding flags, which are not observed but show in
    /// how a car brakes; clearing a flag would leave a yielding car stopped for good.
    pub fn forget_unobserved(&mut self) {
        let seen = &self.vehicles[..self.vehicles.len() - self.spawned_unseen];
        let mut keep = self.observer.observed(&self.net, seen, self.ego);
        keep.push(self.ego);
        keep.sort_unstable();
        let ego = self.ego;
        let (lo, hi) = vehicle::IDM_DELTA_RANGE;
        let mut kept = Vec::with_capacity(keep.len());
        for &j in &keep {
            let mut v = self.vehicles[j];
            if let Driver::Idm { delta, .. } = &mut v.driver {
                *delta = (lo + hi) / 2.0;
            }
            if j == ego {
                self.ego = kept.len();
            }
            kept.push(v);
        }
        self.vehicles = kept;
        self.spawned_unseen = 0;
    }

    /// The fraction of `duration` left, in [0, 1]: the time column of the observation
    /// (`observation.time_feature`).
    pub fn time_left(&self) -> f64 {
        let duration = f64::from(self.config.duration);
        ((duration - self.time_s) / duration).clamp(0.0, 1.0)
    }

    /// Writes the current observation (with the time left when `observation.time_feature`).
    fn observe(&mut self, obs: &mut [f32]) {
        let time_left = self.time_left();
        self.observer.observe(
            &self.net,
            &self.vehicles,
            self.ego,
            time_left,
            &mut self.rng,
            obs,
        );
    }

    /// `[rows, columns]` of the row-major observation matrix (a CNN's `algorithm.obs_shape`).
    pub fn observation_shape(&self) -> [usize; 2] {
        [self.observer.rows(), self.observer.columns()]
    }

    /// Policy steps until truncation: the first step at which the accumulated time reaches
    /// `duration`.
    fn steps_until_truncation(config: &IntersectionConfig) -> u32 {
        let (mut time, mut steps) = (0.0f64, 0u32);
        while time < f64::from(config.duration) {
            time += 1.0 / f64::from(config.policy_frequency);
            steps += 1;
        }
        steps
    }

    /// One simulation frame (steps 1–5 of the module docs).
    fn frame(&mut self, action: Option<MetaAction>) {
        let connected = self.config.neighbour_vehicles_connected_lanes;
        for i in 0..self.vehicles.len() {
            // a copy decides while the others are read as they were before this frame
            let mut v = self.vehicles[i];
            if v.is_ego() {
                let a = if i == self.ego { action } else { None };
                v.act_ego(&self.net, a, &self.config.action.target_speeds);
            } else {
                v.act_idm(&self.net, &self.vehicles, i, connected);
            }
            self.vehicles[i] = v;
        }
        self.road_steps += 1;
        if self.road_steps.is_multiple_of(self.regulation_period) {
            regulation::enforce_road_rules(&self.net, &mut self.vehicles, &mut self.predictions);
        }
        for v in self.vehicles.iter_mut() {
            v.step(&self.net, self.dt);
        }
        collision::handle_collisions(&mut self.vehicles, self.dt);
    }

    /// highway-env `_spawn_vehicle`: one try to place a car on a random access lane.
    fn spawn(
        &mut self,
        longitudinal: f64,
        position_deviation: f64,
        speed_deviation: f64,
        probability: f64,
        go_straight: bool,
    ) {
        if self.rng.gen::<f64>() > probability {
            return;
        }
        // np_random.choice(4, 2, replace=False): an origin, then one of the three other arms
        let origin = self.rng.gen_range(0..4usize);
        let other = self.rng.gen_range(0..3usize);
        let mut destination = if other >= origin { other + 1 } else { other };
        if go_straight {
            destination = (origin + 2) % 4;
        }
        let z_position: f64 = self.rng.sample(StandardNormal);
        let z_speed: f64 = self.rng.sample(StandardNormal);
        let s = longitudinal + SPAWN_OFFSET_M + z_position * position_deviation;
        let speed = SPAWN_SPEED_M_S + z_speed * speed_deviation;
        let lane = self.net.lane(Network::access_lane(origin));
        let position = lane.position(s, 0.0);
        let too_close = self.vehicles.iter().any(|v| {
            let (dx, dy) = (v.position[0] - position[0], v.position[1] - position[1]);
            (dx * dx + dy * dy).sqrt() < SPAWN_CLEARANCE_M
        });
        if too_close {
            return;
        }
        let driver = Driver::Idm {
            delta: 4.0,
            yielding: false,
        };
        let mut car = Vehicle::new(&self.net, position, lane.heading_at(s), speed, driver);
        car.plan_route_to(&self.net, road::outer(destination));
        let (lo, hi) = vehicle::IDM_DELTA_RANGE;
        car.driver = Driver::Idm {
            delta: self.rng.gen_range(lo..hi),
            yielding: false,
        };
        self.vehicles.push(car);
    }

    /// The ego at `s` on (o0, ir0) with `speed`, heading of the lane at `heading_s`, routed to
    /// `destination` (`_make_vehicles`; `MDPVehicle` takes the target closest to its speed).
    fn make_ego(&self, s: f64, heading_s: f64, speed: f64, destination: u8) -> Vehicle {
        let lane = self.net.lane(Network::access_lane(0));
        let speeds = &self.config.action.target_speeds;
        let speed_index = vehicle::speed_to_index(speed, speeds);
        let mut ego = Vehicle::new(
            &self.net,
            lane.position(s, 0.0),
            lane.heading_at(heading_s),
            speed,
            Driver::Ego { speed_index },
        );
        ego.target_speed = speeds[speed_index];
        ego.plan_route_to(&self.net, destination);
        let speed_index = vehicle::speed_to_index(lane.speed_limit, speeds);
        ego.driver = Driver::Ego { speed_index };
        ego.target_speed = speeds[speed_index];
        ego
    }

    /// highway-env `_make_vehicles`.
    fn populate(&mut self) {
        let n = self.config.initial_vehicle_count as usize;
        for t in 0..n.saturating_sub(1) {
            // np.linspace(0, 80, n)[t]
            let s = t as f64 * (INITIAL_SPAWN_SPAN_M / (n - 1) as f64);
            self.spawn(s, 1.0, 1.0, INITIAL_SPAWN_PROBABILITY, false);
        }
        for _ in 0..WARM_UP_SECONDS * self.config.simulation_frequency {
            self.frame(None);
        }
        self.spawn(CHALLENGER_S_M, 0.1, 0.0, 1.0, true);
        let destination = match self.config.destination_node() {
            Some(d) => d,
            None => road::outer(1 + self.rng.gen_range(0..3usize)),
        };
        let z: f64 = self.rng.sample(StandardNormal);
        let s = EGO_START_S_M + EGO_START_S_SCALE_M * (1.0 + z);
        let ego = self.make_ego(s, EGO_START_S_M, SPEED_LIMIT, destination);
        let start = ego.position;
        self.vehicles.retain(|v| {
            let (dx, dy) = (v.position[0] - start[0], v.position[1] - start[1]);
            (dx * dx + dy * dy).sqrt() >= EGO_CLEARANCE_M
        });
        self.vehicles.push(ego);
        self.ego = self.vehicles.len() - 1;
        self.others_after_reset = self.vehicles.len() - 1;
        self.ego_start_s = s;
    }

    /// The ego's reward terms now.
    pub fn reward_terms(&self) -> RewardTerms {
        let ego = self.ego();
        let lane = self.net.lane(ego.lane);
        let (s, lateral) = lane.local_coordinates(ego.position);
        let [lo, hi] = self.config.reward_speed_range;
        RewardTerms {
            collision: f64::from(u8::from(ego.crashed)),
            high_speed: ((ego.speed - lo) * (1.0 - 0.0) / (hi - lo)).clamp(0.0, 1.0),
            arrived: f64::from(u8::from(Network::is_exit(ego.lane) && s >= ARRIVED_S_M)),
            on_road: f64::from(u8::from(lane.on_lane(s, lateral, 0.0))),
        }
    }

    fn reward(&self, t: &RewardTerms) -> f64 {
        let c = &self.config;
        let mut r = c.collision_reward * t.collision
            + c.high_speed_reward * t.high_speed
            + c.arrived_reward * t.arrived;
        if t.arrived > 0.0 {
            r = c.arrived_reward;
        }
        r *= t.on_road;
        if c.normalize_reward {
            r = (r - c.collision_reward) / (c.arrived_reward - c.collision_reward);
        }
        r
    }

    fn info(&self, t: &RewardTerms) -> Info {
        Info {
            success: t.arrived > 0.0,
            crashed: self.ego().crashed,
            time_limit: false,
            values: vec![
                ("speed", self.ego().speed),
                ("collision_reward", t.collision),
                ("high_speed_reward", t.high_speed),
                ("arrived_reward", t.arrived),
                ("on_road_reward", t.on_road),
            ],
        }
    }

    /// The meta-action an action stands for, or why it is refused.
    pub fn parse_action(&self, action: &[f32]) -> Result<MetaAction, EnvError> {
        let n = self.actions.len();
        let expected = || {
            let names: Vec<String> = self
                .config
                .action_names()
                .iter()
                .enumerate()
                .map(|(i, a)| format!("{i} {a}"))
                .collect();
            format!("an integer in 0..={} ({})", n - 1, names.join(", "))
        };
        if action.len() != 1 {
            return Err(EnvError::Action(format!(
                "length {}, expected 1 (one integer-valued number: {})",
                action.len(),
                expected()
            )));
        }
        check_finite(action)?;
        let a = action[0];
        if a.fract() != 0.0 || a < 0.0 || a >= n as f32 {
            return Err(EnvError::Action(format!(
                "value {a}, expected {}",
                expected()
            )));
        }
        Ok(self.actions[a as usize])
    }

    /// One policy step, calling `on_frame` after every simulation frame (for rendering).
    pub fn step_with_frames(
        &mut self,
        action: &[f32],
        obs: &mut [f32],
        mut on_frame: impl FnMut(&Self),
    ) -> Result<Step, EnvError> {
        let meta = self.parse_action(action)?;
        self.steps += 1;
        self.time_s += 1.0 / f64::from(self.config.policy_frequency);
        for f in 0..self.frames {
            self.frame((f == 0).then_some(meta));
            on_frame(self);
        }
        self.observe(obs);
        let terms = self.reward_terms();
        let reward = self.reward(&terms);
        let offroad = self.config.offroad_terminal && terms.on_road == 0.0;
        let mut terminated = terms.collision > 0.0 || terms.arrived > 0.0 || offroad;
        let time_limit = self.time_s >= f64::from(self.config.duration);
        let mut truncated = time_limit;
        if self.config.time_limit_terminal {
            terminated |= truncated;
            truncated = false;
        }
        let info = Info {
            time_limit,
            ..self.info(&terms)
        };
        self.clear_vehicles();
        let seen = self.vehicles.len();
        self.spawn(0.0, 1.0, 1.0, self.config.spawn_probability, false);
        self.spawned_unseen = self.vehicles.len() - seen;
        Ok(Step {
            reward,
            terminated,
            truncated,
            info,
        })
    }

    /// highway-env `_clear_vehicles`: other cars near the end of an exit lane leave.
    fn clear_vehicles(&mut self) {
        let net = &self.net;
        self.vehicles.retain(|v| {
            if v.is_ego() {
                return true;
            }
            let lane = net.lane(v.lane);
            !(Network::is_exit(v.lane)
                && lane.local_coordinates(v.position).0 >= lane.length - CLEAR_BEFORE_END_M)
        });
        self.ego = self
            .vehicles
            .iter()
            .position(Vehicle::is_ego)
            .expect("the ego stays");
    }

    fn reset_info(&self) -> Info {
        let mut info = self.info(&self.reward_terms());
        info.success = false;
        info.values
            .push((RESET_VALUES[0], self.others_after_reset as f64));
        info.values.push((RESET_VALUES[1], self.ego_start_s));
        info
    }

    /// Places the ego alone at `s` on (o0, ir0) with `speed` and `target_speed`.
    fn set_ego_alone(&mut self, s: f64, speed: f64, target_speed: f64) -> Result<(), EnvError> {
        if !(0.0..=road::ACCESS_LENGTH_M).contains(&s) {
            return Err(EnvError::State(format!(
                "ego s {s}, expected a position on the 100 m access lane, 0..=100"
            )));
        }
        let speeds = &self.config.action.target_speeds;
        let Some(speed_index) = speeds.iter().position(|&t| t == target_speed) else {
            return Err(EnvError::State(format!(
                "ego target speed {target_speed}, expected one of action.target_speeds {speeds:?}"
            )));
        };
        let destination = self.config.destination_node().unwrap_or(1);
        let mut ego = self.make_ego(s, s, speed, destination);
        ego.driver = Driver::Ego { speed_index };
        ego.target_speed = target_speed;
        self.vehicles.clear();
        self.vehicles.push(ego);
        self.ego = 0;
        // as after a reset's warm-up
        self.road_steps = u64::from(WARM_UP_SECONDS * self.config.simulation_frequency);
        Ok(())
    }

    fn set_full_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        let bad = |what: String| Err(EnvError::State(what));
        let count = state[1];
        if count.fract() != 0.0 || !(1.0..=1000.0).contains(&count) {
            return bad(format!(
                "element 1 (vehicle count) is {count}, expected an integer in 1..=1000"
            ));
        }
        let count = count as usize;
        let expected_len = STATE_HEADER_LEN + count * VEHICLE_STATE_LEN;
        if state.len() != expected_len {
            return bad(format!("length {}, expected {expected_len} ({STATE_HEADER_LEN} + {count} vehicles × {VEHICLE_STATE_LEN})", state.len()));
        }
        let integer = |i: usize, lo: f64, hi: f64, what: &str| -> Result<usize, EnvError> {
            let v = state[i];
            if v.fract() != 0.0 || v < lo || v > hi {
                return Err(EnvError::State(format!(
                    "element {i} ({what}) is {v}, expected an integer in {lo}..={hi}"
                )));
            }
            Ok(v as usize)
        };
        let road_steps = integer(0, 0.0, 1e15, "road steps")? as u64;
        let ego = integer(2, 0.0, (count - 1) as f64, "ego index")?;
        let lane_max = (LANE_COUNT - 1) as f64;
        let speeds = &self.config.action.target_speeds;
        let mut vehicles = Vec::with_capacity(count);
        for k in 0..count {
            let b = STATE_HEADER_LEN + k * VEHICLE_STATE_LEN;
            let r = &state[b..b + VEHICLE_STATE_LEN];
            let flag = |i: usize, what: &str| {
                integer(b + i, 0.0, 1.0, &format!("vehicle {k} {what}")).map(|v| v == 1)
            };
            let is_ego = integer(
                b + 11,
                0.0,
                1.0,
                &format!("vehicle {k} driver (0 ego, 1 IDM)"),
            )? == 0;
            if is_ego != (k == ego) {
                return bad(format!("vehicle {k}: driver {}, but the ego index is {ego} (exactly one ego, at that index)", r[11]));
            }
            let driver = if is_ego {
                let speed_index = integer(
                    b + 12,
                    0.0,
                    (speeds.len() - 1) as f64,
                    &format!("vehicle {k} speed index"),
                )?;
                Driver::Ego { speed_index }
            } else {
                if r[12].is_nan() || r[12] <= 0.0 {
                    return bad(format!(
                        "element {} (vehicle {k} IDM delta) is {}, expected a number > 0",
                        b + 12,
                        r[12]
                    ));
                }
                Driver::Idm {
                    delta: r[12],
                    yielding: flag(13, "yielding")?,
                }
            };
            let target_lane =
                integer(b + 14, 0.0, lane_max, &format!("vehicle {k} target lane"))? as LaneId;
            let route_len = integer(
                b + 15,
                1.0,
                MAX_ROUTE_LEN as f64,
                &format!("vehicle {k} route length"),
            )?;
            let route_head = integer(
                b + 16,
                0.0,
                route_len as f64,
                &format!("vehicle {k} route head"),
            )?;
            let mut lanes = [0 as LaneId; MAX_ROUTE_LEN];
            for (i, lane) in lanes.iter_mut().enumerate().take(route_len) {
                *lane = integer(
                    b + 17 + i,
                    0.0,
                    lane_max,
                    &format!("vehicle {k} route lane {i}"),
                )? as LaneId;
            }
            let position = [r[0], r[1]];
            let mut v = Vehicle::new(&self.net, position, r[2], r[3], driver);
            v.target_speed = r[4];
            v.set_steering(r[5]);
            v.acceleration = r[6];
            v.crashed = flag(7, "crashed")?;
            v.impact = flag(8, "has impact")?.then_some([r[9], r[10]]);
            v.target_lane = target_lane;
            v.route = Route {
                lanes,
                len: route_len as u8,
                head: route_head as u8,
            };
            vehicles.push(v);
        }
        self.vehicles = vehicles;
        self.ego = ego;
        self.road_steps = road_steps;
        Ok(())
    }
}

/// The lane speed limit the ego starts at.
const SPEED_LIMIT: f64 = road::SPEED_LIMIT_M_S;

impl Default for Intersection {
    fn default() -> Self {
        Self::new(IntersectionConfig::default()).expect("the default config is valid")
    }
}

impl Env for Intersection {
    fn id(&self) -> &'static str {
        INTERSECTION_ID
    }

    fn observation_space(&self) -> Space {
        let dim = self.observer.dim();
        Space::Box {
            low: vec![f32::NEG_INFINITY; dim],
            high: vec![f32::INFINITY; dim],
        }
    }

    fn action_space(&self) -> Space {
        Space::Discrete(self.actions.len())
    }

    fn action_names(&self) -> &'static [&'static str] {
        self.config.action_names()
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Info {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.vehicles.clear();
        self.road_steps = 0;
        self.steps = 0;
        self.time_s = 0.0;
        self.populate();
        self.observe(obs);
        self.spawned_unseen = 0;
        self.reset_info()
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Step, EnvError> {
        self.step_with_frames(action, obs, |_| {})
    }

    /// `[road_steps, vehicle_count, ego_index]`, then per vehicle in list order
    /// ([`VEHICLE_STATE_LEN`] values): `x, y, heading, speed, target_speed, steering,
    /// acceleration, crashed, has_impact, impact_x, impact_y, driver (0 ego, 1 IDM),
    /// speed_index (ego) or delta (IDM), yielding, target_lane, route_len, route_head,
    /// route lanes ×6 (−1 unused)`. Lane ids are positions in the 20-lane graph order
    /// ([`road::Network`]). The current lane is not stored: it is recomputed from the position
    /// and heading. The step counter and the RNG are not part of the state.
    fn state(&self) -> Vec<f64> {
        let mut s = Vec::with_capacity(STATE_HEADER_LEN + self.vehicles.len() * VEHICLE_STATE_LEN);
        s.extend([
            self.road_steps as f64,
            self.vehicles.len() as f64,
            self.ego as f64,
        ]);
        for v in &self.vehicles {
            let (driver, param, yielding) = match v.driver {
                Driver::Ego { speed_index } => (0.0, speed_index as f64, false),
                Driver::Idm { delta, yielding } => (1.0, delta, yielding),
            };
            let impact = v.impact.unwrap_or([0.0; 2]);
            let flag = |b: bool| f64::from(u8::from(b));
            s.extend([
                v.position[0],
                v.position[1],
                v.heading(),
                v.speed,
                v.target_speed,
                v.steering(),
                v.acceleration,
                flag(v.crashed),
                flag(v.impact.is_some()),
                impact[0],
                impact[1],
                driver,
                param,
                flag(yielding),
                f64::from(v.target_lane),
                f64::from(v.route.len),
                f64::from(v.route.head),
            ]);
            for i in 0..MAX_ROUTE_LEN {
                s.push(if i < v.route.len as usize {
                    f64::from(v.route.lanes[i])
                } else {
                    -1.0
                });
            }
        }
        s
    }

    /// Either the full state of [`Env::state`], or the short form `[s, speed, target_speed]`:
    /// the ego alone at `s` on (o0, ir0), heading along it, routed to the configured destination
    /// (o1 when random), the road step counter as after a reset's warm-up. The step counter
    /// restarts at 0.
    fn set_state(&mut self, state: &[f64], obs: &mut [f32]) -> Result<(), EnvError> {
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(EnvError::State(format!(
                "element {i} is {}, expected a finite number",
                state[i]
            )));
        }
        match state.len() {
            3 => self.set_ego_alone(state[0], state[1], state[2])?,
            n if n >= STATE_HEADER_LEN + VEHICLE_STATE_LEN => self.set_full_state(state)?,
            n => {
                return Err(EnvError::State(format!(
                    "length {n}, expected 3 ([s, speed, target_speed] of the ego alone) or {STATE_HEADER_LEN} + {VEHICLE_STATE_LEN}·vehicles (the full state)"
                )))
            }
        }
        self.steps = 0;
        self.time_s = 0.0;
        self.observe(obs);
        Ok(())
    }

    /// About `duration · policy_frequency` steps (13 by default).
    fn max_episode_steps(&self) -> u32 {
        Self::steps_until_truncation(&self.config)
    }
}

#[cfg(test)]
mod tests;
