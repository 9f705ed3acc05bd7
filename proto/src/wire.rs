//! `#[repr(C)]` headers and fixed messages of every channel. Payloads are flat `f32` slices.

use iceoryx2::prelude::ZeroCopySend;

/// Most actors one run supports; fixed so the replay statistics fit one plain message.
pub const MAX_ACTORS: usize = 32;

/// Header of one chunk of transitions. The payload holds `count` rows of
/// `[obs, action, reward, next_obs, terminated, truncated]`.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct TransitionHeader {
    pub spec_hash: u64,
    pub actor_id: u32,
    pub count: u32,
    /// Per-actor chunk sequence number, starting at 0 and without gaps.
    pub sequence: u64,
    pub obs_dim: u32,
    pub action_dim: u32,
}

/// Length of one transition row for the given dims.
pub const fn transition_row_len(obs_dim: usize, action_dim: usize) -> usize {
    2 * obs_dim + action_dim + 3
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

/// Header of one sampled batch. Payload: `count` transition rows, then `count` importance
/// weights (all 1 for uniform sampling).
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

#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct ActorCounts {
    pub chunks: u64,
    pub transitions: u64,
    pub refused_chunks: u64,
    pub refused_transitions: u64,
    /// Chunks whose sequence number skipped ahead: a gap means chunks never arrived.
    pub gap_chunks: u64,
    pub next_sequence: u64,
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
    pub batches_served: u64,
    pub refused_wrong_spec: u64,
    pub actors: [ActorCounts; MAX_ACTORS],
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
            batches_served: 0,
            refused_wrong_spec: 0,
            actors: [ActorCounts::default(); MAX_ACTORS],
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
    pub evals: u64,
    pub finished: u8,
    pub _pad: [u8; 7],
}
