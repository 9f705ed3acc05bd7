//! Vehicles of highway-env 1.12.1: the kinematic bicycle (`Vehicle.step`), the low-level
//! controllers (`ControlledVehicle`), the ego's discrete target speeds (`MDPVehicle`) and the
//! other cars' IDM (`IDMVehicle`). MOBIL is left out: every road here has one lane, so it never
//! proposes a lane change.

use std::f64::consts::PI;

use super::road::{
    not_zero, wrap_to_pi, LaneId, Network, NodeId, LANE_VEHICLE_LENGTH_M, MAX_ROUTE_LEN,
};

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
/// tan(π/3) as f64 evaluates it (`math.tan(math.pi / 3)`).
const TAN_MAX_STEERING: f64 = 1.732_050_807_568_876_7;

// IDMVehicle after IntersectionEnv._make_vehicles: COMFORT_ACC_MAX 6, COMFORT_ACC_MIN −3,
// DISTANCE_WANTED 7 (the library's defaults 3, −5 and 10 are overwritten at every reset);
// TIME_WANTED 1.5 s and ACC_MAX 6 unchanged.
const IDM_COMFORT_ACC_MAX: f64 = 6.0;
const IDM_COMFORT_ACC_MIN: f64 = -3.0;
const IDM_DISTANCE_WANTED_M: f64 = 7.0;
const IDM_TIME_WANTED_S: f64 = 1.5;
pub(super) const IDM_ACC_MAX: f64 = 6.0;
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
    /// Set through [`Vehicle::set_heading`], which keeps `direction` in step.
    heading: f64,
    /// `(cos h, sin h)`, computed once per heading change.
    direction: [f64; 2],
    pub speed: f64,
    /// The steering of the next kinematic step (highway-env `vehicle.action["steering"]`), kept
    /// as tan δ: the bicycle model only uses tan δ, and the controller yields it without a
    /// tan/atan pair. [`Vehicle::steering`] gives the angle.
    pub tan_steering: f64,
    /// The acceleration of the next kinematic step.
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
    pub fn new(
        net: &Network,
        position: [f64; 2],
        heading: f64,
        speed: f64,
        driver: Driver,
    ) -> Vehicle {
        let lane = net.closest_lane(position, heading, 0);
        let (sin, cos) = heading.sin_cos();
        Vehicle {
            position,
            heading,
            direction: [cos, sin],
            speed,
            tan_steering: 0.0,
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
    pub fn heading(&self) -> f64 {
        self.heading
    }

    pub fn set_heading(&mut self, heading: f64) {
        self.heading = heading;
        let (sin, cos) = heading.sin_cos();
        self.direction = [cos, sin];
    }

    #[inline]
    pub fn direction(&self) -> [f64; 2] {
        self.direction
    }

    /// The steering angle δ (rad).
    pub fn steering(&self) -> f64 {
        self.tan_steering.atan()
    }

    pub fn set_steering(&mut self, steering: f64) {
        self.tan_steering = steering.tan();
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

    /// highway-env `follow_road`: past the end of the target lane (s > length − 2.5), take the
    /// next one. Returns the position's (s, lateral) on the target lane, for the steering.
    fn follow_road(&mut self, net: &Network) -> (f64, f64) {
        let lane = net.lane(self.target_lane);
        let coordinates = lane.local_coordinates(self.position);
        if coordinates.0 > lane.length - LANE_VEHICLE_LENGTH_M / 2.0 {
            self.target_lane = self.next_lane(net);
            return net.lane(self.target_lane).local_coordinates(self.position);
        }
        coordinates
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

    /// highway-env `steering_control` from the (s, lateral) on the target lane: lateral
    /// P-control → heading reference → heading rate → slip angle β → steering δ =
    /// atan(2·tan β), clipped to ±π/3. Returns tan δ (= 2·sin β / cos β unclipped).
    fn steering_control(&self, net: &Network, (s, lateral): (f64, f64)) -> f64 {
        let lane = net.lane(self.target_lane);
        let future_heading = lane.heading_at(s + self.speed * TAU_PURSUIT_S);
        // one division by the speed serves both conversions
        let inverse_speed = 1.0 / not_zero(self.speed);
        let lateral_speed_command = -KP_LATERAL * lateral;
        let heading_command = (lateral_speed_command * inverse_speed)
            .clamp(-1.0, 1.0)
            .asin();
        let heading_ref = future_heading + heading_command.clamp(-PI / 4.0, PI / 4.0);
        let heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - self.heading);
        let sin_slip = (LENGTH_M / 2.0 * inverse_speed * heading_rate_command).clamp(-1.0, 1.0);
        let tan_steering = 2.0 * sin_slip / (1.0 - sin_slip * sin_slip).sqrt();
        tan_steering.clamp(-TAN_MAX_STEERING, TAN_MAX_STEERING)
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
        let coordinates = self.follow_road(net);
        self.tan_steering = self.steering_control(net, coordinates);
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
        let coordinates = self.follow_road(net);
        self.tan_steering = self.steering_control(net, coordinates);
        let free = self.idm_free_road(net);
        let front = front_vehicle(net, others, me, self.position, self.lane, connected);
        let mut a = free - self.idm_interaction(net, front.map(|j| &others[j]));
        if self.lane != self.target_lane {
            let target_front =
                front_vehicle(net, others, me, self.position, self.target_lane, connected);
            if target_front != front {
                a = a.min(free - self.idm_interaction(net, target_front.map(|j| &others[j])));
            }
        }
        self.acceleration = a.clamp(-IDM_ACC_MAX, IDM_ACC_MAX);
    }

    /// highway-env `IDMVehicle.acceleration` (before act's clip): the free-road term minus the
    /// interaction with `front`.
    pub fn idm_acceleration(&self, net: &Network, front: Option<&Vehicle>) -> f64 {
        self.idm_free_road(net) - self.idm_interaction(net, front)
    }

    /// `A·[1 − (max(v, 0)/v0)^δ]`, v0 the target speed clipped to [0, the lane's speed limit].
    fn idm_free_road(&self, net: &Network) -> f64 {
        let delta = match self.driver {
            Driver::Idm { delta, .. } => delta,
            Driver::Ego { .. } => 4.0,
        };
        let target = self
            .target_speed
            .clamp(0.0, net.lane(self.lane).speed_limit);
        IDM_COMFORT_ACC_MAX * (1.0 - (self.speed.max(0.0) / not_zero(target).abs()).powf(delta))
    }

    /// `A·(d*/d)²`, the distance d measured centre to centre along the current lane.
    fn idm_interaction(&self, net: &Network, front: Option<&Vehicle>) -> f64 {
        let Some(front) = front else {
            return 0.0;
        };
        let lane = net.lane(self.lane);
        let d = lane.local_coordinates(front.position).0 - lane.local_coordinates(self.position).0;
        IDM_COMFORT_ACC_MAX * (self.desired_gap(front) / not_zero(d)).powi(2)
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
    /// frame, β = atan(tan δ / 2)), a pending impact, and the new closest lane.
    pub fn step(&mut self, net: &Network, dt: f64) {
        if self.crashed {
            self.tan_steering = 0.0;
            self.acceleration = -self.speed;
        }
        if self.speed > MAX_SPEED_M_S {
            self.acceleration = self.acceleration.min(MAX_SPEED_M_S - self.speed);
        } else if self.speed < MIN_SPEED_M_S {
            self.acceleration = self.acceleration.max(MIN_SPEED_M_S - self.speed);
        }
        // cos β and sin β from tan β = tan δ / 2, and the direction of h + β by rotation
        let tan_beta = 0.5 * self.tan_steering;
        let cos_beta = 1.0 / (1.0 + tan_beta * tan_beta).sqrt();
        let sin_beta = tan_beta * cos_beta;
        let [c, s] = self.direction;
        let (cos_hb, sin_hb) = (c * cos_beta - s * sin_beta, s * cos_beta + c * sin_beta);
        self.position[0] += self.speed * cos_hb * dt;
        self.position[1] += self.speed * sin_hb * dt;
        if let Some(impact) = self.impact.take() {
            self.position[0] += impact[0];
            self.position[1] += impact[1];
            self.crashed = true;
        }
        let heading = self.heading + self.speed * sin_beta / (LENGTH_M / 2.0) * dt;
        // stopped, crashed or straight-steered vehicles keep their direction as it is
        if heading != self.heading {
            self.set_heading(heading);
        }
        self.speed += self.acceleration * dt;
        self.lane = net.closest_lane(self.position, self.heading, self.lane);
    }
}

/// `MDPVehicle.speed_to_index`: the index of the closest target speed, assuming uniform spacing
/// (numpy's round: half to even).
pub fn speed_to_index(speed: f64, target_speeds: &[f64]) -> usize {
    let n = target_speeds.len();
    let x = (speed - target_speeds[0]) / (target_speeds[n - 1] - target_speeds[0]);
    (x * (n - 1) as f64)
        .round_ties_even()
        .clamp(0.0, (n - 1) as f64) as usize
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
