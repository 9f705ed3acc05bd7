//! The **replay** stage: what the replay server does per batch, in this process, on buffers of
//! 10 k, 100 k and 1 M quadrotor transitions (24 floats a row), each figure beside a baseline
//! measured in the same run, all per CPU-second of one thread:
//!
//! - `replay_uniform_<n>`: batches of 256/s — uniform slots, then the rows, IS weights and
//!   sampled slots written into a batch payload (`RingBuffer::write_batch`, the server's own
//!   path) — against a plain random gather copying the same 256 rows (the memory bound).
//! - `replay_per_<n>`: the same with the prioritized sampler (stratified sum-tree search and
//!   IS weights) over random priorities, against the uniform sampler at the same size.
//! - `replay_priority_update_<n>`: priority messages of 256 entries applied per second (the
//!   server's checks, generation comparison and two O(log n) tree updates per entry), against
//!   PER batches/s at the same size: ≥ 1× means updates keep up with sampling.
//! - `replay_ring_insert_<n>`: transitions/s written into a full ring, a 64-row chunk at a time
//!   (`RingBuffer::insert_rows` with the uniform sampler, as the server stores a chunk), against
//!   a plain `copy_from_slice` of the same chunk into a flat buffer of the ring's size (the
//!   memory bound).
//! - `replay_per_insert_<n>`: transitions/s written into a full ring with the prioritized
//!   sampler's insert (one tree update per row), against the uniform ring insert.
//!
//! - `replay_snapshot_stall_1m_halfcheetah`: milliseconds the serving loop stops to copy a full
//!   1 M-row HalfCheetah buffer (obs 17, action 6) with prioritized replay for a snapshot,
//!   against the 50 ms the design allows (< 1× is within it); the note gives the background
//!   write's time and size and the time to read it back.
//!
//! The details list how each cost per batch grows per 10× buffer size.

use super::{fmt_num, thread_cpu_seconds, Report, Row};
use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shmrl_proto::config::ReplayConfig;
use shmrl_proto::wire::{batch_payload_len, PrioritiesHeader, PriorityUpdate, RowLayout};
use shmrl_replay::buffer::RingBuffer;
use shmrl_replay::priorities::PriorityIngest;
use shmrl_replay::sampler::{PrioritizedSampler, Sampler, UniformSampler};
use std::mem::MaybeUninit;

const BATCH: usize = 256;
const SIZES: [(usize, &str); 3] = [(10_000, "10k"), (100_000, "100k"), (1_000_000, "1m")];
/// Quadrotor: obs 9, action 2.
const ROW_LEN: usize = RowLayout::new(9, 2).row_len();

/// Calls `step` in rounds of 16 until `seconds` of this thread's CPU time have passed; returns
/// calls per CPU-second (the 2-core machine is shared, so wall time would count other
/// processes' turns).
fn rate(seconds: f64, mut step: impl FnMut()) -> f64 {
    for _ in 0..16 {
        step(); // untimed warm-up
    }
    let mut calls = 0u64;
    let t0 = thread_cpu_seconds();
    loop {
        for _ in 0..16 {
            step();
        }
        calls += 16;
        let dt = thread_cpu_seconds() - t0;
        if dt >= seconds {
            return calls as f64 / dt;
        }
    }
}

fn filled_ring(n: usize, rng: &mut ChaCha8Rng, mut on_slot: impl FnMut(usize)) -> RingBuffer {
    let mut ring = RingBuffer::new(n, ROW_LEN);
    let rows: Vec<f32> = (0..n * ROW_LEN).map(|_| rng.gen::<f32>()).collect();
    ring.insert_rows(&rows, &mut on_slot);
    ring
}

/// |TD| with a long tail (exponential of a normal), as a learner's TD errors spread.
fn td_error(rng: &mut ChaCha8Rng) -> f32 {
    let u: f32 = rng.gen::<f32>().max(1e-12);
    let v: f32 = rng.gen();
    let normal = (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos();
    (1.5 * normal).exp() * 0.1
}

pub(super) fn replay_stage(seconds: f64, report: &mut Report) -> Result<()> {
    let config = ReplayConfig {
        sampler: "prioritized".into(),
        ..ReplayConfig::default()
    };
    // Seconds per batch (or per message / per row) at each size, for the growth notes.
    let mut costs: Vec<(&str, Vec<f64>)> = vec![
        ("plain gather", vec![]),
        ("uniform batch", vec![]),
        ("PER batch", vec![]),
        ("priority update", vec![]),
        ("PER insert", vec![]),
    ];
    let mut out = vec![MaybeUninit::<f32>::uninit(); batch_payload_len(BATCH, ROW_LEN)];
    let (mut slots, mut weights) = (Vec::with_capacity(BATCH), Vec::with_capacity(BATCH));
    for (n, label) in SIZES {
        let mut rng = ChaCha8Rng::seed_from_u64(n as u64);
        let mut per = PrioritizedSampler::new(n, &config, ChaCha8Rng::seed_from_u64(1));
        let ring = filled_ring(n, &mut rng, |slot| per.on_insert(slot));
        for slot in 0..n {
            per.update_priority(slot, td_error(&mut rng));
        }
        let mut uniform = UniformSampler::new(ChaCha8Rng::seed_from_u64(1));

        // Baseline: 256 random rows copied, nothing else.
        let mut plain = vec![0.0f32; BATCH * ROW_LEN];
        let mut gather_rng = ChaCha8Rng::seed_from_u64(2);
        let plain_rate = rate(seconds, || {
            for dst in plain.chunks_exact_mut(ROW_LEN) {
                dst.copy_from_slice(ring.row(gather_rng.gen_range(0..n)));
            }
            std::hint::black_box(&plain);
        });
        let uniform_rate = rate(seconds, || {
            uniform.sample(n, BATCH, &mut slots, &mut weights);
            ring.write_batch(&slots, &weights, &mut out);
            std::hint::black_box(&out);
        });
        report.push(Row::new(
            &format!("replay_uniform_{label}"),
            uniform_rate,
            "batches of 256/CPU-s",
            "random gather of the same rows",
            Some(plain_rate),
        ));
        let per_rate = rate(seconds, || {
            per.sample(n, BATCH, &mut slots, &mut weights);
            ring.write_batch(&slots, &weights, &mut out);
            std::hint::black_box(&out);
        });
        report.push(Row::new(
            &format!("replay_per_{label}"),
            per_rate,
            "batches of 256/CPU-s",
            "uniform sampler, same size",
            Some(uniform_rate),
        ));

        // Priority messages as the learner sends them: the slots of a PER batch, current
        // generations (all applied), new |TD| errors.
        let mut ingest = PriorityIngest::new(0);
        let header = PrioritiesHeader {
            count: BATCH as u32,
            ..Default::default()
        };
        let mut messages: Vec<Vec<PriorityUpdate>> = Vec::new();
        for _ in 0..64 {
            per.sample(n, BATCH, &mut slots, &mut weights);
            messages.push(
                slots
                    .iter()
                    .map(|&slot| PriorityUpdate {
                        slot: slot as u32,
                        generation: ring.generation(slot),
                        td_abs: td_error(&mut rng),
                    })
                    .collect(),
            );
        }
        let mut next = 0;
        let update_rate = rate(seconds, || {
            let _ = ingest.apply(&header, &messages[next % 64], &ring, &mut per);
            next += 1;
        });
        assert_eq!(ingest.counts.applied, ingest.counts.received());
        report.push(Row::new(
            &format!("replay_priority_update_{label}"),
            update_rate,
            "messages of 256/CPU-s",
            "PER batches/s, same size",
            Some(per_rate),
        ));

        let per_insert = insert_stage(n, label, seconds, ring, &mut per, &mut rng, report);
        for (i, r) in [
            plain_rate,
            uniform_rate,
            per_rate,
            update_rate,
            per_insert / 64.0,
        ]
        .into_iter()
        .enumerate()
        {
            costs[i].1.push(1.0 / r);
        }
    }
    note_growth(&costs, report);
    snapshot_stall(report)
}

/// A full 1 M-row HalfCheetah buffer under prioritized replay, snapshotted as the server does:
/// the copy on its loop, then the encoding and atomic write (on the writer thread there; timed
/// here on this one), then the read back.
fn snapshot_stall(report: &mut Report) -> Result<()> {
    use shmrl_replay::ingest::Ingest;
    use shmrl_replay::intake::Store;
    use shmrl_replay::snapshot::Snapshot;
    let (obs_dim, action_dim) = (17, 6);
    let rows = RowLayout::new(obs_dim, action_dim);
    let n = 1_000_000;
    let config = ReplayConfig {
        sampler: "prioritized".into(),
        capacity: n,
        ..ReplayConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut store = Store {
        buffer: RingBuffer::new(n, rows.row_len()),
        sampler: shmrl_replay::sampler::build(&config, ChaCha8Rng::seed_from_u64(4)),
    };
    let chunk: Vec<f32> = (0..4096 * rows.row_len()).map(|_| rng.gen()).collect();
    for _ in 0..n.div_ceil(4096) {
        store.insert_rows(&chunk);
    }
    let updates: Vec<(usize, f32)> = (0..n).map(|slot| (slot, td_error(&mut rng))).collect();
    store.sampler.update_priorities(&updates);
    let ingest = Ingest::new(7, obs_dim, action_dim);
    // The server's spare, allocated and touched beside the loop before the first snapshot;
    // the copy into fresh pages is timed too, for the note.
    let mut snapshot = Snapshot::with_room(n, rows.row_len());
    let copy_started = std::time::Instant::now();
    snapshot.capture_into(&store, &ingest, 7, 0);
    let stall_ms = copy_started.elapsed().as_secs_f64() * 1e3;
    let mut fresh = Snapshot::with_room(0, 0);
    let fresh_started = std::time::Instant::now();
    fresh.capture_into(&store, &ingest, 7, 0);
    let fresh_ms = fresh_started.elapsed().as_secs_f64() * 1e3;
    drop(fresh);
    let dir = std::env::temp_dir().join(format!("shmrl-bench-snapshot-{}", std::process::id()));
    let path = dir.join("snapshot.bin");
    let written = snapshot.write(&path)?;
    drop(snapshot);
    let read_started = std::time::Instant::now();
    let back = Snapshot::read(&path)?;
    let read_seconds = read_started.elapsed().as_secs_f64();
    assert_eq!(back.len as usize, n);
    std::fs::remove_dir_all(&dir).ok();
    report.push(Row::new(
        "replay_snapshot_stall_1m_halfcheetah",
        stall_ms,
        "ms loop stall",
        "the 50 ms allowed",
        Some(50.0),
    ));
    report.note(format!(
        "replay snapshot of 1 M HalfCheetah rows + priorities: the loop stalls {stall_ms:.1} ms \
         (copy into the touched spare; {fresh_ms:.0} ms into fresh memory); encoding + fsynced \
         write {:.2} s on the writer thread, {:.0} MB; read back and checked in \
         {read_seconds:.2} s",
        written.seconds,
        written.bytes as f64 / 1e6
    ));
    Ok(())
}

/// Inserts into a full ring of `n` rows, a 64-row chunk at a time (the actors' chunk size):
/// the uniform ring against a plain copy, the prioritized one against the uniform. Returns the
/// prioritized insert's transitions/CPU-s.
fn insert_stage(
    n: usize,
    label: &str,
    seconds: f64,
    ring: RingBuffer,
    per: &mut PrioritizedSampler,
    rng: &mut ChaCha8Rng,
    report: &mut Report,
) -> f64 {
    let chunk: Vec<f32> = (0..64 * ROW_LEN).map(|_| rng.gen::<f32>()).collect();
    let mut plain_ring = filled_ring(n, rng, |_| {});
    let uniform_insert = 64.0 * rate(seconds, || plain_ring.insert_rows(&chunk, |_| {}));
    let mut flat = vec![0f32; n * ROW_LEN];
    let mut at = 0;
    let plain_copy = 64.0
        * rate(seconds, || {
            if at + chunk.len() > flat.len() {
                at = 0;
            }
            flat[at..at + chunk.len()].copy_from_slice(&chunk);
            at += chunk.len();
        });
    report.push(Row::new(
        &format!("replay_ring_insert_{label}"),
        uniform_insert,
        "transitions/CPU-s",
        "plain copy of the same 64-row chunk",
        Some(plain_copy),
    ));
    let mut per_ring = ring;
    let per_insert = 64.0
        * rate(seconds, || {
            per_ring.insert_rows(&chunk, |slot| per.on_insert(slot));
        });
    report.push(Row::new(
        &format!("replay_per_insert_{label}"),
        per_insert,
        "transitions/CPU-s",
        "uniform ring insert",
        Some(uniform_insert),
    ));
    per_insert
}

/// The cost per call at each size and its growth per 10×, one note per measured operation.
fn note_growth(costs: &[(&str, Vec<f64>)], report: &mut Report) {
    for (name, seconds_per) in costs {
        let per_call: Vec<String> = seconds_per
            .iter()
            .map(|s| format!("{:.2} µs", s * 1e6))
            .collect();
        let growth: Vec<String> = seconds_per
            .windows(2)
            .map(|w| format!("{:.2}×", w[1] / w[0]))
            .collect();
        report.note(format!(
            "replay {name}: {} per {} at 10 k / 100 k / 1 M; cost growth per 10× size: {}",
            per_call.join(" / "),
            if name.ends_with("insert") {
                "64-row chunk"
            } else {
                "batch of 256"
            },
            growth.join(", ")
        ));
    }
}

/// The goals: ≥ 20 k uniform and ≥ 5 k PER batches of 256 per second at 1 M.
pub(super) fn goal_line(row: &Row) -> Option<String> {
    let goal = match row.stage.as_str() {
        "replay_uniform_1m" => 20e3,
        "replay_per_1m" => 5e3,
        _ => return None,
    };
    Some(format!(
        "{}: ≥ {} batches of 256 per CPU-second — {} ({})",
        row.stage,
        fmt_num(goal),
        if row.figure >= goal { "met" } else { "NOT met" },
        fmt_num(row.figure)
    ))
}
