//! highway-env's `KinematicObservation`: a `vehicles_count × features` matrix, row-major.
//!
//! Row 0 is the ego. Then the other vehicles within 200 m (`PERCEPTION_DISTANCE` = 5 ·
//! MAX_SPEED), without those 10 m or more behind along the ego's lane unless `see_behind`,
//! sorted (stably) by |lane distance| — the difference of their s and the ego's on the ego's
//! current lane, not the Euclidean distance. Each feature with a range is mapped onto [−1, 1]
//! and clipped; unused rows are zeros.
//!
//! With `observation.time_feature` (not in highway-env) every row has one more, last column:
//! the fraction of the episode's duration left, in the rows of observed vehicles (ego
//! included) and 0 in the unused rows.

use rand::Rng;

use super::config::{Feature, IntersectionConfig};
use super::road::{wrap_to_pi, Network, LANE_WIDTH_M};
use super::vehicle::{Vehicle, IDM_ACC_MAX, LENGTH_M, MAX_SPEED_M_S};

const PERCEPTION_DISTANCE_M: f64 = 5.0 * MAX_SPEED_M_S;
const FEATURES: usize = Feature::ALL.len();
/// The default normalisation of `centre_ahead`: the access roads are about 100 m long.
const CENTRE_AHEAD_RANGE_M: f64 = 100.0;
/// The default normalisation of `time_to_centre`: the tutorial's episode lasts 13 s.
const TIME_TO_CENTRE_RANGE_S: f64 = 13.0;

/// What the observation needs from the config, resolved once.
#[derive(Debug, Clone)]
pub struct Observer {
    rows: usize,
    features: Vec<Feature>,
    /// Per column, the `[lo, hi]` it is normalised from.
    ranges: Vec<Option<[f64; 2]>>,
    absolute: bool,
    normalize: bool,
    clip: bool,
    see_behind: bool,
    shuffled: bool,
    observe_intentions: bool,
    time_feature: bool,
    /// Scratch: (|lane distance|, vehicle index) of the candidates.
    candidates: Vec<(f64, usize)>,
}

impl Observer {
    pub fn new(config: &IntersectionConfig) -> Observer {
        let o = &config.observation;
        let features = config.features();
        let fallback = |f: Feature| match f {
            // highway-env normalize_obs without features_range (one lane per road)
            Feature::X => Some([-5.0 * MAX_SPEED_M_S, 5.0 * MAX_SPEED_M_S]),
            Feature::Y => Some([-LANE_WIDTH_M, LANE_WIDTH_M]),
            Feature::Vx | Feature::Vy => Some([-2.0 * MAX_SPEED_M_S, 2.0 * MAX_SPEED_M_S]),
            _ => None,
        };
        let ranges = features
            .iter()
            .zip(&o.features)
            .map(|(&f, name)| {
                // not in highway-env, so no fallback of its to keep: always normalised
                let own_range = match f {
                    Feature::Acceleration => Some([-IDM_ACC_MAX, IDM_ACC_MAX]),
                    Feature::CentreAhead => Some([-CENTRE_AHEAD_RANGE_M, CENTRE_AHEAD_RANGE_M]),
                    Feature::TimeToCentre => {
                        Some([-TIME_TO_CENTRE_RANGE_S, TIME_TO_CENTRE_RANGE_S])
                    }
                    _ => None,
                };
                if let Some(range) = own_range {
                    Some(o.features_range.get(name).copied().unwrap_or(range))
                } else if o.features_range.is_empty() {
                    fallback(f)
                } else {
                    o.features_range.get(name).copied()
                }
            })
            .collect();
        Observer {
            rows: o.vehicles_count,
            features,
            ranges,
            absolute: o.absolute,
            normalize: o.normalize,
            clip: o.clip,
            see_behind: o.see_behind,
            shuffled: o.order == "shuffled",
            observe_intentions: o.observe_intentions,
            time_feature: o.time_feature,
            candidates: Vec::with_capacity(64),
        }
    }

    pub fn dim(&self) -> usize {
        self.rows * self.columns()
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The features, plus the time column when `time_feature` is on.
    pub fn columns(&self) -> usize {
        self.features.len() + usize::from(self.time_feature)
    }

    /// The vehicles the observation of `vehicles[ego]` lists after the ego's row, nearest first.
    pub fn observed(&mut self, net: &Network, vehicles: &[Vehicle], ego: usize) -> Vec<usize> {
        self.select(net, vehicles, ego);
        self.candidates.iter().map(|&(_, j)| j).collect()
    }

    /// Fills `candidates` with the vehicles within perception (and not behind, unless
    /// `see_behind`), nearest along the ego's lane first, as many as the rows hold.
    fn select(&mut self, net: &Network, vehicles: &[Vehicle], ego: usize) {
        let me = &vehicles[ego];
        let lane = net.lane(me.lane);
        let s_ego = lane.local_coordinates(me.position).0;
        self.candidates.clear();
        for (j, v) in vehicles.iter().enumerate() {
            if j == ego {
                continue;
            }
            let (dx, dy) = (
                v.position[0] - me.position[0],
                v.position[1] - me.position[1],
            );
            if (dx * dx + dy * dy).sqrt() >= PERCEPTION_DISTANCE_M {
                continue;
            }
            let lane_distance = lane.local_coordinates(v.position).0 - s_ego;
            if !self.see_behind && lane_distance <= -2.0 * LENGTH_M {
                continue;
            }
            self.candidates.push((lane_distance.abs(), j));
        }
        // stable, as Python's sorted
        self.candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        self.candidates.truncate(self.rows - 1);
    }

    /// Writes the observation of the ego `vehicles[ego]` into `obs` (length [`Self::dim`]);
    /// `time_left` (the fraction of the duration left) fills the time column, if any.
    pub fn observe<R: Rng>(
        &mut self,
        net: &Network,
        vehicles: &[Vehicle],
        ego: usize,
        time_left: f64,
        rng: &mut R,
        obs: &mut [f32],
    ) {
        assert_eq!(
            obs.len(),
            self.dim(),
            "intersection obs buffer has length {}, expected {}",
            obs.len(),
            self.dim()
        );
        self.select(net, vehicles, ego);
        let me = &vehicles[ego];

        let columns = self.columns();
        obs.fill(0.0);
        let ego_row = self.row_values(net, me, None);
        self.write_row(&mut obs[..columns], &ego_row, time_left);
        for (r, &(_, j)) in self.candidates.iter().enumerate() {
            let origin = if self.absolute { None } else { Some(me) };
            let row = self.row_values(net, &vehicles[j], origin);
            let start = (r + 1) * columns;
            self.write_row(&mut obs[start..start + columns], &row, time_left);
        }
        if self.shuffled {
            // numpy's shuffle of obs[1:], zero rows included
            let n = self.rows - 1;
            for i in (1..n).rev() {
                let k = rng.gen_range(0..=i);
                for c in 0..columns {
                    obs.swap((1 + i) * columns + c, (1 + k) * columns + c);
                }
            }
        }
    }

    fn write_row(&self, out: &mut [f32], values: &[f64; FEATURES], time_left: f64) {
        let (features, time) = out.split_at_mut(self.features.len());
        if let Some(t) = time.first_mut() {
            *t = time_left as f32;
        }
        for (c, o) in features.iter_mut().enumerate() {
            let mut v = values[c];
            if self.normalize {
                if let Some([lo, hi]) = self.ranges[c] {
                    v = -1.0 + (v - lo) * 2.0 / (hi - lo);
                    if self.clip {
                        v = v.clamp(-1.0, 1.0);
                    }
                }
            }
            *o = v as f32;
        }
    }

    /// The row's features in column order (`Vehicle.to_dict`), relative to `origin` if given.
    fn row_values(&self, net: &Network, v: &Vehicle, origin: Option<&Vehicle>) -> [f64; FEATURES] {
        let mut out = [0.0; FEATURES];
        let direction = v.direction();
        let velocity = [v.speed * direction[0], v.speed * direction[1]];
        let origin_kinematics = origin.map(|o| (o.position, o.velocity()));
        for (c, f) in self.features.iter().enumerate() {
            out[c] = match f {
                Feature::Presence => 1.0,
                Feature::X => v.position[0] - origin_kinematics.map_or(0.0, |o| o.0[0]),
                Feature::Y => v.position[1] - origin_kinematics.map_or(0.0, |o| o.0[1]),
                Feature::Vx => velocity[0] - origin_kinematics.map_or(0.0, |o| o.1[0]),
                Feature::Vy => velocity[1] - origin_kinematics.map_or(0.0, |o| o.1[1]),
                Feature::Heading => v.heading(),
                Feature::CosH => direction[0],
                Feature::SinH => direction[1],
                Feature::CosD | Feature::SinD => {
                    if !self.observe_intentions {
                        0.0
                    } else {
                        let d = destination_direction(net, v);
                        if *f == Feature::CosD {
                            d[0]
                        } else {
                            d[1]
                        }
                    }
                }
                Feature::LongOff | Feature::LatOff | Feature::AngOff => {
                    let lane = net.lane(v.lane);
                    let (s, lat) = lane.local_coordinates(v.position);
                    match f {
                        Feature::LongOff => s,
                        Feature::LatOff => lat,
                        _ => wrap_to_pi(v.heading() - lane.heading_at(s)),
                    }
                }
                Feature::Acceleration => v.acceleration,
                Feature::CentreAhead | Feature::TimeToCentre => {
                    let ahead = -(v.position[0] * direction[0] + v.position[1] * direction[1]);
                    if *f == Feature::CentreAhead {
                        ahead
                    } else {
                        ahead / v.speed.max(1.0)
                    }
                }
            };
        }
        out
    }
}

/// highway-env `destination_direction`: the unit vector to the end of the route's last lane.
fn destination_direction(net: &Network, v: &Vehicle) -> [f64; 2] {
    // highway-env pops the driven lanes, so a used-up route points nowhere
    let Some(&last) = v.route.remaining().last() else {
        return [0.0; 2];
    };
    let lane = net.lane(last);
    let end = lane.position(lane.length, 0.0);
    let d = [end[0] - v.position[0], end[1] - v.position[1]];
    let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
    if n == 0.0 {
        [0.0; 2]
    } else {
        [d[0] / n, d[1] / n]
    }
}
