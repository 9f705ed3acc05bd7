//! When the replay server snapshots itself, and keeping that off the serving loop: the loop
//! only copies what it holds (the rows, generations, priorities and counts) into a spare
//! snapshot whose memory was allocated and touched in advance; a thread of its own encodes and
//! writes the file and hands the spare back. One write at a time: a periodic snapshot that
//! falls due while the previous one is still being written is skipped and counted. The spare
//! costs a second copy of the buffer's memory.

use crate::snapshot::{Snapshot, Written};
use anyhow::Result;
use shmrl_proto::reports::SnapshotCounts;
use std::path::PathBuf;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The writer thread: the write's outcome, and the spare back.
type Writer = JoinHandle<(Result<Written>, Box<Snapshot>)>;

enum Spare {
    /// Being allocated and touched on a thread.
    Warming(JoinHandle<Snapshot>),
    Ready(Box<Snapshot>),
    /// With the writer thread.
    Away,
}

pub struct Snapshotter {
    path: PathBuf,
    every: Option<Duration>,
    at_exit: bool,
    last: Instant,
    spare: Spare,
    /// The write in progress and the rows it holds.
    writing: Option<(Writer, u64)>,
    pub counts: SnapshotCounts,
}

impl Snapshotter {
    /// Snapshots into `path` every `every_seconds` (0 = never periodically) and, when
    /// `at_exit`, once more after the last chunk was taken in; `room` is the buffer's
    /// (capacity, row length), for the spare.
    pub fn new(
        path: PathBuf,
        every_seconds: u64,
        at_exit: bool,
        room: (usize, usize),
    ) -> Snapshotter {
        let on = every_seconds > 0 || at_exit;
        let (rows, row_len) = if on { room } else { (0, 0) };
        let warming = std::thread::Builder::new()
            .name("snapshot-spare".into())
            .spawn(move || Snapshot::with_room(rows, row_len))
            .expect("spawning the snapshot spare's thread");
        Snapshotter {
            counts: SnapshotCounts {
                path: if on {
                    path.display().to_string()
                } else {
                    String::new()
                },
                ..SnapshotCounts::default()
            },
            path,
            every: (every_seconds > 0).then(|| Duration::from_secs(every_seconds)),
            at_exit,
            last: Instant::now(),
            spare: Spare::Warming(warming),
            writing: None,
        }
    }

    /// The consistent cuts of a deterministic run (`Rounds`): no period, each written to its
    /// own file by [`Self::write_cut`]; `pattern` is what the report names as their path.
    pub fn for_cuts(pattern: String, room: (usize, usize)) -> Snapshotter {
        let mut cuts = Snapshotter::new(PathBuf::new(), 0, true, room);
        cuts.at_exit = false;
        cuts.counts.path = pattern;
        cuts
    }

    /// Writes a cut to `path`: after the previous write (a cut is never skipped, or the
    /// learner's side of it would have no partner).
    pub fn write_cut(&mut self, path: PathBuf, capture: impl FnOnce(&mut Snapshot)) {
        self.collect(true);
        self.path = path;
        self.start(capture);
    }

    /// Whether a periodic snapshot is due now (collects a finished write on the way).
    pub fn due(&mut self) -> bool {
        self.collect(false);
        let Some(every) = self.every else {
            return false;
        };
        if self.last.elapsed() < every {
            return false;
        }
        self.last = Instant::now();
        if self.writing.is_some() {
            self.counts.skipped_busy += 1;
            return false;
        }
        true
    }

    /// Fills the spare through `capture` (timed: that is the loop's stall) and writes it on
    /// the writer thread.
    pub fn start(&mut self, capture: impl FnOnce(&mut Snapshot)) {
        let mut snapshot = match std::mem::replace(&mut self.spare, Spare::Away) {
            Spare::Ready(snapshot) => snapshot,
            Spare::Warming(handle) => {
                Box::new(handle.join().expect("the snapshot spare's thread panicked"))
            }
            Spare::Away => unreachable!("one snapshot is written at a time"),
        };
        let copy_started = Instant::now();
        capture(&mut snapshot);
        let copy_ms = copy_started.elapsed().as_secs_f64() * 1e3;
        self.counts.max_copy_ms = self.counts.max_copy_ms.max(copy_ms);
        let rows = snapshot.len;
        let path = self.path.clone();
        let handle = std::thread::Builder::new()
            .name("snapshot".into())
            .spawn(move || (snapshot.write(&path), snapshot))
            .expect("spawning the snapshot writer");
        self.writing = Some((handle, rows));
    }

    /// At exit: waits for a write in progress, then writes the final snapshot (if asked).
    pub fn finish(&mut self, capture: impl FnOnce(&mut Snapshot)) {
        self.collect(true);
        if self.at_exit {
            self.start(capture);
            self.collect(true);
        }
    }

    fn collect(&mut self, wait: bool) {
        let finished = matches!(&self.writing, Some((h, _)) if h.is_finished());
        if !(wait || finished) {
            return;
        }
        let Some((handle, rows)) = self.writing.take() else {
            return;
        };
        let (result, spare) = handle.join().expect("the snapshot writer panicked");
        self.spare = Spare::Ready(spare);
        match result {
            Ok(written) => {
                self.counts.written += 1;
                self.counts.last_rows = rows;
                self.counts.last_bytes = written.bytes;
                self.counts.last_write_seconds = written.seconds;
                tracing::info!(
                    "replay snapshot: {rows} rows, {} bytes in {:.2} s -> {}",
                    written.bytes,
                    written.seconds,
                    self.path.display()
                );
            }
            Err(e) => {
                self.counts.failed += 1;
                tracing::warn!("replay snapshot failed (the previous one is kept): {e:#}");
            }
        }
    }
}
