//! Each actor's rows, life by life: what the life counted in its ledger before sending (the
//! actor's side) against what the replay server counted from that life (the server's side).
//! The two are counted apart, so the check can fail: a life that exited cleanly must have lost
//! nothing, and no life can have more rows received than published. A life that was killed may
//! have lost what was still in flight; that is reported as lost, row by row and chunk by chunk.
//! Rows that the server itself knows never arrived (a gap in the life's sequence numbers, as
//! after a replay server restarted from an older snapshot) are lost too, and counted by the
//! server apart (`gap_rows`): a life that exited cleanly must have lost exactly those.

use serde::Serialize;
use shmrl_proto::ledger::LifeLedger;
use shmrl_proto::reports::{ActorIngest, ActorReport, LifeIngest};

/// One life of one actor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LifeLine {
    pub life: u32,
    /// How the launcher saw it end ("exit status: 0", "signal: 9 (SIGKILL)"), if it did.
    pub ended: Option<String>,
    /// Whether it went through its own shutdown path (the ledger's finished flag).
    pub finished: bool,
    pub published: u64,
    pub published_chunks: u64,
    pub received: u64,
    pub refused: u64,
    pub lost: i64,
    pub lost_chunks: i64,
    pub gap_chunks: u64,
    /// Rows the server counted as never arrived (from the sequence gaps).
    pub gap_rows: u64,
    pub env_steps: u64,
}

/// One actor over all its lives.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActorLine {
    pub id: usize,
    /// The host that runs it, in a run across hosts.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
    pub published: Option<u64>,
    pub published_chunks: Option<u64>,
    pub received: Option<u64>,
    pub refused: Option<u64>,
    /// Rows published and neither received nor refused; null where a side is missing.
    pub lost: Option<i64>,
    pub gap_chunks: Option<u64>,
    /// Rows the replay server counted as never arrived; part of `lost`.
    pub gap_rows: Option<u64>,
    pub restarts: u32,
    pub env_steps: u64,
    pub lives: Vec<LifeLine>,
    /// Where the two sides disagree in a way loss cannot explain; empty when they reconcile.
    pub miscounts: Vec<String>,
    pub reconciled: bool,
    pub episodes: Option<u64>,
    /// The last life's steps whose action was clipped into the action box.
    pub clipped_actions: Option<u64>,
    pub weight_version: Option<u64>,
    pub weight_updates: Option<u64>,
    /// Weight broadcasts the last life refused: of another run or layout, and malformed.
    pub weights_refused: Option<(u64, u64)>,
    pub acknowledged: bool,
    /// The reports that were never written.
    pub missing: Vec<&'static str>,
}

/// `ledgers`: the actor's lives as their ledgers tell them; `ended`: how the launcher saw each
/// life end; `report`: the last life's own report; `ingest`: the replay server's counts.
pub fn reconcile_actor(
    id: usize,
    ledgers: &[LifeLedger],
    ended: &[String],
    report: Option<&ActorReport>,
    ingest: Option<&ActorIngest>,
) -> ActorLine {
    let mut miscounts = Vec::new();
    let server_life = |life: u32| -> Option<LifeIngest> {
        ingest.and_then(|g| g.lives.iter().find(|l| l.life == life).copied())
    };
    let lives: Vec<LifeLine> = ledgers
        .iter()
        .map(|ledger| {
            let got = server_life(ledger.life).unwrap_or(LifeIngest {
                life: ledger.life,
                received_chunks: 0,
                received: 0,
                refused_chunks: 0,
                refused: 0,
                gap_chunks: 0,
                gap_rows: 0,
            });
            let lost = ledger.rows as i64 - got.received as i64 - got.refused as i64;
            let lost_chunks =
                ledger.chunks as i64 - got.received_chunks as i64 - got.refused_chunks as i64;
            let life = ledger.life;
            if lost < 0 || lost_chunks < 0 {
                miscounts.push(format!(
                    "life {life}: the replay server counted {} rows in {} chunks, more than the \
                     {} rows in {} chunks it published",
                    got.received + got.refused,
                    got.received_chunks + got.refused_chunks,
                    ledger.rows,
                    ledger.chunks
                ));
            } else if ledger.finished && lost != got.gap_rows as i64 {
                miscounts.push(format!(
                    "life {life} exited cleanly, yet {lost} of its {} rows were neither \
                     received nor refused, and the replay server counted {} missing",
                    ledger.rows, got.gap_rows
                ));
            } else if lost < got.gap_rows as i64 {
                miscounts.push(format!(
                    "life {life}: the replay server counted {} rows missing, more than the \
                     {lost} the ledger leaves unaccounted",
                    got.gap_rows
                ));
            }
            LifeLine {
                life,
                ended: ended.get(life as usize).cloned(),
                finished: ledger.finished,
                published: ledger.rows,
                published_chunks: ledger.chunks,
                received: got.received,
                refused: got.refused,
                lost,
                lost_chunks,
                gap_chunks: got.gap_chunks,
                gap_rows: got.gap_rows,
                env_steps: ledger.env_steps,
            }
        })
        .collect();
    if let Some(g) = ingest {
        for l in &g.lives {
            let heard = l.received_chunks + l.refused_chunks > 0;
            if heard && !ledgers.iter().any(|x| x.life == l.life) {
                miscounts.push(format!(
                    "the replay server counted {} rows from life {}, which left no ledger",
                    l.received + l.refused,
                    l.life
                ));
            }
        }
    }
    // The last life's own report counts what it sent after the fact: it must equal the ledger.
    if let (Some(r), Some(last)) = (report, ledgers.last()) {
        if r.published != last.rows || r.published_chunks != last.chunks {
            miscounts.push(format!(
                "life {}: its report says {} rows in {} chunks, its ledger {} in {}",
                last.life, r.published, r.published_chunks, last.rows, last.chunks
            ));
        }
    }
    let missing: Vec<&'static str> = [
        ledgers.is_empty().then_some("actor ledger"),
        report.is_none().then_some("actor report"),
        ingest.is_none().then_some("replay server's count"),
    ]
    .into_iter()
    .flatten()
    .collect();
    let both_sides = !ledgers.is_empty() && ingest.is_some();
    let sum = |f: fn(&LifeLine) -> u64| lives.iter().map(f).sum::<u64>();
    ActorLine {
        id,
        host: None,
        published: (!ledgers.is_empty()).then(|| sum(|l| l.published)),
        published_chunks: (!ledgers.is_empty()).then(|| sum(|l| l.published_chunks)),
        received: ingest.map(|g| g.received),
        refused: ingest.map(|g| g.refused),
        lost: both_sides.then(|| lives.iter().map(|l| l.lost).sum()),
        gap_chunks: ingest.map(|g| g.gap_chunks),
        gap_rows: ingest.map(|g| g.gap_rows),
        restarts: ledgers.len().saturating_sub(1) as u32,
        env_steps: sum(|l| l.env_steps),
        reconciled: both_sides && miscounts.is_empty(),
        miscounts,
        lives,
        episodes: report.map(|r| r.episodes),
        clipped_actions: report.map(|r| r.clipped_actions),
        weight_version: report.map(|r| r.weight_version),
        weight_updates: report.map(|r| r.weight_updates),
        weights_refused: report.map(|r| (r.weights_refused_foreign, r.weights_refused_malformed)),
        acknowledged: report.is_some_and(|r| r.acknowledged),
        missing,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ledger(life: u32, chunks: u64, rows: u64, finished: bool) -> LifeLedger {
        LifeLedger {
            actor: 0,
            life,
            pid: 1,
            chunks,
            rows,
            env_steps: rows,
            finished,
        }
    }

    fn got(life: u32, chunks: u64, rows: u64) -> LifeIngest {
        LifeIngest {
            life,
            received_chunks: chunks,
            received: rows,
            refused_chunks: 0,
            refused: 0,
            gap_chunks: 0,
            gap_rows: 0,
        }
    }

    fn report(rows: u64, chunks: u64) -> ActorReport {
        ActorReport {
            published: rows,
            published_chunks: chunks,
            acknowledged: true,
            ..ActorReport::default()
        }
    }

    #[test]
    fn a_killed_life_shows_its_in_flight_chunk_as_lost() {
        let ledgers = [ledger(0, 10, 160, false), ledger(1, 5, 80, true)];
        let ingest = ActorIngest::from_lives(0, vec![got(0, 9, 144), got(1, 5, 80)]);
        let ended = ["signal: 9 (SIGKILL)".to_string(), "exit status: 0".into()];
        let line = reconcile_actor(0, &ledgers, &ended, Some(&report(80, 5)), Some(&ingest));
        assert!(line.reconciled, "{:?}", line.miscounts);
        assert_eq!(line.published, Some(240));
        assert_eq!(line.received, Some(224));
        assert_eq!(line.lost, Some(16));
        assert_eq!(line.restarts, 1);
        assert_eq!((line.lives[0].lost, line.lives[0].lost_chunks), (16, 1));
        assert_eq!(line.lives[0].ended.as_deref(), Some("signal: 9 (SIGKILL)"));
        assert_eq!(line.lives[1].lost, 0);
        assert_eq!(line.env_steps, 240);
    }

    #[test]
    fn more_received_than_published_is_a_miscount_not_a_negative_loss() {
        // The old reconciliation: published of the last life only, lost as the remainder.
        let ledgers = [ledger(0, 10, 160, false), ledger(1, 5, 80, true)];
        let ingest = ActorIngest::from_lives(0, vec![got(0, 11, 176), got(1, 5, 80)]);
        let line = reconcile_actor(0, &ledgers, &[], Some(&report(80, 5)), Some(&ingest));
        assert!(!line.reconciled);
        assert_eq!(
            line.miscounts,
            [
                "life 0: the replay server counted 176 rows in 11 chunks, more than the 160 rows \
              in 10 chunks it published"
            ]
        );
    }

    #[test]
    fn a_clean_life_that_lost_rows_a_server_life_without_ledger_and_a_report_that_disagrees() {
        let ledgers = [ledger(0, 10, 160, true)];
        let ingest = ActorIngest::from_lives(0, vec![got(0, 9, 144), got(1, 1, 16)]);
        let line = reconcile_actor(0, &ledgers, &[], Some(&report(150, 10)), Some(&ingest));
        assert_eq!(
            line.miscounts,
            [
                "life 0 exited cleanly, yet 16 of its 160 rows were neither received nor refused, \
                 and the replay server counted 0 missing",
                "the replay server counted 16 rows from life 1, which left no ledger",
                "life 0: its report says 150 rows in 10 chunks, its ledger 160 in 10",
            ]
        );
        assert!(!line.reconciled);
    }

    #[test]
    fn missing_sides_give_null_counts_and_are_named() {
        let line = reconcile_actor(2, &[], &[], None, None);
        assert_eq!(
            (line.published, line.received, line.lost),
            (None, None, None)
        );
        assert_eq!(
            line.missing,
            ["actor ledger", "actor report", "replay server's count"]
        );
        assert!(!line.reconciled);
    }

    #[test]
    fn rows_a_restarted_server_never_got_are_lost_and_must_match_its_own_count() {
        // 3 chunks of 16 arrived after the snapshot the server was restored from: the next
        // chunk's sequence number and rows_before let it count them.
        let ledgers = [ledger(0, 10, 160, true)];
        let mut life = got(0, 7, 112);
        (life.gap_chunks, life.gap_rows) = (3, 48);
        let ingest = ActorIngest::from_lives(0, vec![life]);
        let line = reconcile_actor(0, &ledgers, &[], Some(&report(160, 10)), Some(&ingest));
        assert!(line.reconciled, "{:?}", line.miscounts);
        assert_eq!((line.lost, line.gap_rows), (Some(48), Some(48)));

        life.gap_rows = 32;
        let ingest = ActorIngest::from_lives(0, vec![life]);
        let line = reconcile_actor(0, &ledgers, &[], Some(&report(160, 10)), Some(&ingest));
        assert!(!line.reconciled);
        assert_eq!(
            line.miscounts,
            [
                "life 0 exited cleanly, yet 48 of its 160 rows were neither received nor refused, \
              and the replay server counted 32 missing"
            ]
        );
    }
}
