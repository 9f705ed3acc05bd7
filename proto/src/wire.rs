//! `#[repr(C)]` headers and fixed messages of every channel. Payloads are flat `f32` slices.

use std::ops::Range;

use iceoryx2::prelude::ZeroCopySend;

/// Most actors one run supports; fixed so the replay statistics fit one plain message.
pub const MAX_ACTORS: usize = 32;

/// Header of one chunk of transitions. The payload holds `count` rows laid out by
/// [`RowLayout`].
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct TransitionHeader {
    pub spec_hash: u64,
    pub actor_id: u32,
    pub count: u32,
    /// Per-life chunk sequence number, starting at 0 and without gaps.
    pub sequence: u64,
    pub obs_dim: u32,
    pub action_dim: u32,
    /// Which life of the actor sent it: 0 for its first start, k after its k-th restart. Each
    /// life is counted apart, on both sides (see [`crate::ledger`]).
    pub life: u32,
    pub _pad: u32,
    /// Rows this life sent before this chunk: after a gap in the sequence numbers (a replay
    /// server restarted from an older snapshot, chunks sent while none was listening) the
    /// server counts exactly how many rows never arrived.
    pub rows_before: u64,
}

/// Where each field of one transition row sits: `[obs, action, reward, next_obs, terminated,
/// truncated, discount]`, one `f32` each (obs and action of their dims). Every writer and reader
/// of rows (actors, replay server, learner, benches) goes through it.
///
/// A row is an n-step transition: `reward` is the discounted sum of the m ≤ n rewards after
/// `obs`, `next_obs` the observation m steps later, and `discount` γ^m, the factor of the
/// bootstrap value (the targets use `discount · (1 − terminated)`). `truncated` marks a row
/// cut by a time limit: it still bootstraps, from the last real observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowLayout {
    pub obs_dim: usize,
    pub action_dim: usize,
}

/// One transition row, borrowed (see [`RowLayout`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub terminated: bool,
    pub truncated: bool,
    pub discount: f32,
}

impl RowLayout {
    pub const fn new(obs_dim: usize, action_dim: usize) -> RowLayout {
        RowLayout {
            obs_dim,
            action_dim,
        }
    }

    /// Floats in one row.
    pub const fn row_len(&self) -> usize {
        2 * self.obs_dim + self.action_dim + 4
    }

    pub const fn obs(&self) -> Range<usize> {
        0..self.obs_dim
    }

    pub const fn action(&self) -> Range<usize> {
        self.obs_dim..self.obs_dim + self.action_dim
    }

    pub const fn reward(&self) -> usize {
        self.obs_dim + self.action_dim
    }

    pub const fn next_obs(&self) -> Range<usize> {
        self.reward() + 1..self.reward() + 1 + self.obs_dim
    }

    /// 1.0 or 0.0.
    pub const fn terminated(&self) -> usize {
        self.reward() + 1 + self.obs_dim
    }

    /// 1.0 or 0.0.
    pub const fn truncated(&self) -> usize {
        self.terminated() + 1
    }

    /// γ^m, in [0, 1].
    pub const fn discount(&self) -> usize {
        self.truncated() + 1
    }

    /// Appends `t` as one row to `out`.
    pub fn push(&self, t: &Transition, out: &mut Vec<f32>) {
        debug_assert_eq!(t.obs.len(), self.obs_dim);
        debug_assert_eq!(t.action.len(), self.action_dim);
        debug_assert_eq!(t.next_obs.len(), self.obs_dim);
        out.extend_from_slice(t.obs);
        out.extend_from_slice(t.action);
        out.push(t.reward);
        out.extend_from_slice(t.next_obs);
        out.push(f32::from(u8::from(t.terminated)));
        out.push(f32::from(u8::from(t.truncated)));
        out.push(t.discount);
    }

    /// The row `row` (of length [`Self::row_len`]); the flags read as set when they are 1.
    pub fn read<'a>(&self, row: &'a [f32]) -> Transition<'a> {
        assert_eq!(row.len(), self.row_len(), "transition row length");
        Transition {
            obs: &row[self.obs()],
            action: &row[self.action()],
            reward: row[self.reward()],
            next_obs: &row[self.next_obs()],
            terminated: row[self.terminated()] == 1.0,
            truncated: row[self.truncated()] == 1.0,
            discount: row[self.discount()],
        }
    }
}

/// A learner's ask for one batch; answered on the batches channel with the same `request_id`.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct SampleRequest {
    pub spec_hash: u64,
    pub request_id: u64,
    pub batch_size: u32,
    pub _pad: u32,
}

/// Header of one sampled batch. Payload ([`batch_payload_len`] floats): `count` transition
/// rows, then `count` importance weights (all 1 for uniform sampling), then `count`
/// [`SampledSlot`]s, two words each (see [`write_sampled_slots`]), which the learner echoes back
/// with the new priorities.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct BatchHeader {
    pub spec_hash: u64,
    pub request_id: u64,
    pub count: u32,
    pub obs_dim: u32,
    pub action_dim: u32,
    pub _pad: u32,
    /// Transitions stored when the batch was drawn, and inserted since the start.
    pub buffer_len: u64,
    pub total_inserted: u64,
    /// Rows the actors sent that never arrived (sequence gaps): with `total_inserted`, the env
    /// steps the run has taken when no row was refused.
    pub rows_lost: u64,
    /// Deterministic mode: the rows inserted at the newest consistent cut the server took (0:
    /// none yet). The first batch that carries a new cut is drawn after it, so the learner
    /// saves its side of the cut before training on that batch.
    pub cut_rows: u64,
}

/// Floats in the payload of a batch of `count` rows of `row_len` floats.
pub const fn batch_payload_len(count: usize, row_len: usize) -> usize {
    count * (row_len + 1 + SAMPLED_SLOT_WORDS)
}

/// Which stored transition a batch row is: its ring slot and how many times that slot had been
/// written when the row was drawn. A priority update whose generation no longer matches the
/// slot's is stale (the slot holds a newer transition) and is ignored.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct SampledSlot {
    pub slot: u32,
    pub generation: u32,
}

/// Words of one [`SampledSlot`] in the `f32` batch payload.
pub const SAMPLED_SLOT_WORDS: usize = 2;

/// Writes `slots` into the batch payload's tail, each `u32` bit for bit in one `f32` word (the
/// batch stays one flat `f32` slice; the learner reads them back with [`read_sampled_slots`]
/// and never treats them as numbers).
pub fn write_sampled_slots(
    slots: impl ExactSizeIterator<Item = SampledSlot>,
    out: &mut [std::mem::MaybeUninit<f32>],
) {
    assert_eq!(out.len(), slots.len() * SAMPLED_SLOT_WORDS);
    for (s, pair) in slots.zip(out.chunks_exact_mut(SAMPLED_SLOT_WORDS)) {
        pair[0].write(f32::from_bits(s.slot));
        pair[1].write(f32::from_bits(s.generation));
    }
}

/// The [`SampledSlot`]s of a batch payload of `count` rows of `row_len` floats.
pub fn read_sampled_slots(payload: &[f32], count: usize, row_len: usize) -> Vec<SampledSlot> {
    let tail = &payload[count * (row_len + 1)..batch_payload_len(count, row_len)];
    tail.chunks_exact(SAMPLED_SLOT_WORDS)
        .map(|pair| SampledSlot {
            slot: pair[0].to_bits(),
            generation: pair[1].to_bits(),
        })
        .collect()
}

/// Header of a priority update (learner → replay server) for one trained batch. Payload:
/// `count` [`PriorityUpdate`]s, in batch order.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct PrioritiesHeader {
    pub spec_hash: u64,
    /// The learner's update number that produced these TD errors.
    pub learner_update: u64,
    /// The sample request the batch answered.
    pub request_id: u64,
    pub count: u32,
    pub _pad: u32,
}

/// New priority of one sampled transition: the batch row's slot and generation, echoed, and
/// its |TD error| (the replay server adds ε and raises it to α).
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct PriorityUpdate {
    pub slot: u32,
    pub generation: u32,
    pub td_abs: f32,
}

/// Header of a policy weight broadcast. Payload: the flat parameters (layer by layer, weight
/// row-major `[out][in]` then bias).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct WeightsHeader {
    pub spec_hash: u64,
    pub version: u64,
    pub learner_step: u64,
    pub layout_hash: u64,
    pub len: u64,
}

/// One finished episode, sent by the actor that ran it.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct EpisodeRecord {
    pub spec_hash: u64,
    pub actor_id: u32,
    pub env_index: u32,
    pub episode_return: f64,
    pub length: u32,
    pub success: u8,
    pub crashed: u8,
    pub terminated: u8,
    pub truncated: u8,
    /// The actor's env steps so far and the weight version the episode ended with.
    pub actor_env_steps: u64,
    pub weight_version: u64,
    pub exploration_sigma: f32,
    pub _pad: u32,
}

/// The replay server's counts of one actor life (also what a replay snapshot keeps of it).
#[derive(
    Debug, Default, Clone, Copy, PartialEq, ZeroCopySend, serde::Serialize, serde::Deserialize,
)]
#[repr(C)]
pub struct ActorCounts {
    pub chunks: u64,
    pub transitions: u64,
    pub refused_chunks: u64,
    pub refused_transitions: u64,
    /// Chunks whose sequence number skipped ahead: a gap means chunks never arrived.
    pub gap_chunks: u64,
    /// The rows of those chunks (from the next chunk's `rows_before`).
    pub gap_rows: u64,
    pub next_sequence: u64,
    /// The life these counts belong to: the newest the replay server has heard from.
    pub life: u64,
}

/// Replay-server statistics, published periodically; actors read their counts from it to
/// know everything they sent has been ingested before they exit.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct ReplayStats {
    pub spec_hash: u64,
    pub buffer_len: u64,
    pub capacity: u64,
    pub total_inserted: u64,
    /// Rows sent that never arrived (sequence gaps, every actor and life).
    pub rows_lost: u64,
    pub batches_served: u64,
    pub refused_wrong_spec: u64,
    /// Priority updates (entries) received on the priorities channel: applied, ignored because
    /// their slot was overwritten since it was sampled, or refused as malformed. They add up to
    /// what the learner sent once everything queued has been taken.
    pub priority_updates_applied: u64,
    pub priority_updates_stale: u64,
    pub priority_updates_refused: u64,
    /// Priority messages received, and those refused whole (wrong spec hash or count).
    pub priority_messages: u64,
    pub priority_messages_refused: u64,
    pub actors: [ActorCounts; MAX_ACTORS],
    /// Deterministic mode: each actor's rows the rounds have taken in, every life and session
    /// counted (a resumed actor steps its action log again up to there before it sends).
    pub round_rows: [u64; MAX_ACTORS],
    /// The replay server's run spec, so a mismatching process can name both specs.
    pub spec_text: [u8; crate::spec::SPEC_TEXT_LEN],
}

impl Default for ReplayStats {
    fn default() -> Self {
        ReplayStats {
            spec_hash: 0,
            buffer_len: 0,
            capacity: 0,
            total_inserted: 0,
            rows_lost: 0,
            batches_served: 0,
            refused_wrong_spec: 0,
            priority_updates_applied: 0,
            priority_updates_stale: 0,
            priority_updates_refused: 0,
            priority_messages: 0,
            priority_messages_refused: 0,
            actors: [ActorCounts::default(); MAX_ACTORS],
            round_rows: [0; MAX_ACTORS],
            spec_text: [0; crate::spec::SPEC_TEXT_LEN],
        }
    }
}

/// Learner progress, published after every few updates for the launcher's progress line.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct LearnerStatus {
    pub spec_hash: u64,
    pub updates: u64,
    pub weight_version: u64,
    pub total_inserted: u64,
    pub last_eval_success: f64,
    pub last_eval_return: f64,
    pub best_eval_success: f64,
    /// The best evaluation's mean return (the best is chosen on success, then return).
    pub best_eval_return: f64,
    pub evals: u64,
    pub finished: u8,
    pub _pad: [u8; 7],
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::MaybeUninit;

    #[test]
    fn row_layout_offsets_tile_the_row_and_round_trip() {
        // obs 2, action 1: [o0 o1 a r n0 n1 term trunc discount]
        let l = RowLayout::new(2, 1);
        assert_eq!(l.row_len(), 9);
        assert_eq!((l.obs(), l.action(), l.reward()), (0..2, 2..3, 3));
        assert_eq!(
            (l.next_obs(), l.terminated(), l.truncated(), l.discount()),
            (4..6, 6, 7, 8)
        );
        let t = Transition {
            obs: &[1.0, 2.0],
            action: &[0.5],
            reward: -3.0,
            next_obs: &[4.0, 5.0],
            terminated: false,
            truncated: true,
            discount: 0.25,
        };
        let mut row = vec![9.0];
        l.push(&t, &mut row);
        assert_eq!(row, [9.0, 1.0, 2.0, 0.5, -3.0, 4.0, 5.0, 0.0, 1.0, 0.25]);
        assert_eq!(l.read(&row[1..]), t);
        assert_eq!(RowLayout::new(9, 2).row_len(), 24);
    }

    #[test]
    fn sampled_slots_survive_the_f32_payload_bit_for_bit() {
        // Bit patterns that are NaNs, infinities, subnormals and zero as f32.
        let slots = [
            SampledSlot {
                slot: 0,
                generation: u32::MAX,
            },
            SampledSlot {
                slot: 0x7fc0_0001,
                generation: 0x7f80_0000,
            },
            SampledSlot {
                slot: 1,
                generation: 0xffc0_1234,
            },
        ];
        let (count, row_len) = (slots.len(), 2);
        let mut payload = vec![MaybeUninit::new(0.5f32); batch_payload_len(count, row_len)];
        write_sampled_slots(slots.iter().copied(), &mut payload[count * (row_len + 1)..]);
        // SAFETY: every element was initialised above.
        let flat: Vec<f32> = payload.iter().map(|v| unsafe { v.assume_init() }).collect();
        assert_eq!(read_sampled_slots(&flat, count, row_len), slots);
        assert!(flat[..count * (row_len + 1)].iter().all(|&v| v == 0.5));
    }
}
