//! A training batch, built from the flat rows the replay server sends.

use shmrl_proto::wire::RowLayout;
use tch::{Device, Tensor};

/// One minibatch of transitions, every tensor f32 on the algorithm's device.
#[derive(Debug)]
pub struct Batch {
    /// `[B, obs_dim]`
    pub obs: Tensor,
    /// `[B, action_dim]`, in [−1, 1].
    pub actions: Tensor,
    /// `[B]`: the row's n-step return Σ_{k<m} γ^k r_{t+k} (the reward when n = 1).
    pub rewards: Tensor,
    /// `[B, obs_dim]`: the observation m steps later.
    pub next_obs: Tensor,
    /// `[B]`, 1.0 where the episode ended inside the MDP (no bootstrap), else 0.0.
    pub terminated: Tensor,
    /// `[B]`, 1.0 where the episode was cut by a time limit. Such transitions still bootstrap;
    /// the column is carried for logging and must not enter the TD target.
    pub truncated: Tensor,
    /// `[B]`, γ^m: the factor of the bootstrap value, `y = r + discount·(1 − terminated)·V(s')`.
    pub discount: Tensor,
    /// `[B]` importance-sampling weights (all 1 for uniform replay).
    pub weights: Tensor,
    /// The last this many rows are demonstrations (`algorithm.demonstrations`), not replay rows:
    /// they take the large-margin loss as well, and send no priorities back.
    pub demonstrations: usize,
}

impl Batch {
    /// `flat` holds `count` rows laid out by [`RowLayout`], then `count` IS weights: a batch
    /// payload without its sampled-slot tail (see `shmrl_proto::wire::batch_payload_len`).
    ///
    /// Panics if `flat.len()` is not `count · row_len + count`.
    pub fn from_flat(
        flat: &[f32],
        count: usize,
        obs_dim: usize,
        action_dim: usize,
        device: Device,
    ) -> Batch {
        let layout = RowLayout::new(obs_dim, action_dim);
        let row = layout.row_len();
        assert_eq!(
            flat.len(),
            count * row + count,
            "batch of {count} rows (obs {obs_dim}, action {action_dim}) needs {} floats",
            count * row + count
        );
        let (rows, weights) = flat.split_at(count * row);
        // De-interleave once into contiguous columns (one pass, one copy into each tensor).
        let mut obs = Vec::with_capacity(count * obs_dim);
        let mut actions = Vec::with_capacity(count * action_dim);
        let mut rewards = Vec::with_capacity(count);
        let mut next_obs = Vec::with_capacity(count * obs_dim);
        let mut terminated = Vec::with_capacity(count);
        let mut truncated = Vec::with_capacity(count);
        let mut discount = Vec::with_capacity(count);
        for r in rows.chunks_exact(row) {
            obs.extend_from_slice(&r[layout.obs()]);
            actions.extend_from_slice(&r[layout.action()]);
            rewards.push(r[layout.reward()]);
            next_obs.extend_from_slice(&r[layout.next_obs()]);
            terminated.push(r[layout.terminated()]);
            truncated.push(r[layout.truncated()]);
            discount.push(r[layout.discount()]);
        }
        let b = count as i64;
        let tensor = |v: &[f32], cols: Option<usize>| {
            let t = Tensor::from_slice(v);
            let t = match cols {
                Some(c) => t.view([b, c as i64]),
                None => t,
            };
            if device == Device::Cpu {
                t
            } else {
                t.to_device(device)
            }
        };
        Batch {
            obs: tensor(&obs, Some(obs_dim)),
            actions: tensor(&actions, Some(action_dim)),
            rewards: tensor(&rewards, None),
            next_obs: tensor(&next_obs, Some(obs_dim)),
            terminated: tensor(&terminated, None),
            truncated: tensor(&truncated, None),
            discount: tensor(&discount, None),
            weights: tensor(weights, None),
            demonstrations: 0,
        }
    }

    /// `self`'s rows followed by `demonstrations`' rows, these counted as demonstrations.
    pub fn with_demonstrations(self, demonstrations: Batch) -> Batch {
        let cat = |a: &Tensor, b: &Tensor| Tensor::cat(&[a, b], 0);
        Batch {
            obs: cat(&self.obs, &demonstrations.obs),
            actions: cat(&self.actions, &demonstrations.actions),
            rewards: cat(&self.rewards, &demonstrations.rewards),
            next_obs: cat(&self.next_obs, &demonstrations.next_obs),
            terminated: cat(&self.terminated, &demonstrations.terminated),
            truncated: cat(&self.truncated, &demonstrations.truncated),
            discount: cat(&self.discount, &demonstrations.discount),
            weights: cat(&self.weights, &demonstrations.weights),
            demonstrations: self.demonstrations + demonstrations.len(),
        }
    }

    /// Rows that came from the replay (and get priorities back).
    pub fn replay_rows(&self) -> usize {
        self.len() - self.demonstrations
    }

    /// Rows in the batch.
    pub fn len(&self) -> usize {
        self.rewards.size()[0] as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_flat_splits_columns() {
        // obs 2, action 1: row = [o0 o1 a r n0 n1 term trunc discount]
        let flat = [
            1.0, 2.0, 0.5, 10.0, 3.0, 4.0, 1.0, 0.0, 0.5, //
            5.0, 6.0, -0.5, 20.0, 7.0, 8.0, 0.0, 1.0, 0.125, //
            0.9, 1.1,
        ];
        let b = Batch::from_flat(&flat, 2, 2, 1, Device::Cpu);
        assert_eq!(b.len(), 2);
        assert_eq!(b.obs.size(), vec![2, 2]);
        assert_eq!(
            Vec::<f32>::try_from(b.obs.reshape([-1])).unwrap(),
            vec![1.0, 2.0, 5.0, 6.0]
        );
        assert_eq!(b.actions.size(), vec![2, 1]);
        assert_eq!(
            Vec::<f32>::try_from(b.actions.reshape([-1])).unwrap(),
            vec![0.5, -0.5]
        );
        assert_eq!(Vec::<f32>::try_from(&b.rewards).unwrap(), vec![10.0, 20.0]);
        assert_eq!(
            Vec::<f32>::try_from(b.next_obs.reshape([-1])).unwrap(),
            vec![3.0, 4.0, 7.0, 8.0]
        );
        assert_eq!(Vec::<f32>::try_from(&b.terminated).unwrap(), vec![1.0, 0.0]);
        assert_eq!(Vec::<f32>::try_from(&b.truncated).unwrap(), vec![0.0, 1.0]);
        assert_eq!(Vec::<f32>::try_from(&b.discount).unwrap(), vec![0.5, 0.125]);
        assert_eq!(Vec::<f32>::try_from(&b.weights).unwrap(), vec![0.9, 1.1]);
    }

    #[test]
    #[should_panic(expected = "needs")]
    fn from_flat_refuses_wrong_length() {
        Batch::from_flat(&[0.0; 12], 2, 2, 1, Device::Cpu);
    }
}
