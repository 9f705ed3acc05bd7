//! Ingestion checks: a chunk from another run spec or of the wrong shape is refused whole; a
//! row holding NaN/Inf, a flag other than 0/1 or a discount outside [0, 1] is refused alone, so
//! the good rows of the same chunk are kept. Every refusal is counted per actor and life and
//! logged once per kind. Each life of an actor (see `shmrl_proto::ledger`) has its own counts
//! and its own sequence numbers; the newest life's counts are the ones published for the
//! actor's acknowledgement, earlier lives' are kept for the report.

use shmrl_proto::wire::{ActorCounts, RowLayout, TransitionHeader, MAX_ACTORS};
use std::collections::{BTreeMap, HashSet};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("actor {actor}: run spec hash {got:#018x}, expected this run's {expected:#018x}")]
    WrongSpec { actor: u32, got: u64, expected: u64 },
    #[error("actor id {0}, expected 0..{MAX_ACTORS}")]
    UnknownActor(u32),
    #[error("actor {actor}: {field} {got}, expected {expected}")]
    WrongShape {
        actor: u32,
        field: &'static str,
        got: u64,
        expected: u64,
    },
}

/// What one chunk contributed: rows accepted (in payload order) and rows refused.
#[derive(Debug, Default, PartialEq)]
pub struct Accepted {
    pub rows: Vec<usize>,
    pub refused_rows: usize,
}

pub struct Ingest {
    spec_hash: u64,
    layout: RowLayout,
    /// Each actor's newest life.
    pub counts: [ActorCounts; MAX_ACTORS],
    /// Each actor's earlier lives, by life.
    earlier: Vec<BTreeMap<u64, ActorCounts>>,
    pub refused_wrong_spec: u64,
    logged: HashSet<&'static str>,
}

impl Ingest {
    pub fn new(spec_hash: u64, obs_dim: usize, action_dim: usize) -> Ingest {
        Ingest {
            spec_hash,
            layout: RowLayout::new(obs_dim, action_dim),
            counts: [ActorCounts::default(); MAX_ACTORS],
            earlier: vec![BTreeMap::new(); MAX_ACTORS],
            refused_wrong_spec: 0,
            logged: HashSet::new(),
        }
    }

    /// The counts of `actor`'s life `life`. A newer life retires the current one; a chunk of an
    /// earlier life (still queued when its process died) goes to that life's counts.
    fn life_counts(&mut self, actor: usize, life: u64) -> &mut ActorCounts {
        let current = self.counts[actor].life;
        if life > current {
            self.earlier[actor].insert(current, self.counts[actor]);
            self.counts[actor] = ActorCounts {
                life,
                ..ActorCounts::default()
            };
        }
        if life < current {
            return self.earlier[actor].entry(life).or_insert(ActorCounts {
                life,
                ..ActorCounts::default()
            });
        }
        &mut self.counts[actor]
    }

    /// Every life of `actor` heard from (the first life even when silent), in life order.
    pub fn lives(&self, actor: usize) -> Vec<ActorCounts> {
        let mut lives: Vec<ActorCounts> = self.earlier[actor].values().copied().collect();
        lives.push(self.counts[actor]);
        lives
    }

    /// Rows that never arrived, over every actor and life.
    pub fn rows_lost(&self) -> u64 {
        (0..MAX_ACTORS)
            .flat_map(|actor| self.lives(actor))
            .map(|c| c.gap_rows)
            .sum()
    }

    /// Every actor's lives (see [`Self::lives`]) for a snapshot, by actor index.
    pub fn all_lives(&self) -> Vec<Vec<ActorCounts>> {
        (0..MAX_ACTORS).map(|actor| self.lives(actor)).collect()
    }

    /// Continues the counts of a snapshot's [`Self::all_lives`] (and its wrong-spec count):
    /// chunks that follow carry on each life's sequence numbers.
    pub fn restore(&mut self, lives: &[Vec<ActorCounts>], refused_wrong_spec: u64) {
        for (actor, actor_lives) in lives.iter().enumerate().take(MAX_ACTORS) {
            self.earlier[actor].clear();
            let Some((newest, earlier)) = actor_lives.split_last() else {
                continue;
            };
            for counts in earlier {
                self.earlier[actor].insert(counts.life, *counts);
            }
            self.counts[actor] = *newest;
        }
        self.refused_wrong_spec = refused_wrong_spec;
    }

    fn log_once(&mut self, kind: &'static str, message: &str) {
        if self.logged.insert(kind) {
            tracing::warn!("refused ({kind}; logged once, counted always): {message}");
        }
    }

    /// Checks one chunk. On `Err` nothing of it is stored; on `Ok` the listed rows are.
    pub fn check(
        &mut self,
        header: &TransitionHeader,
        payload: &[f32],
    ) -> Result<Accepted, Refusal> {
        let actor = header.actor_id;
        let (obs_dim, action_dim, row_len) = (
            self.layout.obs_dim,
            self.layout.action_dim,
            self.layout.row_len(),
        );
        if actor as usize >= MAX_ACTORS {
            let r = Refusal::UnknownActor(actor);
            self.log_once("unknown actor", &r.to_string());
            return Err(r);
        }
        let refusal = if header.spec_hash != self.spec_hash {
            self.refused_wrong_spec += 1;
            Some(Refusal::WrongSpec {
                actor,
                got: header.spec_hash,
                expected: self.spec_hash,
            })
        } else if header.obs_dim as usize != obs_dim {
            Some(Refusal::WrongShape {
                actor,
                field: "obs_dim",
                got: header.obs_dim as u64,
                expected: obs_dim as u64,
            })
        } else if header.action_dim as usize != action_dim {
            Some(Refusal::WrongShape {
                actor,
                field: "action_dim",
                got: header.action_dim as u64,
                expected: action_dim as u64,
            })
        } else if payload.len() != header.count as usize * row_len {
            Some(Refusal::WrongShape {
                actor,
                field: "payload length",
                got: payload.len() as u64,
                expected: header.count as u64 * row_len as u64,
            })
        } else {
            None
        };
        let counts = self.life_counts(actor as usize, u64::from(header.life));
        if header.sequence > counts.next_sequence {
            counts.gap_chunks += header.sequence - counts.next_sequence;
            let heard = counts.transitions + counts.refused_transitions + counts.gap_rows;
            counts.gap_rows += header.rows_before.saturating_sub(heard);
        }
        counts.next_sequence = counts.next_sequence.max(header.sequence + 1);
        if let Some(r) = refusal {
            counts.refused_chunks += 1;
            counts.refused_transitions += header.count as u64;
            let kind = match r {
                Refusal::WrongSpec { .. } => "wrong run spec",
                _ => "wrong shape",
            };
            self.log_once(kind, &r.to_string());
            return Err(r);
        }
        let l = self.layout;
        let mut accepted = Accepted::default();
        let mut first_bad: Option<String> = None;
        for (i, row) in payload.chunks_exact(row_len).enumerate() {
            let problem = if let Some(col) = row.iter().position(|v| !v.is_finite()) {
                Some(format!(
                    "column {col} is {}, expected a finite number",
                    row[col]
                ))
            } else if let Some((name, f)) =
                [("terminated", l.terminated()), ("truncated", l.truncated())]
                    .into_iter()
                    .find(|&(_, c)| row[c] != 0.0 && row[c] != 1.0)
            {
                Some(format!("{name} flag {}, expected 0 or 1", row[f]))
            } else if !(0.0..=1.0).contains(&row[l.discount()]) {
                Some(format!(
                    "discount {}, expected γ^m in [0, 1]",
                    row[l.discount()]
                ))
            } else {
                None
            };
            match problem {
                None => accepted.rows.push(i),
                Some(what) => {
                    accepted.refused_rows += 1;
                    first_bad.get_or_insert_with(|| format!("actor {actor}: row {i} {what}"));
                }
            }
        }
        let counts = self.life_counts(actor as usize, u64::from(header.life));
        counts.chunks += 1;
        counts.transitions += accepted.rows.len() as u64;
        counts.refused_transitions += accepted.refused_rows as u64;
        if let Some(message) = first_bad {
            self.log_once("non-finite or bad flag", &message);
        }
        Ok(accepted)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shmrl_proto::wire::Transition;

    fn header(count: u32, sequence: u64) -> TransitionHeader {
        TransitionHeader {
            spec_hash: 7,
            actor_id: 1,
            count,
            sequence,
            obs_dim: 1,
            action_dim: 1,
            life: 0,
            _pad: 0,
            rows_before: 0,
        }
    }

    const L: RowLayout = RowLayout::new(1, 1);

    /// Rows of obs 0, action 0, next obs 0 with these rewards, flags and discounts.
    fn rows(rows: &[(f32, bool, bool, f32)]) -> Vec<f32> {
        let mut out = Vec::new();
        for &(reward, terminated, truncated, discount) in rows {
            let t = Transition {
                obs: &[0.0],
                action: &[0.0],
                reward,
                next_obs: &[0.0],
                terminated,
                truncated,
                discount,
            };
            L.push(&t, &mut out);
        }
        out
    }

    #[test]
    fn nan_rows_refused_good_rows_kept() {
        let mut ing = Ingest::new(7, 1, 1);
        let payload = rows(&[
            (1.0, false, false, 0.99),
            (f32::NAN, false, false, 0.99),
            (0.0, true, false, 0.99),
        ]);
        let acc = ing.check(&header(3, 0), &payload).unwrap();
        assert_eq!(acc.rows, vec![0, 2]);
        assert_eq!(acc.refused_rows, 1);
        let c = ing.counts[1];
        assert_eq!((c.chunks, c.transitions, c.refused_transitions), (1, 2, 1));
    }

    #[test]
    fn bad_flags_and_discounts_are_refused() {
        let mut ing = Ingest::new(7, 1, 1);
        let mut payload = rows(&[
            (1.0, false, false, 0.5),
            (1.0, false, false, 0.5),
            (1.0, false, false, 1.5),
            (1.0, false, false, -0.1),
            (1.0, false, true, 0.0),
            (1.0, true, false, 1.0),
        ]);
        payload[L.terminated()] = 0.5;
        payload[L.row_len() + L.truncated()] = 2.0;
        let acc = ing.check(&header(6, 0), &payload).unwrap();
        assert_eq!(acc.rows, vec![4, 5], "discounts 0 and 1 are fine");
        assert_eq!(acc.refused_rows, 4);
    }

    #[test]
    fn wrong_spec_names_both_hashes() {
        let mut ing = Ingest::new(7, 1, 1);
        let mut h = header(1, 0);
        h.spec_hash = 9;
        let err = ing.check(&h, &[0.; 7]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "actor 1: run spec hash 0x0000000000000009, expected this run's 0x0000000000000007"
        );
        assert_eq!(ing.counts[1].refused_chunks, 1);
        assert_eq!(ing.counts[1].refused_transitions, 1);
    }

    #[test]
    fn wrong_length_and_gaps_are_counted() {
        let mut ing = Ingest::new(7, 1, 1);
        let err = ing.check(&header(2, 0), &[0.; 7]).unwrap_err();
        assert!(err.to_string().contains("payload length 7, expected 14"));
        ing.check(&header(1, 3), &[0.; 7]).unwrap();
        assert_eq!(ing.counts[1].gap_chunks, 2);
        assert_eq!(ing.counts[1].next_sequence, 4);
    }

    #[test]
    fn a_gap_counts_the_rows_that_never_arrived_from_rows_before() {
        let mut ing = Ingest::new(7, 1, 1);
        let chunk = |count: u32, sequence: u64, rows_before: u64| TransitionHeader {
            rows_before,
            ..header(count, sequence)
        };
        ing.check(&chunk(2, 0, 0), &[0.; 14]).unwrap();
        // chunks 1 and 2 (3 + 4 rows) never arrive
        ing.check(&chunk(1, 3, 9), &[0.; 7]).unwrap();
        let c = ing.counts[1];
        assert_eq!((c.gap_chunks, c.gap_rows, c.transitions), (2, 7, 3));
        ing.check(&chunk(2, 5, 12), &[0.; 14]).unwrap();
        assert_eq!((ing.counts[1].gap_chunks, ing.counts[1].gap_rows), (3, 9));
        assert_eq!(ing.rows_lost(), 9);
    }

    #[test]
    fn each_life_is_counted_apart_with_its_own_sequence() {
        let mut ing = Ingest::new(7, 1, 1);
        ing.check(&header(1, 0), &[0.; 7]).unwrap();
        ing.check(&header(1, 1), &[0.; 7]).unwrap();
        // The restarted actor starts its sequence again at 0: no gap, a new life.
        let mut h = header(2, 0);
        h.life = 1;
        ing.check(&h, &[0.; 14]).unwrap();
        // A chunk of life 0 still queued when it died arrives late, after a gap.
        ing.check(&header(1, 3), &[0.; 7]).unwrap();
        let lives = ing.lives(1);
        assert_eq!(lives.len(), 2);
        let (a, b) = (lives[0], lives[1]);
        assert_eq!(
            (a.life, a.chunks, a.transitions, a.gap_chunks),
            (0, 3, 3, 1)
        );
        assert_eq!(
            (b.life, b.chunks, b.transitions, b.gap_chunks),
            (1, 1, 2, 0)
        );
        assert_eq!(
            ing.counts[1].life, 1,
            "the newest life is the one published"
        );
        assert_eq!(
            ing.lives(0).len(),
            1,
            "a silent actor still has its first life"
        );
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 512,
            failure_persistence: None,
            ..Default::default()
        })]

        /// Arbitrary headers and payloads (NaN, ±inf, huge values, wrong lengths, foreign
        /// specs, unknown actors, any sequence or life): never a panic; a refused chunk names
        /// its field; every row of an accepted chunk is kept or refused; the counts add up.
        #[test]
        fn arbitrary_chunks_are_refused_by_name_or_counted_row_by_row(
            chunks in proptest::collection::vec(
                (
                    proptest::prop_oneof![proptest::strategy::Just(7u64), proptest::prelude::any::<u64>()],
                    0u32..40,
                    0u32..6,
                    0u64..12,
                    proptest::prop_oneof![proptest::strategy::Just(1u32), 0u32..4],
                    proptest::prop_oneof![proptest::strategy::Just(1u32), 0u32..4],
                    0u32..3,
                    proptest::collection::vec(
                        proptest::prop_oneof![
                            proptest::strategy::Just(0.0f32),
                            proptest::strategy::Just(1.0f32),
                            proptest::strategy::Just(f32::NAN),
                            proptest::strategy::Just(f32::INFINITY),
                            proptest::strategy::Just(f32::MAX),
                            -2.0f32..2.0,
                        ],
                        0..50,
                    ),
                ),
                1..20,
            )
        ) {
            let mut ing = Ingest::new(7, 1, 1);
            let mut offered = [0u64; MAX_ACTORS];
            for (spec_hash, actor_id, count, sequence, obs_dim, action_dim, life, payload) in chunks {
                let header = TransitionHeader {
                    spec_hash,
                    actor_id,
                    count,
                    sequence,
                    obs_dim,
                    action_dim,
                    life,
                    _pad: 0,
                    rows_before: 0,
                };
                match ing.check(&header, &payload) {
                    Ok(accepted) => {
                        proptest::prop_assert_eq!(
                            accepted.rows.len() + accepted.refused_rows,
                            count as usize
                        );
                        offered[actor_id as usize] += u64::from(count);
                    }
                    Err(Refusal::UnknownActor(a)) => proptest::prop_assert!(a as usize >= MAX_ACTORS),
                    Err(r) => {
                        let message = r.to_string();
                        proptest::prop_assert!(
                            ["run spec hash", "obs_dim", "action_dim", "payload length"]
                                .iter()
                                .any(|f| message.contains(f)),
                            "{}", message
                        );
                        offered[actor_id as usize] += u64::from(count);
                    }
                }
            }
            for (actor, &rows) in offered.iter().enumerate() {
                let counted: u64 = ing
                    .lives(actor)
                    .iter()
                    .map(|c| c.transitions + c.refused_transitions)
                    .sum();
                proptest::prop_assert_eq!(counted, rows, "actor {}", actor);
            }
        }
    }
}
