//! References: reference/intersection.md and its deterministic trace
//! intersection_ego_alone_trace.json (highway-env 1.12.1), and values computed by hand.

use std::f64::consts::PI;

use super::road::*;
use super::vehicle::*;
use super::*;

fn table(text: &str) -> toml::Table {
    text.parse().unwrap()
}

fn env_with(text: &str) -> Intersection {
    Intersection::from_table(&table(text)).unwrap()
}

fn obs_for(env: &Intersection) -> Vec<f32> {
    vec![0.0; env.observation_space().dim()]
}

fn value(info: &Info, name: &str) -> f64 {
    info.values
        .iter()
        .find(|(n, _)| *n == name)
        .unwrap_or_else(|| panic!("no info value {name}"))
        .1
}

// ---------------------------------------------------------------------------------------------
// trace A: the ego alone (reference/intersection_ego_alone_trace.json)

/// `framesA`: per frame `[x, y, heading, speed, steering, acceleration]`, 180 frames.
fn trace_a() -> (Vec<[f64; 6]>, Vec<serde_json::Value>) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        // a copy of ../shared/reference/intersection_ego_alone_trace.json, so that a clone
        // tests without the shared folder beside it
        "/src/intersection/testdata/intersection_ego_alone_trace.json"
    );
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let frames = json["framesA"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let f = f.as_array().unwrap();
            std::array::from_fn(|i| f[i].as_f64().unwrap())
        })
        .collect();
    (frames, json["stepsA"].as_array().unwrap().clone())
}

#[test]
fn trace_a_ego_alone_matches_highway_env_frame_by_frame() {
    let (frames, steps) = trace_a();
    assert_eq!(frames.len(), 180);
    assert_eq!(steps.len(), 12);
    let mut env = env_with("spawn_probability = 0\ninitial_vehicle_count = 0");
    let mut obs = obs_for(&env);
    env.set_state(&[60.0, 10.0, 9.0], &mut obs).unwrap();
    assert_eq!(env.vehicles().len(), 1);
    let mut recorded: Vec<[f64; 6]> = Vec::new();
    let mut outcomes = Vec::new();
    for step in &steps {
        let action = step["action"].as_f64().unwrap() as f32;
        let out = env
            .step_with_frames(&[action], &mut obs, |e| {
                let v = e.ego();
                recorded.push([
                    v.position[0],
                    v.position[1],
                    v.heading(),
                    v.speed,
                    v.steering(),
                    v.acceleration,
                ]);
            })
            .unwrap();
        outcomes.push(out);
        if outcomes.last().unwrap().terminated {
            break;
        }
    }
    assert_eq!(recorded.len(), frames.len(), "frames until arrival");
    let names = ["x", "y", "heading", "speed", "steering", "acceleration"];
    for (k, (got, want)) in recorded.iter().zip(&frames).enumerate() {
        for i in 0..6 {
            assert!(
                (got[i] - want[i]).abs() < 1e-3,
                "frame {k} {}: {} vs reference {}",
                names[i],
                got[i],
                want[i]
            );
        }
    }
    for (k, (out, step)) in outcomes.iter().zip(&steps).enumerate() {
        let want = step["reward"].as_f64().unwrap();
        assert!(
            (out.reward - want).abs() < 1e-3,
            "step {} reward {} vs {want}",
            k + 1,
            out.reward
        );
        assert_eq!(
            out.terminated,
            step["term"].as_bool().unwrap(),
            "step {} terminated",
            k + 1
        );
        assert_eq!(
            out.truncated,
            step["trunc"].as_bool().unwrap(),
            "step {} truncated",
            k + 1
        );
        assert_eq!(
            out.info.success,
            step["arrived"].as_bool().unwrap(),
            "step {} arrived",
            k + 1
        );
        assert!(!out.info.crashed);
        let speed = step["speed"].as_f64().unwrap();
        assert!(
            (value(&out.info, "speed") - speed).abs() < 1e-3,
            "step {} speed",
            k + 1
        );
    }
    // arrives at step 12 at (-41.745, -1.996), on (il1, o1)
    let ego = env.ego();
    assert!((ego.position[0] + 41.745).abs() < 1e-3 && (ego.position[1] + 1.996).abs() < 1e-3);
    assert_eq!(env.network().lane_name(ego.lane), "(il1, o1)");
    assert_eq!(value(&outcomes[11].info, "arrived_reward"), 1.0);
}

// ---------------------------------------------------------------------------------------------
// IDM spot checks (reference "Trace B", δ = 4)

fn idm_car(speed: f64, target: f64, s: f64) -> Vehicle {
    let net = Network::new();
    let lane = net.lane(Network::access_lane(0));
    let mut v = Vehicle::new(
        &net,
        lane.position(s, 0.0),
        lane.heading_at(s),
        speed,
        Driver::Idm {
            delta: 4.0,
            yielding: false,
        },
    );
    v.target_speed = target;
    v
}

#[test]
fn idm_spot_checks_match_the_reference() {
    let net = Network::new();
    let free = |v: f64, target: f64| idm_car(v, target, 20.0).idm_acceleration(&net, None);
    assert!(free(8.0, 8.0).abs() < 1e-9);
    assert!((free(5.0, 8.0) - 5.0845).abs() < 1e-4, "{}", free(5.0, 8.0));
    assert!(
        (free(8.0, 12.0) - 3.5424).abs() < 1e-4,
        "{}",
        free(8.0, 12.0)
    );
    let behind = |v: f64, gap: f64, v_front: f64, target: f64| {
        let me = idm_car(v, target, 20.0);
        let front = idm_car(v_front, v_front, 20.0 + gap);
        me.idm_acceleration(&net, Some(&front))
    };
    assert!(
        (behind(8.0, 20.0, 8.0, 8.0) + 5.415).abs() < 1e-3,
        "{}",
        behind(8.0, 20.0, 8.0, 8.0)
    );
    let raw = behind(8.0, 20.0, 4.0, 8.0);
    assert!((raw + 7.778).abs() < 1e-3, "{raw}");
    // target 8, the spawn speed
    assert!(
        (behind(3.0, 30.0, 6.0, 8.0) - 5.1548).abs() < 1e-3,
        "{}",
        behind(3.0, 30.0, 6.0, 8.0)
    );

    // in act(), the clip to ±6 and the front-vehicle search: a car 20 m ahead on the same lane
    let mut cars = vec![idm_car(8.0, 8.0, 20.0), idm_car(4.0, 4.0, 40.0)];
    let mut me = cars[0];
    me.act_idm(&net, &cars, 0, false);
    assert_eq!(me.acceleration, -6.0);
    // a yielding car (target 0) brakes at −6
    cars[0].target_speed = 0.0;
    cars[1].position = [500.0, 500.0];
    let mut me = cars[0];
    me.act_idm(&net, &cars, 0, false);
    assert_eq!(me.acceleration, -6.0);
}

// ---------------------------------------------------------------------------------------------
// lane geometry

#[test]
fn lanes_have_the_reference_lengths_headings_and_priorities() {
    let net = Network::new();
    let expect = |name: &str, length: f64, priority: i32| {
        let id = (0..LANE_COUNT as LaneId)
            .find(|&l| net.lane_name(l) == name)
            .unwrap_or_else(|| panic!("no lane {name}"));
        let lane = net.lane(id);
        assert!(
            (lane.length - length).abs() < 1e-3,
            "{name}: length {}",
            lane.length
        );
        assert_eq!(lane.priority, priority, "{name}");
        lane
    };
    let access = expect("(o0, ir0)", 100.0, 1);
    assert!((access.heading_at(0.0) + PI / 2.0).abs() < 1e-12);
    let p = access.position(0.0, 0.0);
    assert!((p[0] - 2.0).abs() < 1e-12 && (p[1] - 111.0).abs() < 1e-12);
    let right = expect("(ir0, il3)", 9.0 * PI / 2.0, 1);
    let left = expect("(ir0, il1)", 13.0 * PI / 2.0, 0);
    assert!((right.length - 14.137).abs() < 1e-3 && (left.length - 20.420).abs() < 1e-3);
    expect("(ir0, il2)", 22.0, 1);
    let exit = expect("(il3, o3)", 100.0, 1);
    assert!(exit.heading_at(50.0).abs() < 1e-12);
    // horizontal approaches have priority 3, their left turns 2
    expect("(o1, ir1)", 100.0, 3);
    expect("(ir1, il2)", 13.0 * PI / 2.0, 2);
    expect("(ir3, il0)", 13.0 * PI / 2.0, 2);
    expect("(il0, o0)", 100.0, 3);

    // the left turn starts where the access lane ends, heading south, and ends heading west
    let start = left.position(0.0, 0.0);
    assert!((start[0] - 2.0).abs() < 1e-9 && (start[1] - 11.0).abs() < 1e-9);
    assert!((wrap_to_pi(left.heading_at(0.0)) + PI / 2.0).abs() < 1e-12);
    let end = left.position(left.length, 0.0);
    assert!(
        (end[0] + 11.0).abs() < 1e-9 && (end[1] + 2.0).abs() < 1e-9,
        "{end:?}"
    );
    assert!((wrap_to_pi(left.heading_at(left.length)).abs() - PI).abs() < 1e-9);
    // local coordinates invert position on both kinds
    for lane in [access, right, left] {
        let p = lane.position(5.0, 0.7);
        let (s, r) = lane.local_coordinates(p);
        assert!((s - 5.0).abs() < 1e-9 && (r - 0.7).abs() < 1e-9, "{s} {r}");
    }
    // the right turn's centre is (11, 11), radius 9, clockwise
    let mid = right.position(right.length / 2.0, 0.0);
    let d = ((mid[0] - 11.0).powi(2) + (mid[1] - 11.0).powi(2)).sqrt();
    assert!((d - 9.0).abs() < 1e-9);
}

#[test]
fn closest_lane_with_pruning_equals_the_plain_argmin() {
    let net = Network::new();
    let plain = |p: [f64; 2], h: f64| {
        let mut best = (f64::INFINITY, 0);
        for id in 0..LANE_COUNT as LaneId {
            let lane = net.lane(id);
            let (s, r) = lane.local_coordinates(p);
            let d = r.abs()
                + (s - lane.length).max(0.0)
                + (-s).max(0.0)
                + wrap_to_pi(h - lane.heading_at(s)).abs();
            if d < best.0 {
                best = (d, id);
            }
        }
        best.1
    };
    let grid = LaneGrid::get();
    assert!(grid.mean_candidates() < 6.0, "{}", grid.mean_candidates());
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for k in 0..200_000 {
        // half the points near the lanes, where the candidates compete
        let p = if k % 2 == 0 {
            let lane = net.lane(rng.gen_range(0..LANE_COUNT as LaneId));
            lane.position(
                rng.gen_range(-8.0..lane.length + 8.0),
                rng.gen_range(-6.0..6.0),
            )
        } else {
            [rng.gen_range(-130.0..130.0), rng.gen_range(-130.0..130.0)]
        };
        let h = rng.gen_range(-4.0..4.0);
        let hint = rng.gen_range(0..LANE_COUNT as LaneId);
        assert_eq!(
            net.closest_lane(p, h, hint),
            plain(p, h),
            "at {p:?}, heading {h}, hint {hint}"
        );
    }
}

#[test]
fn routes_follow_the_shortest_paths() {
    let net = Network::new();
    let names = |lanes: &[LaneId]| lanes.iter().map(|&l| net.lane_name(l)).collect::<Vec<_>>();
    // the ego: o0 → ir0 → il1 → o1
    let path = net.shortest_path(inner_entry(0), outer(1)).unwrap();
    assert_eq!(names(&path), ["(ir0, il1)", "(il1, o1)"]);
    // back to its own arm: a U-turn over the far end of the west road
    let path = net.shortest_path(inner_entry(0), outer(0)).unwrap();
    assert_eq!(path.len(), 5, "{:?}", names(&path));
    assert_eq!(names(&path)[..2], ["(ir0, il1)", "(il1, o1)"]);
}

// ---------------------------------------------------------------------------------------------
// observation

#[test]
fn ego_row_is_normalised_like_the_seed_0_example() {
    // reference: ego at (2, 39.27), heading −π/2, 10 m/s → [1, 0.02, 0.3927, 0, −0.5, 0, −1]
    let mut env = env_with("spawn_probability = 0\ninitial_vehicle_count = 0");
    let mut obs = obs_for(&env);
    env.set_state(&[111.0 - 39.27, 10.0, 9.0], &mut obs)
        .unwrap();
    let want = [1.0, 0.02, 39.27 / 100.0, 0.0, -0.5, 0.0, -1.0];
    for (i, w) in want.iter().enumerate() {
        assert!(
            (obs[i] as f64 - w).abs() < 1e-5,
            "column {i}: {} vs {w}",
            obs[i]
        );
    }
    assert!(obs[7..].iter().all(|&v| v == 0.0), "no other rows");
    assert_eq!(obs.len(), 105);
}

#[test]
fn observation_sorts_by_lane_distance_and_drops_cars_behind() {
    let mut env = env_with("spawn_probability = 0\ninitial_vehicle_count = 0");
    let mut obs = obs_for(&env);
    env.set_state(&[50.0, 9.0, 9.0], &mut obs).unwrap();
    let mut state = env.state();
    let ego = state[STATE_HEADER_LEN..].to_vec();
    // cars 30 m ahead on the ego's lane, 9 m behind, 11 m behind (dropped), and one on the exit
    // lane beside it, 25 m ahead when projected on the ego's lane
    let net = Network::new();
    let lane = net.lane(Network::access_lane(0));
    let mut add = |position: [f64; 2], heading: f64| {
        let mut car = ego.clone();
        car[0] = position[0];
        car[1] = position[1];
        car[2] = heading;
        car[11] = 1.0;
        car[12] = 4.0;
        state.extend(car);
        state[1] += 1.0;
    };
    add(lane.position(80.0, 0.0), lane.heading_at(80.0));
    add(lane.position(41.0, 0.0), lane.heading_at(41.0));
    add(lane.position(39.0, 0.0), lane.heading_at(39.0));
    let exit = net.lane(
        (0..LANE_COUNT as LaneId)
            .find(|&l| net.lane_name(l) == "(il0, o0)")
            .unwrap(),
    );
    let beside = exit.position(100.0 - 75.0, 0.0); // (−2, 36): lane distance 75 − 50 = 25
    add(beside, exit.heading_at(25.0));
    env.set_state(&state, &mut obs).unwrap();
    let row = |r: usize| &obs[r * 7..(r + 1) * 7];
    // ego s 50 (y 61); sorted by |Δs|: 9 (y 70), 25 (the exit-lane car at (−2, 36), whose s on
    // the ego's lane is 111 − 36 = 75), 30 (y 31)
    assert!((row(1)[2] as f64 - 0.70).abs() < 1e-6, "{:?}", row(1));
    assert!(
        (row(2)[2] as f64 - 0.36).abs() < 1e-6 && (row(2)[1] as f64 + 0.02).abs() < 1e-6,
        "{:?}",
        row(2)
    );
    assert!((row(3)[2] as f64 - 0.31).abs() < 1e-6, "{:?}", row(3));
    assert!(
        row(4).iter().all(|&v| v == 0.0),
        "the car 11 m behind is not observed"
    );
}

// ---------------------------------------------------------------------------------------------
// config

#[test]
fn config_errors_name_the_field() {
    let err = |text: &str| {
        Intersection::from_table(&table(text))
            .err()
            .unwrap()
            .to_string()
    };
    let e = err("spawn_probability = 1.5");
    assert!(
        e.contains("`spawn_probability`") && e.contains("1.5"),
        "{e}"
    );
    let e = err("duraton = 3");
    assert!(e.contains("`duraton`") && e.contains("known field"), "{e}");
    let e = err("[observation]\nvehicles_count = 0");
    assert!(
        e.contains("`observation.vehicles_count`") && e.contains('0'),
        "{e}"
    );
    let e = err("[observation]\nfeatures = [\"x\", \"speed\"]");
    assert!(
        e.contains("`observation.features`") && e.contains("speed"),
        "{e}"
    );
    let e = err("[action]\ntarget_speeds = [9, 4.5]");
    assert!(e.contains("`action.target_speeds`"), "{e}");
    let e = err("[action]\ntype = \"ContinuousAction\"");
    assert!(
        e.contains("`action.type`") && e.contains("ContinuousAction"),
        "{e}"
    );
    let e = err("reward_speed_range = [9, 7]");
    assert!(e.contains("`reward_speed_range`"), "{e}");
    let e = err("duration = \"long\"");
    assert!(e.contains("`duration`") && e.contains("long"), "{e}");
    let e = err("preset = \"hard\"");
    assert!(e.contains("`preset`") && e.contains("hard"), "{e}");
    let e = err("controlled_vehicles = 2");
    assert!(e.contains("`controlled_vehicles`"), "{e}");
    let e = err("destination = \"o7\"");
    assert!(e.contains("`destination`") && e.contains("o7"), "{e}");
    let e = err("[observation]\nsee_behind = 1");
    assert!(e.contains("`observation.see_behind`"), "{e}");
}

#[test]
fn presets_and_keys() {
    let five = env_with("preset = \"five-action\"");
    assert_eq!(five.action_space(), Space::Discrete(5));
    assert_eq!(
        five.action_names(),
        ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]
    );
    let c = five.config();
    assert_eq!(
        (c.collision_reward, c.high_speed_reward, c.arrived_reward),
        (-10.0, 2.0, 5.0)
    );
    assert_eq!(c.reward_speed_range, [7.0, 9.0]);
    // keys override the preset
    let five = env_with("preset = \"five-action\"\narrived_reward = 3");
    assert_eq!(five.config().arrived_reward, 3.0);
    // the tutorial's values as keys
    let t = env_with("duration = 13\ninitial_vehicle_count = 10\nspawn_probability = 0.6\nreward_speed_range = [7, 10]\narrived_reward = 2");
    assert_eq!(t.config(), env_with("preset = \"tutorial\"").config());
    let d = Intersection::default();
    assert_eq!(d.action_space(), Space::Discrete(3));
    assert_eq!(d.action_names(), ["SLOWER", "IDLE", "FASTER"]);
    assert_eq!(d.observation_space().dim(), 105);
    assert_eq!(d.max_episode_steps(), 13);
    let built = crate::make("intersection", &toml::Table::new()).unwrap();
    assert_eq!(built.id(), "intersection");
    let small =
        env_with("[observation]\nvehicles_count = 5\nfeatures = [\"presence\", \"x\", \"y\"]");
    assert_eq!(small.observation_space().dim(), 15);
}

#[test]
fn actions_must_be_integers_in_range() {
    let mut env = Intersection::default();
    let mut obs = obs_for(&env);
    for bad in [[3.0f32], [-1.0], [1.5], [f32::NAN]] {
        let e = env.step(&bad, &mut obs).err().unwrap().to_string();
        assert!(e.contains("expected"), "{e}");
    }
    let e = env.step(&[2.5], &mut obs).err().unwrap().to_string();
    assert!(
        e.contains("2.5") && e.contains("0..=2") && e.contains("FASTER"),
        "{e}"
    );
    let e = env.step(&[1.0, 1.0], &mut obs).err().unwrap().to_string();
    assert!(e.contains("length 2"), "{e}");
    assert!(env.step(&[2.0], &mut obs).is_ok());
}

// ---------------------------------------------------------------------------------------------
// statistics against highway-env (reference table, default config)

#[derive(Debug, Default)]
struct Stats {
    episodes: usize,
    mean_return: f64,
    mean_length: f64,
    crash: f64,
    arrived: f64,
    timeout: f64,
    others_after_reset: f64,
    ego_start_s: f64,
}

/// Episodes seeded `first_seed..`; `policy(step, rng)` picks the action.
fn run_episodes(
    config: &str,
    episodes: usize,
    first_seed: u64,
    mut policy: impl FnMut(&mut ChaCha8Rng) -> f32,
) -> Stats {
    let mut env = env_with(config);
    let mut obs = obs_for(&env);
    let mut returns = Vec::with_capacity(episodes);
    let (mut length, mut crash, mut arrived, mut timeout, mut others, mut start_s) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for k in 0..episodes {
        let seed = first_seed + k as u64;
        let info = env.reset(Some(seed), &mut obs);
        others += value(&info, "others_after_reset");
        start_s += value(&info, "ego_start_s");
        let mut policy_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut ret = 0.0;
        loop {
            let out = env.step(&[policy(&mut policy_rng)], &mut obs).unwrap();
            ret += out.reward;
            length += 1.0;
            if out.terminated || out.truncated {
                crash += f64::from(u8::from(out.info.crashed));
                arrived += f64::from(u8::from(out.info.success));
                timeout += f64::from(u8::from(out.truncated && !out.terminated));
                break;
            }
        }
        returns.push(ret);
    }
    let n = episodes as f64;
    Stats {
        episodes,
        mean_return: returns.iter().sum::<f64>() / n,
        mean_length: length / n,
        crash: crash / n,
        arrived: arrived / n,
        timeout: timeout / n,
        others_after_reset: others / n,
        ego_start_s: start_s / n,
    }
}

/// A statistics target: means and standard deviations of return and length, outcome rates,
/// and the number of episodes they were measured on.
struct Target {
    source: &'static str,
    episodes: f64,
    return_mean: f64,
    return_std: f64,
    length_mean: f64,
    length_std: f64,
    crash: f64,
    arrived: f64,
    timeout: f64,
}

/// reference/intersection.md "Statistical targets": highway-env 1.12.1, default config, seeds
/// 0..99.
const REFERENCE_RANDOM: Target = Target {
    source: "reference table",
    episodes: 100.0,
    return_mean: 1.027,
    return_std: 3.227,
    length_mean: 10.45,
    length_std: 3.13,
    crash: 0.40,
    arrived: 0.12,
    timeout: 0.48,
};
const REFERENCE_IDLE: Target = Target {
    source: "reference table",
    episodes: 100.0,
    return_mean: 4.568,
    return_std: 4.906,
    length_mean: 7.37,
    length_std: 2.06,
    crash: 0.49,
    arrived: 0.52,
    timeout: 0.00,
};
/// highway-env 1.12.1 measured the same way on seeds 0..999 (uniform random actions from
/// `numpy.random.default_rng(12345)`), for tighter bounds than 100 episodes allow.
const HIGHWAY_ENV_RANDOM_1000: Target = Target {
    source: "highway-env, 1000 episodes",
    episodes: 1000.0,
    return_mean: 1.346,
    return_std: 3.600,
    length_mean: 10.111,
    length_std: 3.124,
    crash: 0.430,
    arrived: 0.163,
    timeout: 0.407,
};
const HIGHWAY_ENV_IDLE_1000: Target = Target {
    source: "highway-env, 1000 episodes",
    episodes: 1000.0,
    return_mean: 4.374,
    return_std: 4.838,
    length_mean: 7.313,
    length_std: 2.017,
    crash: 0.511,
    arrived: 0.495,
    timeout: 0.0,
};

/// Checks `got` (n episodes) against `want`. Each bound is 3.5 σ of the difference of two
/// independent estimates: σ² = v/n_want + v/n_got, with v = p(1 − p) for a rate (binomial, at
/// the target's p) and the target's variance for a mean. A rate of 0 in n_want episodes gets
/// the rule-of-three bound 3/n_want instead. With 3000 episodes of the port, against the 100 of
/// the reference table the crash rate's bound is ±0.18 and the arrival's ±0.11; against 1000
/// episodes of highway-env ±0.06 and ±0.05: a port off by a tenth in any rate fails.
fn check_statistics(policy: &str, got: &Stats, want: &Target) -> Vec<String> {
    let n = got.episodes as f64;
    let mut failures = Vec::new();
    let mut check = |name: &str, value: f64, target: f64, variance: f64| {
        let sigma = (variance / want.episodes + variance / n).sqrt();
        let bound = if variance == 0.0 {
            3.0 / want.episodes
        } else {
            3.5 * sigma
        };
        let line = format!(
            "{policy} {name}: {value:.3} vs {target:.3} ({}), bound ±{bound:.3}",
            want.source
        );
        eprintln!("{line}");
        if (value - target).abs() > bound {
            failures.push(line);
        }
    };
    check(
        "return mean",
        got.mean_return,
        want.return_mean,
        want.return_std.powi(2),
    );
    check(
        "length mean",
        got.mean_length,
        want.length_mean,
        want.length_std.powi(2),
    );
    for (name, value, p) in [
        ("crash rate", got.crash, want.crash),
        ("arrived rate", got.arrived, want.arrived),
        ("timeout rate", got.timeout, want.timeout),
    ] {
        check(name, value, p, p * (1.0 - p));
    }
    failures
}

#[test]
fn random_and_idle_policies_match_highway_env_statistics() {
    let episodes = 3000;
    let random = run_episodes("", episodes, 0, |rng| rng.gen_range(0..3) as f32);
    let idle = run_episodes("", episodes, 0, |_| 1.0);
    // always FASTER is always IDLE here: the ego starts at the top target speed
    let faster = run_episodes("", 200, 0, |_| 2.0);
    let idle_200 = run_episodes("", 200, 0, |_| 1.0);
    assert_eq!(
        (faster.mean_return, faster.mean_length),
        (idle_200.mean_return, idle_200.mean_length)
    );
    let mut failures = Vec::new();
    for target in [&REFERENCE_RANDOM, &HIGHWAY_ENV_RANDOM_1000] {
        failures.extend(check_statistics("random", &random, target));
    }
    for target in [&REFERENCE_IDLE, &HIGHWAY_ENV_IDLE_1000] {
        failures.extend(check_statistics("idle", &idle, target));
    }
    assert!(failures.is_empty(), "{failures:#?}");
    // the reset draws: 9 tries at p = 0.6 less rejections and the 20 m clearance, ego s ~ N(65, 5)
    // (highway-env, 1000 resets: 4.614 others)
    assert!(
        (idle.others_after_reset - 4.614).abs() < 0.15,
        "{}",
        idle.others_after_reset
    );
    assert!(
        (idle.ego_start_s - 65.0).abs() < 3.5 * 5.0 / (episodes as f64).sqrt(),
        "{}",
        idle.ego_start_s
    );
}

// ---------------------------------------------------------------------------------------------
// rendering

#[test]
fn render_draws_road_and_vehicles_in_the_palette() {
    let mut env = Intersection::default();
    let mut obs = obs_for(&env);
    env.reset(Some(4), &mut obs);
    let renderer = render::Renderer::new(&env);
    let mut frame = Vec::new();
    renderer.render(&env, &mut frame);
    assert_eq!(frame.len(), 600 * 600);
    assert!(frame.iter().all(|&c| (c as usize) < render::PALETTE.len()));
    let count = |colour: u8| frame.iter().filter(|&&c| c == colour).count();
    // the ego (5 × 2 m at 7.15 px/m ≈ 511 px, partly its darker front) sits at (300, 360)
    let ego_pixels = count(3) + count(8);
    assert!((350..700).contains(&ego_pixels), "{ego_pixels}");
    assert_eq!(
        frame[360 * 600 + 300],
        3,
        "ego body at the centring position"
    );
    assert!(
        count(1) > 20_000 && count(2) > 1_000,
        "road and lines drawn"
    );
    // a crashed ego turns red
    let mut state = env.state();
    state[STATE_HEADER_LEN + env.ego_index() * VEHICLE_STATE_LEN + 7] = 1.0;
    env.set_state(&state, &mut obs).unwrap();
    renderer.render(&env, &mut frame);
    let red = frame.iter().filter(|&&c| c == 6).count();
    assert!(red > 150, "{red}");
    assert!(
        frame.iter().filter(|&&c| c == 8).count() > 50,
        "the crashed ego keeps its front"
    );
    assert_eq!(frame.iter().filter(|&&c| c == 3).count(), 0);
    assert_eq!(render::to_rgb(&frame[..2]).len(), 6);
}

/// Replays episodes of highway-env (testdata/make_trace_b.py) from their reset states and
/// returns one line per episode that departs from it: after every step, every vehicle's
/// position and speed (within `tolerance`), crash flag, the reward and the flags.
fn replay_trace_b(episodes: &[serde_json::Value], tolerance: f64) -> Vec<String> {
    let mut env = env_with("spawn_probability = 0");
    let mut obs = obs_for(&env);
    let mut failures = Vec::new();
    for ep in episodes {
        let numbers = |v: &serde_json::Value| -> Vec<f64> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        };
        env.set_state(&numbers(&ep["state"]), &mut obs).unwrap();
        let seed = &ep["seed"];
        let mut failure = None;
        for (t, (a, want)) in ep["actions"]
            .as_array()
            .unwrap()
            .iter()
            .zip(ep["steps"].as_array().unwrap())
            .enumerate()
        {
            let mut last_frame: Vec<[f64; 5]> = Vec::new();
            let out = env
                .step_with_frames(&[a.as_f64().unwrap() as f32], &mut obs, |e| {
                    last_frame = e
                        .vehicles()
                        .iter()
                        .map(|v| {
                            [
                                v.position[0],
                                v.position[1],
                                v.heading(),
                                v.speed,
                                f64::from(u8::from(v.crashed)),
                            ]
                        })
                        .collect();
                })
                .unwrap();
            let vehicles = want["vehicles"].as_array().unwrap();
            if vehicles.len() != last_frame.len() {
                failure = Some(format!(
                    "step {}: {} vehicles, highway-env {}",
                    t + 1,
                    last_frame.len(),
                    vehicles.len()
                ));
            }
            for (i, (got, w)) in last_frame.iter().zip(vehicles).enumerate() {
                let w = numbers(w);
                let error = (got[0] - w[0])
                    .abs()
                    .max((got[1] - w[1]).abs())
                    .max((got[3] - w[3]).abs());
                if failure.is_none() && (error > tolerance || got[4] != w[4]) {
                    failure = Some(format!(
                        "step {} vehicle {i}: x, y, v, crashed {:?} vs highway-env {:?}",
                        t + 1,
                        [got[0], got[1], got[3], got[4]],
                        [w[0], w[1], w[3], w[4]]
                    ));
                }
            }
            let flags = (out.terminated, out.truncated);
            let want_flags = (
                want["terminated"].as_bool().unwrap(),
                want["truncated"].as_bool().unwrap(),
            );
            if failure.is_none()
                && ((out.reward - want["reward"].as_f64().unwrap()).abs() > 1e-3
                    || flags != want_flags)
            {
                failure = Some(format!(
                    "step {}: reward {} {flags:?} vs highway-env {} {want_flags:?}",
                    t + 1,
                    out.reward,
                    want["reward"]
                ));
            }
            if failure.is_some() || out.terminated || out.truncated {
                break;
            }
        }
        if let Some(f) = failure {
            failures.push(format!("seed {seed}: {f}"));
        }
    }
    failures
}

#[test]
fn trace_b_with_traffic_matches_highway_env() {
    // 12 episodes of highway-env from its own reset states (5–9 vehicles), random actions
    let json: serde_json::Value =
        serde_json::from_str(include_str!("testdata/trace_b.json")).unwrap();
    let episodes = json["episodes"].as_array().unwrap();
    assert_eq!(episodes.len(), 12);
    let failures = replay_trace_b(episodes, 1e-3);
    assert!(failures.is_empty(), "{failures:#?}");
}

/// A longer trace from `testdata/make_trace_b.py N > FILE`: `TRACE_B=FILE cargo test --release
/// -p shmrl-envs compare_trace_b_file -- --ignored --nocapture`. Measured on 400 episodes:
/// 396 within 1e-3 m for the whole episode, 399 within 0.1 m; the one that departs does so
/// where a right-of-way tie between two head-on cars is decided by the last bit of a heading.
#[test]
#[ignore]
fn compare_trace_b_file() {
    let path =
        std::env::var("TRACE_B").expect("TRACE_B: a file written by testdata/make_trace_b.py");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let episodes = json["episodes"].as_array().unwrap();
    for tolerance in [1e-3, 1e-1] {
        let failures = replay_trace_b(episodes, tolerance);
        eprintln!(
            "tolerance {tolerance}: {} of {} episodes depart",
            failures.len(),
            episodes.len()
        );
        for f in failures.iter().take(12) {
            eprintln!("  {f}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Gymnasium semantics: seeding, state, truncation, action maps

#[test]
fn same_seed_same_episode_and_seeds_differ() {
    let run = |seed: u64| {
        let mut env = Intersection::default();
        let mut obs = obs_for(&env);
        env.reset(Some(seed), &mut obs);
        let mut trace = vec![obs.clone()];
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..13 {
            let out = env.step(&[rng.gen_range(0..3) as f32], &mut obs).unwrap();
            trace.push(obs.clone());
            trace.push(vec![out.reward as f32]);
            if out.terminated || out.truncated {
                break;
            }
        }
        trace
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7)[0], run(8)[0]);
    // reset(None) continues the stream: a second episode differs from the first
    let mut env = Intersection::default();
    let mut a = obs_for(&env);
    let mut b = obs_for(&env);
    env.reset(Some(3), &mut a);
    env.reset(None, &mut b);
    assert_ne!(a, b);
}

#[test]
fn state_round_trip_continues_the_same_simulation() {
    let mut env = env_with("spawn_probability = 0");
    let mut obs = obs_for(&env);
    env.reset(Some(11), &mut obs);
    for _ in 0..2 {
        env.step(&[1.0], &mut obs).unwrap();
    }
    let state = env.state();
    assert_eq!(
        state.len(),
        STATE_HEADER_LEN + env.vehicles().len() * VEHICLE_STATE_LEN
    );
    let mut copy = env_with("spawn_probability = 0");
    let mut copy_obs = obs_for(&copy);
    copy.set_state(&state, &mut copy_obs).unwrap();
    assert_eq!(copy_obs, obs);
    assert_eq!(copy.steps(), 0, "set_state restarts the step counter");
    for a in [0.0, 2.0, 1.0] {
        let x = env.step(&[a], &mut obs).unwrap();
        let y = copy.step(&[a], &mut copy_obs).unwrap();
        for (p, q) in obs.iter().zip(&copy_obs) {
            assert!((p - q).abs() < 1e-6, "{p} vs {q}");
        }
        assert!((x.reward - y.reward).abs() < 1e-9);
    }
    let e = copy
        .set_state(&state[..10], &mut copy_obs)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("length 10"), "{e}");
    let mut bad = state.clone();
    bad[STATE_HEADER_LEN + 14] = 25.0;
    let e = copy
        .set_state(&bad, &mut copy_obs)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("target lane") && e.contains("25"), "{e}");
}

#[test]
fn stopping_alone_truncates_at_the_duration() {
    let mut env = env_with("spawn_probability = 0");
    let mut obs = obs_for(&env);
    env.set_state(&[20.0, 10.0, 9.0], &mut obs).unwrap();
    for t in 1..=13 {
        let out = env.step(&[0.0], &mut obs).unwrap();
        assert!(!out.terminated && !out.info.crashed, "step {t}");
        assert_eq!(out.truncated, t == 13, "step {t}");
        if t >= 4 {
            // stopped below the reward's speed range
            assert_eq!(out.reward, 0.0);
            assert!(value(&out.info, "speed") < 1.0);
        }
    }
}

#[test]
fn five_action_map_moves_the_target_speed_by_name() {
    let mut env = env_with("preset = \"five-action\"\nspawn_probability = 0");
    let mut obs = obs_for(&env);
    // 0 LANE_LEFT, 2 LANE_RIGHT and 3 FASTER act as IDLE at the top speed
    let mut targets = Vec::new();
    env.set_state(&[20.0, 10.0, 9.0], &mut obs).unwrap();
    for a in [0.0, 2.0, 3.0, 1.0, 4.0, 4.0, 3.0] {
        env.step(&[a], &mut obs).unwrap();
        targets.push(env.ego().target_speed);
    }
    assert_eq!(targets, [9.0, 9.0, 9.0, 9.0, 4.5, 0.0, 4.5]);
    let e = env.step(&[5.0], &mut obs).err().unwrap().to_string();
    assert!(e.contains("0..=4") && e.contains("4 SLOWER"), "{e}");
}

#[test]
fn reset_info_reports_the_start() {
    let mut env = Intersection::default();
    let mut obs = obs_for(&env);
    let info = env.reset(Some(0), &mut obs);
    assert_eq!(
        value(&info, "others_after_reset"),
        (env.vehicles().len() - 1) as f64
    );
    let s = value(&info, "ego_start_s");
    let lane = env.network().lane(Network::access_lane(0));
    let (s_now, _) = lane.local_coordinates(env.ego().position);
    assert!((s - s_now).abs() < 1e-9);
    assert_eq!(value(&info, "speed"), 10.0);
    assert!(!info.success && !info.crashed);
    // nobody starts within 20 m of the ego
    for (i, v) in env.vehicles().iter().enumerate() {
        if i != env.ego_index() {
            let d = ((v.position[0] - env.ego().position[0]).powi(2)
                + (v.position[1] - env.ego().position[1]).powi(2))
            .sqrt();
            assert!(d >= 20.0, "vehicle {i} at {d} m");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// time semantics (not in highway-env): the time column and time_limit_terminal

/// The full state of `env` with one more car: a copy of the ego at `s` on (o0, ir0), an IDM
/// driver with `speed` and `target_speed`.
fn with_car_ahead(env: &Intersection, s: f64, speed: f64, target_speed: f64) -> Vec<f64> {
    let mut state = env.state();
    let mut car = state[STATE_HEADER_LEN..STATE_HEADER_LEN + VEHICLE_STATE_LEN].to_vec();
    let net = Network::new();
    let lane = net.lane(Network::access_lane(0));
    let p = lane.position(s, 0.0);
    (car[0], car[1], car[2]) = (p[0], p[1], lane.heading_at(s));
    (car[3], car[4]) = (speed, target_speed);
    (car[11], car[12]) = (1.0, 4.0);
    state.extend(car);
    state[1] += 1.0;
    state
}

#[test]
fn time_feature_appends_the_fraction_of_the_duration_left_to_observed_rows() {
    let base = "spawn_probability = 0\ninitial_vehicle_count = 0";
    let mut plain = env_with(base);
    let mut timed = env_with(&format!("{base}\nobservation.time_feature = true"));
    assert_eq!(plain.observation_space().dim(), 105);
    assert_eq!(plain.observation_shape(), [15, 7]);
    assert_eq!(timed.observation_space().dim(), 120);
    assert_eq!(timed.observation_shape(), [15, 8]);
    let (mut obs7, mut obs8) = (obs_for(&plain), obs_for(&timed));
    plain.set_state(&[20.0, 10.0, 9.0], &mut obs7).unwrap();
    let state = with_car_ahead(&plain, 50.0, 8.0, 9.0);
    plain.set_state(&state, &mut obs7).unwrap();
    timed.set_state(&state, &mut obs8).unwrap();
    // Every row: the same 7 features, then the time left in rows that hold a vehicle.
    let check = |obs7: &[f32], obs8: &[f32], left: f32, when: &str| {
        let mut present = 0;
        for r in 0..15 {
            let (row7, row8) = (&obs7[r * 7..(r + 1) * 7], &obs8[r * 8..(r + 1) * 8]);
            assert_eq!(&row8[..7], row7, "{when}: row {r} features");
            let expected = if row7[0] == 1.0 { left } else { 0.0 };
            assert_eq!(row8[7], expected, "{when}: row {r} time column");
            present += usize::from(row7[0] == 1.0);
        }
        present
    };
    assert_eq!(
        check(&obs7, &obs8, 1.0, "after set_state"),
        2,
        "the ego and the car"
    );
    // SLOWER: the ego stops on its lane and the episode runs to the time limit (13 steps).
    for t in 1..=13u32 {
        let a = plain.step(&[0.0], &mut obs7).unwrap();
        let b = timed.step(&[0.0], &mut obs8).unwrap();
        assert_eq!(
            (a.reward, a.terminated, a.truncated),
            (b.reward, b.terminated, b.truncated)
        );
        assert_eq!(b.truncated, t == 13, "step {t}");
        let left = (13 - t) as f32 / 13.0;
        assert_eq!(timed.time_left() as f32, left, "step {t}");
        let present = check(&obs7, &obs8, left, &format!("step {t}"));
        assert!(present >= 1, "step {t}: the ego row");
    }
    assert!(
        obs8[7] == 0.0 && obs8[0] == 1.0,
        "the last step: no time left"
    );
    // a reset starts the clock again
    timed.reset(Some(3), &mut obs8);
    assert_eq!(obs8[7], 1.0);
    let rows_with_time = (0..15).filter(|r| obs8[r * 8 + 7] == 1.0).count();
    let rows_present = (0..15).filter(|r| obs8[r * 8] == 1.0).count();
    assert_eq!(rows_with_time, rows_present);
}

#[test]
fn time_limit_terminal_reports_the_timeout_as_terminated() {
    let base = "spawn_probability = 0\ninitial_vehicle_count = 0\nduration = 3";
    for flag in [false, true] {
        let mut env = env_with(&format!("{base}\ntime_limit_terminal = {flag}"));
        let mut obs = obs_for(&env);
        env.set_state(&[20.0, 10.0, 9.0], &mut obs).unwrap();
        let outs: Vec<_> = (0..3)
            .map(|_| env.step(&[0.0], &mut obs).unwrap())
            .collect();
        for out in &outs[..2] {
            assert!(!out.terminated && !out.truncated, "flag {flag}");
            assert!(!out.info.time_limit, "flag {flag}");
        }
        let last = &outs[2];
        assert!(!last.info.crashed && !last.info.success);
        // the deadline is reported alike under both semantics
        assert!(last.info.time_limit, "flag {flag}");
        // off: highway-env 1.12.1 (truncated); on: the pre-2022 semantics (terminated)
        assert_eq!(
            (last.terminated, last.truncated),
            (flag, !flag),
            "flag {flag}"
        );
    }
}

#[test]
fn crashes_and_arrivals_keep_their_flags_under_time_limit_terminal() {
    // A stopped car 7 m ahead of the ego (a 2 m gap), which keeps coming at 10 m/s.
    for (duration, flag) in [(13, false), (13, true), (1, false), (1, true)] {
        let text = format!(
            "spawn_probability = 0\ninitial_vehicle_count = 0\nduration = {duration}\ntime_limit_terminal = {flag}"
        );
        let mut env = env_with(&text);
        let mut obs = obs_for(&env);
        env.set_state(&[20.0, 10.0, 9.0], &mut obs).unwrap();
        let state = with_car_ahead(&env, 27.0, 0.0, 0.0);
        env.set_state(&state, &mut obs).unwrap();
        let out = env.step(&[1.0], &mut obs).unwrap();
        assert!(out.info.crashed && out.terminated, "{text}");
        // the crash and the time-out at once: both flags unless the time-out is terminal
        assert_eq!(out.truncated, duration == 1 && !flag, "{text}");
    }
    // Trace A arrives at step 12; with duration 12 the time-out falls on the same step.
    let (_, steps) = trace_a();
    for (duration, flag) in [(13, false), (13, true), (12, false), (12, true)] {
        let text = format!(
            "spawn_probability = 0\ninitial_vehicle_count = 0\nduration = {duration}\ntime_limit_terminal = {flag}"
        );
        let mut env = env_with(&text);
        let mut obs = obs_for(&env);
        env.set_state(&[60.0, 10.0, 9.0], &mut obs).unwrap();
        for (k, step) in steps.iter().enumerate() {
            let out = env
                .step(&[step["action"].as_f64().unwrap() as f32], &mut obs)
                .unwrap();
            let last = k == 11;
            assert_eq!(out.info.success, last, "{text}: step {}", k + 1);
            assert_eq!(out.terminated, last, "{text}: step {}", k + 1);
            assert_eq!(
                out.truncated,
                last && duration == 12 && !flag,
                "{text}: step {}",
                k + 1
            );
        }
    }
}

#[test]
fn acceleration_feature_reads_each_vehicles_last_acceleration_normalised_by_its_range() {
    let base = "spawn_probability = 0\ninitial_vehicle_count = 0\n\
                observation.features = [\"presence\", \"vx\", \"acceleration\"]";
    let mut env = env_with(base);
    assert_eq!(env.observation_shape(), [15, 3]);
    let mut obs = obs_for(&env);
    env.set_state(&[20.0, 10.0, 9.0], &mut obs).unwrap();
    let state = with_car_ahead(&env, 50.0, 4.0, 9.0);
    env.set_state(&state, &mut obs).unwrap();
    // SLOWER brakes the ego hard while the car ahead speeds up towards its target
    let mut seen = [false; 2];
    for step in 0..3 {
        env.step(&[0.0], &mut obs).unwrap();
        let ego = env.ego().acceleration;
        let car = other_car(&env).acceleration;
        let expect = |a: f64| (a / 6.0).clamp(-1.0, 1.0) as f32;
        assert_eq!(obs[2], expect(ego), "step {step}: the ego's row");
        assert_eq!(obs[5], expect(car), "step {step}: the car's row");
        seen[0] |= ego < -0.5;
        seen[1] |= car > 0.5;
    }
    assert_eq!(seen, [true, true], "the ego braked and the car accelerated");
    // its own range, when given, replaces ±6 m/s²; the other features keep highway-env's
    let mut wide = env_with(&format!(
        "{base}\nobservation.features_range = {{ acceleration = [-12.0, 12.0] }}"
    ));
    let mut wide_obs = obs_for(&wide);
    wide.set_state(&state, &mut wide_obs).unwrap();
    wide.step(&[0.0], &mut wide_obs).unwrap();
    let car = other_car(&wide);
    assert_eq!(
        wide_obs[5],
        (car.acceleration / 12.0).clamp(-1.0, 1.0) as f32
    );
    let vx = car.speed * car.direction()[0];
    assert_eq!(wide_obs[4], vx as f32, "vx raw without its range");
}

#[test]
fn centre_features_read_the_distance_and_time_to_the_centre_along_the_heading() {
    let base = "spawn_probability = 0\ninitial_vehicle_count = 0\n\
                observation.features = [\"presence\", \"centre_ahead\", \"time_to_centre\"]";
    let mut env = env_with(base);
    let mut obs = obs_for(&env);
    env.reset(Some(4), &mut obs);
    let expect = |env: &Intersection| {
        let ego = env.ego();
        let d = ego.direction();
        let ahead = -(ego.position[0] * d[0] + ego.position[1] * d[1]);
        let time = ahead / ego.speed.max(1.0);
        (
            (ahead / 100.0).clamp(-1.0, 1.0) as f32,
            (time / 13.0).clamp(-1.0, 1.0) as f32,
            ahead,
        )
    };
    let (ahead, time, metres) = expect(&env);
    assert_eq!((obs[1], obs[2]), (ahead, time), "at the reset");
    assert!(
        metres > 20.0,
        "the ego starts short of the centre: {metres} m"
    );
    // FASTER until the ego is past the centre: both turn negative.
    let mut passed = false;
    for step in 0..13 {
        let out = env.step(&[2.0], &mut obs).unwrap();
        let (ahead, time, metres) = expect(&env);
        assert_eq!((obs[1], obs[2]), (ahead, time), "step {step}");
        passed |= metres < 0.0 && obs[1] < 0.0 && obs[2] < 0.0;
        if out.terminated || out.truncated {
            break;
        }
    }
    assert!(passed, "the ego drove past the centre");
}

fn other_car(env: &Intersection) -> &Vehicle {
    let ego = env.ego() as *const Vehicle;
    env.vehicles
        .iter()
        .find(|v| !std::ptr::eq(*v, ego))
        .unwrap()
}

#[test]
fn forgetting_the_unobserved_keeps_the_observation_and_drops_the_rest() {
    let mut env = env_with("preset = \"tutorial\"");
    let mut obs = vec![0.0; env.observation_space().dim()];
    let columns = env.observation_shape()[1];
    let (mut dropped_somewhere, mut equal, mut checked) = (false, 0, 0);
    for seed in 0..20 {
        env.reset(Some(seed), &mut obs);
        for _ in 0..6 {
            let step = env.step(&[2.0], &mut obs).unwrap();
            if step.terminated || step.truncated {
                break;
            }
            let mut known = env.clone();
            known.forget_unobserved();
            let mut known_obs = vec![0.0; obs.len()];
            known.observe(&mut known_obs);
            assert_eq!(known.ego().position, env.ego().position);
            // Every car the copy knows was in the step's observation (cars that left the road
            // at the exits after it are gone from both the env and the copy).
            let rows = |o: &[f32]| -> Vec<Vec<f32>> {
                o.chunks(columns)
                    .filter(|r| r[0] > 0.5)
                    .map(<[f32]>::to_vec)
                    .collect()
            };
            let (seen, known_rows) = (rows(&obs), rows(&known_obs));
            assert!(known_rows.iter().all(|r| seen.contains(r)), "seed {seed}");
            assert_eq!(known.vehicles().len(), known_rows.len(), "seed {seed}");
            checked += 1;
            equal += usize::from(known_obs == obs);
            dropped_somewhere |= known.vehicles().len() < env.vehicles().len();
            let (lo, hi) = IDM_DELTA_RANGE;
            for v in known.vehicles() {
                if let Driver::Idm { delta, .. } = v.driver {
                    assert_eq!(delta, (lo + hi) / 2.0);
                }
            }
        }
    }
    assert!(dropped_somewhere, "some car is out of sight in 20 episodes");
    assert!(
        equal * 10 >= checked * 9,
        "{equal} of {checked} observations equal"
    );
}
