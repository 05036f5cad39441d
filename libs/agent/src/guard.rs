//! The loop guard of greedy skills. Where ψ is nearly flat across the actions (0.48–0.50 in the
//! Crafting pairs that fail), a greedy skill can take an action that leaves its observation as it
//! was (toggle a wall, step into one, drop nothing) or undo its last step, and then repeats itself
//! until the episode ends: every unfinished first skill of the Crafting pairs measured with
//! `crafting_failures` was such a one- or two-step cycle. The guard remembers, per environment,
//! which actions the skill already took from each observation since its chain started, and masks
//! them when it meets that observation again ([`crate::Policy::act_masked`]). A deterministic
//! policy in a deterministic environment that meets an observation again is in a cycle, so the
//! guard changes nothing on a path without one. When every action was taken from an observation, none is
//! masked (the mask of [`crate::net::open_actions`]). The high level's rule that a chain which
//! changed nothing is not offered again (`SketchPos::blocked`) is the same rule one level up.

use std::collections::HashMap;
use std::hash::{Hash, Hasher};

use sim::Rng;

use crate::net::Policy;
use crate::spec::Chain;
use crate::Result;

/// Per environment, the actions taken from each observation (by a 64-bit hash of its bytes)
/// since the last [`LoopGuard::clear`]. Off: every mask is 0 and nothing is stored.
#[derive(Clone, Debug)]
pub struct LoopGuard {
    envs: Option<Vec<Taken>>,
}

#[derive(Clone, Debug, Default)]
struct Taken {
    by_obs: HashMap<u64, u64>,
    /// The hash of the observation the last [`LoopGuard::mask`] was asked for.
    last: u64,
}

impl LoopGuard {
    /// A guard over `k` environments; `on = false`: a guard that masks nothing.
    pub fn new(k: usize, on: bool) -> LoopGuard {
        LoopGuard {
            envs: on.then(|| vec![Taken::default(); k]),
        }
    }

    /// Env `i` starts a new chain (or episode): nothing was taken yet.
    pub fn clear(&mut self, i: usize) {
        if let Some(t) = self.envs.as_mut().and_then(|e| e.get_mut(i)) {
            t.by_obs.clear();
        }
    }

    /// The actions env `i` already took from `obs` since its chain started (a bit per action).
    /// The action then taken is recorded with [`LoopGuard::took`].
    pub fn mask(&mut self, i: usize, obs: &[u8]) -> u64 {
        let Some(t) = self.envs.as_mut().and_then(|e| e.get_mut(i)) else {
            return 0;
        };
        let mut h = std::collections::hash_map::DefaultHasher::new();
        obs.hash(&mut h);
        t.last = h.finish();
        t.by_obs.get(&t.last).copied().unwrap_or(0)
    }

    /// Env `i` took `action` from the observation of its last [`LoopGuard::mask`].
    pub fn took(&mut self, i: usize, action: u8) {
        if let Some(t) = self.envs.as_mut().and_then(|e| e.get_mut(i)) {
            if action < 64 {
                *t.by_obs.entry(t.last).or_default() |= 1 << action;
            }
        }
    }

    /// The greedy actions of `policy` for `batch`, where `batch[j]` is env `envs[j]`'s
    /// observation and chain: each masked by what that env already took from its observation
    /// ([`LoopGuard::mask`]), then recorded as taken ([`LoopGuard::took`]). `masks` is scratch.
    pub fn act(
        &mut self,
        policy: &mut Policy,
        envs: &[usize],
        batch: &[(&[u8], Chain)],
        rng: &mut Rng,
        masks: &mut Vec<u64>,
        out: &mut Vec<u8>,
    ) -> Result<()> {
        debug_assert_eq!(envs.len(), batch.len());
        masks.clear();
        masks.extend(
            envs.iter()
                .zip(batch)
                .map(|(&i, (obs, _))| self.mask(i, obs)),
        );
        policy.act_masked(batch, masks, 0.0, rng, out)?;
        for (&i, &a) in envs.iter().zip(out.iter()) {
            self.took(i, a);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_observation_met_again_masks_the_actions_taken_from_it_until_cleared() {
        let mut g = LoopGuard::new(2, true);
        let (a, b) = ([1u8, 2, 3], [1u8, 2, 4]);
        assert_eq!(g.mask(0, &a), 0);
        g.took(0, 5);
        assert_eq!(g.mask(0, &b), 0);
        g.took(0, 2);
        assert_eq!(g.mask(0, &a), 1 << 5);
        g.took(0, 3);
        assert_eq!(g.mask(0, &a), 1 << 5 | 1 << 3);
        // Environments do not share what they took.
        assert_eq!(g.mask(1, &a), 0);
        g.clear(0);
        assert_eq!(g.mask(0, &a), 0);
        assert_eq!(g.mask(0, &b), 0);
        let mut off = LoopGuard::new(2, false);
        assert_eq!(off.mask(0, &a), 0);
        off.took(0, 5);
        assert_eq!(off.mask(0, &a), 0);
    }
}
