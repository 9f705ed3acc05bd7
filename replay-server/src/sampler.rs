//! Which stored slots a batch is drawn from. Uniform now; prioritized replay plugs in here.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub trait Sampler: Send {
    /// A new row was written into `slot`.
    fn on_insert(&mut self, slot: usize);
    /// Draws `batch` slots among `len` stored rows, with their importance weights.
    fn sample(&mut self, len: usize, batch: usize, slots: &mut Vec<usize>, weights: &mut Vec<f32>);
}

pub struct UniformSampler {
    rng: ChaCha8Rng,
}

impl UniformSampler {
    pub fn new(rng: ChaCha8Rng) -> UniformSampler {
        UniformSampler { rng }
    }
}

impl Sampler for UniformSampler {
    fn on_insert(&mut self, _slot: usize) {}

    fn sample(&mut self, len: usize, batch: usize, slots: &mut Vec<usize>, weights: &mut Vec<f32>) {
        slots.clear();
        weights.clear();
        slots.extend((0..batch).map(|_| self.rng.gen_range(0..len)));
        weights.resize(batch, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn uniform_covers_every_slot_evenly() {
        let mut s = UniformSampler::new(ChaCha8Rng::seed_from_u64(1));
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        let mut counts = [0usize; 10];
        for _ in 0..1000 {
            s.sample(10, 100, &mut slots, &mut weights);
            for &i in &slots {
                counts[i] += 1;
            }
        }
        assert!(weights.iter().all(|&w| w == 1.0));
        // 10 000 expected per slot; 5 σ ≈ 475.
        for c in counts {
            assert!((c as i64 - 10_000).abs() < 475, "{counts:?}");
        }
    }
}
