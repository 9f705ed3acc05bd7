//! Right of way (highway-env `RegulatedRoad.enforce_road_rules`), run every
//! `int(simulation_frequency / 2)` road steps, after the vehicles decided and before they move.
//!
//! 1. Every yielding car is released: target speed = its lane's speed limit (YIELD_DURATION 0).
//! 2. For every pair i < j whose predicted rectangles (1.5·L × 0.9·W) meet within 2.75 s at
//!    constant speed along their routes, the car on the lower-priority lane yields (on a tie the
//!    one behind); only IDM cars yield — the ego never does, and a conflict the ego would lose
//!    stops nobody. The yielder's target speed becomes 0.

use super::road::Network;
use super::vehicle::{Driver, Vehicle, LENGTH_M, WIDTH_M};

/// `is_conflict_possible`: times `np.arange(0.25, 3, 0.25)`.
pub const PREDICTION_POINTS: usize = 11;
const PREDICTION_STEP_S: f64 = 0.25;

/// A predicted centre and heading.
pub type Pose = ([f64; 2], f64);

/// highway-env `ControlledVehicle.predict_trajectory_constant_speed`: s on the current lane plus
/// v·t, walked along the remaining route (or the current lane when the route is used up).
pub fn predict(net: &Network, v: &Vehicle, out: &mut [Pose; PREDICTION_POINTS]) {
    let s0 = net.lane(v.lane).local_coordinates(v.position).0;
    let current = [v.lane];
    let route = match v.route.remaining() {
        [] => &current[..],
        r => r,
    };
    for (k, pose) in out.iter_mut().enumerate() {
        let t = PREDICTION_STEP_S + k as f64 * PREDICTION_STEP_S;
        *pose = net.position_heading_along_route(route, s0 + v.speed * t);
    }
}

/// A vehicle's predicted poses and their bounding box.
#[derive(Debug, Clone, Copy, Default)]
pub struct Prediction {
    poses: [Pose; PREDICTION_POINTS],
    min: [f64; 2],
    max: [f64; 2],
}

impl Prediction {
    fn update_bounds(&mut self) {
        self.min = [f64::INFINITY; 2];
        self.max = [f64::NEG_INFINITY; 2];
        for (p, _) in &self.poses {
            for ((lo, hi), x) in self.min.iter_mut().zip(self.max.iter_mut()).zip(p) {
                *lo = lo.min(*x);
                *hi = hi.max(*x);
            }
        }
    }

    /// Whether the boxes come within `margin` of each other (else no two points can).
    fn bounds_within(&self, other: &Prediction, margin: f64) -> bool {
        (0..2).all(|k| self.min[k] - margin <= other.max[k] && other.min[k] - margin <= self.max[k])
    }
}

/// Releases the yielding cars, then assigns new yielders. `predictions` is scratch space.
pub fn enforce_road_rules(
    net: &Network,
    vehicles: &mut [Vehicle],
    predictions: &mut Vec<Prediction>,
) {
    for v in vehicles.iter_mut() {
        if let Driver::Idm { yielding, .. } = &mut v.driver {
            if *yielding {
                *yielding = false;
                v.target_speed = net.lane(v.lane).speed_limit;
            }
        }
    }
    // the predictions depend on position, speed, lane and route, none of which change here
    predictions.resize(vehicles.len(), Prediction::default());
    for (v, p) in vehicles.iter().zip(predictions.iter_mut()) {
        predict(net, v, &mut p.poses);
        p.update_bounds();
    }
    let n = vehicles.len();
    for i in 0..n.saturating_sub(1) {
        for j in i + 1..n {
            let (a, b) = (&predictions[i], &predictions[j]);
            // no two points within one length: the per-point pre-check would skip them all
            if !a.bounds_within(b, LENGTH_M) || !conflict_possible(&a.poses, &b.poses) {
                continue;
            }
            let yielder = if yields_first(net, &vehicles[i], &vehicles[j]) {
                i
            } else {
                j
            };
            let v = &mut vehicles[yielder];
            if let Driver::Idm { yielding, .. } = &mut v.driver {
                *yielding = true;
                v.target_speed = 0.0;
            }
        }
    }
}

/// highway-env `respect_priorities`: does v1 (rather than v2) yield?
fn yields_first(net: &Network, v1: &Vehicle, v2: &Vehicle) -> bool {
    let (p1, p2) = (net.lane(v1.lane).priority, net.lane(v2.lane).priority);
    if p1 != p2 {
        return p1 < p2;
    }
    let front_distance = |a: &Vehicle, b: &Vehicle| {
        let d = a.direction();
        d[0] * (b.position[0] - a.position[0]) + d[1] * (b.position[1] - a.position[1])
    };
    front_distance(v1, v2) > front_distance(v2, v1)
}

/// highway-env `is_conflict_possible`: any time point where the centres are within one vehicle
/// length and the enlarged rectangles touch.
pub fn conflict_possible(a: &[Pose; PREDICTION_POINTS], b: &[Pose; PREDICTION_POINTS]) -> bool {
    let (length, width) = (1.5 * LENGTH_M, 0.9 * WIDTH_M);
    a.iter().zip(b.iter()).any(|(&(pa, ha), &(pb, hb))| {
        let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
        (dx * dx + dy * dy).sqrt() <= LENGTH_M
            && rotated_rectangles_intersect((pa, length, width, ha), (pb, length, width, hb))
    })
}

/// (centre, length, width, angle).
pub type Rect = ([f64; 2], f64, f64, f64);

/// highway-env `utils.rotated_rectangles_intersect`: a corner, edge midpoint or centre of either
/// rectangle lies in the other.
pub fn rotated_rectangles_intersect(r1: Rect, r2: Rect) -> bool {
    has_corner_inside(r1, r2) || has_corner_inside(r2, r1)
}

fn has_corner_inside(r1: Rect, r2: Rect) -> bool {
    let (c1, l1, w1, a1) = r1;
    let (hl, hw) = (l1 / 2.0, w1 / 2.0);
    // corners, centre, then the edge midpoints, as `rect_corners(..., True, True)` lists them
    let points = [
        (-hl, -hw),
        (-hl, hw),
        (hl, hw),
        (hl, -hw),
        (0.0, 0.0),
        (-hl, 0.0),
        (hl, 0.0),
        (0.0, -hw),
        (0.0, hw),
    ];
    let (s, c) = a1.sin_cos();
    points.iter().any(|&(px, py)| {
        let p = [c * px - s * py + c1[0], s * px + c * py + c1[1]];
        point_in_rotated_rectangle(p, r2)
    })
}

/// highway-env `point_in_rotated_rectangle`. It rotates the offset by +angle (not −angle), so it
/// tests the rectangle mirrored about its own axis; kept as it is, since the regulation's
/// decisions depend on it (the two agree for headings that are multiples of π/2).
fn point_in_rotated_rectangle(p: [f64; 2], rect: Rect) -> bool {
    let (centre, length, width, angle) = rect;
    let (s, c) = angle.sin_cos();
    let d = [p[0] - centre[0], p[1] - centre[1]];
    let ru = [c * d[0] - s * d[1], s * d[0] + c * d[1]];
    -length / 2.0 <= ru[0] && ru[0] <= length / 2.0 && -width / 2.0 <= ru[1] && ru[1] <= width / 2.0
}
