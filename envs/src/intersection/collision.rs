//! Collisions between vehicles (highway-env `RoadObject.handle_collisions` with
//! `utils.are_polygons_intersecting`), checked for every pair i < j after all vehicles moved.
//!
//! Overlapping now → both crashed. Overlapping within the next frame (the rectangles swept by
//! v·dt) → each gets half the minimum translation vector as an impact, applied at its next
//! kinematic step (which also marks it crashed).

use super::vehicle::{Vehicle, LENGTH_M, WIDTH_M};

/// `RoadObject.diagonal` = √(L² + W²).
fn diagonal_m() -> f64 {
    (LENGTH_M * LENGTH_M + WIDTH_M * WIDTH_M).sqrt()
}

/// The four corners of a vehicle's rectangle, in highway-env's `polygon()` order.
pub fn polygon(v: &Vehicle) -> [[f64; 2]; 4] {
    let (hl, hw) = (LENGTH_M / 2.0, WIDTH_M / 2.0);
    let [c, s] = v.direction();
    let [x, y] = v.position;
    [(-hl, -hw), (-hl, hw), (hl, hw), (hl, -hw)]
        .map(|(px, py)| [c * px - s * py + x, s * px + c * py + y])
}

/// The outcome of one pair's test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    pub intersecting: bool,
    pub will_intersect: bool,
    /// Pushes `a` away from `b` (the minimum translation vector), when `will_intersect`.
    pub translation: [f64; 2],
}

/// highway-env `_is_colliding(a, b, dt)`: a spherical pre-check with a's speed, then the
/// separating-axis test of the two rectangles, a's swept relative to b's.
pub fn is_colliding(a: &Vehicle, b: &Vehicle, dt: f64) -> Option<Contact> {
    let (dx, dy) = (b.position[0] - a.position[0], b.position[1] - a.position[1]);
    let diagonal = diagonal_m();
    let reach = (diagonal + diagonal) / 2.0 + a.speed * dt;
    let d2 = dx * dx + dy * dy;
    // the square root only near the threshold, where rounding could decide
    if reach < 0.0 || d2 > reach * reach * (1.0 + 1e-9) || d2.sqrt() > reach {
        return None;
    }
    let (va, vb) = (a.velocity(), b.velocity());
    let contact = polygons_intersecting(
        &polygon(a),
        &polygon(b),
        [va[0] * dt, va[1] * dt],
        [vb[0] * dt, vb[1] * dt],
    );
    Some(contact)
}

fn project(polygon: &[[f64; 2]; 4], axis: [f64; 2]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for p in polygon {
        let x = p[0] * axis[0] + p[1] * axis[1];
        lo = lo.min(x);
        hi = hi.max(x);
    }
    (lo, hi)
}

/// Negative when the intervals overlap (highway-env `interval_distance`).
fn interval_distance(min_a: f64, max_a: f64, min_b: f64, max_b: f64) -> f64 {
    if min_a < min_b {
        min_b - max_a
    } else {
        min_a - max_b
    }
}

/// highway-env `are_polygons_intersecting` for two rectangles.
pub fn polygons_intersecting(
    a: &[[f64; 2]; 4],
    b: &[[f64; 2]; 4],
    displacement_a: [f64; 2],
    displacement_b: [f64; 2],
) -> Contact {
    let mut intersecting = true;
    let mut will_intersect = true;
    let mut min_distance = f64::INFINITY;
    let mut translation_axis = [0.0; 2];
    let centre = |p: &[[f64; 2]; 4]| {
        [
            (p[0][0] + p[1][0] + p[2][0] + p[3][0]) / 4.0,
            (p[0][1] + p[1][1] + p[2][1] + p[3][1]) / 4.0,
        ]
    };
    let (ca, cb) = (centre(a), centre(b));
    let d = [ca[0] - cb[0], ca[1] - cb[1]];
    let relative = [
        displacement_a[0] - displacement_b[0],
        displacement_a[1] - displacement_b[1],
    ];
    'polygons: for polygon in [a, b] {
        for k in 0..4 {
            let (p1, p2) = (polygon[k], polygon[(k + 1) % 4]);
            let normal = [-p2[1] + p1[1], p2[0] - p1[0]];
            let norm = (normal[0] * normal[0] + normal[1] * normal[1]).sqrt();
            let normal = [normal[0] / norm, normal[1] / norm];
            let (mut min_a, mut max_a) = project(a, normal);
            let (min_b, max_b) = project(b, normal);
            if interval_distance(min_a, max_a, min_b, max_b) > 0.0 {
                intersecting = false;
            }
            let velocity_projection = normal[0] * relative[0] + normal[1] * relative[1];
            if velocity_projection < 0.0 {
                min_a += velocity_projection;
            } else {
                max_a += velocity_projection;
            }
            let distance = interval_distance(min_a, max_a, min_b, max_b);
            if distance > 0.0 {
                will_intersect = false;
            }
            if !intersecting && !will_intersect {
                // nothing more can change the outcome (highway-env only leaves the inner loop,
                // but once both are false the result is fixed)
                break 'polygons;
            }
            if distance.abs() < min_distance {
                min_distance = distance.abs();
                translation_axis = if d[0] * normal[0] + d[1] * normal[1] > 0.0 {
                    normal
                } else {
                    [-normal[0], -normal[1]]
                };
            }
        }
    }
    let translation = if will_intersect {
        [
            min_distance * translation_axis[0],
            min_distance * translation_axis[1],
        ]
    } else {
        [0.0; 2]
    };
    Contact {
        intersecting,
        will_intersect,
        translation,
    }
}

/// highway-env `Road.step`'s collision pass over every pair i < j, in list order.
pub fn handle_collisions(vehicles: &mut [Vehicle], dt: f64) {
    let n = vehicles.len();
    for i in 0..n {
        for j in i + 1..n {
            let Some(contact) = is_colliding(&vehicles[i], &vehicles[j], dt) else {
                continue;
            };
            if contact.will_intersect {
                let t = contact.translation;
                vehicles[i].impact = Some([t[0] / 2.0, t[1] / 2.0]);
                vehicles[j].impact = Some([-t[0] / 2.0, -t[1] / 2.0]);
            }
            if contact.intersecting {
                vehicles[i].crashed = true;
                vehicles[j].crashed = true;
            }
        }
    }
}
