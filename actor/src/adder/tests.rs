//! Rows computed by hand: n = 3, γ = 0.5 (discounts 1/2, 1/4, 1/8), obs and action of one
//! number each; the step from s_t has action 10 + t and reward t + 1.

use super::*;
use shmrl_envs::Info;

fn step(reward: f64, terminated: bool, truncated: bool) -> Step {
    Step {
        reward,
        terminated,
        truncated,
        info: Info::default(),
    }
}

/// One read-back row: (obs, action, return, next_obs, terminated, truncated, discount).
type Row = (f32, f32, f32, f32, bool, bool, f32);

const LAYOUT: RowLayout = RowLayout::new(1, 1);

fn rows(out: &[f32]) -> Vec<Row> {
    out.chunks_exact(LAYOUT.row_len())
        .map(|r| {
            let t = LAYOUT.read(r);
            let (o, a, n) = (t.obs[0], t.action[0], t.next_obs[0]);
            (o, a, t.reward, n, t.terminated, t.truncated, t.discount)
        })
        .collect()
}

/// Steps env `env` through `rewards` from s_0 = `first`, the last step ending the episode with
/// `end` = (terminated, truncated); returns the rows completed after each step.
fn episode(
    adder: &mut Adder,
    env: usize,
    first: f32,
    rewards: &[f64],
    end: (bool, bool),
) -> Vec<Vec<Row>> {
    let mut after = Vec::new();
    for (t, &r) in rewards.iter().enumerate() {
        let s = first + t as f32;
        let last = t + 1 == rewards.len();
        let (term, trunc) = if last { end } else { (false, false) };
        let mut out = Vec::new();
        let a = [10.0 + t as f32];
        adder.add(env, &[s], &a, &step(r, term, trunc), &[s + 1.0], &mut out);
        after.push(rows(&out));
    }
    after
}

#[test]
fn three_step_returns_of_a_terminated_episode() {
    let mut adder = Adder::new(LAYOUT, 1, 3, 0.5);
    let after = episode(
        &mut adder,
        0,
        0.0,
        &[1.0, 2.0, 3.0, 4.0, 5.0],
        (true, false),
    );
    assert!(
        after[0].is_empty() && after[1].is_empty(),
        "fewer than 3 steps held"
    );
    // R_0 = 1 + 2/2 + 3/4, R_1 = 2 + 3/2 + 4/4: both bootstrap from 3 steps later with 1/8
    assert_eq!(after[2], [(0.0, 10.0, 2.75, 3.0, false, false, 0.125)]);
    assert_eq!(after[3], [(1.0, 11.0, 4.5, 4.0, false, false, 0.125)]);
    // the end: R_2 = 3 + 4/2 + 5/4, R_3 = 4 + 5/2, R_4 = 5, all from the final s_5, terminated
    assert_eq!(
        after[4],
        [
            (2.0, 12.0, 6.25, 5.0, true, false, 0.125),
            (3.0, 13.0, 6.5, 5.0, true, false, 0.25),
            (4.0, 14.0, 5.0, 5.0, true, false, 0.5),
        ]
    );
    assert_eq!(adder.pending(0), 0);
}

#[test]
fn a_truncated_episode_bootstraps_from_its_final_observation() {
    let mut adder = Adder::new(LAYOUT, 1, 3, 0.5);
    let after = episode(
        &mut adder,
        0,
        0.0,
        &[1.0, 2.0, 3.0, 4.0, 5.0],
        (false, true),
    );
    assert_eq!(after[2], [(0.0, 10.0, 2.75, 3.0, false, false, 0.125)]);
    assert_eq!(after[3], [(1.0, 11.0, 4.5, 4.0, false, false, 0.125)]);
    // s_5 is the truncating step's observation; each row bootstraps from it with γ^m
    assert_eq!(
        after[4],
        [
            (2.0, 12.0, 6.25, 5.0, false, true, 0.125),
            (3.0, 13.0, 6.5, 5.0, false, true, 0.25),
            (4.0, 14.0, 5.0, 5.0, false, true, 0.5),
        ]
    );
    // the next episode (from a reset obs 100) starts an empty window
    let after = episode(&mut adder, 0, 100.0, &[7.0], (false, false));
    assert!(after[0].is_empty());
    assert_eq!(adder.pending(0), 1);
}

#[test]
fn an_episode_shorter_than_n_flushes_every_step() {
    let mut adder = Adder::new(LAYOUT, 1, 3, 0.5);
    let after = episode(&mut adder, 0, 0.0, &[1.0, 2.0], (true, false));
    assert!(after[0].is_empty());
    // R_0 = 1 + 2/2 with 1/4, R_1 = 2 with 1/2, both from s_2
    assert_eq!(
        after[1],
        [
            (0.0, 10.0, 2.0, 2.0, true, false, 0.25),
            (1.0, 11.0, 2.0, 2.0, true, false, 0.5),
        ]
    );
    // a one-step episode that both terminates and truncates keeps both flags
    let after = episode(&mut adder, 0, 50.0, &[-4.0], (true, true));
    assert_eq!(after[0], [(50.0, 10.0, -4.0, 51.0, true, true, 0.5)]);
}

#[test]
fn one_step_rows_are_the_plain_transitions() {
    let gamma = 0.99;
    let mut adder = Adder::new(RowLayout::new(2, 1), 1, 1, gamma);
    /// (obs, action, reward, next_obs, terminated, truncated)
    type PlainStep = ([f32; 2], f32, f64, [f32; 2], bool, bool);
    let steps: [PlainStep; 4] = [
        ([0.5, -1.0], 2.0, 0.25, [0.75, -0.5], false, false),
        ([0.75, -0.5], 0.0, -1.5, [1.0, 0.0], false, true),
        ([3.0, 4.0], 1.0, 1e-3, [5.0, 6.0], false, false),
        ([5.0, 6.0], 2.0, 9.0, [7.0, 8.0], true, false),
    ];
    for (o, a, r, o2, term, trunc) in steps {
        let mut out = Vec::new();
        adder.add(0, &o, &[a], &step(r, term, trunc), &o2, &mut out);
        let mut plain = vec![];
        plain.extend_from_slice(&o);
        plain.extend_from_slice(&[a, r as f32]);
        plain.extend_from_slice(&o2);
        plain.extend_from_slice(&[f32::from(u8::from(term)), f32::from(u8::from(trunc))]);
        plain.push(gamma as f32);
        assert_eq!(out, plain);
        assert_eq!(adder.pending(0), 0);
    }
}

#[test]
fn interleaved_envs_keep_their_windows_apart() {
    let mut adder = Adder::new(LAYOUT, 2, 2, 0.5);
    let mut out = Vec::new();
    // env 0 from s = 0: rewards 1, 2, 3, no end; env 1 from s = 20: rewards 10, 20, truncated
    adder.add(
        0,
        &[0.0],
        &[10.0],
        &step(1.0, false, false),
        &[1.0],
        &mut out,
    );
    adder.add(
        1,
        &[20.0],
        &[30.0],
        &step(10.0, false, false),
        &[21.0],
        &mut out,
    );
    assert!(out.is_empty());
    adder.add(
        0,
        &[1.0],
        &[11.0],
        &step(2.0, false, false),
        &[2.0],
        &mut out,
    );
    adder.add(
        1,
        &[21.0],
        &[31.0],
        &step(20.0, false, true),
        &[22.0],
        &mut out,
    );
    adder.add(
        0,
        &[2.0],
        &[12.0],
        &step(3.0, false, false),
        &[3.0],
        &mut out,
    );
    assert_eq!(
        rows(&out),
        [
            (0.0, 10.0, 2.0, 2.0, false, false, 0.25),
            (20.0, 30.0, 20.0, 22.0, false, true, 0.25),
            (21.0, 31.0, 20.0, 22.0, false, true, 0.5),
            (1.0, 11.0, 3.5, 3.0, false, false, 0.25),
        ]
    );
    assert_eq!((adder.pending(0), adder.pending(1)), (1, 0));
}

#[test]
fn flush_writes_the_held_steps_as_shorter_rows_that_bootstrap() {
    let mut adder = Adder::new(LAYOUT, 2, 3, 0.5);
    // env 1 holds two steps of an episode that goes on: s_0 → s_1 → s_2
    let after = episode(&mut adder, 1, 0.0, &[1.0, 2.0], (false, false));
    assert!(after.iter().all(|rows| rows.is_empty()));
    let mut out = Vec::new();
    adder.flush(0, &[0.0], &mut out);
    assert!(out.is_empty(), "env 0 holds nothing");
    adder.flush(1, &[2.0], &mut out);
    // R_0 = 1 + 2/2 with 1/4, R_1 = 2 with 1/2, both from s_2, neither flag
    assert_eq!(
        rows(&out),
        [
            (0.0, 10.0, 2.0, 2.0, false, false, 0.25),
            (1.0, 11.0, 2.0, 2.0, false, false, 0.5),
        ]
    );
    assert_eq!(adder.pending(1), 0);
    out.clear();
    adder.flush(1, &[2.0], &mut out);
    assert!(out.is_empty(), "a second flush writes nothing");
}
