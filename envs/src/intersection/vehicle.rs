//! Vehicles of highway-env 1.12.1: the kinematic bicycle (`Vehicle.step`), the low-level
//! controllers (`ControlledVehicle`), the ego's discrete target speeds (`MDPVehicle`) and the
//! other cars' IDM (`IDMVehicle`). MOBIL is left out: every road here has one lane, so it never
//! proposes a lane change.

use std::f64::consts::PI;

use super::road::{not_zero, wrap_to_pi, LaneId, Network, NodeId, MAX_ROUTE_LEN};

/// highway-env `Vehicle.LENGTH`, `Vehicle.WIDTH`.
pub const LENGTH_M: f64 = 5.0;
pub const WIDTH_M: f64 = 2.0;
/// highway-env `Vehicle.MAX_SPEED`, `MIN_SPEED`: the acceleration is limited to push the speed
/// back into this range.
pub const MAX_SPEED_M_S: f64 = 40.0;
pub const MIN_SPEED_M_S: f64 = -40.0;

// ControlledVehicle: TAU_ACC 0.6 s, TAU_HEADING 0.2 s, TAU_LATERAL 0.6 s, TAU_PURSUIT = 0.5·TAU_HEADING
const KP_A: f64 = 1.0 / 0.6;
const KP_HEADING: f64 = 1.0 / 0.2;
const KP_LATERAL: f64 = 1.0 / 0.6;
const TAU_PURSUIT_S: f64 = 0.5 * 0.2;
/// ControlledVehicle.MAX_STEERING_ANGLE.
pub const MAX_STEERING_RAD: f64 = PI / 3.0;

// IDMVehicle after IntersectionEnv._make_vehicles: COMFORT_ACC_MAX 6, COMFORT_ACC_MIN −3,
// DISTANCE_WANTED 7 (the library's defaults 3, −5 and 10 are overwritten at every reset);
// TIME_WANTED 1.5 s and ACC_MAX 6 unchanged.
const IDM_COMFORT_ACC_MAX: f64 = 6.0;
const IDM_COMFORT_ACC_MIN: f64 = -3.0;
const IDM_DISTANCE_WANTED_M: f64 = 7.0;
const IDM_TIME_WANTED_S: f64 = 1.5;
const IDM_ACC_MAX: f64 = 6.0;
/// IDMVehicle.DELTA_RANGE: `randomize_behavior` draws the exponent uniformly from it.
pub const IDM_DELTA_RANGE: (f64, f64) = (3.5, 4.5);
/// Margin of the front-vehicle search around the lane (`on_lane(margin=1)`).
const NEIGHBOUR_LANE_MARGIN_M: f64 = 1.0;

/// A planned route: lanes in order; those before `head` have been driven (highway-env pops them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Route {
    pub lanes: [LaneId; MAX_ROUTE_LEN],
    pub len: u8,
    pub head: u8,
}

impl Route {
    pub fn new(lanes: &[LaneId]) -> Route {
        let mut r = Route {
            lanes: [0; MAX_ROUTE_LEN],
            len: lanes.len().min(MAX_ROUTE_LEN) as u8,
            head: 0,
        };
        r.lanes[..r.len as usize].copy_from_slice(&lanes[..r.len as usize]);
        r
    }

    /// The lanes still ahead, the current one first.
    pub fn remaining(&self) -> &[LaneId] {
        &self.lanes[self.head as usize..self.len as usize]
    }
}

/// Who decides a vehicle's targets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Driver {
    /// The controlled `MDPVehicle`: target speed from the discrete set; it never yields.
    Ego { speed_index: usize },
    /// An `IDMVehicle` with its own velocity exponent; `yielding` while the regulation holds it.
    Idm { delta: f64, yielding: bool },
}

/// A high-level action of `DiscreteMetaAction`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MetaAction {
    LaneLeft,
    Idle,
    LaneRight,
    Faster,
    Slower,
}

impl MetaAction {
    pub fn name(self) -> &'static str {
        match self {
            MetaAction::LaneLeft => "LANE_LEFT",
            MetaAction::Idle => "IDLE",
            MetaAction::LaneRight => "LANE_RIGHT",
            MetaAction::Faster => "FASTER",
            MetaAction::Slower => "SLOWER",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vehicle {
    pub position: [f64; 2],
    pub heading: f64,
    pub speed: f64,
    /// The action applied by the next kinematic step (highway-env `vehicle.action`).
    pub steering: f64,
    pub acceleration: f64,
    pub target_speed: f64,
    /// The closest lane, recomputed after every kinematic step.
    pub lane: LaneId,
    /// The lane the steering follows.
    pub target_lane: LaneId,
    pub route: Route,
    pub crashed: bool,
    /// Half the minimum translation of a collision expected within the next frame; applied
    /// (and the vehicle marked crashed) at the next kinematic step.
    pub impact: Option<[f64; 2]>,
    pub driver: Driver,
}

impl Vehicle {
    /// A vehicle on its closest lane, following it, with `target_speed = speed`
    /// (`ControlledVehicle.__init__`) and a route of that lane alone.
    pub fn new(net: &Network, position: [f64; 2], heading: f64, speed: f64, driver: Driver) -> Vehicle {
        let lane = net.closest_lane(position, heading, 0);
        Vehicle {
            position,
            heading,
            speed,
            steering: 0.0,
            acceleration: 0.0,
            target_speed: speed,
            lane,
            target_lane: lane,
            route: Route::new(&[lane]),
            crashed: false,
            impact: None,
            driver,
        }
    }

    pub fn is_ego(&self) -> bool {
        matches!(self.driver, Driver::Ego { .. })
    }

    #[inline]
    pub fn direction(&self) -> [f64; 2] {
        let (s, c) = self.heading.sin_cos();
        [c, s]
    }

    /// `speed · (cos h, sin h)`: highway-env's velocity has no slip angle.
    #[inline]
    pub fn velocity(&self) -> [f64; 2] {
        let d = self.direction();
        [self.speed * d[0], self.speed * d[1]]
    }

    /// highway-env `plan_route_to`: the current lane, then the shortest path from its end node.
    pub fn plan_route_to(&mut self, net: &Network, destination: NodeId) {
        let mut lanes = vec![self.lane];
        if let Some(path) = net.shortest_path(net.lane(self.lane).to, destination) {
            lanes.extend(path);
        }
        self.route = Route::new(&lanes);
    }

    /// highway-env `follow_road`: past the end of the target lane, take the next one.
    fn follow_road(&mut self, net: &Network) {
        if net.lane(self.target_lane).after_end(self.position) {
            self.target_lane = self.next_lane(net);
        }
    }

    /// highway-env `RoadNetwork.next_lane` for single-lane roads: the route's next lane if it
    /// starts where the current one ends, else the outgoing lane closest to the projection of
    /// the position on the current lane, else the current lane (a dead end).
    fn next_lane(&mut self, net: &Network) -> LaneId {
        let current = net.lane(self.target_lane);
        if let Some(&head) = self.route.remaining().first() {
            if head == self.target_lane {
                self.route.head += 1;
            }
            if let Some(&next) = self.route.remaining().first() {
                if net.lane(next).from == current.to {
                    return next;
                }
            }
        }
        let (s, _) = current.local_coordinates(self.position);
        let projected = current.position(s, 0.0);
        let mut best: Option<(f64, LaneId)> = None;
        for &l in net.successors(current.to) {
            let d = net.lane(l).distance(projected);
            if best.is_none_or(|(b, _)| d < b) {
                best = Some((d, l));
            }
        }
        best.map_or(self.target_lane, |(_, l)| l)
    }

    /// highway-env `steering_control`: lateral P-control → heading reference → heading rate →
    /// steering angle, clipped to ±π/3.
    fn steering_control(&self, net: &Network) -> f64 {
        let lane = net.lane(self.target_lane);
        let (s, lateral) = lane.local_coordinates(self.position);
        let future_heading = lane.heading_at(s + self.speed * TAU_PURSUIT_S);
        let lateral_speed_command = -KP_LATERAL * lateral;
        let heading_command = (lateral_speed_command / not_zero(self.speed))
            .clamp(-1.0, 1.0)
            .asin();
        let heading_ref = future_heading + heading_command.clamp(-PI / 4.0, PI / 4.0);
        let heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - self.heading);
        let slip_angle = (LENGTH_M / 2.0 / not_zero(self.speed) * heading_rate_command)
            .clamp(-1.0, 1.0)
            .asin();
        (2.0 * slip_angle.tan())
            .atan()
            .clamp(-MAX_STEERING_RAD, MAX_STEERING_RAD)
    }

    /// `MDPVehicle.act` then `ControlledVehicle.act`: FASTER/SLOWER move the target one index
    /// from the one closest to the *current* speed; the lane changes find no other lane on these
    /// single-lane roads and act as IDLE. Then follow the road, steer, and track the target speed
    /// (the acceleration is not clipped).
    pub fn act_ego(&mut self, net: &Network, action: Option<MetaAction>, target_speeds: &[f64]) {
        if let Driver::Ego { speed_index } = &mut self.driver {
            let step: i64 = match action {
                Some(MetaAction::Faster) => 1,
                Some(MetaAction::Slower) => -1,
                _ => 0,
            };
            if step != 0 {
                let index = speed_to_index(self.speed, target_speeds) as i64 + step;
                *speed_index = index.clamp(0, target_speeds.len() as i64 - 1) as usize;
                self.target_speed = target_speeds[*speed_index];
            }
        }
        self.follow_road(net);
        self.steering = self.steering_control(net);
        self.acceleration = KP_A * (self.target_speed - self.speed);
    }

    /// `IDMVehicle.act`: crashed cars stop deciding. Otherwise follow the road, steer, and take
    /// the IDM acceleration behind the front vehicle on the current lane — and, while the current
    /// lane is not the target lane, the smaller of that and the one behind the front vehicle on
    /// the target lane — clipped to ±6.
    pub fn act_idm(&mut self, net: &Network, others: &[Vehicle], me: usize, connected: bool) {
        if self.crashed {
            return;
        }
        self.follow_road(net);
        self.steering = self.steering_control(net);
        let front = front_vehicle(net, others, me, self.position, self.lane, connected);
        let mut a = self.idm_acceleration(net, front.map(|j| &others[j]));
        if self.lane != self.target_lane {
            let front = front_vehicle(net, others, me, self.position, self.target_lane, connected);
            a = a.min(self.idm_acceleration(net, front.map(|j| &others[j])));
        }
        self.acceleration = a.clamp(-IDM_ACC_MAX, IDM_ACC_MAX);
    }

    /// highway-env `IDMVehicle.acceleration`, the distance measured centre to centre along the
    /// current lane and the target speed clipped to [0, speed limit].
    pub fn idm_acceleration(&self, net: &Network, front: Option<&Vehicle>) -> f64 {
        let delta = match self.driver {
            Driver::Idm { delta, .. } => delta,
            Driver::Ego { .. } => 4.0,
        };
        let lane = net.lane(self.lane);
        let target = self.target_speed.clamp(0.0, lane.speed_limit);
        let mut a = IDM_COMFORT_ACC_MAX
            * (1.0 - (self.speed.max(0.0) / not_zero(target).abs()).powf(delta));
        if let Some(front) = front {
            let d = lane.local_coordinates(front.position).0 - lane.local_coordinates(self.position).0;
            let gap = self.desired_gap(front);
            a -= IDM_COMFORT_ACC_MAX * (gap / not_zero(d)).powi(2);
        }
        a
    }

    /// highway-env `desired_gap` (projected): d0 + v·T + v·Δv / (2·√(a·b)).
    fn desired_gap(&self, front: &Vehicle) -> f64 {
        let ab = -IDM_COMFORT_ACC_MAX * IDM_COMFORT_ACC_MIN;
        let (v, vf, dir) = (self.velocity(), front.velocity(), self.direction());
        let dv = (v[0] - vf[0]) * dir[0] + (v[1] - vf[1]) * dir[1];
        IDM_DISTANCE_WANTED_M + self.speed * IDM_TIME_WANTED_S + self.speed * dv / (2.0 * ab.sqrt())
    }

    /// highway-env `Vehicle.step`: crashed vehicles steer 0 and brake with −v; the acceleration
    /// keeps the speed within ±40; then the bicycle model (each update from the values before the
    /// frame), a pending impact, and the new closest lane.
    pub fn step(&mut self, net: &Network, dt: f64) {
        if self.crashed {
            self.steering = 0.0;
            self.acceleration = -self.speed;
        }
        if self.speed > MAX_SPEED_M_S {
            self.acceleration = self.acceleration.min(MAX_SPEED_M_S - self.speed);
        } else if self.speed < MIN_SPEED_M_S {
            self.acceleration = self.acceleration.max(MIN_SPEED_M_S - self.speed);
        }
        let beta = (0.5 * self.steering.tan()).atan();
        let (sin, cos) = (self.heading + beta).sin_cos();
        self.position[0] += self.speed * cos * dt;
        self.position[1] += self.speed * sin * dt;
        if let Some(impact) = self.impact.take() {
            self.position[0] += impact[0];
            self.position[1] += impact[1];
            self.crashed = true;
        }
        self.heading += self.speed * beta.sin() / (LENGTH_M / 2.0) * dt;
        self.speed += self.acceleration * dt;
        self.lane = net.closest_lane(self.position, self.heading, self.lane);
    }
}

/// `MDPVehicle.speed_to_index`: the index of the closest target speed, assuming uniform spacing
/// (numpy's round: half to even).
pub fn speed_to_index(speed: f64, target_speeds: &[f64]) -> usize {
    let n = target_speeds.len();
    let x = (speed - target_speeds[0]) / (target_speeds[n - 1] - target_speeds[0]);
    (x * (n - 1) as f64).round_ties_even().clamp(0.0, (n - 1) as f64) as usize
}

/// highway-env `Road.neighbour_vehicles(v, lane)`, front side only: the vehicle with the smallest
/// s ≥ s_self among those within 1 m of the lane's edges and 5 m of its ends (the ego included);
/// a tie goes to the later one in the list. With `connected`, the lanes after and before it are
/// searched too, their s shifted by the lane lengths (highway-env's
/// `neighbour_vehicles_connected_lanes`).
pub fn front_vehicle(
    net: &Network,
    vehicles: &[Vehicle],
    me: usize,
    position: [f64; 2],
    lane_id: LaneId,
    connected: bool,
) -> Option<usize> {
    let lane = net.lane(lane_id);
    let s = lane.local_coordinates(position).0;
    let mut front: Option<(f64, usize)> = None;
    let mut consider = |s_v: f64, j: usize| {
        if s <= s_v && front.is_none_or(|(f, _)| s_v <= f) {
            front = Some((s_v, j));
        }
    };
    let half_width = super::road::LANE_WIDTH_M / 2.0 + NEIGHBOUR_LANE_MARGIN_M;
    for (j, v) in vehicles.iter().enumerate() {
        if j == me {
            continue;
        }
        if !connected {
            // the lateral test first: it spares the arc's atan2 for vehicles far from the lane
            if lane.lateral(v.position).abs() > half_width {
                continue;
            }
            let (s_v, lat_v) = lane.local_coordinates(v.position);
            if lane.on_lane(s_v, lat_v, NEIGHBOUR_LANE_MARGIN_M) {
                consider(s_v, j);
            }
            continue;
        }
        let (s_v, lat_v) = lane.local_coordinates(v.position);
        if lane.on_lane(s_v, lat_v, NEIGHBOUR_LANE_MARGIN_M) {
            consider(s_v, j);
            continue;
        }
        let next = net.successors(lane.to).iter().map(|&l| (l, lane.length));
        let prev = net
            .predecessors(lane.from)
            .map(|l| (l, -net.lane(l).length));
        for (l, offset) in next.chain(prev) {
            let other = net.lane(l);
            let (s_v, lat_v) = other.local_coordinates(v.position);
            if other.on_lane(s_v, lat_v, NEIGHBOUR_LANE_MARGIN_M) {
                consider(s_v + offset, j);
                break;
            }
        }
    }
    front.map(|(_, j)| j)
}
