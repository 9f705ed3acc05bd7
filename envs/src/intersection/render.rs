//! Top-down raster of the intersection (for `shmrl env render`), drawn in pure Rust into an
//! indexed-colour buffer (see [`PALETTE`]); [`to_rgb`] expands it for PNG encoders.
//!
//! The camera follows the ego as highway-env's viewer does: `scaling` px per metre, the ego at
//! `centering_position` (fractions of `screen_width` × `screen_height`), world y pointing down
//! the image (pygame's convention, so the ego enters from the bottom). Lanes are drawn as road
//! surface with their side lines (continuous or striped as highway-env declares them);
//! vehicles as rotated 5 × 2 m rectangles with a darker front: the ego green, other cars yellow,
//! cars held by the right-of-way rule orange, crashed vehicles red with a dark cross (the ego
//! keeps its dark green front).

use super::road::{LaneGrid, LaneKind, Network, LANE_COUNT, LANE_WIDTH_M};
use super::vehicle::{Driver, Vehicle, LENGTH_M, WIDTH_M};
use super::Intersection;

/// Colours by index.
pub const PALETTE: [[u8; 3]; 10] = [
    [100, 200, 100], // 0 grass
    [100, 100, 100], // 1 road
    [255, 255, 255], // 2 lane line
    [50, 200, 0],    // 3 ego
    [200, 200, 0],   // 4 other car
    [255, 128, 0],   // 5 yielding car
    [220, 30, 30],   // 6 crashed
    [20, 20, 20],    // 7 outline, cross
    [0, 100, 0],     // 8 ego front
    [120, 110, 0],   // 9 car front
];
const GRASS: u8 = 0;
const ROAD: u8 = 1;
const LINE: u8 = 2;
const EGO: u8 = 3;
const CAR: u8 = 4;
const YIELDING: u8 = 5;
const CRASHED: u8 = 6;
const OUTLINE: u8 = 7;
const EGO_FRONT: u8 = 8;
const CAR_FRONT: u8 = 9;

/// Half the extent of the pre-drawn world (m): the access lanes end 111 m out.
const WORLD_HALF_M: f64 = 116.0;
/// Side lines: drawn width and, for striped ones, dash and period along the lane (m).
const LINE_WIDTH_M: f64 = 0.3;
const STRIPE_LENGTH_M: f64 = 3.0;
const STRIPE_PERIOD_M: f64 = 8.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Line {
    None,
    Striped,
    Continuous,
}

/// highway-env `_make_road` line types, (left side at lateral −w/2, right side at +w/2).
fn line_types(kind: LaneKind) -> [Line; 2] {
    match kind {
        LaneKind::Access => [Line::Striped, Line::Continuous],
        LaneKind::RightTurn => [Line::None, Line::Continuous],
        LaneKind::LeftTurn => [Line::None, Line::None],
        LaneKind::Straight => [Line::Striped, Line::None],
        LaneKind::Exit => [Line::None, Line::Continuous],
    }
}

/// Draws frames of one env configuration; the road is drawn once, at construction.
#[derive(Debug, Clone)]
pub struct Renderer {
    width: usize,
    height: usize,
    scaling: f64,
    centering: [f64; 2],
    render_agent: bool,
    /// The road around the crossing at `scaling`, pixel (0, 0) at world (−116, −116).
    world: Vec<u8>,
    world_size: usize,
}

impl Renderer {
    pub fn new(env: &Intersection) -> Renderer {
        let c = env.config();
        let scaling = c.scaling;
        let world_size = (2.0 * WORLD_HALF_M * scaling).ceil() as usize;
        let mut world = vec![GRASS; world_size * world_size];
        let net = env.network();
        let grid = LaneGrid::get();
        for row in 0..world_size {
            for col in 0..world_size {
                let p = [
                    -WORLD_HALF_M + (col as f64 + 0.5) / scaling,
                    -WORLD_HALF_M + (row as f64 + 0.5) / scaling,
                ];
                world[row * world_size + col] = road_pixel(net, grid, p);
            }
        }
        Renderer {
            width: c.screen_width as usize,
            height: c.screen_height as usize,
            scaling,
            centering: c.centering_position,
            render_agent: c.render_agent,
            world,
            world_size,
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Draws the env as it is now into `out` (palette indices, row-major, width × height).
    pub fn render(&self, env: &Intersection, out: &mut Vec<u8>) {
        out.clear();
        out.resize(self.width * self.height, GRASS);
        let ego = env.ego().position;
        // world position of the image's top-left corner
        let origin = [
            ego[0] - self.centering[0] * self.width as f64 / self.scaling,
            ego[1] - self.centering[1] * self.height as f64 / self.scaling,
        ];
        let offset = [
            ((origin[0] + WORLD_HALF_M) * self.scaling).round() as i64,
            ((origin[1] + WORLD_HALF_M) * self.scaling).round() as i64,
        ];
        for row in 0..self.height {
            let wr = row as i64 + offset[1];
            if wr < 0 || wr >= self.world_size as i64 {
                continue;
            }
            let c0 = offset[0].clamp(0, self.world_size as i64);
            let c1 = (offset[0] + self.width as i64).clamp(0, self.world_size as i64);
            if c0 >= c1 {
                continue;
            }
            let src = wr as usize * self.world_size;
            let dst = row * self.width + (c0 - offset[0]) as usize;
            out[dst..dst + (c1 - c0) as usize]
                .copy_from_slice(&self.world[src + c0 as usize..src + c1 as usize]);
        }
        // the image's pixel grid is the world map's, shifted by the rounded offset
        let to_pixel = |p: [f64; 2]| {
            [
                (p[0] + WORLD_HALF_M) * self.scaling - offset[0] as f64,
                (p[1] + WORLD_HALF_M) * self.scaling - offset[1] as f64,
            ]
        };
        for (i, v) in env.vehicles().iter().enumerate() {
            if i == env.ego_index() && !self.render_agent {
                continue;
            }
            self.draw_vehicle(v, to_pixel(v.position), out);
        }
    }

    fn draw_vehicle(&self, v: &Vehicle, centre: [f64; 2], out: &mut [u8]) {
        // a crashed vehicle keeps the front of its kind, so the crashed ego stays recognisable
        let (body, front) = match v.driver {
            Driver::Ego { .. } if v.crashed => (CRASHED, EGO_FRONT),
            _ if v.crashed => (CRASHED, CAR_FRONT),
            Driver::Ego { .. } => (EGO, EGO_FRONT),
            Driver::Idm { yielding: true, .. } => (YIELDING, CAR_FRONT),
            Driver::Idm { .. } => (CAR, CAR_FRONT),
        };
        let [c, s] = v.direction();
        let (hl, hw) = (LENGTH_M / 2.0 * self.scaling, WIDTH_M / 2.0 * self.scaling);
        let outline = 1.0;
        let reach = (hl * hl + hw * hw).sqrt() + outline + 1.0;
        let x0 = (centre[0] - reach).floor().max(0.0) as usize;
        let x1 = ((centre[0] + reach).ceil() as usize).min(self.width);
        let y0 = (centre[1] - reach).floor().max(0.0) as usize;
        let y1 = ((centre[1] + reach).ceil() as usize).min(self.height);
        if centre[0] + reach < 0.0 || centre[1] + reach < 0.0 {
            return;
        }
        for y in y0..y1 {
            for x in x0..x1 {
                let d = [x as f64 + 0.5 - centre[0], y as f64 + 0.5 - centre[1]];
                // vehicle frame: u along the heading, w across
                let u = c * d[0] + s * d[1];
                let w = -s * d[0] + c * d[1];
                if u.abs() > hl + outline || w.abs() > hw + outline {
                    continue;
                }
                let on_edge = u.abs() > hl || w.abs() > hw;
                let on_cross =
                    v.crashed && ((u / hl - w / hw).abs() < 0.25 || (u / hl + w / hw).abs() < 0.25);
                let colour = if on_edge || on_cross {
                    OUTLINE
                } else if u > 0.6 * hl {
                    front
                } else {
                    body
                };
                out[y * self.width + x] = colour;
            }
        }
    }
}

/// The colour of the road map at world point `p`.
fn road_pixel(net: &Network, grid: &LaneGrid, p: [f64; 2]) -> u8 {
    let mut colour = GRASS;
    let candidates = grid.candidates(p);
    for id in (0..LANE_COUNT as u8).filter(|&l| candidates & (1 << l) != 0) {
        let lane = net.lane(id);
        let (s, lateral) = lane.local_coordinates(p);
        if !(0.0..=lane.length).contains(&s) || lateral.abs() > LANE_WIDTH_M / 2.0 {
            continue;
        }
        colour = ROAD;
        let types = line_types(Network::kind(id));
        for (side, line) in types.iter().enumerate() {
            let at = if side == 0 {
                -LANE_WIDTH_M / 2.0
            } else {
                LANE_WIDTH_M / 2.0
            };
            let on_line = (lateral - at).abs() <= LINE_WIDTH_M;
            let drawn = match line {
                Line::None => false,
                Line::Continuous => true,
                Line::Striped => s.rem_euclid(STRIPE_PERIOD_M) < STRIPE_LENGTH_M,
            };
            if on_line && drawn {
                return LINE;
            }
        }
    }
    colour
}

/// Palette indices → RGB bytes.
pub fn to_rgb(indices: &[u8]) -> Vec<u8> {
    indices.iter().flat_map(|&i| PALETTE[i as usize]).collect()
}
