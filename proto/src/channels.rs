//! Every channel of a run, opened by run id, so no process spells a service name. Services are
//! named `shmrl/<run>/<channel>`; all processes open them with the same settings here, because
//! iceoryx2 refuses to open a service whose settings differ from its creator's.

use crate::wire::{
    BatchHeader, EpisodeRecord, LearnerStatus, PrioritiesHeader, PriorityUpdate, ReplayStats,
    SampleRequest, TransitionHeader, WeightsHeader, MAX_ACTORS,
};
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Set once any node of this process has heard SIGINT or SIGTERM. iceoryx2's handler hands a
/// signal to the first wait that asks and then forgets it, so in a process with several nodes
/// (`shmrl experiment --parallel` trains its runs as threads, each watching its own node) the
/// others would never hear it: the request is the process's, not the node's.
static TERMINATION_REQUESTED: AtomicBool = AtomicBool::new(false);

pub type Ipc = ipc::Service;
pub type SliceService<H> = PortFactory<Ipc, [f32], H>;
pub type PlainService<T> = PortFactory<Ipc, T, ()>;

pub const TRANSITIONS: &str = "transitions";
pub const SAMPLE_REQUESTS: &str = "sample_requests";
pub const BATCHES: &str = "batches";
pub const PRIORITIES: &str = "priorities";
pub const WEIGHTS: &str = "weights";
pub const EPISODES: &str = "episodes";
/// Episode records a publisher keeps for subscribers that connect after they were sent.
const EPISODE_HISTORY: usize = 256;
pub const REPLAY_STATS: &str = "replay_stats";
pub const LEARNER_STATUS: &str = "learner_status";

/// Queue depth of the replay server's priority subscriber: one message per learner update; with
/// back-pressure on, a learner that runs ahead waits instead of dropping updates.
pub const PRIORITY_QUEUE: usize = 64;

/// Queue depth of the replay server's transition subscriber: with back-pressure on, a full
/// queue makes actors wait instead of dropping chunks.
pub const TRANSITION_QUEUE: usize = 512;

#[derive(Debug, thiserror::Error)]
#[error("{what}: {message}")]
pub struct ChannelError {
    pub what: String,
    pub message: String,
}

fn fail(what: impl Into<String>, e: impl std::fmt::Debug) -> ChannelError {
    ChannelError {
        what: what.into(),
        message: format!("{e:?}"),
    }
}

pub fn service_name(run_id: &str, channel: &str) -> String {
    format!("shmrl/{run_id}/{channel}")
}

/// One process's node plus the run it belongs to.
pub struct RunNode {
    pub node: Node<Ipc>,
    pub run_id: String,
}

impl RunNode {
    /// Creates this process's node (named after its role) and removes what dead processes of
    /// earlier runs left in shared memory.
    pub fn create(run_id: &str, role: &str) -> Result<RunNode, ChannelError> {
        if run_id.is_empty()
            || !run_id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return Err(fail(
                "run id",
                format!("{run_id:?}: expected ASCII letters, digits, '-', '_' or '.'"),
            ));
        }
        iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
        let name: NodeName = role
            .try_into()
            .map_err(|e| fail(format!("node name {role:?}"), e))?;
        let node = NodeBuilder::new()
            .name(&name)
            .create::<Ipc>()
            .map_err(|e| fail("creating the iceoryx2 node", e))?;
        let _ = node.try_cleanup_dead_nodes();
        Ok(RunNode {
            node,
            run_id: run_id.to_string(),
        })
    }

    fn name(&self, channel: &str) -> Result<ServiceName, ChannelError> {
        service_name(&self.run_id, channel)
            .as_str()
            .try_into()
            .map_err(|e| fail(format!("service name for {channel}"), e))
    }

    /// False once SIGINT or SIGTERM arrived; the loop condition of every process.
    pub fn keep_running(&self) -> bool {
        self.wait(Duration::ZERO)
    }

    /// Sleeps up to `cycle`; false once a termination signal arrived.
    pub fn wait(&self, cycle: Duration) -> bool {
        if TERMINATION_REQUESTED.load(Ordering::Relaxed) {
            return false;
        }
        let running = match self.node.wait(cycle) {
            Ok(()) => true,
            // iceoryx2 reports any signal that cuts the sleep short as an interrupt — also a
            // process stopped and continued (Ctrl-Z and `fg`, SIGSTOP/SIGCONT), which asked for
            // nothing. Its handler has recorded a SIGINT or SIGTERM if one came, and a wait of
            // zero reports that as a termination request.
            Err(NodeWaitFailure::Interrupt) => self.node.wait(Duration::ZERO).is_ok(),
            Err(_) => false,
        };
        if !running {
            TERMINATION_REQUESTED.store(true, Ordering::Relaxed);
        }
        running
    }

    /// One service per actor: a subscriber's `receive` serves its publishers in connection
    /// order, so one shared service lets a saturating first actor starve the others. With one
    /// service each, the replay server takes from every actor in turn.
    pub fn transitions(
        &self,
        actor: usize,
    ) -> Result<SliceService<TransitionHeader>, ChannelError> {
        self.node
            .service_builder(&self.name(&format!("{TRANSITIONS}/{actor}"))?)
            .publish_subscribe::<[f32]>()
            .user_header::<TransitionHeader>()
            .max_publishers(4)
            .max_subscribers(4)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(TRANSITION_QUEUE)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| fail(TRANSITIONS, e))
    }

    pub fn sample_requests(&self) -> Result<PlainService<SampleRequest>, ChannelError> {
        self.node
            .service_builder(&self.name(SAMPLE_REQUESTS)?)
            .publish_subscribe::<SampleRequest>()
            .max_publishers(4)
            .max_subscribers(4)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(64)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| fail(SAMPLE_REQUESTS, e))
    }

    pub fn batches(&self) -> Result<SliceService<BatchHeader>, ChannelError> {
        self.node
            .service_builder(&self.name(BATCHES)?)
            .publish_subscribe::<[f32]>()
            .user_header::<BatchHeader>()
            .max_publishers(4)
            .max_subscribers(4)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(64)
            .subscriber_max_borrowed_samples(4)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| fail(BATCHES, e))
    }

    /// New |TD| priorities of trained batches (learner → replay server, prioritized replay).
    pub fn priorities(
        &self,
    ) -> Result<PortFactory<Ipc, [PriorityUpdate], PrioritiesHeader>, ChannelError> {
        self.node
            .service_builder(&self.name(PRIORITIES)?)
            .publish_subscribe::<[PriorityUpdate]>()
            .user_header::<PrioritiesHeader>()
            .max_publishers(4)
            .max_subscribers(4)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(PRIORITY_QUEUE)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| fail(PRIORITIES, e))
    }

    /// Actors keep only the newest weights: a one-deep queue that overwrites, and a history of
    /// one so an actor that starts late still gets the current policy.
    pub fn weights(&self) -> Result<SliceService<WeightsHeader>, ChannelError> {
        self.node
            .service_builder(&self.name(WEIGHTS)?)
            .publish_subscribe::<[f32]>()
            .user_header::<WeightsHeader>()
            .max_publishers(2)
            .max_subscribers(MAX_ACTORS + 8)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| fail(WEIGHTS, e))
    }

    pub fn episodes(&self) -> Result<PlainService<EpisodeRecord>, ChannelError> {
        self.node
            .service_builder(&self.name(EPISODES)?)
            .publish_subscribe::<EpisodeRecord>()
            .max_publishers(MAX_ACTORS + 8)
            .max_subscribers(8)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(4096)
            // an actor can finish episodes before the learner has subscribed (long episodes
            // start at once, libtorch takes a while to load); history hands them over late
            .history_size(EPISODE_HISTORY)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| fail(EPISODES, e))
    }

    pub fn replay_stats(&self) -> Result<PlainService<ReplayStats>, ChannelError> {
        self.node
            .service_builder(&self.name(REPLAY_STATS)?)
            .publish_subscribe::<ReplayStats>()
            .max_publishers(2)
            .max_subscribers(MAX_ACTORS + 8)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| fail(REPLAY_STATS, e))
    }

    pub fn learner_status(&self) -> Result<PlainService<LearnerStatus>, ChannelError> {
        self.node
            .service_builder(&self.name(LEARNER_STATUS)?)
            .publish_subscribe::<LearnerStatus>()
            .max_publishers(2)
            .max_subscribers(MAX_ACTORS + 8)
            .max_nodes(MAX_ACTORS + 16)
            .subscriber_max_buffer_size(1)
            .history_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| fail(LEARNER_STATUS, e))
    }
}

/// Receives everything queued and returns the newest, for channels where only the latest counts.
pub fn latest<T: std::fmt::Debug + Copy + ZeroCopySend>(
    subscriber: &iceoryx2::port::subscriber::Subscriber<Ipc, T, ()>,
) -> Option<T> {
    let mut newest = None;
    while let Ok(Some(sample)) = subscriber.receive() {
        newest = Some(*sample.payload());
    }
    newest
}
