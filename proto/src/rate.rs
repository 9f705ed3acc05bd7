//! The samples-per-insert limit, written once for both of its sides: the learner never updates
//! ahead of what the inserted rows have earned, and the actors never step more than
//! `max_steps_ahead` beyond what the learner's updates have consumed.

use crate::Topology;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    /// Rows inserted before the first update.
    pub learning_starts: u64,
    /// Updates per inserted row (`learner.updates_per_insert`).
    pub updates_per_insert: f64,
    /// How far the fleet may step beyond the learner (0 = no limit).
    pub max_steps_ahead: u64,
}

impl RateLimit {
    pub fn of(topology: &Topology) -> RateLimit {
        RateLimit {
            learning_starts: topology.learner.learning_starts,
            updates_per_insert: topology.learner.updates_per_insert,
            max_steps_ahead: topology.actors.max_steps_ahead,
        }
    }

    /// Updates that `inserted` rows allow.
    pub fn updates_earned(&self, inserted: u64) -> u64 {
        (inserted.saturating_sub(self.learning_starts) as f64 * self.updates_per_insert) as u64
    }

    /// Whether the fleet, having inserted `fleet_inserted` rows, must wait for a learner at
    /// `updates`: the inverse of [`Self::updates_earned`] plus the allowed lead.
    pub fn fleet_must_wait(&self, fleet_inserted: u64, updates: u64) -> bool {
        if self.max_steps_ahead == 0 {
            return false;
        }
        let consumed = self.learning_starts as f64 + updates as f64 / self.updates_per_insert;
        fleet_inserted as f64 > consumed + self.max_steps_ahead as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMIT: RateLimit = RateLimit {
        learning_starts: 100,
        updates_per_insert: 0.5,
        max_steps_ahead: 40,
    };

    #[test]
    fn updates_are_earned_after_learning_starts_at_the_ratio() {
        assert_eq!(LIMIT.updates_earned(0), 0);
        assert_eq!(LIMIT.updates_earned(100), 0);
        assert_eq!(LIMIT.updates_earned(101), 0);
        assert_eq!(LIMIT.updates_earned(102), 1);
        assert_eq!(LIMIT.updates_earned(300), 100);
    }

    #[test]
    fn the_fleet_waits_beyond_what_the_updates_consumed_plus_its_lead() {
        // 10 updates consumed 100 + 10/0.5 = 120 rows; the lead is 40.
        assert!(!LIMIT.fleet_must_wait(160, 10));
        assert!(LIMIT.fleet_must_wait(161, 10));
        // The two sides agree: a learner that did every update the rows earned never makes
        // a fleet within its lead wait.
        for inserted in [100, 150, 1000, 12345] {
            assert!(!LIMIT.fleet_must_wait(inserted, LIMIT.updates_earned(inserted)));
        }
        let unlimited = RateLimit {
            max_steps_ahead: 0,
            ..LIMIT
        };
        assert!(!unlimited.fleet_must_wait(u64::MAX, 0));
    }
}
