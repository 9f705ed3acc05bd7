//! The actor's envs: K of them stepped together, with one batched policy call per step, the
//! exploration of each (Gaussian noise or ε-greedy) and their episodes' bookkeeping. What the
//! steps produce goes to a [`StepSink`].

use crate::exploration::{EpsilonGreedy, Exploration, GaussianSchedule};
use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use shmrl_envs::{Env, Space, Step};
use shmrl_policy::{layout_for_env, DiscreteRandomPolicy, Policy, RandomPolicy};
use shmrl_proto::layout::PolicyLayout;
use shmrl_proto::spec::{derive_seed, episode_seed, SeedUse};
use shmrl_proto::wire::{RowLayout, MAX_ACTORS};
use shmrl_proto::Topology;

/// A finished episode, as the env loop saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    pub env: usize,
    pub episode_return: f64,
    pub length: u32,
    pub success: bool,
    pub crashed: bool,
    pub terminated: bool,
    pub truncated: bool,
    /// σ of the Gaussian noise, or ε of ε-greedy, when it ended.
    pub exploration: f64,
}

/// Where each step goes.
pub trait StepSink {
    /// Env `env` went `obs --action--> next_obs`; `next_obs` is the step's own final
    /// observation also when the episode ends (the reset comes after).
    fn transition(
        &mut self,
        env: usize,
        obs: &[f32],
        action: &[f32],
        step: &Step,
        next_obs: &[f32],
    ) -> Result<()>;
    fn episode_end(&mut self, end: EpisodeEnd, env_steps: u64) -> Result<()>;
}

struct Slot {
    env: Box<dyn Env>,
    obs: Vec<f32>,
    episode_return: f64,
    episode_length: u32,
    exploration: Exploration,
}

pub struct EnvLoop {
    slots: Vec<Slot>,
    rows: RowLayout,
    action_space: Space,
    layout: PolicyLayout,
    low: Vec<f32>,
    high: Vec<f32>,
    random: Box<dyn Policy>,
    rng: ChaCha8Rng,
    batch_obs: Vec<f32>,
    actions: Vec<f32>,
    next_obs: Vec<f32>,
    actors: u64,
    random_steps: u64,
    /// Env steps taken by this actor (all its envs).
    pub env_steps: u64,
    pub episodes: u64,
    /// Steps whose continuous action left the box and was clipped into it before the env saw
    /// it (so the stored row holds the action the env applied).
    pub clipped_actions: u64,
}

/// Clips a finite action into `[low, high]`; true if any component was outside. A NaN is left
/// for the env to refuse by name.
fn clip_into(action: &mut [f32], low: &[f32], high: &[f32]) -> bool {
    let mut clipped = false;
    for ((a, &lo), &hi) in action.iter_mut().zip(low).zip(high) {
        if *a < lo || *a > hi {
            *a = a.clamp(lo, hi);
            clipped = true;
        }
    }
    clipped
}

impl EnvLoop {
    /// Actor `index`'s envs in its life `life`, each reset with its own training seed: a
    /// restarted actor does not replay the episodes of its earlier lives.
    pub fn new(topo: &Topology, index: usize, life: u32) -> Result<EnvLoop> {
        // Life 0 keeps the seeds of an actor that never restarts.
        let stream = life as usize * MAX_ACTORS + index;
        let k = topo.actors.envs_per_actor;
        let envs = (0..k)
            .map(|_| {
                shmrl_envs::make(&topo.env.id, &topo.env.params)
                    .with_context(|| format!("env section of the topology (id {:?})", topo.env.id))
            })
            .collect::<Result<Vec<_>>>()?;
        let obs_dim = envs[0].observation_space().dim();
        let action_space = envs[0].action_space();
        let act_dim = action_space.dim();
        let layout = layout_for_env(&topo.algorithm, &topo.env.id, obs_dim, &action_space)?;
        let (low, high) = match &action_space {
            Space::Box { low, high } => (low.clone(), high.clone()),
            Space::Discrete(n) => (vec![0.0], vec![(*n - 1) as f32]),
        };
        // Ape-X's i and N run over every env of the fleet.
        let fleet_envs = topo.actors.count * k;
        let slots = envs
            .into_iter()
            .enumerate()
            .map(|(e, mut env)| {
                let exploration = match (&action_space, topo.algorithm.q_learning()) {
                    (Space::Discrete(n), Some(q)) => Exploration::EpsilonGreedy(
                        EpsilonGreedy::new(&q.epsilon, *n, index * k + e, fleet_envs),
                    ),
                    _ => Exploration::Gaussian(GaussianSchedule::new(&topo.actors.exploration)),
                };
                let mut obs = vec![0.0; obs_dim];
                let seed =
                    episode_seed(topo.run.seed, SeedUse::Training, (stream * 4096 + e) as u64);
                env.reset(Some(seed), &mut obs);
                Slot {
                    env,
                    obs,
                    episode_return: 0.0,
                    episode_length: 0,
                    exploration,
                }
            })
            .collect();
        let random_rng =
            ChaCha8Rng::seed_from_u64(derive_seed(topo.run.seed, "actor-random", stream as u64));
        let random: Box<dyn Policy> = match &action_space {
            Space::Discrete(n) => Box::new(DiscreteRandomPolicy {
                n: *n,
                rng: random_rng,
            }),
            Space::Box { .. } => Box::new(RandomPolicy {
                low: low.clone(),
                high: high.clone(),
                rng: random_rng,
            }),
        };
        Ok(EnvLoop {
            slots,
            rows: RowLayout::new(obs_dim, act_dim),
            action_space,
            layout,
            low,
            high,
            random,
            rng: ChaCha8Rng::seed_from_u64(derive_seed(topo.run.seed, "actor", stream as u64)),
            batch_obs: vec![0.0; k * obs_dim],
            actions: vec![0.0; k * act_dim],
            next_obs: vec![0.0; obs_dim],
            actors: topo.actors.count as u64,
            random_steps: topo.actors.random_steps,
            env_steps: 0,
            episodes: 0,
            clipped_actions: 0,
        })
    }

    /// Observation and action sizes of the rows these envs produce.
    pub fn rows(&self) -> RowLayout {
        self.rows
    }

    /// The policy layout the actor runs for these envs and the topology's algorithm.
    pub fn policy_layout(&self) -> &PolicyLayout {
        &self.layout
    }

    pub fn action_space(&self) -> &Space {
        &self.action_space
    }

    /// Env `env`'s current observation.
    pub fn observation(&self, env: usize) -> &[f32] {
        &self.slots[env].obs
    }

    pub fn envs(&self) -> usize {
        self.slots.len()
    }

    /// One step of every env: random actions until `policy` exists and the warm-up is over,
    /// then the policy plus exploration (its schedules count the fleet's steps as this
    /// actor's times the fleet size).
    pub fn step(&mut self, policy: Option<&mut dyn Policy>, sink: &mut dyn StepSink) -> Result<()> {
        let (obs_dim, act_dim, k) = (self.rows.obs_dim, self.rows.action_dim, self.slots.len());
        for (e, slot) in self.slots.iter().enumerate() {
            self.batch_obs[e * obs_dim..(e + 1) * obs_dim].copy_from_slice(&slot.obs);
        }
        let fleet_steps = self.env_steps * self.actors;
        match policy {
            Some(p) if self.env_steps >= self.random_steps => {
                p.act(&self.batch_obs, k, &mut self.actions);
                for (e, slot) in self.slots.iter().enumerate() {
                    slot.exploration.perturb(
                        &mut self.rng,
                        &mut self.actions[e * act_dim..(e + 1) * act_dim],
                        &self.low,
                        &self.high,
                        fleet_steps,
                    );
                }
            }
            _ => self.random.act(&self.batch_obs, k, &mut self.actions),
        }
        if matches!(self.action_space, Space::Box { .. }) {
            for action in self.actions.chunks_exact_mut(act_dim) {
                if clip_into(action, &self.low, &self.high) {
                    if self.clipped_actions == 0 {
                        tracing::warn!(
                            "an action left the action box and was clipped into it \
                             (logged once, counted in clipped_actions)"
                        );
                    }
                    self.clipped_actions += 1;
                }
            }
        }
        for (e, slot) in self.slots.iter_mut().enumerate() {
            let action = &self.actions[e * act_dim..(e + 1) * act_dim];
            let step = slot.env.step(action, &mut self.next_obs)?;
            self.env_steps += 1;
            slot.episode_return += step.reward;
            slot.episode_length += 1;
            sink.transition(e, &slot.obs, action, &step, &self.next_obs)?;
            if step.terminated || step.truncated {
                let end = EpisodeEnd {
                    env: e,
                    episode_return: slot.episode_return,
                    length: slot.episode_length,
                    success: step.info.success,
                    crashed: step.info.crashed,
                    terminated: step.terminated,
                    truncated: step.truncated,
                    exploration: slot.exploration.level(fleet_steps),
                };
                sink.episode_end(end, self.env_steps)?;
                self.episodes += 1;
                slot.exploration.on_episode_end();
                slot.episode_return = 0.0;
                slot.episode_length = 0;
                slot.env.reset(None, &mut slot.obs);
            } else {
                slot.obs.copy_from_slice(&self.next_obs);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One handed-over step: env, obs, action, reward, next_obs, episode ended.
    type Recorded = (usize, Vec<f32>, Vec<f32>, f64, Vec<f32>, bool);

    /// Records what the loop hands over.
    #[derive(Default)]
    struct Recorder {
        transitions: Vec<Recorded>,
        ends: Vec<(EpisodeEnd, u64)>,
    }

    impl StepSink for Recorder {
        fn transition(
            &mut self,
            env: usize,
            obs: &[f32],
            action: &[f32],
            step: &Step,
            next_obs: &[f32],
        ) -> Result<()> {
            let done = step.terminated || step.truncated;
            self.transitions.push((
                env,
                obs.to_vec(),
                action.to_vec(),
                step.reward,
                next_obs.to_vec(),
                done,
            ));
            Ok(())
        }
        fn episode_end(&mut self, end: EpisodeEnd, env_steps: u64) -> Result<()> {
            self.ends.push((end, env_steps));
            Ok(())
        }
    }

    fn topology() -> Topology {
        let text = r#"
            [run]
            name = "env-loop-test"
            seed = 5
            env_steps = 1000
            [env]
            id = "quadrotor"
            [algorithm]
            name = "td3"
            [actors]
            count = 2
            envs_per_actor = 3
            random_steps = 1000000
        "#;
        Topology::parse(text, "test", &[]).unwrap()
    }

    #[test]
    fn each_env_s_transitions_chain_and_episode_returns_add_up() {
        let mut envs = EnvLoop::new(&topology(), 1, 0).unwrap();
        let mut sink = Recorder::default();
        for _ in 0..400 {
            envs.step(None, &mut sink).unwrap();
        }
        assert_eq!(envs.env_steps, 1200);
        assert_eq!(sink.transitions.len(), 1200);
        assert!(
            !sink.ends.is_empty(),
            "random flight ends episodes within 400 steps"
        );
        for e in 0..3 {
            let own: Vec<_> = sink.transitions.iter().filter(|t| t.0 == e).collect();
            let mut episode_return = 0.0;
            let ends: Vec<_> = sink.ends.iter().filter(|(end, _)| end.env == e).collect();
            let mut next_end = ends.iter();
            for pair in own.windows(2) {
                episode_return += pair[0].3;
                if pair[0].5 {
                    let (end, _) = next_end.next().expect("an end per done transition");
                    assert!((end.episode_return - episode_return).abs() < 1e-9);
                    episode_return = 0.0;
                } else {
                    assert_eq!(pair[1].1, pair[0].4, "env {e}: next_obs is the next obs");
                }
            }
            assert!(own.iter().all(|t| t.2.len() == 2));
        }
        assert_eq!(envs.episodes as usize, sink.ends.len());
    }

    #[test]
    fn the_same_topology_and_index_repeat_and_another_index_differs() {
        let run = |index| {
            let mut envs = EnvLoop::new(&topology(), index, 0).unwrap();
            let mut sink = Recorder::default();
            for _ in 0..50 {
                envs.step(None, &mut sink).unwrap();
            }
            sink.transitions
        };
        assert_eq!(run(0), run(0));
        assert_ne!(run(0), run(1));
    }

    #[test]
    fn actions_outside_the_box_are_clipped_and_counted_nan_is_left_alone() {
        let (low, high) = ([-1.0f32, 0.0], [1.0f32, 2.0]);
        let mut inside = [0.5f32, 2.0];
        assert!(!clip_into(&mut inside, &low, &high));
        assert_eq!(inside, [0.5, 2.0]);
        let mut outside = [-3.0f32, 2.5];
        assert!(clip_into(&mut outside, &low, &high));
        assert_eq!(outside, [-1.0, 2.0]);
        let mut nan = [f32::NAN, 1.0];
        assert!(!clip_into(&mut nan, &low, &high));
        assert!(nan[0].is_nan());
    }
}
