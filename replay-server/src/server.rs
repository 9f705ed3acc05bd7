//! The replay-server process, a composition of named parts:
//!
//! * [`TransitionIntake`]: chunks from every actor, checked, into the [`Store`] (ring buffer
//!   and sampler);
//! * [`PriorityIntake`]: the learner's |TD| priorities onto the sampler;
//! * [`BatchService`]: sample requests answered with batches;
//! * [`StatsBoard`]: the counters every other process reads (fill, inserts, per-actor counts).
//!
//! It needs the run's [`RunShape`], not an env: no env code is linked here.

use crate::batch_service::BatchService;
use crate::buffer::RingBuffer;
use crate::ingest::Ingest;
use crate::intake::{PriorityIntake, Rounds, Store, TransitionIntake};
use crate::priorities::{PriorityCounts, PriorityIngest};
use crate::snapshot::{Snapshot, SNAPSHOT_PATH};
use crate::snapshotter::Snapshotter;
use anyhow::{anyhow, Result};
use iceoryx2::port::publisher::Publisher;
use rand::SeedableRng;
use shmrl_proto::channels::{Ipc, RunNode};
use shmrl_proto::cuts;
use shmrl_proto::rate::RateLimit;
pub use shmrl_proto::reports::{ActorIngest, LifeIngest, RestoredSnapshot, ServerReport};
use shmrl_proto::shape::RunShape;
use shmrl_proto::spec::{derive_seed, spec_text};
use shmrl_proto::wire::{ReplayStats, MAX_ACTORS};
use shmrl_proto::Topology;
use std::path::PathBuf;
use std::time::{Duration, Instant};

pub struct ServerArgs {
    pub run_id: String,
    pub topology: Topology,
    pub shape: RunShape,
    /// Where `replay.json` and the snapshots go.
    pub run_dir: Option<PathBuf>,
    /// A snapshot to start from (a restarted server, a resumed run).
    pub restore: Option<PathBuf>,
}

const STATS_PERIOD: Duration = Duration::from_millis(2);
const STATS_IDLE_PERIOD: Duration = Duration::from_millis(20);
const IDLE_WAIT: Duration = Duration::from_micros(200);

/// Publishes the counters: every `STATS_PERIOD` while rows move, every `STATS_IDLE_PERIOD`
/// otherwise (a subscriber that connects late receives the history sample only on the next send).
pub struct StatsBoard {
    publisher: Publisher<Ipc, ReplayStats, ()>,
    stats: ReplayStats,
    last: Instant,
    dirty: bool,
}

impl StatsBoard {
    pub fn connect(node: &RunNode, stats: ReplayStats) -> Result<StatsBoard> {
        let publisher = node
            .replay_stats()?
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("replay stats publisher: {e:?}"))?;
        Ok(StatsBoard {
            publisher,
            stats,
            last: Instant::now(),
            dirty: false,
        })
    }

    pub fn publish(
        &mut self,
        store: &Store,
        ingest: &Ingest,
        priorities: &PriorityCounts,
        batches_served: u64,
    ) {
        let s = &mut self.stats;
        s.buffer_len = store.buffer.len() as u64;
        s.total_inserted = store.buffer.total_inserted();
        s.rows_lost = ingest.rows_lost();
        s.batches_served = batches_served;
        s.refused_wrong_spec = ingest.refused_wrong_spec;
        s.priority_updates_applied = priorities.applied;
        s.priority_updates_stale = priorities.stale;
        s.priority_updates_refused = priorities.refused;
        s.priority_messages = priorities.messages;
        s.priority_messages_refused = priorities.messages_refused;
        s.actors = ingest.counts;
        let _ = self.publisher.send_copy(*s);
        self.last = Instant::now();
        self.dirty = false;
    }

    /// Whether [`Self::publish`] is due, `moved` saying whether anything arrived just now.
    pub fn due(&mut self, moved: bool) -> bool {
        self.dirty |= moved;
        let since = self.last.elapsed();
        (self.dirty && since >= STATS_PERIOD) || since >= STATS_IDLE_PERIOD
    }
}

struct Server {
    spec_hash: u64,
    store: Store,
    transitions: TransitionIntake,
    priorities: PriorityIntake,
    batches: BatchService,
    board: StatsBoard,
    restored: Option<RestoredSnapshot>,
}

impl Server {
    fn connect(args: &ServerArgs, node: &RunNode) -> Result<Server> {
        let topo = &args.topology;
        let rows = args.shape.rows();
        let spec = topo.run_spec(rows.obs_dim, rows.action_dim);
        let spec_hash = spec.hash();
        let store = Store {
            buffer: RingBuffer::new(topo.replay.capacity, rows.row_len()),
            sampler: crate::sampler::build(
                &topo.replay,
                rand_chacha::ChaCha8Rng::seed_from_u64(derive_seed(topo.run.seed, "replay", 0)),
            ),
        };
        let mut transitions = TransitionIntake::connect(
            node,
            topo.actors.count,
            Ingest::new(spec_hash, rows.obs_dim, rows.action_dim),
        )?;
        // Subscribed before the request subscriber appears: the learner starts once that one
        // does, so its first priority update finds this one connected.
        let priorities = PriorityIntake::connect(node, PriorityIngest::new(spec_hash))?;
        let mut batches = BatchService::connect(node, spec_hash, rows, topo.learner.batch_size)?;
        if topo.run.deterministic {
            let planned = (0..topo.actors.count)
                .map(|actor| topo.actor_steps_taken(actor))
                .collect();
            transitions.rounds = Some(Rounds::new(planned, topo.run.deterministic_cut_every));
            batches.limit = Some(RateLimit::of(topo));
        }
        let stats = ReplayStats {
            spec_hash,
            capacity: store.buffer.capacity() as u64,
            spec_text: spec_text(&spec),
            ..Default::default()
        };
        let board = StatsBoard::connect(node, stats)?;
        tracing::info!("replay server ready: {}", spec.describe());
        let mut server = Server {
            spec_hash,
            store,
            transitions,
            priorities,
            batches,
            board,
            restored: None,
        };
        if let Some(path) = &args.restore {
            server.restore(path)?;
        }
        Ok(server)
    }

    /// Copies what it holds into `snapshot` (the serving loop's only cost of one).
    fn capture(&self, snapshot: &mut Snapshot) {
        snapshot.capture_into(
            &self.store,
            &self.transitions.ingest,
            self.spec_hash,
            self.batches.batches_served,
        );
    }

    /// Starts from the snapshot at `path`: its rows, sampler state and per-life counts. A
    /// snapshot of another run spec or buffer shape is refused, naming the field.
    fn restore(&mut self, path: &std::path::Path) -> Result<()> {
        let started = Instant::now();
        let snapshot = Snapshot::read(path)?;
        let buffer = &mut self.store.buffer;
        let expect = |field: &str, got: u64, want: u64, what: &str| -> Result<()> {
            if got == want {
                Ok(())
            } else {
                Err(anyhow!(
                    "replay snapshot {}: {field} {got:#x}, this run's is {want:#x} ({what})",
                    path.display()
                ))
            }
        };
        expect(
            "spec_hash",
            snapshot.spec_hash,
            self.spec_hash,
            "its rows belong to another run spec",
        )?;
        expect(
            "row_len",
            snapshot.row_len as u64,
            buffer.row_len() as u64,
            "another row layout",
        )?;
        expect(
            "capacity",
            snapshot.capacity,
            buffer.capacity() as u64,
            "replay.capacity changed since it was written",
        )?;
        self.store
            .sampler
            .restore(&snapshot.sampler)
            .map_err(|e| anyhow!("replay snapshot {}: {e}", path.display()))?;
        self.store.buffer.restore(
            snapshot.len as usize,
            snapshot.next as usize,
            snapshot.total_inserted,
            &snapshot.rows,
            &snapshot.generations,
        );
        self.store.buffer.move_generations_on();
        self.transitions
            .ingest
            .restore(&snapshot.actors, snapshot.refused_wrong_spec);
        self.batches.batches_served = snapshot.batches_served;
        if let Some(rounds) = &mut self.transitions.rounds {
            // A deterministic run resumes from a cut: the rounds go on where it was taken.
            let rows_taken = (0..rounds.rows_taken.len())
                .map(|actor| {
                    let lives = snapshot.actors.get(actor).map(Vec::as_slice).unwrap_or(&[]);
                    lives
                        .iter()
                        .map(|c| c.transitions + c.refused_transitions)
                        .sum()
                })
                .collect();
            rounds.restore(snapshot.total_inserted, rows_taken);
            self.batches.cut_rows = snapshot.total_inserted;
        }
        let restored = RestoredSnapshot {
            path: path.display().to_string(),
            rows: snapshot.len,
            total_inserted: snapshot.total_inserted,
            batches_served: snapshot.batches_served,
            file_bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
            read_seconds: started.elapsed().as_secs_f64(),
        };
        tracing::info!(
            "restored {} rows ({} inserted so far) from {} in {:.2} s",
            restored.rows,
            restored.total_inserted,
            restored.path,
            restored.read_seconds
        );
        self.restored = Some(restored);
        Ok(())
    }

    /// Takes what arrived (at most `limit` chunks per actor); returns messages taken.
    fn take_in(&mut self, limit: usize) -> Result<usize> {
        Ok(self.transitions.drain(&mut self.store, limit)?
            + self.priorities.drain(&mut self.store)?)
    }

    fn publish_stats(&mut self) {
        if let Some(rounds) = &self.transitions.rounds {
            for (slot, rows) in self
                .board
                .stats
                .round_rows
                .iter_mut()
                .zip(&rounds.rows_taken)
            {
                *slot = *rows;
            }
        }
        self.board.publish(
            &self.store,
            &self.transitions.ingest,
            &self.priorities.ingest.counts,
            self.batches.batches_served,
        );
    }

    /// Deterministic mode: a complete round waits while the cut before it is captured; the
    /// batches drawn after it carry its rows, so the learner saves its side before training
    /// on them. The older cuts beyond [`cuts::KEEP`] go first.
    fn take_cut(&mut self, cuts: &mut Snapshotter, run_dir: Option<&std::path::Path>) {
        let Some(rows) = self.transitions.rounds.as_ref().and_then(|r| r.cut_due) else {
            return;
        };
        if let Some(dir) = run_dir {
            for old in cuts::to_prune(&cuts::replay_cuts(dir)) {
                let _ = std::fs::remove_file(cuts::replay_cut_path(dir, *old));
            }
            cuts.write_cut(cuts::replay_cut_path(dir, rows), |snapshot| {
                self.capture(snapshot)
            });
        }
        self.batches.cut_rows = rows;
        if let Some(rounds) = &mut self.transitions.rounds {
            rounds.cut_taken(rows);
        }
    }

    fn report(&self, topo: &Topology, snapshots: &Snapshotter, cuts: &Snapshotter) -> ServerReport {
        let ingest = &self.transitions.ingest;
        let buffer = &self.store.buffer;
        ServerReport {
            buffer_len: buffer.len(),
            capacity: buffer.capacity(),
            total_inserted: buffer.total_inserted(),
            batches_served: self.batches.batches_served,
            refused_wrong_spec: ingest.refused_wrong_spec,
            refused_requests: self.batches.refused_requests,
            sampler: topo.replay.sampler.clone(),
            beta: self.store.sampler.beta(),
            priority_updates: self.priorities.ingest.counts,
            actors: (0..MAX_ACTORS)
                .filter(|&i| {
                    ingest.counts[i].next_sequence > 0
                        || ingest.counts[i].life > 0
                        || i < topo.actors.count
                })
                .map(|i| {
                    let lives = ingest.lives(i).into_iter().map(|c| LifeIngest {
                        life: c.life as u32,
                        received_chunks: c.chunks,
                        received: c.transitions,
                        refused_chunks: c.refused_chunks,
                        refused: c.refused_transitions,
                        gap_chunks: c.gap_chunks,
                        gap_rows: c.gap_rows,
                    });
                    ActorIngest::from_lives(i, lives.collect())
                })
                .collect(),
            restored: self.restored.clone(),
            snapshots: snapshots.counts.clone(),
            cuts: cuts.counts.clone(),
        }
    }
}

pub fn run(args: ServerArgs) -> Result<ServerReport> {
    let node = RunNode::create(&args.run_id, "replay-server")?;
    let mut server = Server::connect(&args, &node)?;
    let replay = &args.topology.replay;
    let room = (
        server.store.buffer.capacity(),
        server.store.buffer.row_len(),
    );
    let mut snapshots = match &args.run_dir {
        Some(dir) => Snapshotter::new(
            dir.join(SNAPSHOT_PATH),
            replay.snapshot_every_seconds,
            replay.snapshot_at_exit,
            room,
        ),
        None => Snapshotter::new(PathBuf::new(), 0, false, room),
    };
    let mut cuts = match (&args.run_dir, args.topology.run.deterministic) {
        (Some(dir), true) => Snapshotter::for_cuts(
            cuts::replay_cut_path(dir, 0)
                .with_file_name("cut-<rows>.bin")
                .display()
                .to_string(),
            room,
        ),
        _ => Snapshotter::new(PathBuf::new(), 0, false, room),
    };
    server.publish_stats();
    let mut iteration = 0u64;
    loop {
        iteration += 1;
        if iteration.is_multiple_of(64) && !node.keep_running() {
            break;
        }
        let received = server.take_in(64)?;
        server.take_cut(&mut cuts, args.run_dir.as_deref());
        server.batches.take_requests()?;
        let rows_lost = server.transitions.ingest.rows_lost();
        let served = server.batches.serve(&mut server.store, rows_lost)?;
        if server.board.due(received > 0) {
            server.publish_stats();
        }
        if iteration.is_multiple_of(64) && snapshots.due() {
            snapshots.start(|snapshot| server.capture(snapshot));
        }
        if received == 0 && served == 0 && !node.wait(IDLE_WAIT) {
            break;
        }
    }
    // Take what is still queued: actors (and the learner, for priorities) wait for these
    // counts before they exit.
    let mut quiet_since = Instant::now();
    while quiet_since.elapsed() < Duration::from_millis(50) {
        if server.take_in(usize::MAX)? > 0 {
            quiet_since = Instant::now();
        }
        server.publish_stats();
        std::thread::sleep(Duration::from_millis(1));
    }
    server.publish_stats();
    snapshots.finish(|snapshot| server.capture(snapshot));
    cuts.finish(|_| {});
    let report = server.report(&args.topology, &snapshots, &cuts);
    if let Some(dir) = &args.run_dir {
        shmrl_proto::reports::write(&dir.join("replay.json"), &report)?;
    }
    Ok(report)
}
