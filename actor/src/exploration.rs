//! Gaussian action noise whose σ decays per episode down to a floor (the report's schedule:
//! start 0.1 or 0.8, ×0.98 per episode, floor 0.01).

use rand::Rng;
use rand_distr::StandardNormal;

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
