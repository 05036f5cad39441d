//! `transition`: executor (skills) and dqn planner (high level) → replay, every tick they
//! act on, lossless; and the compact bytes replay snapshots keep.

use iceoryx2::prelude::*;

use crate::{MAX_OBS_LEN, MAX_ORDER, MAX_SKILLS};

/// (s, a, every skill's reward, s', terminated, truncated, chain, steps): all the SOS relabelling
/// needs.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.Transition.v5")]
pub struct Transition {
    pub episode: u64,
    pub policy_version: u32,
    pub step: u32,
    pub action: u8,
    pub chain: [u8; MAX_ORDER],
    pub chain_len: u8,
    pub terminated: u8,
    pub truncated: u8,
    pub obs_len: u16,
    /// The replay table it goes to (`TABLE_SKILLS`, `TABLE_HIGH`).
    pub table: u8,
    /// How many env steps it spans: 1 for a skill's transition, the chain's k for a high-level
    /// one. 0 reads as 1.
    pub steps: u8,
    pub reward: f32,
    pub skill_rewards: [f32; MAX_SKILLS],
    pub s: [u8; MAX_OBS_LEN],
    pub s_next: [u8; MAX_OBS_LEN],
}

/// Replay tables: the skills' transitions (the executor's), and the high-level policy's SMDP
/// transitions (the planner's): s where a chain started, `action` = its index in the planner's
/// chain set, `reward` = R = Σ γ^t r_task over its k = `steps` env steps, s' where it ended,
/// `terminated`, `truncated`. The high-level learner trains on them.
pub const TABLE_SKILLS: u8 = 0;
pub const TABLE_HIGH: u8 = 1;
pub const TABLE_NAMES: [&str; 2] = ["skills", "high"];

/// A snapshot record's fixed fields, before s and s' (the record of [`Transition::encode`]).
/// Records written with an action mask after them (8 bytes, no longer kept) still read.
const FIXED: usize = 8 + 4 + 4 + 1 + MAX_ORDER + 4 + 2 + 4 + 4 * MAX_SKILLS;

impl Transition {
    /// Compact bytes for replay snapshots: the fixed fields, then `obs_len` bytes of s and s'.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let n = (self.obs_len as usize).min(MAX_OBS_LEN);
        out.extend_from_slice(&self.episode.to_le_bytes());
        out.extend_from_slice(&self.policy_version.to_le_bytes());
        out.extend_from_slice(&self.step.to_le_bytes());
        out.push(self.action);
        out.extend_from_slice(&self.chain);
        out.extend_from_slice(&[self.chain_len, self.terminated, self.truncated, self.steps]);
        out.extend_from_slice(&(n as u16).to_le_bytes());
        out.extend_from_slice(&self.reward.to_le_bytes());
        for r in &self.skill_rewards {
            out.extend_from_slice(&r.to_le_bytes());
        }
        out.extend_from_slice(&self.s[..n]);
        out.extend_from_slice(&self.s_next[..n]);
    }

    /// The inverse of `encode`; None for bytes that are not a whole transition. A record with
    /// the 8 bytes of an action mask after the fixed fields (snapshots of earlier versions)
    /// reads with them skipped.
    pub fn decode(b: &[u8]) -> Option<Transition> {
        if b.len() < FIXED {
            return None;
        }
        let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap());
        let n = u16::from_le_bytes(
            b[FIXED - 4 - 4 * MAX_SKILLS - 2..FIXED - 4 - 4 * MAX_SKILLS]
                .try_into()
                .unwrap(),
        ) as usize;
        let with_mask = b.len() == FIXED + 8 + 2 * n;
        if n > MAX_OBS_LEN || !(with_mask || b.len() == FIXED + 2 * n) {
            return None;
        }
        // Where s starts.
        let at = if with_mask { FIXED + 8 } else { FIXED };
        let mut t = Transition {
            episode: u64::from_le_bytes(b[0..8].try_into().unwrap()),
            policy_version: u32_at(8),
            step: u32_at(12),
            action: b[16],
            chain: b[17..17 + MAX_ORDER].try_into().unwrap(),
            chain_len: b[17 + MAX_ORDER],
            terminated: b[18 + MAX_ORDER],
            truncated: b[19 + MAX_ORDER],
            obs_len: n as u16,
            table: TABLE_SKILLS,
            steps: b[20 + MAX_ORDER],
            reward: f32::from_bits(u32_at(23 + MAX_ORDER)),
            skill_rewards: [0.0; MAX_SKILLS],
            s: [0; MAX_OBS_LEN],
            s_next: [0; MAX_OBS_LEN],
        };
        for (g, r) in t.skill_rewards.iter_mut().enumerate() {
            *r = f32::from_bits(u32_at(27 + MAX_ORDER + 4 * g));
        }
        t.s[..n].copy_from_slice(&b[at..at + n]);
        t.s_next[..n].copy_from_slice(&b[at + n..]);
        Some(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transitions_round_trip_through_snapshot_bytes() {
        let mut t = Transition {
            episode: 77,
            policy_version: 3,
            step: 9,
            action: 4,
            chain: [1, 0, 0, 0],
            chain_len: 2,
            terminated: 1,
            truncated: 0,
            obs_len: 34,
            table: TABLE_SKILLS,
            steps: 3,
            reward: 1.0,
            skill_rewards: [1.0, 0.0, 0.25, 0.0, 0.0, 0.5],
            s: [0; MAX_OBS_LEN],
            s_next: [0; MAX_OBS_LEN],
        };
        t.s[..34].fill(6);
        t.s_next[33] = 2;
        let mut b = Vec::new();
        t.encode(&mut b);
        let r = Transition::decode(&b).unwrap();
        assert_eq!(
            (
                r.episode,
                r.action,
                r.chain,
                r.chain_len,
                r.skill_rewards,
                r.s,
                r.s_next
            ),
            (
                t.episode,
                t.action,
                t.chain,
                t.chain_len,
                t.skill_rewards,
                t.s,
                t.s_next
            )
        );
        // A record with an action mask after the fixed fields (earlier snapshots) reads the same.
        let old = [&b[..FIXED], &[0xFF; 8][..], &b[FIXED..]].concat();
        let o = Transition::decode(&old).unwrap();
        assert_eq!(
            (o.episode, o.skill_rewards, o.s, o.s_next),
            (t.episode, t.skill_rewards, t.s, t.s_next)
        );
        assert_eq!(
            (r.steps, r.reward, r.terminated, r.truncated, r.obs_len),
            (3, 1.0, 1, 0, 34)
        );
        assert!(Transition::decode(&b[..b.len() - 1]).is_none());
    }
}
