//! Priority updates from the learner: each names a batch row's slot and generation and carries
//! the row's new |TD error|. A message from another run spec or whose count disagrees with its
//! payload is refused whole; an entry naming a slot that holds nothing, a generation that slot
//! never had, or a priority that is negative or not finite is refused alone; an entry whose
//! slot has been overwritten since it was sampled is stale and ignored. Everything is counted,
//! refusals are logged once per kind, and nothing stored changes because of a refusal.

use crate::buffer::RingBuffer;
use crate::sampler::Sampler;
pub use shmrl_proto::reports::PriorityCounts;
use shmrl_proto::wire::{PrioritiesHeader, PriorityUpdate};
use std::collections::HashSet;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MessageRefusal {
    #[error(
        "priority update {update}: run spec hash {got:#018x}, expected this run's {expected:#018x}"
    )]
    WrongSpec {
        update: u64,
        got: u64,
        expected: u64,
    },
    #[error("priority update {update}: count {count}, expected the payload's {entries} entries")]
    CountMismatch {
        update: u64,
        count: u32,
        entries: usize,
    },
}

pub struct PriorityIngest {
    spec_hash: u64,
    pub counts: PriorityCounts,
    logged: HashSet<&'static str>,
    valid: Vec<(usize, f32)>,
}

impl PriorityIngest {
    pub fn new(spec_hash: u64) -> PriorityIngest {
        PriorityIngest {
            spec_hash,
            counts: PriorityCounts::default(),
            logged: HashSet::new(),
            valid: Vec::new(),
        }
    }

    fn log_once(&mut self, kind: &'static str, message: &str) {
        if self.logged.insert(kind) {
            tracing::error!("refused ({kind}; logged once, counted always): {message}");
        }
    }

    /// Applies one message's entries to `sampler`. On `Err` nothing of it was applied.
    pub fn apply(
        &mut self,
        header: &PrioritiesHeader,
        entries: &[PriorityUpdate],
        buffer: &RingBuffer,
        sampler: &mut dyn Sampler,
    ) -> Result<(), MessageRefusal> {
        self.counts.messages += 1;
        let refusal = if header.spec_hash != self.spec_hash {
            Some(MessageRefusal::WrongSpec {
                update: header.learner_update,
                got: header.spec_hash,
                expected: self.spec_hash,
            })
        } else if header.count as usize != entries.len() {
            Some(MessageRefusal::CountMismatch {
                update: header.learner_update,
                count: header.count,
                entries: entries.len(),
            })
        } else {
            None
        };
        if let Some(r) = refusal {
            self.counts.messages_refused += 1;
            self.counts.refused += entries.len() as u64;
            let kind = match r {
                MessageRefusal::WrongSpec { .. } => "priorities of another run spec",
                MessageRefusal::CountMismatch { .. } => "priority count mismatch",
            };
            self.log_once(kind, &r.to_string());
            return Err(r);
        }
        self.valid.clear();
        for (row, e) in entries.iter().enumerate() {
            let slot = e.slot as usize;
            let bad = if slot >= buffer.len() {
                Some((
                    "priority slot",
                    format!(
                        "row {row}: slot {slot}, expected a stored slot < {}",
                        buffer.len()
                    ),
                ))
            } else if e.generation > buffer.generation(slot) {
                Some((
                    "priority generation",
                    format!(
                        "row {row}: slot {slot} generation {}, expected ≤ {} (its writes so far)",
                        e.generation,
                        buffer.generation(slot)
                    ),
                ))
            } else if !(e.td_abs >= 0.0 && e.td_abs.is_finite()) {
                Some((
                    "priority value",
                    format!(
                        "row {row}: td_abs {}, expected a finite |TD error| ≥ 0",
                        e.td_abs
                    ),
                ))
            } else {
                None
            };
            if let Some((kind, message)) = bad {
                self.counts.refused += 1;
                self.log_once(
                    kind,
                    &format!("priority update {}: {message}", header.learner_update),
                );
            } else if e.generation < buffer.generation(slot) {
                // Overwritten since it was sampled: the TD error belongs to a transition that
                // is gone.
                self.counts.stale += 1;
            } else {
                self.valid.push((slot, e.td_abs));
            }
        }
        // One call for the message: the sum tree updates a batch of leaves level by level.
        sampler.update_priorities(&self.valid);
        self.counts.applied += self.valid.len() as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampler::PrioritizedSampler;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use shmrl_proto::config::ReplayConfig;

    fn header(count: u32) -> PrioritiesHeader {
        PrioritiesHeader {
            spec_hash: 7,
            learner_update: 12,
            request_id: 3,
            count,
            _pad: 0,
        }
    }

    fn entry(slot: u32, generation: u32, td_abs: f32) -> PriorityUpdate {
        PriorityUpdate {
            slot,
            generation,
            td_abs,
        }
    }

    /// A 3-slot ring written 4 times (slot 0 twice) and a sampler with α = 1.
    fn setup() -> (RingBuffer, PrioritizedSampler) {
        let config = ReplayConfig {
            sampler: "prioritized".into(),
            alpha: 1.0,
            priority_eps: 0.0,
            ..ReplayConfig::default()
        };
        let mut sampler = PrioritizedSampler::new(3, &config, ChaCha8Rng::seed_from_u64(1));
        let mut buffer = RingBuffer::new(3, 1);
        buffer.insert_rows(&[1., 2., 3., 4.], |slot| sampler.on_insert(slot));
        (buffer, sampler)
    }

    #[test]
    fn stale_entries_are_ignored_and_counted() {
        let (buffer, mut sampler) = setup();
        let mut ingest = PriorityIngest::new(7);
        // Slot 0 was sampled at generation 1, then overwritten (now 2): stale. Slot 1 current.
        let entries = [entry(0, 1, 5.0), entry(1, 1, 3.0), entry(0, 2, 0.5)];
        ingest
            .apply(&header(3), &entries, &buffer, &mut sampler)
            .unwrap();
        assert_eq!(
            ingest.counts,
            PriorityCounts {
                applied: 2,
                stale: 1,
                refused: 0,
                messages: 1,
                messages_refused: 0
            }
        );
        assert_eq!(sampler.leaf(0), 0.5, "the current transition's priority");
        assert_eq!(sampler.leaf(1), 3.0);
        assert_eq!(sampler.leaf(2), 1.0, "untouched: still the initial max");
        assert_eq!(sampler.max_priority(), 3.0, "the stale 5.0 never counted");
    }

    #[test]
    fn malformed_entries_are_refused_alone() {
        let (buffer, mut sampler) = setup();
        let mut ingest = PriorityIngest::new(7);
        let entries = [
            entry(9, 1, 1.0),           // no such stored slot
            entry(1, 4, 1.0),           // a generation slot 1 never had
            entry(1, 1, f32::NAN),      // not finite
            entry(2, 1, -0.5),          // negative
            entry(2, 1, f32::INFINITY), // not finite
            entry(2, 1, 2.5),           // fine
        ];
        ingest
            .apply(&header(6), &entries, &buffer, &mut sampler)
            .unwrap();
        let c = ingest.counts;
        assert_eq!((c.applied, c.stale, c.refused), (1, 0, 5));
        assert_eq!(c.received(), 6);
        assert_eq!(sampler.leaf(1), 1.0);
        assert_eq!(sampler.leaf(2), 2.5);
    }

    #[test]
    fn wrong_spec_or_count_refuses_the_whole_message() {
        let (buffer, mut sampler) = setup();
        let mut ingest = PriorityIngest::new(7);
        let entries = [entry(1, 1, 4.0), entry(2, 1, 4.0)];
        let mut h = header(2);
        h.spec_hash = 8;
        let err = ingest
            .apply(&h, &entries, &buffer, &mut sampler)
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "priority update 12: run spec hash 0x0000000000000008, expected this run's 0x0000000000000007"
        );
        let err = ingest
            .apply(&header(3), &entries, &buffer, &mut sampler)
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "priority update 12: count 3, expected the payload's 2 entries"
        );
        let c = ingest.counts;
        assert_eq!(
            (c.messages, c.messages_refused, c.refused, c.applied),
            (2, 2, 4, 0)
        );
        assert_eq!(
            (sampler.leaf(1), sampler.leaf(2)),
            (1.0, 1.0),
            "nothing applied"
        );
        assert_eq!(buffer.len(), 3, "nothing stored was lost");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 256,
            failure_persistence: None,
            ..proptest::prelude::ProptestConfig::default()
        })]

        /// Arbitrary messages (any spec hash, count, slot, generation and priority bits) never
        /// panic, every entry is counted once as applied, stale or refused, and the sampler only
        /// ever holds finite priorities ≥ 0.
        #[test]
        fn arbitrary_priority_messages_are_counted_and_never_corrupt_the_tree(
            messages in proptest::collection::vec(
                (
                    proptest::prelude::any::<bool>(),
                    proptest::prelude::any::<bool>(),
                    0u32..40,
                    proptest::collection::vec(
                        (0u32..40, 0u32..4, proptest::prelude::any::<u32>()),
                        0..24,
                    ),
                ),
                1..12,
            ),
        ) {
            let config = ReplayConfig {
                sampler: "prioritized".into(),
                ..ReplayConfig::default()
            };
            let mut sampler = PrioritizedSampler::new(32, &config, ChaCha8Rng::seed_from_u64(1));
            let mut buffer = RingBuffer::new(32, 2);
            buffer.insert_rows(&[0.5; 2 * 40], |slot| sampler.on_insert(slot));
            let mut ingest = PriorityIngest::new(7);
            let mut offered = 0u64;
            for (good_spec, exact_count, count, raw) in messages {
                let entries: Vec<PriorityUpdate> = raw
                    .iter()
                    .map(|&(slot, generation, bits)| PriorityUpdate {
                        slot,
                        generation,
                        td_abs: f32::from_bits(bits),
                    })
                    .collect();
                let header = PrioritiesHeader {
                    spec_hash: if good_spec { 7 } else { 8 },
                    count: if exact_count { entries.len() as u32 } else { count },
                    ..header(0)
                };
                offered += entries.len() as u64;
                let _ = ingest.apply(&header, &entries, &buffer, &mut sampler);
            }
            proptest::prop_assert_eq!(ingest.counts.received(), offered);
            for slot in 0..32 {
                let leaf = sampler.leaf(slot);
                proptest::prop_assert!(leaf.is_finite() && leaf >= 0.0, "slot {}: {}", slot, leaf);
            }
            proptest::prop_assert!(sampler.max_priority().is_finite());
        }
    }
}
