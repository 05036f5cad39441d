//! n-step transitions (`learner.n_step`) from an env's one-step ones.
//!
//! A window opens at every step and closes n steps later, or earlier at the first step with any
//! non-zero skill reward (included as its last step), at the episode's end, or when the chain
//! changes (the window then ends at the step before). Inside a window every step but the last
//! has all skill rewards 0, so the learner's target is the last step's one-step target,
//! discounted by γ per step before it (the SOS relabelling, applied at the last step).

use std::collections::VecDeque;

use messages::Transition;

pub struct NStep {
    n: usize,
    open: VecDeque<Transition>,
}

impl NStep {
    pub fn new(n: usize) -> NStep {
        NStep { n: n.max(1), open: VecDeque::new() }
    }

    /// Takes the env's next one-step transition and appends the n-step transitions that are
    /// complete to `out`, oldest first. With n = 1 each comes out as it went in.
    pub fn push(&mut self, t: Transition, out: &mut Vec<Transition>) {
        if self.open.front().is_some_and(|f| f.episode != t.episode || f.chain_len != t.chain_len || f.chain != t.chain) {
            self.flush(out);
        }
        self.open.push_back(t);
        if t.terminated != 0 || t.truncated != 0 || t.skill_rewards.iter().any(|&r| r != 0.0) {
            self.flush(out);
        } else if self.open.len() >= self.n {
            out.push(self.window(0));
            self.open.pop_front();
        }
    }

    /// Closes every open window at the last step taken.
    pub fn flush(&mut self, out: &mut Vec<Transition>) {
        for start in 0..self.open.len() {
            out.push(self.window(start));
        }
        self.open.clear();
    }

    fn window(&self, start: usize) -> Transition {
        let last = self.open.back().expect("an open window");
        Transition {
            s_next: last.s_next,
            skill_rewards: last.skill_rewards,
            reward: last.reward,
            terminated: last.terminated,
            truncated: last.truncated,
            steps: (self.open.len() - start) as u8,
            ..self.open[start]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Step `i` of an episode: s = [i], s' = [i + 1], chain [chain].
    fn step(episode: u64, i: u8, chain: u8, reward: f32, end: bool) -> Transition {
        let mut t = Transition {
            episode,
            next_mask: 0,
            policy_version: 0,
            step: i as u32,
            action: i,
            chain: [chain, 0, 0, 0],
            chain_len: 1,
            terminated: end as u8,
            truncated: 0,
            obs_len: 1,
            table: messages::TABLE_SKILLS,
            steps: 1,
            reward,
            skill_rewards: [0.0; 6],
            s: [0; 256],
            s_next: [0; 256],
        };
        t.skill_rewards[chain as usize] = reward;
        t.s[0] = i;
        t.s_next[0] = i + 1;
        t
    }

    /// (first step, steps, s' of the last) of each transition out.
    fn spans(out: &[Transition]) -> Vec<(u8, u8, u8)> {
        out.iter().map(|t| (t.s[0], t.steps, t.s_next[0])).collect()
    }

    #[test]
    fn one_step_transitions_pass_through_unchanged() {
        let mut n = NStep::new(1);
        let mut out = Vec::new();
        for i in 0..4 {
            n.push(step(1, i, 0, (i == 3) as u8 as f32, i == 3), &mut out);
        }
        assert_eq!(spans(&out), [(0, 1, 1), (1, 1, 2), (2, 1, 3), (3, 1, 4)]);
    }

    #[test]
    fn windows_close_after_n_steps_and_at_a_reward() {
        let mut n = NStep::new(3);
        let mut out = Vec::new();
        for i in 0..6 {
            n.push(step(1, i, 0, 0.0, false), &mut out);
        }
        assert_eq!(spans(&out), [(0, 3, 3), (1, 3, 4), (2, 3, 5), (3, 3, 6)]);
        out.clear();
        // A skill reward at step 6 closes the open windows (from steps 4, 5 and 6) there.
        n.push(step(1, 6, 0, 1.0, false), &mut out);
        assert_eq!(spans(&out), [(4, 3, 7), (5, 2, 7), (6, 1, 7)]);
        assert!(out.iter().all(|t| t.skill_rewards[0] == 1.0 && t.terminated == 0));
        assert_eq!(out[1].action, 5, "a window keeps its first step's action");
    }

    #[test]
    fn windows_close_at_the_episode_end_and_before_a_chain_change() {
        let mut n = NStep::new(4);
        let mut out = Vec::new();
        n.push(step(1, 0, 0, 0.0, false), &mut out);
        n.push(step(1, 1, 0, 0.0, false), &mut out);
        // The chain changes at step 2: the windows from 0 and 1 end at step 1.
        n.push(step(1, 2, 1, 0.0, false), &mut out);
        assert_eq!(spans(&out), [(0, 2, 2), (1, 1, 2)]);
        out.clear();
        n.push(step(1, 3, 1, 0.0, true), &mut out);
        assert_eq!(spans(&out), [(2, 2, 4), (3, 1, 4)]);
        assert!(out.iter().all(|t| t.terminated == 1));
        out.clear();
        // A new episode never joins the last one's windows.
        n.push(step(2, 0, 1, 0.0, false), &mut out);
        n.push(step(3, 0, 1, 0.0, false), &mut out);
        assert_eq!(spans(&out), [(0, 1, 1)]);
        assert_eq!(out[0].episode, 2);
    }
}
