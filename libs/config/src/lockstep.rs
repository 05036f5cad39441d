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

/// An actor's side of the schedule (the executor's for the skills, the dqn planner's for the
/// high level): the env steps it sent, the updates of the weights in force, and the next
/// version (`P`: the policy), held from its arrival until the schedule reaches it.
pub struct Follower<P> {
    lockstep: Lockstep,
    /// Env steps sent, as the replay counts them.
    pub sent: u64,
    /// Updates of the weights in force.
    pub acting: u64,
    /// A new version is in force and not yet acted with: the learner publishes the next one
    /// only once it sees this one acted with, so the schedule moves on only after it is.
    switched: bool,
    next: Option<(u64, P)>,
}

impl<P> Follower<P> {
    pub fn new(lockstep: Lockstep) -> Self {
        Follower {
            lockstep,
            sent: 0,
            acting: 0,
            switched: false,
            next: None,
        }
    }

    /// Whether weights of `version`, arrived while `in_force` acts, are to be held as the next.
    pub fn wants(&self, version: u64, in_force: u64) -> bool {
        version > in_force && self.next.as_ref().is_none_or(|(v, _)| *v != version)
    }

    pub fn hold(&mut self, version: u64, policy: P) {
        self.next = Some((version, policy));
    }

    /// A restarted actor whose first weights are of `version`, after `sent` env steps as the
    /// replay counts them, joins the schedule there.
    pub fn join(&mut self, version: u64, sent: u64) {
        (self.acting, self.sent) = (version.saturating_sub(1), sent);
    }

    /// Before acting, with the weights of version `in_force`: the held policy to put in force
    /// now when the schedule has reached it, and whether the weights in force (after it) are
    /// the ones the schedule names. An error when a version it needs was never received.
    pub fn advance(&mut self, in_force: u64) -> Result<(Option<P>, bool), String> {
        let need = if self.switched {
            self.acting
        } else {
            self.lockstep.next_acting(self.acting, self.sent)
        };
        let mut taken = None;
        match &self.next {
            Some((v, _)) if need > self.acting && *v == need + 1 => {
                taken = self.next.take().map(|(_, p)| p);
                (self.acting, self.switched) = (need, true);
            }
            Some((v, _)) if need > self.acting && *v > need + 1 => {
                return Err(format!("deterministic mode: the weights of update {need} were never received (version {v} arrived first); the run is no longer in lockstep"));
            }
            _ => {}
        }
        let ready = need == self.acting && (taken.is_some() || in_force == self.acting + 1);
        Ok((taken, ready))
    }

    /// After acting on a tick that sent `steps` env steps.
    pub fn acted(&mut self, steps: u64) {
        self.sent += steps;
        self.switched = false;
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

    /// The next version may arrive early (held, no error); the schedule takes it when it
    /// reaches it, waits one acted tick before the next step, and fails when a version it
    /// needs was overwritten by a later one.
    #[test]
    fn a_follower_holds_an_early_version_and_fails_on_a_lost_one() {
        let l = Lockstep {
            min_size: 0,
            replay_frequency: 1,
            publish_every: 10,
        };
        let mut f: Follower<&str> = Follower::new(l);
        assert_eq!(
            f.advance(1).unwrap(),
            (None, true),
            "update 0's weights act at once"
        );
        assert!(f.wants(11, 1));
        f.hold(11, "v11");
        assert!(!f.wants(11, 1), "held already");
        assert_eq!(
            f.advance(1).unwrap(),
            (None, true),
            "nothing due yet: v11 waits"
        );
        f.acted(25);
        assert_eq!(f.advance(1).unwrap(), (Some("v11"), true));
        assert_eq!(
            f.advance(11).unwrap(),
            (None, true),
            "the step after a switch waits for a tick acted with it"
        );
        f.acted(100);
        assert_eq!(
            f.advance(11).unwrap(),
            (None, false),
            "waiting for update 20's weights"
        );
        f.hold(31, "v31");
        assert!(
            f.advance(11).is_err(),
            "v31 came first: update 20's weights were lost"
        );
    }
}
