//! Which stored slots a batch is drawn from: uniformly, or in proportion to priorities
//! (proportional prioritized replay, Schaul et al. 2016, "Prioritized Experience Replay",
//! arXiv:1511.05952).

use crate::sum_tree::SumTree;
use anyhow::{bail, Result};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use shmrl_proto::config::ReplayConfig;

pub trait Sampler: Send {
    /// A new row was written into `slot`.
    fn on_insert(&mut self, slot: usize);
    /// Draws `batch` slots among `len` stored rows, with their importance weights.
    fn sample(&mut self, len: usize, batch: usize, slots: &mut Vec<usize>, weights: &mut Vec<f32>);
    /// The learner's new |TD error| (finite, ≥ 0) for the transition stored in `slot`.
    /// Samplers without priorities ignore it.
    fn update_priority(&mut self, _slot: usize, _td_abs: f32) {}
    /// [`Sampler::update_priority`] for each `(slot, td_abs)` in order (a later entry for the
    /// same slot wins).
    fn update_priorities(&mut self, updates: &[(usize, f32)]) {
        for &(slot, td_abs) in updates {
            self.update_priority(slot, td_abs);
        }
    }
    /// The IS exponent the next batch gets (`None` where there is no IS correction).
    fn beta(&self) -> Option<f64> {
        None
    }
    /// What a snapshot keeps of this sampler, for slots `0..len`, written into `state` (whose
    /// memory is reused when it holds this kind already).
    fn state_into(&self, len: usize, state: &mut SamplerState);
    /// [`Sampler::state_into`] a new state.
    fn state(&self, len: usize) -> SamplerState {
        let mut state = SamplerState::Uniform {
            rng: RngState::default(),
        };
        self.state_into(len, &mut state);
        state
    }
    /// Continues from a snapshot's state; a state of the other kind is refused.
    fn restore(&mut self, state: &SamplerState) -> Result<()>;
}

/// A sampler's state beyond the rows, as a replay snapshot keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SamplerState {
    Uniform {
        rng: RngState,
    },
    Prioritized {
        /// p^α of slots `0..len`.
        leaves: Vec<f64>,
        max_priority: f64,
        max_leaf: f64,
        batches_sampled: u64,
        rng: RngState,
    },
}

/// A ChaCha8 stream's position: restored, it draws exactly what it would have drawn next.
#[derive(Debug, Default, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos: u128,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> RngState {
        RngState {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos(),
        }
    }

    pub fn rng(&self) -> ChaCha8Rng {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }
}

/// Builds the sampler `replay.sampler` names (the topology was validated: uniform or
/// prioritized).
pub fn build(config: &ReplayConfig, rng: ChaCha8Rng) -> Box<dyn Sampler> {
    if config.prioritized() {
        Box::new(PrioritizedSampler::new(config.capacity, config, rng))
    } else {
        Box::new(UniformSampler::new(rng))
    }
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

    fn state_into(&self, _len: usize, state: &mut SamplerState) {
        *state = SamplerState::Uniform {
            rng: RngState::of(&self.rng),
        };
    }

    fn restore(&mut self, state: &SamplerState) -> Result<()> {
        match state {
            SamplerState::Uniform { rng } => {
                self.rng = rng.rng();
                Ok(())
            }
            SamplerState::Prioritized { .. } => {
                bail!("it holds a prioritized sampler's state, and replay.sampler is \"uniform\"")
            }
        }
    }

    fn sample(&mut self, len: usize, batch: usize, slots: &mut Vec<usize>, weights: &mut Vec<f32>) {
        slots.clear();
        weights.clear();
        slots.extend((0..batch).map(|_| self.rng.gen_range(0..len)));
        weights.resize(batch, 1.0);
    }
}

/// Proportional prioritized replay.
///
/// * A transition's priority is p = |δ| + ε from its latest TD error δ; the tree stores p^α,
///   so P(i) = p_i^α / Σ_k p_k^α.
/// * A new transition gets the largest p seen so far (1 until a larger one arrives), so it is
///   likely to be replayed before long. The maximum is a running one: it never decreases.
/// * Stratified sampling: the total mass is cut into `batch` equal segments and one target is
///   drawn uniformly inside each, so a batch spans the whole distribution (each row's marginal
///   is still exactly P(i)).
/// * IS weights w_i = (N·P(i))^(−β) / max_j (N·P(j))^(−β), the max over every stored
///   transition (not just the batch, so a batch's weights do not depend on what else it
///   drew); it belongs to the smallest priority, so w_i = (p_min^α / p_i^α)^β ≤ 1.
/// * β = β0 + (1 − β0)·min(1, b / beta_steps), b = batches sampled before this one.
pub struct PrioritizedSampler {
    tree: SumTree,
    alpha: f64,
    beta0: f64,
    beta_steps: u64,
    eps: f64,
    /// Largest p = |δ| + ε so far, and its p^α (what a new transition gets).
    max_priority: f64,
    max_leaf: f64,
    batches_sampled: u64,
    rng: ChaCha8Rng,
    targets: Vec<f64>,
    leaf_updates: Vec<(usize, f64)>,
    nodes: Vec<usize>,
}

impl PrioritizedSampler {
    /// `capacity` slots; α, β0, the β schedule and ε from `config` (validated ranges).
    pub fn new(capacity: usize, config: &ReplayConfig, rng: ChaCha8Rng) -> PrioritizedSampler {
        PrioritizedSampler {
            tree: SumTree::new(capacity),
            alpha: config.alpha,
            beta0: config.beta0,
            beta_steps: config.beta_steps.max(1),
            eps: config.priority_eps,
            max_priority: 1.0,
            max_leaf: 1.0,
            batches_sampled: 0,
            rng,
            targets: Vec::new(),
            leaf_updates: Vec::new(),
            nodes: Vec::new(),
        }
    }

    /// p^α of `slot` (0 for a slot never written).
    pub fn leaf(&self, slot: usize) -> f64 {
        self.tree.get(slot)
    }

    /// The largest p = |δ| + ε seen so far (1 before any update above it).
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }

    pub fn batches_sampled(&self) -> u64 {
        self.batches_sampled
    }

    /// p^α for p = |δ| + ε, raising the running maximum on the way.
    fn leaf_value(&mut self, td_abs: f32) -> f64 {
        let p = td_abs as f64 + self.eps;
        let leaf = p.powf(self.alpha);
        if p > self.max_priority {
            self.max_priority = p;
            self.max_leaf = leaf;
        }
        leaf
    }

    fn current_beta(&self) -> f64 {
        let progress = (self.batches_sampled as f64 / self.beta_steps as f64).min(1.0);
        self.beta0 + (1.0 - self.beta0) * progress
    }
}

impl Sampler for PrioritizedSampler {
    fn on_insert(&mut self, slot: usize) {
        self.tree.set(slot, self.max_leaf);
    }

    fn sample(&mut self, len: usize, batch: usize, slots: &mut Vec<usize>, weights: &mut Vec<f32>) {
        // Only written slots have mass, so `len` is implied by the tree.
        debug_assert!(len > 0 && self.tree.total() > 0.0);
        let beta = self.current_beta();
        self.batches_sampled += 1;
        let segment = self.tree.total() / batch as f64;
        self.targets.clear();
        for k in 0..batch {
            self.targets
                .push((k as f64 + self.rng.gen::<f64>()) * segment);
        }
        self.tree.find_many(&mut self.targets, slots);
        let min_leaf = self.tree.min_positive();
        let beta = beta as f32;
        weights.clear();
        // f32 powers: the weights travel as f32 anyway, and f64 pow costs twice as much.
        weights.extend(
            slots
                .iter()
                .map(|&s| ((min_leaf / self.tree.get(s)) as f32).powf(beta)),
        );
    }

    fn update_priority(&mut self, slot: usize, td_abs: f32) {
        let leaf = self.leaf_value(td_abs);
        self.tree.set(slot, leaf);
    }

    fn update_priorities(&mut self, updates: &[(usize, f32)]) {
        let mut leaf_updates = std::mem::take(&mut self.leaf_updates);
        leaf_updates.clear();
        leaf_updates.extend(
            updates
                .iter()
                .map(|&(slot, td)| (slot, self.leaf_value(td))),
        );
        self.tree.set_many(&leaf_updates, &mut self.nodes);
        self.leaf_updates = leaf_updates;
    }

    fn beta(&self) -> Option<f64> {
        Some(self.current_beta())
    }

    fn state_into(&self, len: usize, state: &mut SamplerState) {
        let mut leaves = match std::mem::replace(
            state,
            SamplerState::Uniform {
                rng: RngState::default(),
            },
        ) {
            SamplerState::Prioritized { leaves, .. } => leaves,
            SamplerState::Uniform { .. } => Vec::new(),
        };
        leaves.clear();
        leaves.extend((0..len).map(|slot| self.tree.get(slot)));
        *state = SamplerState::Prioritized {
            leaves,
            max_priority: self.max_priority,
            max_leaf: self.max_leaf,
            batches_sampled: self.batches_sampled,
            rng: RngState::of(&self.rng),
        };
    }

    fn restore(&mut self, state: &SamplerState) -> Result<()> {
        let SamplerState::Prioritized {
            leaves,
            max_priority,
            max_leaf,
            batches_sampled,
            rng,
        } = state
        else {
            bail!("it holds a uniform sampler's state, and replay.sampler is \"prioritized\"");
        };
        if leaves.len() > self.tree.capacity() {
            bail!(
                "{} priorities, more than replay.capacity {}",
                leaves.len(),
                self.tree.capacity()
            );
        }
        self.tree = SumTree::new(self.tree.capacity());
        let updates: Vec<(usize, f64)> = leaves.iter().copied().enumerate().collect();
        self.tree.set_many(&updates, &mut self.nodes);
        self.max_priority = *max_priority;
        self.max_leaf = *max_leaf;
        self.batches_sampled = *batches_sampled;
        self.rng = rng.rng();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sum_tree::tests::{chi_square, chi_square_critical};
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

    fn config(alpha: f64, beta0: f64, beta_steps: u64, eps: f64) -> ReplayConfig {
        ReplayConfig {
            sampler: "prioritized".into(),
            alpha,
            beta0,
            beta_steps,
            priority_eps: eps,
            ..ReplayConfig::default()
        }
    }

    fn per(capacity: usize, c: &ReplayConfig) -> PrioritizedSampler {
        PrioritizedSampler::new(capacity, c, ChaCha8Rng::seed_from_u64(7))
    }

    #[test]
    fn stratified_sampling_matches_p_to_the_alpha() {
        // 53 slots (not a power of two) of which 50 written; |δ| spread over three decades.
        let c = config(0.6, 0.4, 1000, 1e-6);
        let mut s = per(53, &c);
        let written = 50;
        let td: Vec<f32> = (0..written)
            .map(|i| 0.01 * 1.15f32.powi(i as i32))
            .collect();
        for (slot, &d) in td.iter().enumerate() {
            s.on_insert(slot);
            s.update_priority(slot, d);
        }
        let mass: Vec<f64> = (0..53)
            .map(|i| td.get(i).map_or(0.0, |&d| (d as f64 + 1e-6).powf(0.6)))
            .collect();
        let total: f64 = mass.iter().sum();
        let p: Vec<f64> = mass.iter().map(|m| m / total).collect();
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        let mut counts = vec![0u64; 53];
        for _ in 0..(200_000 / 64) {
            s.sample(written, 64, &mut slots, &mut weights);
            for &i in &slots {
                counts[i] += 1;
            }
        }
        // Stratification makes counts less variable than multinomial ones, so the χ² test
        // at a one-in-a-million threshold is conservative here; it still sees a wrong α.
        let (chi2, df) = chi_square(&counts, &p);
        let critical = chi_square_critical(df, 4.75);
        assert!(chi2 < critical, "χ² {chi2:.1} ≥ {critical:.1} (df {df})");
        let wrong_mass: Vec<f64> = (0..53)
            .map(|i| td.get(i).map_or(0.0, |&d| d as f64 + 1e-6))
            .collect();
        let wrong_total: f64 = wrong_mass.iter().sum();
        let wrong: Vec<f64> = wrong_mass.iter().map(|m| m / wrong_total).collect();
        let (chi2_wrong, _) = chi_square(&counts, &wrong);
        assert!(
            chi2_wrong > 10.0 * critical,
            "χ² against α = 1: {chi2_wrong:.1}"
        );
        // Unwritten slots (mass 0) never came up: chi_square asserts it.
    }

    #[test]
    fn is_weights_by_hand() {
        // α = 0.5, ε tiny: |δ| 0.25, 1, 4, 16 → p^α = 0.5, 1, 2, 4 (total 7.5); β = 0.5
        // (annealed over so many batches that it stays put).
        let c = config(0.5, 0.5, u64::MAX, 1e-9);
        let mut s = per(4, &c);
        for (slot, d) in [0.25f32, 1.0, 4.0, 16.0].into_iter().enumerate() {
            s.on_insert(slot);
            s.update_priority(slot, d);
        }
        // w_i = (N·P(i))^−β / max_j (N·P(j))^−β with N = 4, P = p^α / 7.5.
        let by_definition = |leaf: f64| {
            let w = |x: f64| (4.0 * x / 7.5).powf(-0.5);
            w(leaf) / w(0.5)
        };
        // By hand: w_i = (p_min^α / p_i^α)^β = (0.5 / p_i^α)^0.5.
        let hand = [1.0, 0.5f64.sqrt(), 0.5, 0.125f64.sqrt()];
        for (slot, &h) in hand.iter().enumerate() {
            assert!((by_definition([0.5, 1.0, 2.0, 4.0][slot]) - h).abs() < 1e-8);
        }
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        let mut seen = [false; 4];
        let mut batches_without_slot_0 = 0;
        for _ in 0..50 {
            s.sample(4, 8, &mut slots, &mut weights);
            for (&slot, &w) in slots.iter().zip(&weights) {
                assert!((w as f64 - hand[slot]).abs() < 1e-6, "slot {slot}: {w}");
                seen[slot] = true;
            }
            // The normalising maximum is the buffer's: without slot 0 every weight stays < 1.
            if !slots.contains(&0) {
                batches_without_slot_0 += 1;
                assert!(weights.iter().all(|&w| w < 0.75), "{weights:?}");
            }
        }
        assert_eq!(seen, [true; 4]);
        assert!(batches_without_slot_0 > 0);
    }

    #[test]
    fn beta_anneals_linearly_to_one_then_stays() {
        // Two slots with p^α = 1 and 4: w of the heavier slot = (1/4)^β, so β = −log4 w.
        let c = config(1.0, 0.4, 4, 1e-9);
        let mut s = per(2, &c);
        s.on_insert(0);
        s.on_insert(1);
        s.update_priority(0, 1.0);
        s.update_priority(1, 4.0);
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        let mut betas = Vec::new();
        for _ in 0..7 {
            let announced = s.beta().unwrap();
            s.sample(2, 16, &mut slots, &mut weights);
            let i = slots.iter().position(|&x| x == 1).expect("slot 1 drawn");
            let beta = -(weights[i] as f64).ln() / 4f64.ln();
            assert!((beta - announced).abs() < 1e-6, "{beta} vs {announced}");
            betas.push(beta);
        }
        let expected = [0.4, 0.55, 0.7, 0.85, 1.0, 1.0, 1.0];
        for (b, e) in betas.iter().zip(expected) {
            assert!((b - e).abs() < 1e-6, "{betas:?}");
        }
        assert_eq!(s.batches_sampled(), 7);
    }

    #[test]
    fn new_transitions_get_the_running_max_priority() {
        let c = config(0.6, 0.4, 100, 1e-6);
        let mut s = per(8, &c);
        s.on_insert(0);
        assert_eq!(s.leaf(0), 1.0, "before any update: p = 1");
        s.update_priority(0, 3.0);
        s.update_priority(0, 0.5);
        let max_leaf = (3.0f64 + 1e-6).powf(0.6);
        assert!((s.max_priority() - (3.0 + 1e-6)).abs() < 1e-12);
        s.on_insert(1);
        assert!((s.leaf(1) - max_leaf).abs() < 1e-12);
        assert!((s.leaf(0) - (0.5f64 + 1e-6).powf(0.6)).abs() < 1e-12);
        // A TD error of 0 still leaves ε: never starved.
        s.update_priority(2, 0.0);
        assert!((s.leaf(2) - 1e-6f64.powf(0.6)).abs() < 1e-15);
        assert!(s.leaf(2) > 0.0);
    }

    #[test]
    fn alpha_zero_is_uniform_with_unit_weights() {
        let c = config(0.0, 0.4, 100, 1e-6);
        let mut s = per(3, &c);
        for slot in 0..3 {
            s.on_insert(slot);
            s.update_priority(slot, slot as f32 * 10.0);
        }
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        s.sample(3, 6, &mut slots, &mut weights);
        assert_eq!(slots, vec![0, 0, 1, 1, 2, 2], "one per sixth of the mass");
        assert!(weights.iter().all(|&w| w == 1.0));
    }

    #[test]
    fn a_restored_sampler_draws_what_the_original_draws_next() {
        let c = config(0.6, 0.4, 1000, 1e-6);
        let mut original = per(40, &c);
        for slot in 0..30 {
            original.on_insert(slot);
        }
        let (mut slots, mut weights) = (Vec::new(), Vec::new());
        original.sample(30, 8, &mut slots, &mut weights);
        original.update_priorities(&[(3, 2.5), (7, 0.01), (29, 9.0)]);
        let state = original.state(30);
        let mut restored = PrioritizedSampler::new(40, &c, ChaCha8Rng::seed_from_u64(99));
        restored.restore(&state).unwrap();
        assert_eq!(restored.max_priority(), original.max_priority());
        assert_eq!(restored.batches_sampled(), 1);
        for _ in 0..5 {
            let (mut a, mut wa, mut b, mut wb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            original.sample(30, 16, &mut a, &mut wa);
            restored.sample(30, 16, &mut b, &mut wb);
            assert_eq!((a, wa), (b, wb));
        }
        original.on_insert(30);
        restored.on_insert(30);
        assert_eq!(
            restored.leaf(30),
            original.leaf(30),
            "new rows get the same maximum"
        );

        let mut uniform = UniformSampler::new(ChaCha8Rng::seed_from_u64(3));
        uniform.sample(10, 4, &mut slots, &mut weights);
        let mut copy = UniformSampler::new(ChaCha8Rng::seed_from_u64(4));
        copy.restore(&uniform.state(10)).unwrap();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        uniform.sample(10, 32, &mut a, &mut weights);
        copy.sample(10, 32, &mut b, &mut weights);
        assert_eq!(a, b);
        let error = copy.restore(&state).unwrap_err().to_string();
        assert!(error.contains("replay.sampler is \"uniform\""), "{error}");
    }
}
