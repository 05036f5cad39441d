//! The planner node: the high-level policy. Subscribes to `obs`; publishes `command`, the skill
//! chain g1 → … → gn each environment runs, every tick.
//!
//! Kinds: `sketch` follows the task's sketch, `oracle` follows it as the exact oracle does
//! (shears as wood, iron, workbench), `sampler` draws a chain per episode from its chain set
//! (skill pre-training, paper Algorithm 1 line 10): one that starts with the episode's skill task
//! and whose later skills are not done yet. The order n chooses how many sketch entries
//! a chain holds: an order-2 planner following red, blue hands out red → blue, then blue.
//! `dqn` is the learned high-level DQN over a chain set ([`high`]): it also publishes the SMDP
//! transitions the high-level learner trains on.

pub mod high;
pub mod io;

use messages::{EnvCommand, EnvObs, MAX_ORDER};
use sim::oracle::{Order, SketchFollower};
use sim::{Rng, Skill, Task};

pub use config::PlannerKind as Kind;

pub fn order_from_config(n: u8) -> Order {
    if n == 0 {
        Order::Inf
    } else {
        Order::N(n)
    }
}

pub struct Planner {
    kind: Kind,
    task: Task,
    order: Order,
    followers: Vec<SketchFollower>,
    episodes: Vec<Option<u64>>,
    rng: Rng,
    chain: Vec<Skill>,
    /// The sampler's chain set (default: every single skill).
    chains: Vec<Vec<u8>>,
    /// Observations dropped as malformed (here: a skill task outside the domain; the node drops
    /// samples of the wrong shape before they reach `plan`, `EnvObs::tick_fits`).
    pub invalid_obs: u64,
}

impl Planner {
    pub fn new(kind: Kind, task: Task, order: Order, k: usize, seed: u64) -> Self {
        let sketch = self_sketch(kind, task);
        Planner {
            kind,
            task,
            order,
            followers: (0..k).map(|_| SketchFollower::new(sketch, order)).collect(),
            episodes: vec![None; k],
            rng: Rng::derived(seed, 0x9_1A77),
            chain: Vec::new(),
            chains: (0..task.domain().num_skills() as u8)
                .map(|g| vec![g])
                .collect(),
            invalid_obs: 0,
        }
    }

    /// The sampler's chain set.
    pub fn with_chains(mut self, chains: Vec<Vec<u8>>) -> Self {
        if !chains.is_empty() {
            self.chains = chains;
        }
        if self.kind == Kind::Sampler {
            for f in &mut self.followers {
                f.set_order(Order::Inf);
            }
        }
        self
    }

    /// A chain of the set for an episode of skill `g` (any skill when the episode is a
    /// composite one), whose later skills are not already done.
    fn sample_chain(&mut self, g: u8, done: u8) -> Vec<Skill> {
        let first = (g != messages::NO_SKILL).then_some(g);
        let fits = |c: &&Vec<u8>| sim::chain_fits(c, first, done);
        let candidates: Vec<&Vec<u8>> = self.chains.iter().filter(fits).collect();
        if candidates.is_empty() {
            let g = if g == messages::NO_SKILL {
                self.rng.below(self.task.domain().num_skills()) as u8
            } else {
                g
            };
            return vec![Skill(g)];
        }
        candidates[self.rng.below(candidates.len())]
            .iter()
            .map(|&h| Skill(h))
            .collect()
    }

    /// Whether an observation's skill task is within the domain (a malformed one gets an empty
    /// chain and is counted).
    fn valid(&self, o: &EnvObs) -> bool {
        o.task_skill == messages::NO_SKILL
            || (o.task_skill as usize) < self.task.domain().num_skills()
    }

    /// The chain of every environment for this tick's observations.
    pub fn plan(&mut self, obs: &[EnvObs], out: &mut Vec<EnvCommand>) {
        out.clear();
        for (i, o) in obs.iter().enumerate().take(self.followers.len()) {
            if !self.valid(o) {
                self.invalid_obs += 1;
                self.episodes[i] = None;
                out.push(EnvCommand {
                    episode: o.episode,
                    ..Default::default()
                });
                continue;
            }
            if o.first != 0 || self.episodes[i] != Some(o.episode) {
                let sketch: Vec<Skill> = match self.kind {
                    Kind::Sampler => self.sample_chain(o.task_skill, o.skills_done),
                    k => self_sketch(k, self.task).to_vec(),
                };
                let f = &mut self.followers[i];
                f.restart(&sketch);
                self.episodes[i] = Some(o.episode);
            } else {
                self.followers[i].observe(&sim::StepResult {
                    skill_success: o.skill_success,
                    ..Default::default()
                });
            }
            let f = &mut self.followers[i];
            f.chain_from_mask(o.skills_done, &mut self.chain);
            let mut cmd = EnvCommand {
                episode: o.episode,
                order: order_byte(self.order),
                ..Default::default()
            };
            for (slot, g) in cmd.chain.iter_mut().zip(self.chain.iter().take(MAX_ORDER)) {
                *slot = g.0;
            }
            cmd.chain_len = self.chain.len().min(MAX_ORDER) as u8;
            out.push(cmd);
        }
    }
}

pub fn order_byte(order: Order) -> u8 {
    match order {
        Order::N(n) => n,
        Order::Inf => 0,
    }
}

fn self_sketch(kind: Kind, task: Task) -> &'static [Skill] {
    match kind {
        Kind::Oracle => task.oracle_sketch(),
        _ => task.sketch(),
    }
}

/// An observation for the planners' tests: nothing set but these.
#[cfg(test)]
pub(crate) fn test_obs(episode: u64, step: u32, first: bool) -> EnvObs {
    EnvObs {
        episode,
        step,
        obs_len: 0,
        skills_done: 0,
        skill_success: 0,
        terminated: 0,
        truncated: 0,
        first: first as u8,
        under: 1,
        task_skill: messages::NO_SKILL,
        task: 0,
        _pad: [0; 2],
        reward: 0.0,
        skill_rewards: [0.0; 6],
        obs: [0; 256],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(episode: u64, first: bool, done: u8, success: u8) -> EnvObs {
        EnvObs {
            skills_done: done,
            skill_success: success,
            ..test_obs(episode, 0, first)
        }
    }

    #[test]
    fn order_two_hands_out_red_blue_then_blue() {
        let task = Task::parse(sim::Domain::Placement, "both").unwrap();
        let mut p = Planner::new(Kind::Sketch, task, Order::N(2), 1, 0);
        let mut out = Vec::new();
        p.plan(&[obs(0, true, 0, 0)], &mut out);
        assert_eq!(
            (out[0].chain_len, &out[0].chain[..2], out[0].order),
            (2, &[0u8, 1][..], 2)
        );
        p.plan(&[obs(0, false, 1, 1)], &mut out);
        assert_eq!(
            (out[0].chain_len, out[0].chain[0]),
            (1, 1),
            "red placed: blue alone"
        );
        let mut p = Planner::new(Kind::Sketch, task, Order::N(1), 1, 0);
        p.plan(&[obs(0, true, 0, 0)], &mut out);
        assert_eq!(out[0].chain_len, 1);
    }

    #[test]
    fn sampler_chains_start_with_the_episodes_skill_and_skip_done_ones() {
        let task = Task::parse(sim::Domain::Placement, "red").unwrap();
        let mut p = Planner::new(Kind::Sampler, task, Order::N(1), 1, 0).with_chains(vec![
            vec![0],
            vec![1],
            vec![0, 1],
        ]);
        let mut out = Vec::new();
        let (mut pairs, mut singles) = (0, 0);
        for e in 0..200 {
            let mut o = obs(e, true, 0, 0);
            o.task_skill = 0;
            p.plan(&[o], &mut out);
            assert_eq!(out[0].chain[0], 0);
            match out[0].chain_len {
                2 => pairs += 1,
                _ => singles += 1,
            }
        }
        assert!(pairs > 60 && singles > 60, "{pairs} {singles}");
        // Blue already in the zone: red → blue would value a finished skill; only red remains.
        for e in 200..220 {
            let mut o = obs(e, true, 0b10, 0);
            o.task_skill = 0;
            p.plan(&[o], &mut out);
            assert_eq!((out[0].chain_len, out[0].chain[0]), (1, 0));
        }
    }

    #[test]
    fn sampler_draws_one_skill_per_episode() {
        let task = Task::parse(sim::Domain::Crafting, "wood").unwrap();
        let mut p = Planner::new(Kind::Sampler, task, Order::N(1), 1, 0);
        let mut out = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for e in 0..60 {
            p.plan(&[obs(e, true, 0, 0)], &mut out);
            assert_eq!(out[0].chain_len, 1);
            seen.insert(out[0].chain[0]);
        }
        assert_eq!(seen.len(), 6);
    }
}
