//! Exploration on the actors: Gaussian action noise whose σ decays per episode down to a floor
//! (the report's schedule: start 0.1 or 0.8, ×0.98 per episode, floor 0.01) for continuous
//! actions; ε-greedy with a linear or exponential schedule, or Ape-X's fixed per-env ε, for
//! discrete actions.

use rand::Rng;
use rand_distr::StandardNormal;
use shmrl_proto::config::EpsilonConfig;

/// The exploration of one env slot.
#[derive(Debug, Clone)]
pub enum Exploration {
    Gaussian(GaussianSchedule),
    EpsilonGreedy(EpsilonGreedy),
}

impl Exploration {
    /// Perturbs the policy's `action` in place. `fleet_steps` drives the ε schedules.
    pub fn perturb(
        &self,
        rng: &mut impl Rng,
        action: &mut [f32],
        low: &[f32],
        high: &[f32],
        fleet_steps: u64,
    ) {
        match self {
            Exploration::Gaussian(g) => g.perturb(rng, action, low, high),
            Exploration::EpsilonGreedy(e) => {
                e.perturb(rng, action, fleet_steps);
            }
        }
    }

    pub fn on_episode_end(&mut self) {
        if let Exploration::Gaussian(g) = self {
            g.on_episode_end();
        }
    }

    /// σ or ε now (reported with each episode).
    pub fn level(&self, fleet_steps: u64) -> f64 {
        match self {
            Exploration::Gaussian(g) => g.sigma,
            Exploration::EpsilonGreedy(e) => e.epsilon(fleet_steps),
        }
    }
}

/// With probability ε, a uniformly random action index replaces the greedy one.
#[derive(Debug, Clone)]
pub struct EpsilonGreedy {
    schedule: EpsilonConfig,
    actions: usize,
    /// Ape-X: this env's fixed ε.
    fixed: Option<f64>,
}

impl EpsilonGreedy {
    /// For env `env_index` of the fleet's `fleet_envs` (Ape-X's i and N), over `actions` actions.
    pub fn new(
        schedule: &EpsilonConfig,
        actions: usize,
        env_index: usize,
        fleet_envs: usize,
    ) -> EpsilonGreedy {
        let fixed = match schedule {
            EpsilonConfig::Apex { base, alpha } => {
                Some(apex_epsilon(*base, *alpha, env_index, fleet_envs))
            }
            _ => None,
        };
        EpsilonGreedy {
            schedule: schedule.clone(),
            actions,
            fixed,
        }
    }

    /// ε after `fleet_steps` env steps of the whole fleet.
    pub fn epsilon(&self, fleet_steps: u64) -> f64 {
        if let Some(e) = self.fixed {
            return e;
        }
        match self.schedule {
            EpsilonConfig::Linear {
                start,
                end,
                decay_steps,
            } => {
                let progress = (fleet_steps as f64 / decay_steps as f64).min(1.0);
                start + (end - start) * progress
            }
            EpsilonConfig::Exponential {
                start,
                end,
                decay_steps,
            } => end + (start - end) * (-(fleet_steps as f64) / decay_steps as f64).exp(),
            EpsilonConfig::Apex { .. } => unreachable!("Ape-X ε is fixed at construction"),
        }
    }

    /// Replaces `action[0]` (an action index) by a uniform one with probability ε; returns
    /// whether it did.
    pub fn perturb(&self, rng: &mut impl Rng, action: &mut [f32], fleet_steps: u64) -> bool {
        let explore = rng.gen::<f64>() < self.epsilon(fleet_steps);
        if explore {
            action[0] = rng.gen_range(0..self.actions) as f32;
        }
        explore
    }
}

/// Ape-X's ε_i = ε^(1 + α·i/(N − 1)) for env i of N (Horgan et al. 2018, ε = 0.4, α = 7);
/// a single env gets ε.
pub fn apex_epsilon(base: f64, alpha: f64, i: usize, n: usize) -> f64 {
    if n <= 1 {
        return base;
    }
    base.powf(1.0 + alpha * i as f64 / (n - 1) as f64)
}

#[derive(Debug, Clone)]
pub struct GaussianSchedule {
    pub sigma: f64,
    pub decay: f64,
    pub floor: f64,
}

impl GaussianSchedule {
    pub fn new(config: &shmrl_proto::config::ExplorationConfig) -> GaussianSchedule {
        GaussianSchedule {
            sigma: config.sigma_start,
            decay: config.sigma_decay,
            floor: config.sigma_floor,
        }
    }

    pub fn on_episode_end(&mut self) {
        self.sigma = (self.sigma * self.decay).max(self.floor);
    }

    /// Adds N(0, σ²) to each action and clips to [low, high].
    pub fn perturb(&self, rng: &mut impl Rng, action: &mut [f32], low: &[f32], high: &[f32]) {
        for (j, a) in action.iter_mut().enumerate() {
            let noise: f64 = rng.sample(StandardNormal);
            *a = (*a + (self.sigma * noise) as f32).clamp(low[j], high[j]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn linear_and_exponential_epsilon_by_hand() {
        let linear = EpsilonGreedy::new(
            &EpsilonConfig::Linear {
                start: 1.0,
                end: 0.05,
                decay_steps: 1000,
            },
            3,
            0,
            1,
        );
        assert_eq!(linear.epsilon(0), 1.0);
        assert!((linear.epsilon(500) - 0.525).abs() < 1e-12);
        assert!((linear.epsilon(1000) - 0.05).abs() < 1e-12);
        assert!((linear.epsilon(1_000_000) - 0.05).abs() < 1e-12);
        let exponential = EpsilonGreedy::new(
            &EpsilonConfig::Exponential {
                start: 1.0,
                end: 0.05,
                decay_steps: 1000,
            },
            3,
            0,
            1,
        );
        assert_eq!(exponential.epsilon(0), 1.0);
        let expected = 0.05 + 0.95 * (-2.0f64).exp();
        assert!((exponential.epsilon(2000) - expected).abs() < 1e-12);
    }

    #[test]
    fn apex_epsilon_per_env() {
        // ε = 0.4, α = 7, N = 8: ε_0 = 0.4, ε_7 = 0.4^8, ε_i falls in between.
        assert_eq!(apex_epsilon(0.4, 7.0, 0, 8), 0.4);
        assert!((apex_epsilon(0.4, 7.0, 7, 8) - 0.4f64.powi(8)).abs() < 1e-15);
        assert!((apex_epsilon(0.4, 7.0, 1, 8) - 0.4f64.powi(2)).abs() < 1e-15);
        assert_eq!(apex_epsilon(0.4, 7.0, 0, 1), 0.4);
        let schedule = EpsilonConfig::Apex {
            base: 0.4,
            alpha: 7.0,
        };
        let e = EpsilonGreedy::new(&schedule, 5, 7, 8);
        assert_eq!(e.epsilon(0), e.epsilon(1_000_000), "fixed per env");
        assert!((e.epsilon(0) - 0.4f64.powi(8)).abs() < 1e-15);
    }

    #[test]
    fn epsilon_greedy_explores_at_rate_epsilon_uniformly() {
        let schedule = EpsilonConfig::Linear {
            start: 0.3,
            end: 0.3,
            decay_steps: 1,
        };
        let e = EpsilonGreedy::new(&schedule, 4, 0, 1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = 40_000;
        let mut counts = [0usize; 4];
        let mut explored = 0;
        for _ in 0..n {
            let mut a = [2.0f32];
            explored += e.perturb(&mut rng, &mut a, 0) as usize;
            counts[a[0] as usize] += 1;
        }
        let rate = explored as f64 / n as f64;
        assert!((rate - 0.3).abs() < 0.01, "{rate}");
        // Greedy action 2 keeps 0.7 + 0.3/4; the others get 0.3/4 each.
        for (i, &c) in counts.iter().enumerate() {
            let expected = if i == 2 { 0.775 } else { 0.075 };
            let share = c as f64 / n as f64;
            assert!((share - expected).abs() < 0.01, "action {i}: {share}");
        }
    }

    #[test]
    fn sigma_decays_to_floor() {
        let mut s = GaussianSchedule {
            sigma: 0.8,
            decay: 0.98,
            floor: 0.01,
        };
        s.on_episode_end();
        assert!((s.sigma - 0.784).abs() < 1e-12);
        for _ in 0..1000 {
            s.on_episode_end();
        }
        assert_eq!(s.sigma, 0.01);
    }

    #[test]
    fn noise_has_sigma_and_is_clipped() {
        let s = GaussianSchedule {
            sigma: 0.1,
            decay: 1.0,
            floor: 0.0,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut sum, mut sq) = (0.0f64, 0.0f64);
        let n = 20_000;
        for _ in 0..n {
            let mut a = [0.0f32, 0.99];
            s.perturb(&mut rng, &mut a, &[-1.0, -1.0], &[1.0, 1.0]);
            assert!(a[1] <= 1.0);
            sum += a[0] as f64;
            sq += (a[0] as f64).powi(2);
        }
        let mean = sum / n as f64;
        let std = (sq / n as f64 - mean * mean).sqrt();
        assert!(mean.abs() < 0.005, "{mean}");
        assert!((std - 0.1).abs() < 0.005, "{std}");
    }
}
