//! The planner node: the high-level policy. Subscribes to `obs`; publishes `command`, the skill
//! chain g1 → … → gn each environment runs, every tick.
//!
//! Kinds: `sketch` follows the task's sketch, `oracle` follows it as the exact oracle does
//! (shears as wood, iron, workbench), `sampler` draws one skill of the domain per episode
//! (skill pre-training, paper Algorithm 1 line 10). The order n chooses how many sketch entries
//! a chain holds: an order-2 planner following red, blue hands out red → blue, then blue.

pub mod io;

use messages::{EnvCommand, EnvObs, MAX_ORDER};
use sim::oracle::{oracle_sketch, Order, SketchFollower};
use sim::{Rng, Skill, Task};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Sketch,
    Oracle,
    Sampler,
}

impl Kind {
    pub fn parse(s: &str) -> Option<Kind> {
        match s {
            "sketch" => Some(Kind::Sketch),
            "oracle" => Some(Kind::Oracle),
            "sampler" => Some(Kind::Sampler),
            _ => None,
        }
    }
}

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
        }
    }

    /// The chain of every environment for this tick's observations.
    pub fn plan(&mut self, obs: &[EnvObs], out: &mut Vec<EnvCommand>) {
        out.clear();
        let domain = self.task.domain();
        for (i, o) in obs.iter().enumerate().take(self.followers.len()) {
            let f = &mut self.followers[i];
            if o.first != 0 || self.episodes[i] != Some(o.episode) {
                let sketch: Vec<Skill> = match self.kind {
                    Kind::Sampler => vec![Skill(self.rng.below(domain.num_skills()) as u8)],
                    k => self_sketch(k, self.task).to_vec(),
                };
                f.restart(&sketch);
                self.episodes[i] = Some(o.episode);
            } else {
                f.observe(&sim::StepResult { skill_success: o.skill_success, ..Default::default() });
            }
            f.chain_from_mask(o.skills_done, &mut self.chain);
            let mut cmd = EnvCommand { episode: o.episode, order: order_byte(self.order), ..Default::default() };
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
        Kind::Oracle => oracle_sketch(task),
        _ => task.sketch(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(episode: u64, first: bool, done: u8, success: u8) -> EnvObs {
        EnvObs {
            episode,
            step: 0,
            obs_len: 0,
            skills_done: done,
            skill_success: success,
            terminated: 0,
            truncated: 0,
            first: first as u8,
            under: 1,
            reward: 0.0,
            skill_rewards: [0.0; 6],
            obs: [0; 256],
        }
    }

    #[test]
    fn order_two_hands_out_red_blue_then_blue() {
        let task = Task::parse(sim::Domain::Placement, "both").unwrap();
        let mut p = Planner::new(Kind::Sketch, task, Order::N(2), 1, 0);
        let mut out = Vec::new();
        p.plan(&[obs(0, true, 0, 0)], &mut out);
        assert_eq!((out[0].chain_len, &out[0].chain[..2], out[0].order), (2, &[0u8, 1][..], 2));
        p.plan(&[obs(0, false, 1, 1)], &mut out);
        assert_eq!((out[0].chain_len, out[0].chain[0]), (1, 1), "red placed: blue alone");
        let mut p = Planner::new(Kind::Sketch, task, Order::N(1), 1, 0);
        p.plan(&[obs(0, true, 0, 0)], &mut out);
        assert_eq!(out[0].chain_len, 1);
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
