//! The road network of highway-env's `intersection-v0` (`IntersectionEnv._make_road`): 20
//! single-lane roads around a four-way crossing, their geometry, priorities and routes.
//!
//! Nodes: `o{k}` outer, `ir{k}` inner on the entry side, `il{k}` inner on the exit side, for
//! k = 0 south, 1 west, 2 north, 3 east. World frame: x east, y north (rendering flips y).
//! The arithmetic follows highway-env's expressions in the same order, so that lanes, local
//! coordinates and headings agree with it to rounding.

use std::f64::consts::PI;

/// Lane width (highway-env `AbstractLane.DEFAULT_WIDTH`).
pub const LANE_WIDTH_M: f64 = 4.0;
/// Vehicle length used by the lane tests `on_lane` and `after_end` (`AbstractLane.VEHICLE_LENGTH`).
pub const LANE_VEHICLE_LENGTH_M: f64 = 5.0;
/// `_make_road`: right-turn radius = width + 5, left-turn radius = that + width.
pub const RIGHT_TURN_RADIUS_M: f64 = LANE_WIDTH_M + 5.0;
pub const LEFT_TURN_RADIUS_M: f64 = RIGHT_TURN_RADIUS_M + LANE_WIDTH_M;
/// `_make_road`: distance from the centre to where the access lanes end.
pub const OUTER_DISTANCE_M: f64 = RIGHT_TURN_RADIUS_M + LANE_WIDTH_M / 2.0;
/// `_make_road`: access and exit lane length.
pub const ACCESS_LENGTH_M: f64 = 50.0 + 50.0;
/// Every lane's speed limit (m/s).
pub const SPEED_LIMIT_M_S: f64 = 10.0;
/// Number of lanes (5 per corner).
pub const LANE_COUNT: usize = 20;
/// Number of nodes: o0..o3, ir0..ir3, il0..il3.
pub const NODE_COUNT: usize = 12;
/// The longest route a vehicle can plan here (a U-turn over the far end: 6 lanes).
pub const MAX_ROUTE_LEN: usize = 6;

/// A lane id: the position of the lane in highway-env's graph iteration order.
pub type LaneId = u8;
/// A node id: o_k = k, ir_k = 4 + k, il_k = 8 + k.
pub type NodeId = u8;

pub fn outer(k: usize) -> NodeId {
    (k % 4) as NodeId
}
pub fn inner_entry(k: usize) -> NodeId {
    (4 + k % 4) as NodeId
}
pub fn inner_exit(k: usize) -> NodeId {
    (8 + k % 4) as NodeId
}

/// `o0`, `ir2`, `il3`, …
pub fn node_name(n: NodeId) -> String {
    let (prefix, k) = match n {
        0..=3 => ("o", n),
        4..=7 => ("ir", n - 4),
        _ => ("il", n - 8),
    };
    format!("{prefix}{k}")
}

/// Python's `((x + π) % 2π) − π` (highway-env `wrap_to_pi`); the common case skips the division.
#[inline]
pub fn wrap_to_pi(x: f64) -> f64 {
    let y = x + PI;
    if (0.0..2.0 * PI).contains(&y) {
        y - PI
    } else {
        y.rem_euclid(2.0 * PI) - PI
    }
}

/// highway-env `utils.not_zero`: keeps |x| ≥ 0.01.
#[inline]
pub fn not_zero(x: f64) -> f64 {
    const EPS: f64 = 1e-2;
    if x.abs() > EPS {
        x
    } else if x >= 0.0 {
        EPS
    } else {
        -EPS
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Geometry {
    Straight {
        start: [f64; 2],
        direction: [f64; 2],
        direction_lateral: [f64; 2],
        heading: f64,
    },
    /// `direction` is +1 clockwise, −1 counter-clockwise (highway-env's convention).
    Circular {
        center: [f64; 2],
        radius: f64,
        start_phase: f64,
        direction: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lane {
    pub geometry: Geometry,
    pub length: f64,
    pub priority: i32,
    pub speed_limit: f64,
    pub from: NodeId,
    pub to: NodeId,
}

impl Lane {
    fn straight(start: [f64; 2], end: [f64; 2], priority: i32, from: NodeId, to: NodeId) -> Lane {
        let (dx, dy) = (end[0] - start[0], end[1] - start[1]);
        let length = (dx * dx + dy * dy).sqrt();
        let direction = [dx / length, dy / length];
        Lane {
            geometry: Geometry::Straight {
                start,
                direction,
                direction_lateral: [-direction[1], direction[0]],
                heading: dy.atan2(dx),
            },
            length,
            priority,
            speed_limit: SPEED_LIMIT_M_S,
            from,
            to,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn circular(
        center: [f64; 2],
        radius: f64,
        start_phase: f64,
        end_phase: f64,
        clockwise: bool,
        priority: i32,
        from: NodeId,
        to: NodeId,
    ) -> Lane {
        let direction = if clockwise { 1.0 } else { -1.0 };
        Lane {
            geometry: Geometry::Circular {
                center,
                radius,
                start_phase,
                direction,
            },
            length: radius * (end_phase - start_phase) * direction,
            priority,
            speed_limit: SPEED_LIMIT_M_S,
            from,
            to,
        }
    }

    /// World position of the lane coordinates (s, lateral).
    #[inline]
    pub fn position(&self, s: f64, lateral: f64) -> [f64; 2] {
        match self.geometry {
            Geometry::Straight {
                start,
                direction,
                direction_lateral,
                ..
            } => [
                start[0] + s * direction[0] + lateral * direction_lateral[0],
                start[1] + s * direction[1] + lateral * direction_lateral[1],
            ],
            Geometry::Circular {
                center,
                radius,
                start_phase,
                direction,
            } => {
                let phi = direction * s / radius + start_phase;
                let r = radius - lateral * direction;
                let (sin, cos) = phi.sin_cos();
                [center[0] + r * cos, center[1] + r * sin]
            }
        }
    }

    #[inline]
    pub fn heading_at(&self, s: f64) -> f64 {
        match self.geometry {
            Geometry::Straight { heading, .. } => heading,
            Geometry::Circular {
                radius,
                start_phase,
                direction,
                ..
            } => {
                let phi = direction * s / radius + start_phase;
                phi + PI / 2.0 * direction
            }
        }
    }

    /// (s, lateral) of a world position.
    #[inline]
    pub fn local_coordinates(&self, p: [f64; 2]) -> (f64, f64) {
        match self.geometry {
            Geometry::Straight {
                start,
                direction,
                direction_lateral,
                ..
            } => {
                let d = [p[0] - start[0], p[1] - start[1]];
                (
                    d[0] * direction[0] + d[1] * direction[1],
                    d[0] * direction_lateral[0] + d[1] * direction_lateral[1],
                )
            }
            Geometry::Circular {
                center,
                radius,
                start_phase,
                direction,
            } => {
                let d = [p[0] - center[0], p[1] - center[1]];
                let r = (d[0] * d[0] + d[1] * d[1]).sqrt();
                let lateral = direction * (radius - r);
                (circular_s(d, radius, start_phase, direction), lateral)
            }
        }
    }

    /// The lateral coordinate alone (no atan2 on arcs): for pre-checks.
    #[inline]
    pub fn lateral(&self, p: [f64; 2]) -> f64 {
        match self.geometry {
            Geometry::Straight {
                start,
                direction_lateral,
                ..
            } => {
                (p[0] - start[0]) * direction_lateral[0] + (p[1] - start[1]) * direction_lateral[1]
            }
            Geometry::Circular {
                center,
                radius,
                direction,
                ..
            } => {
                let d = [p[0] - center[0], p[1] - center[1]];
                direction * (radius - (d[0] * d[0] + d[1] * d[1]).sqrt())
            }
        }
    }

    /// highway-env `on_lane`: |lat| ≤ width/2 + margin and −5 ≤ s < length + 5.
    #[inline]
    pub fn on_lane(&self, s: f64, lateral: f64, margin: f64) -> bool {
        lateral.abs() <= LANE_WIDTH_M / 2.0 + margin
            && -LANE_VEHICLE_LENGTH_M <= s
            && s < self.length + LANE_VEHICLE_LENGTH_M
    }

    /// highway-env `after_end`: s > length − 2.5.
    #[inline]
    pub fn after_end(&self, p: [f64; 2]) -> bool {
        self.local_coordinates(p).0 > self.length - LANE_VEHICLE_LENGTH_M / 2.0
    }

    /// highway-env `distance`: |lat| + how far s lies outside [0, length].
    #[inline]
    pub fn distance(&self, p: [f64; 2]) -> f64 {
        let (s, r) = self.local_coordinates(p);
        r.abs() + (s - self.length).max(0.0) + (-s).max(0.0)
    }

    /// highway-env `distance_with_heading` (heading weight 1), or `None` when it is certainly
    /// ≥ `bound` (checked before the costly parts: the arc's atan2 and the heading wrap).
    #[inline(always)]
    fn distance_with_heading_below(&self, p: [f64; 2], heading: f64, bound: f64) -> Option<f64> {
        let (s, r) = match self.geometry {
            Geometry::Straight { .. } => self.local_coordinates(p),
            Geometry::Circular {
                center,
                radius,
                start_phase,
                direction,
            } => {
                let d = [p[0] - center[0], p[1] - center[1]];
                let r = direction * (radius - (d[0] * d[0] + d[1] * d[1]).sqrt());
                if r.abs() > bound {
                    return None;
                }
                (circular_s(d, radius, start_phase, direction), r)
            }
        };
        let position_part = r.abs() + (s - self.length).max(0.0) + (-s).max(0.0);
        if position_part > bound {
            return None;
        }
        Some(position_part + wrap_to_pi(heading - self.heading_at(s)).abs())
    }

    pub fn is_circular(&self) -> bool {
        matches!(self.geometry, Geometry::Circular { .. })
    }
}

#[inline]
fn circular_s(d: [f64; 2], radius: f64, start_phase: f64, direction: f64) -> f64 {
    let phi = d[1].atan2(d[0]);
    let phi = start_phase + wrap_to_pi(phi - start_phase);
    direction * (phi - start_phase) * radius
}

/// What a lane is for, by its place in a corner's five lanes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LaneKind {
    Access,
    RightTurn,
    LeftTurn,
    Straight,
    Exit,
}

/// The 20 lanes in highway-env's graph order (corner k: access o_k→ir_k, right turn
/// ir_k→il_{k−1}, left turn ir_k→il_{k+1}, straight ir_k→il_{k+2}, exit il_{k−1}→o_{k−1}).
#[derive(Debug, Clone)]
pub struct Network {
    pub lanes: [Lane; LANE_COUNT],
    /// Outgoing lanes of each node, in graph order (`graph[node].keys()`).
    successors: [[LaneId; 3]; NODE_COUNT],
    successor_count: [u8; NODE_COUNT],
    /// Lane from node a to node b, if any.
    lane_between: [[Option<LaneId>; NODE_COUNT]; NODE_COUNT],
}

impl Default for Network {
    fn default() -> Self {
        Self::new()
    }
}

impl Network {
    pub fn new() -> Network {
        let mut lanes = Vec::with_capacity(LANE_COUNT);
        let w = LANE_WIDTH_M;
        for corner in 0..4usize {
            // np.radians(90 * corner); the rotation is applied as numpy's matmul would
            let angle = (90.0 * corner as f64) * (PI / 180.0);
            let (c, s) = (angle.cos(), angle.sin());
            let rot = |v: [f64; 2]| [c * v[0] - s * v[1], s * v[0] + c * v[1]];
            let horizontal = corner % 2 == 1;
            let priority = if horizontal { 3 } else { 1 };
            let k = corner;
            let (o_k, ir_k) = (outer(k), inner_entry(k));
            let prev = (k + 3) % 4;
            // incoming
            lanes.push(Lane::straight(
                rot([w / 2.0, ACCESS_LENGTH_M + OUTER_DISTANCE_M]),
                rot([w / 2.0, OUTER_DISTANCE_M]),
                priority,
                o_k,
                ir_k,
            ));
            // right turn
            lanes.push(Lane::circular(
                rot([OUTER_DISTANCE_M, OUTER_DISTANCE_M]),
                RIGHT_TURN_RADIUS_M,
                angle + PI,
                angle + 270.0 * (PI / 180.0),
                true,
                priority,
                ir_k,
                inner_exit(prev),
            ));
            // left turn
            lanes.push(Lane::circular(
                rot([-LEFT_TURN_RADIUS_M + w / 2.0, LEFT_TURN_RADIUS_M - w / 2.0]),
                LEFT_TURN_RADIUS_M,
                angle,
                angle + (-90.0) * (PI / 180.0),
                false,
                priority - 1,
                ir_k,
                inner_exit(k + 1),
            ));
            // straight through
            lanes.push(Lane::straight(
                rot([w / 2.0, OUTER_DISTANCE_M]),
                rot([w / 2.0, -OUTER_DISTANCE_M]),
                priority,
                ir_k,
                inner_exit(k + 2),
            ));
            // exit (np.flip of the incoming points, driven outwards)
            lanes.push(Lane::straight(
                rot([OUTER_DISTANCE_M, w / 2.0]),
                rot([ACCESS_LENGTH_M + OUTER_DISTANCE_M, w / 2.0]),
                priority,
                inner_exit(prev),
                outer(prev),
            ));
        }
        let lanes: [Lane; LANE_COUNT] = lanes.try_into().expect("20 lanes");
        let mut successors = [[0; 3]; NODE_COUNT];
        let mut successor_count = [0u8; NODE_COUNT];
        let mut lane_between = [[None; NODE_COUNT]; NODE_COUNT];
        for (id, lane) in lanes.iter().enumerate() {
            let from = lane.from as usize;
            successors[from][successor_count[from] as usize] = id as LaneId;
            successor_count[from] += 1;
            lane_between[from][lane.to as usize] = Some(id as LaneId);
        }
        Network {
            lanes,
            successors,
            successor_count,
            lane_between,
        }
    }

    #[inline]
    pub fn lane(&self, id: LaneId) -> &Lane {
        &self.lanes[id as usize]
    }

    pub fn lane_between(&self, from: NodeId, to: NodeId) -> Option<LaneId> {
        self.lane_between[from as usize][to as usize]
    }

    /// Outgoing lanes of a node, in graph order.
    pub fn successors(&self, node: NodeId) -> &[LaneId] {
        &self.successors[node as usize][..self.successor_count[node as usize] as usize]
    }

    /// Lanes that end at `node`, in graph order.
    pub fn predecessors(&self, node: NodeId) -> impl Iterator<Item = LaneId> + '_ {
        (0..LANE_COUNT as LaneId).filter(move |&l| self.lane(l).to == node)
    }

    pub fn kind(id: LaneId) -> LaneKind {
        match id % 5 {
            0 => LaneKind::Access,
            1 => LaneKind::RightTurn,
            2 => LaneKind::LeftTurn,
            3 => LaneKind::Straight,
            _ => LaneKind::Exit,
        }
    }

    /// The access lane o_k → ir_k.
    pub fn access_lane(k: usize) -> LaneId {
        (5 * (k % 4)) as LaneId
    }

    /// An `il* → o*` lane (where arrival and clearing are measured).
    pub fn is_exit(id: LaneId) -> bool {
        Self::kind(id) == LaneKind::Exit
    }

    /// `"(o0, ir0)"`.
    pub fn lane_name(&self, id: LaneId) -> String {
        let l = self.lane(id);
        format!("({}, {})", node_name(l.from), node_name(l.to))
    }

    /// highway-env `get_closest_lane_index(position, heading)`: the first lane (graph order)
    /// with the smallest `distance_with_heading`. Only the lanes that [`LaneGrid`] lists for
    /// the position's cell can win; `hint` (usually the previous lane) seeds the bound so that
    /// most of those are dismissed by a cheap lower bound. The result is the plain argmin's.
    pub fn closest_lane(&self, p: [f64; 2], heading: f64, hint: LaneId) -> LaneId {
        let candidates = LaneGrid::get().candidates(p);
        let hint = if candidates & (1 << hint) != 0 {
            hint
        } else {
            candidates.trailing_zeros() as LaneId
        };
        let mut best_id = hint;
        let mut best = self
            .lane(hint)
            .distance_with_heading_below(p, heading, f64::INFINITY)
            .expect("an infinite bound never prunes");
        let mut rest = candidates & !(1 << hint);
        while rest != 0 {
            let id = rest.trailing_zeros() as LaneId;
            rest &= rest - 1;
            // a lane before the best one wins a tie, so it is pruned only when strictly worse
            let bound = if id < best_id { best } else { best.next_down() };
            if let Some(d) = self.lane(id).distance_with_heading_below(p, heading, bound) {
                if d < best || (d == best && id < best_id) {
                    best = d;
                    best_id = id;
                }
            }
        }
        best_id
    }

    /// highway-env `shortest_path(start, goal)` (breadth-first, successors in name order):
    /// the lanes after the start node, or `None` when the goal is not reachable.
    pub fn shortest_path(&self, start: NodeId, goal: NodeId) -> Option<Vec<LaneId>> {
        let mut queue: std::collections::VecDeque<(NodeId, Vec<NodeId>)> =
            std::collections::VecDeque::from([(start, vec![start])]);
        while let Some((node, path)) = queue.pop_front() {
            let mut next: Vec<NodeId> = self
                .successors(node)
                .iter()
                .map(|&l| self.lane(l).to)
                .filter(|n| !path.contains(n))
                .collect();
            next.sort_by_key(|&n| node_name(n));
            for n in next {
                let mut longer = path.clone();
                longer.push(n);
                if n == goal {
                    return Some(
                        longer
                            .windows(2)
                            .map(|w| self.lane_between(w[0], w[1]).expect("edge"))
                            .collect(),
                    );
                }
                queue.push_back((n, longer));
            }
        }
        None
    }

    /// highway-env `position_heading_along_route` for single-lane roads: walks `longitudinal`
    /// along the route from its head, extrapolating past the last lane.
    #[inline]
    pub fn position_heading_along_route(&self, route: &[LaneId], mut s: f64) -> ([f64; 2], f64) {
        let mut i = 0;
        while route.len() - i > 1 && s > self.lane(route[i]).length {
            s -= self.lane(route[i]).length;
            i += 1;
        }
        let lane = self.lane(route[i]);
        (lane.position(s, 0.0), lane.heading_at(s))
    }
}

/// For each cell of a grid over the world around the crossing, the lanes that can be the
/// closest one for some point of the cell and some heading: a lane whose position distance is
/// certainly larger, everywhere in the cell, than another lane's position distance plus π (the
/// largest heading term) never wins there. Bounds come from the distance at the cell centre and
/// a Lipschitz constant (√2 on straight lanes; 1 + R/r_min on arcs, whose s changes by R/r per
/// metre at radius r). Built once per process; one 20-bit mask per cell keeps it small enough
/// to stay in cache.
#[derive(Debug)]
pub struct LaneGrid {
    masks: Vec<u32>,
}

const GRID_ORIGIN_M: f64 = -124.0;
const GRID_CELL_M: f64 = 2.0;
const GRID_CELLS: usize = 124;

impl LaneGrid {
    pub fn get() -> &'static LaneGrid {
        static GRID: std::sync::OnceLock<LaneGrid> = std::sync::OnceLock::new();
        GRID.get_or_init(|| LaneGrid::build(&Network::new()))
    }

    fn build(net: &Network) -> LaneGrid {
        let half_diagonal = GRID_CELL_M * std::f64::consts::SQRT_2 / 2.0;
        // rounding of the bounds is far below this
        let slack = 1e-6;
        let mut masks = Vec::with_capacity(GRID_CELLS * GRID_CELLS);
        for i in 0..GRID_CELLS {
            for j in 0..GRID_CELLS {
                let centre = [
                    GRID_ORIGIN_M + (i as f64 + 0.5) * GRID_CELL_M,
                    GRID_ORIGIN_M + (j as f64 + 0.5) * GRID_CELL_M,
                ];
                let bounds: Vec<(f64, f64)> = net
                    .lanes
                    .iter()
                    .map(|lane| {
                        let lipschitz = match lane.geometry {
                            Geometry::Straight { .. } => std::f64::consts::SQRT_2,
                            Geometry::Circular { center, radius, .. } => {
                                let r = ((centre[0] - center[0]).powi(2)
                                    + (centre[1] - center[1]).powi(2))
                                .sqrt();
                                let r_min = r - half_diagonal;
                                if r_min <= 0.1 {
                                    f64::INFINITY
                                } else {
                                    1.0 + radius / r_min
                                }
                            }
                        };
                        let d = lane.distance(centre);
                        let spread = lipschitz * half_diagonal;
                        ((d - spread - slack).max(0.0), d + spread + slack)
                    })
                    .collect();
                let best_upper = bounds
                    .iter()
                    .map(|&(_, hi)| hi + PI + slack)
                    .fold(f64::INFINITY, f64::min);
                let mut mask = 0u32;
                for (id, &(lo, _)) in bounds.iter().enumerate() {
                    if lo <= best_upper {
                        mask |= 1 << id;
                    }
                }
                masks.push(mask);
            }
        }
        LaneGrid { masks }
    }

    /// The candidate lanes of the cell holding `p` as a bit mask (bit i: lane i); all lanes
    /// outside the grid.
    #[inline]
    pub fn candidates(&self, p: [f64; 2]) -> u32 {
        let fi = (p[0] - GRID_ORIGIN_M) * (1.0 / GRID_CELL_M);
        let fj = (p[1] - GRID_ORIGIN_M) * (1.0 / GRID_CELL_M);
        let n = GRID_CELLS as f64;
        if !(fi >= 0.0 && fi < n && fj >= 0.0 && fj < n) {
            return (1 << LANE_COUNT) - 1;
        }
        self.masks[fi as usize * GRID_CELLS + fj as usize]
    }

    /// Mean number of candidates per cell (for tests and tuning).
    pub fn mean_candidates(&self) -> f64 {
        self.masks
            .iter()
            .map(|m| m.count_ones() as f64)
            .sum::<f64>()
            / self.masks.len() as f64
    }
}
