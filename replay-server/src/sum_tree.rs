//! A sum tree over leaf priorities in one flat array, plus a min tree beside it: O(log n)
//! update, O(log n) prefix-sum search, O(1) total and minimum.
//!
//! Layout: node 1 is the root, node k has children 2k and 2k+1, and leaf i sits at node
//! `leaves + i`, where `leaves` is the capacity rounded up to a power of two; the padding leaves
//! hold 0 and are never found. Sums are f64 and every parent is recomputed from its two children
//! (never adjusted by a delta), so a subtree whose leaves are all 0 sums to exactly 0 however
//! many updates went by — the search relies on that to never land on a zero leaf.
//!
//! The min tree holds the smallest positive leaf (+∞ for 0 leaves): the prioritized sampler
//! normalises its IS weights by the weight of the least likely stored transition.

#[derive(Debug, Clone)]
pub struct SumTree {
    capacity: usize,
    leaves: usize,
    sums: Vec<f64>,
    mins: Vec<f64>,
}

impl SumTree {
    /// A tree of `capacity` leaves, all 0.
    pub fn new(capacity: usize) -> SumTree {
        assert!(capacity >= 1, "a sum tree needs at least one leaf");
        let leaves = capacity.next_power_of_two();
        SumTree {
            capacity,
            leaves,
            sums: vec![0.0; 2 * leaves],
            mins: vec![f64::INFINITY; 2 * leaves],
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Sum of all leaves.
    pub fn total(&self) -> f64 {
        self.sums[1]
    }

    /// Smallest positive leaf; +∞ while every leaf is 0.
    pub fn min_positive(&self) -> f64 {
        self.mins[1]
    }

    pub fn get(&self, leaf: usize) -> f64 {
        self.sums[self.leaves + leaf]
    }

    /// Sets leaf `leaf` to `value` (finite, ≥ 0) and recomputes its ancestors.
    pub fn set(&mut self, leaf: usize, value: f64) {
        assert!(leaf < self.capacity, "leaf {leaf} of {}", self.capacity);
        debug_assert!(value >= 0.0 && value.is_finite(), "leaf value {value}");
        let mut node = self.leaves + leaf;
        self.sums[node] = value;
        self.mins[node] = if value > 0.0 { value } else { f64::INFINITY };
        while node > 1 {
            node /= 2;
            let (l, r) = (2 * node, 2 * node + 1);
            self.sums[node] = self.sums[l] + self.sums[r];
            self.mins[node] = self.mins[l].min(self.mins[r]);
        }
    }

    /// [`SumTree::set`] for every `(leaf, value)`, in order (a later value for the same leaf
    /// wins). All leaves are written first, then the ancestors are recomputed level by level:
    /// when a level is recomputed its children are final, and, as in
    /// [`SumTree::find_many`], the loads of one level overlap. `nodes` is scratch space.
    pub fn set_many(&mut self, updates: &[(usize, f64)], nodes: &mut Vec<usize>) {
        nodes.clear();
        for &(leaf, value) in updates {
            assert!(leaf < self.capacity, "leaf {leaf} of {}", self.capacity);
            debug_assert!(value >= 0.0 && value.is_finite(), "leaf value {value}");
            let node = self.leaves + leaf;
            self.sums[node] = value;
            self.mins[node] = if value > 0.0 { value } else { f64::INFINITY };
            nodes.push(node);
        }
        let mut width = self.leaves;
        while width > 1 {
            for node in nodes.iter_mut() {
                *node /= 2;
                let (l, r) = (2 * *node, 2 * *node + 1);
                self.sums[*node] = self.sums[l] + self.sums[r];
                self.mins[*node] = self.mins[l].min(self.mins[r]);
            }
            width /= 2;
        }
    }

    /// The leaf whose cumulative range `[Σ_{j<i} v_j, Σ_{j≤i} v_j)` holds `target`. Never a
    /// 0 leaf while the total is positive: a target at or past the total (rounding) gives the
    /// last positive leaf.
    pub fn find(&self, target: f64) -> usize {
        let mut node = 1;
        let mut rest = target;
        while node < self.leaves {
            let left = self.sums[2 * node];
            // Right only when the target is past the left mass and there is mass to the right;
            // otherwise the left subtree (the node's mass is positive, so it holds some).
            let right = (rest >= left) & (self.sums[2 * node + 1] > 0.0);
            rest -= left * f64::from(right as u8);
            node = 2 * node + right as usize;
        }
        node - self.leaves
    }

    /// [`SumTree::find`] for every target, into `out`; `targets` is consumed (it is left
    /// holding each target's offset within its leaf). The descents run level by level in
    /// lock-step: the loads of one level are independent of each other, so their cache misses
    /// overlap instead of queueing one descent behind the other (what keeps a tree larger than
    /// the L2 cache fast to sample).
    pub fn find_many(&self, targets: &mut [f64], out: &mut Vec<usize>) {
        out.clear();
        out.resize(targets.len(), 1);
        let mut width = 1;
        while width < self.leaves {
            for (node, rest) in out.iter_mut().zip(targets.iter_mut()) {
                let left = self.sums[2 * *node];
                let right = (*rest >= left) & (self.sums[2 * *node + 1] > 0.0);
                // Arithmetic, not a branch: the direction is a coin flip the CPU cannot predict.
                *rest -= left * f64::from(right as u8);
                *node = 2 * *node + right as usize;
            }
            width *= 2;
        }
        for node in out.iter_mut() {
            *node -= self.leaves;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// χ² of `counts` against `expected` probabilities (cells with p = 0 must have count 0).
    pub(crate) fn chi_square(counts: &[u64], expected: &[f64]) -> (f64, usize) {
        let n: u64 = counts.iter().sum();
        let mut chi2 = 0.0;
        let mut cells = 0;
        for (&c, &p) in counts.iter().zip(expected) {
            if p == 0.0 {
                assert_eq!(c, 0, "a cell of probability 0 was drawn");
                continue;
            }
            let e = p * n as f64;
            chi2 += (c as f64 - e).powi(2) / e;
            cells += 1;
        }
        (chi2, cells - 1)
    }

    /// Upper quantile of χ²(df) at the standard-normal quantile z (Wilson–Hilferty 1931; within
    /// a few % of the exact quantile for df ≥ 10). z = 4.75: one false alarm in about a million.
    pub(crate) fn chi_square_critical(df: usize, z: f64) -> f64 {
        let d = df as f64;
        let h = 2.0 / (9.0 * d);
        d * (1.0 - h + z * h.sqrt()).powi(3)
    }

    /// 37 leaves (not a power of two): a spread of values, some 0.
    fn values() -> Vec<f64> {
        (0..37)
            .map(|i| match i % 7 {
                0 => 0.0,
                k => (k as f64).powf(1.5) * (1.0 + i as f64 / 10.0),
            })
            .collect()
    }

    #[test]
    fn totals_min_and_padding() {
        let v = values();
        let mut t = SumTree::new(v.len());
        assert_eq!(t.total(), 0.0);
        assert_eq!(t.min_positive(), f64::INFINITY);
        for (i, &x) in v.iter().enumerate() {
            t.set(i, x);
        }
        let sum: f64 = v.iter().sum();
        assert!((t.total() - sum).abs() < 1e-12 * sum);
        let min = v
            .iter()
            .copied()
            .filter(|&x| x > 0.0)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(t.min_positive(), min);
        // Raising the smallest leaf moves the minimum to the next one; zeroing it drops it.
        let argmin = v.iter().position(|&x| x == min).unwrap();
        t.set(argmin, 1e3);
        let second = v
            .iter()
            .enumerate()
            .filter(|&(i, &x)| x > 0.0 && i != argmin)
            .map(|(_, &x)| x)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(t.min_positive(), second);
        t.set(argmin, 0.0);
        assert_eq!(t.min_positive(), second);
        assert_eq!(t.get(argmin), 0.0);
    }

    #[test]
    fn find_maps_each_cumulative_range_to_its_leaf() {
        let v = values();
        let mut t = SumTree::new(v.len());
        for (i, &x) in v.iter().enumerate() {
            t.set(i, x);
        }
        let mut start = 0.0;
        for (i, &x) in v.iter().enumerate() {
            // Just inside both ends (the exact boundaries depend on summation order).
            if x > 0.0 {
                assert_eq!(t.find(start + 1e-6 * x), i, "start of leaf {i}");
                assert_eq!(t.find(start + 0.5 * x), i, "middle of leaf {i}");
                assert_eq!(t.find(start + (1.0 - 1e-6) * x), i, "end of leaf {i}");
            }
            start += x;
        }
        // At or past the total: the last positive leaf, never a 0 or padding leaf.
        let last = v.iter().rposition(|&x| x > 0.0).unwrap();
        assert_eq!(t.find(t.total()), last);
        assert_eq!(t.find(t.total() * 2.0), last);
    }

    #[test]
    fn iid_search_matches_the_exact_distribution() {
        let v = values();
        let mut t = SumTree::new(v.len());
        for (i, &x) in v.iter().enumerate() {
            t.set(i, x);
        }
        let total: f64 = v.iter().sum();
        let p: Vec<f64> = v.iter().map(|x| x / total).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut counts = vec![0u64; v.len()];
        let targets: Vec<f64> = (0..200_000).map(|_| rng.gen::<f64>() * t.total()).collect();
        let mut found = Vec::new();
        t.find_many(&mut targets.clone(), &mut found);
        for (&target, &leaf) in targets.iter().zip(&found) {
            assert_eq!(leaf, t.find(target), "find_many equals find");
            counts[leaf] += 1;
        }
        let (chi2, df) = chi_square(&counts, &p);
        let critical = chi_square_critical(df, 4.75);
        assert!(chi2 < critical, "χ² {chi2:.1} ≥ {critical:.1} (df {df})");

        // The same test does reject a wrong distribution: uniform over the positive leaves.
        let positive = v.iter().filter(|&&x| x > 0.0).count() as f64;
        let wrong: Vec<f64> = v
            .iter()
            .map(|&x| if x > 0.0 { 1.0 / positive } else { 0.0 })
            .collect();
        let (chi2_wrong, _) = chi_square(&counts, &wrong);
        assert!(
            chi2_wrong > 10.0 * critical,
            "χ² against uniform {chi2_wrong:.1}"
        );
    }

    #[test]
    fn updates_move_the_distribution() {
        let mut t = SumTree::new(5);
        for i in 0..5 {
            t.set(i, 1.0);
        }
        t.set(2, 0.0);
        t.set(4, 6.0);
        assert_eq!(t.total(), 9.0);
        // Cumulative: [0,1) 0, [1,2) 1, leaf 2 empty, [2,3) 3, [3,9) 4.
        assert_eq!(
            [0.5, 1.5, 2.0, 2.5, 3.0, 8.99].map(|x| t.find(x)),
            [0, 1, 3, 3, 4, 4]
        );
        t.set(4, 0.0);
        assert_eq!(t.total(), 3.0);
        assert_eq!(t.find(2.999), 3);
        assert_eq!(t.find(100.0), 3);
        // Exact zero after many updates: the sums are recomputed, not adjusted.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..10_000 {
            t.set(rng.gen_range(0..5), rng.gen::<f64>() * 1e3);
        }
        for i in 0..5 {
            t.set(i, 0.0);
        }
        assert_eq!(t.total(), 0.0);
        assert_eq!(t.min_positive(), f64::INFINITY);
    }

    #[test]
    fn set_many_equals_set_one_by_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (mut one, mut many) = (SumTree::new(1000), SumTree::new(1000));
        let mut nodes = Vec::new();
        for _ in 0..50 {
            // Repeated leaves included: the later value must win in both.
            let updates: Vec<(usize, f64)> = (0..64)
                .map(|_| {
                    (
                        rng.gen_range(0..1000),
                        rng.gen::<f64>() * (rng.gen::<f64>() > 0.1) as u8 as f64,
                    )
                })
                .collect();
            for &(leaf, value) in &updates {
                one.set(leaf, value);
            }
            many.set_many(&updates, &mut nodes);
            assert_eq!(one.sums, many.sums);
            assert_eq!(one.mins, many.mins);
        }
    }

    #[test]
    fn one_leaf_tree() {
        let mut t = SumTree::new(1);
        t.set(0, 2.5);
        assert_eq!((t.total(), t.find(0.0), t.find(10.0)), (2.5, 0, 0));
    }
}
