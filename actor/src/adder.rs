//! The adder: turns each env's steps into n-step transition rows (Sutton & Barto §7.1; the rows
//! Acme's n-step adder writes).
//!
//! Per env it keeps the last n steps `(s_t, a_t, r_t)`. Once n are held, the oldest leaves as
//! `(s_t, a_t, Σ_{k<n} γ^k r_{t+k}, s_{t+n}, 0, 0, γ^n)`. When an episode ends, every held step
//! leaves at once, each with the m ≤ n rewards left in its episode: `next_obs` is the final
//! observation of the step that ended it (never the reset's), `terminated`/`truncated` are that
//! step's flags and the discount is γ^m, so a truncated row bootstraps from the last real
//! observation and a terminated one does not bootstrap. Steps held when the actor stops leave
//! through [`Adder::flush`] as shorter rows.

use shmrl_envs::Step;
use shmrl_proto::wire::{RowLayout, Transition};

/// The n-step windows of `envs` envs.
pub struct Adder {
    layout: RowLayout,
    n: usize,
    gamma: f64,
    windows: Vec<Window>,
}

/// One env's last steps, a ring of n: `obs` and `action` of each, and its reward.
struct Window {
    steps: Vec<f32>,
    rewards: Vec<f64>,
    start: usize,
    len: usize,
}

impl Adder {
    /// Panics if `n` is 0 (`algorithm.n_step` is validated ≥ 1 with the topology).
    pub fn new(layout: RowLayout, envs: usize, n: usize, gamma: f64) -> Adder {
        assert!(n >= 1, "n-step adder needs n ≥ 1, got {n}");
        let width = layout.obs_dim + layout.action_dim;
        let windows = (0..envs)
            .map(|_| Window {
                steps: vec![0.0; n * width],
                rewards: vec![0.0; n],
                start: 0,
                len: 0,
            })
            .collect();
        Adder {
            layout,
            n,
            gamma,
            windows,
        }
    }

    /// Steps env `env` took and not yet written as a row.
    pub fn pending(&self, env: usize) -> usize {
        self.windows[env].len
    }

    /// Adds env `env`'s step `obs --action--> next_obs` (`step` its reward and flags) and
    /// appends the rows it completes to `out`: none while fewer than n steps are held, one, or
    /// every held step when the step ends the episode.
    pub fn add(
        &mut self,
        env: usize,
        obs: &[f32],
        action: &[f32],
        step: &Step,
        next_obs: &[f32],
        out: &mut Vec<f32>,
    ) {
        let (reward, terminated, truncated) = (step.reward, step.terminated, step.truncated);
        let (n, gamma, layout) = (self.n, self.gamma, self.layout);
        let (obs_dim, width) = (layout.obs_dim, layout.obs_dim + layout.action_dim);
        let w = &mut self.windows[env];
        let slot = (w.start + w.len) % n;
        w.steps[slot * width..slot * width + obs_dim].copy_from_slice(obs);
        w.steps[slot * width + obs_dim..(slot + 1) * width].copy_from_slice(action);
        w.rewards[slot] = reward;
        w.len += 1;
        let done = terminated || truncated;
        while w.len == n || (done && w.len > 0) {
            w.emit_oldest(layout, gamma, next_obs, (terminated, truncated), out);
        }
    }

    /// Appends every step env `env` still holds as a row of the m < n rewards it has, towards
    /// `obs` (the observation its latest step reached) with discount γ^m and neither flag set: a
    /// correct m-step target of an episode that goes on. Called once the actor stops stepping.
    pub fn flush(&mut self, env: usize, obs: &[f32], out: &mut Vec<f32>) {
        let (gamma, layout) = (self.gamma, self.layout);
        let w = &mut self.windows[env];
        while w.len > 0 {
            w.emit_oldest(layout, gamma, obs, (false, false), out);
        }
    }
}

impl Window {
    /// Writes the oldest held step as a row over the rewards held from it on (m of them,
    /// discount γ^m) towards `next_obs` with `ends` = (terminated, truncated), then drops it.
    fn emit_oldest(
        &mut self,
        layout: RowLayout,
        gamma: f64,
        next_obs: &[f32],
        ends: (bool, bool),
        out: &mut Vec<f32>,
    ) {
        let (n, width) = (self.rewards.len(), layout.obs_dim + layout.action_dim);
        let (mut ret, mut discount) = (0.0, 1.0);
        for k in 0..self.len {
            ret += discount * self.rewards[(self.start + k) % n];
            discount *= gamma;
        }
        let first = &self.steps[self.start * width..(self.start + 1) * width];
        layout.push(
            &Transition {
                obs: &first[..layout.obs_dim],
                action: &first[layout.obs_dim..],
                reward: ret as f32,
                next_obs,
                terminated: ends.0,
                truncated: ends.1,
                discount: discount as f32,
            },
            out,
        );
        self.start = (self.start + 1) % n;
        self.len -= 1;
    }
}

#[cfg(test)]
mod tests;
