//! The deterministic mode's schedule (`run.deterministic`), one per replay table: which update an
//! insert count makes due, and which weights an actor acts with after it has sent so many env
//! steps. The replay, the learner and the actor each compute it from the config alone, so none
//! of them depends on when the others run:
//!
//! - update `u` samples the table as it stands after exactly `min_size + (u + 1) · F` env steps
//!   (F: the replay frequency), the point the rate limiter allows it at zero tolerance; the
//!   replay holds further inserts until that batch is drawn, with an RNG seeded by `u`;
//! - the learner applies a batch's priorities with its next request, before that batch is drawn;
//! - the actor acts, after `E` env steps sent, with the weights of [`Lockstep::next_acting`]:
//!   one publish step (`publish_every` updates) at a time, trailing the updates due by at least
//!   one publish step, so that the learner trains while the actor acts;
//! - the learner publishes a version only once the actor has acted with the one before, so that
//!   no version the actor needs is overwritten before it reads it.

use crate::RunConfig;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Lockstep {
    /// Env steps in the table before the first update (`replay.min_size`, `high.min_size`).
    pub min_size: u64,
    /// Env steps per update.
    pub replay_frequency: u64,
    /// Updates between published weights.
    pub publish_every: u64,
}

impl Lockstep {
    /// The schedule of the skills' table, or with `high` of the high level's.
    pub fn of(config: &RunConfig, high: bool) -> Lockstep {
        let d = config.dqn(high);
        Lockstep {
            min_size: if high {
                config.high.min_size
            } else {
                config.replay.min_size
            },
            replay_frequency: d.replay_frequency.max(1),
            publish_every: d.publish_every.max(1),
        }
    }

    /// Updates whose batch the table holds once it has taken `env_steps`.
    pub fn updates_due(&self, env_steps: u64) -> u64 {
        env_steps.saturating_sub(self.min_size) / self.replay_frequency
    }

    /// The updates of the weights an actor acts with next, given those it acted with (`acting`)
    /// and the env steps it has sent: one publish step further when the updates due lead by more
    /// than a publish step, else the same.
    pub fn next_acting(&self, acting: u64, env_steps: u64) -> u64 {
        let p = self.publish_every;
        let target = self.updates_due(env_steps).saturating_sub(p) / p * p;
        if target > acting {
            acting + p
        } else {
            acting
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_actor_steps_one_publish_at_a_time_and_never_waits_for_an_update_not_yet_due() {
        let l = Lockstep {
            min_size: 100,
            replay_frequency: 4,
            publish_every: 10,
        };
        assert_eq!(l.updates_due(99), 0);
        assert_eq!(l.updates_due(104), 1, "update 0 draws at min_size + F");
        let mut acting = 0;
        let mut seen = vec![0];
        for env_steps in (0..2000).step_by(16) {
            let next = l.next_acting(acting, env_steps);
            assert!(next == acting || next == acting + 10, "{acting} → {next}");
            assert!(
                next + 10 <= l.updates_due(env_steps).max(10) || next == 0,
                "the weights it waits for are due a publish step before: {next} at {env_steps}"
            );
            if next != acting {
                seen.push(next);
            }
            acting = next;
        }
        assert_eq!(seen, (0..=acting).step_by(10).collect::<Vec<_>>());
        assert!(acting >= l.updates_due(2000) - 30);
    }
}
