//! Exact n-th order oracles (docs/environments.md, "The exact oracles"; paper Table 2).
//!
//! An n-th order oracle skill for the chain g1 → … → gn acts optimally for the total number of
//! steps that complete g1 and then g2 … gn in that order, while only g1 is its own goal: it hands
//! over when g1 completes. Ties between optimal actions are broken uniformly at random, which is
//! what makes first-order composition lose. The composite oracle follows the task's sketch and
//! runs, at each point, the skill whose chain is the next n sketch entries.

pub mod solver;

use crate::core::*;
use crate::env::Env;
pub use crate::placement::oracle::PlacementSpace;
use crate::rng::Rng;

/// How far a skill looks ahead: n sketch entries, or the whole remaining sketch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Order {
    N(u8),
    Inf,
}

impl Order {
    pub fn parse(s: &str) -> Result<Order, String> {
        match s.trim() {
            "inf" | "∞" => Ok(Order::Inf),
            t => match t.parse::<u8>() {
                Ok(n) if n >= 1 => Ok(Order::N(n)),
                _ => Err(format!(
                    "order must be a positive whole number or 'inf', got '{t}'"
                )),
            },
        }
    }

    pub fn label(self) -> String {
        match self {
            Order::N(n) => n.to_string(),
            Order::Inf => "inf".into(),
        }
    }

    /// How many chain positions this order fills from `remaining` sketch entries.
    pub fn len(self, remaining: usize) -> usize {
        match self {
            Order::N(n) => (n as usize).min(remaining),
            Order::Inf => remaining,
        }
    }
}

/// Removes consecutive repeats: a chain padded by repeating its last skill (g → g) is the
/// shorter chain (g).
pub fn normalize_chain(chain: &[Skill], out: &mut Vec<Skill>) {
    out.clear();
    for &g in chain {
        if out.last() != Some(&g) {
            out.push(g);
        }
    }
}

/// The exact n-th order skill oracle. Plans are cached per domain (`DomainModel::Oracle`):
/// Placement's state graph once per layout and its values once per chain; Crafting's values
/// once per (grid, held items, chain), i.e. once per skill execution.
#[derive(Default)]
pub struct SkillOracle {
    scratch: crate::domain::OracleScratch,
    chain: Vec<Skill>,
    caches: crate::registry::OracleCaches,
}

impl SkillOracle {
    pub fn new() -> Self {
        Self::default()
    }

    /// Plans computed so far (for benchmarks and tests).
    pub fn plans(&self) -> u64 {
        self.scratch.plans
    }

    /// The oracle's action for the chain `chain` (g1 first) in the state of `env`, or None
    /// when g1 cannot be completed from here (callers then act as they see fit, e.g. `done`).
    pub fn act(&mut self, env: &Env, chain: &[Skill], rng: &mut Rng) -> Option<u8> {
        let mut c = std::mem::take(&mut self.chain);
        normalize_chain(chain, &mut c);
        let action = if c.is_empty() {
            None
        } else {
            self.caches.act(&mut self.scratch, env, &c, rng)
        };
        self.chain = c;
        action
    }

    /// The exact number of steps the chain needs from this state (None: impossible).
    pub fn chain_cost(&mut self, env: &Env, chain: &[Skill]) -> Option<u32> {
        let mut rng = Rng::new(0);
        self.act(env, chain, &mut rng)?;
        Some(self.caches.steps(env, &self.chain))
    }
}

/// Follows a task's sketch, handing out the chain of the next n entries (the high-level policy of
/// the oracle, and the sketch-following planner).
#[derive(Clone, Debug)]
pub struct SketchFollower {
    sketch: Vec<Skill>,
    position: usize,
    order: Order,
}

impl SketchFollower {
    pub fn new(sketch: &[Skill], order: Order) -> Self {
        SketchFollower {
            sketch: sketch.to_vec(),
            position: 0,
            order,
        }
    }

    pub fn order(&self) -> Order {
        self.order
    }

    pub fn set_order(&mut self, order: Order) {
        self.order = order;
    }

    /// Starts over (a new episode).
    pub fn restart(&mut self, sketch: &[Skill]) {
        self.sketch.clear();
        self.sketch.extend_from_slice(sketch);
        self.position = 0;
    }

    /// The chain in force: the next n entries of the sketch, skipping skills whose item is
    /// already held. Empty when the sketch is used up.
    pub fn chain(&mut self, env: &Env, out: &mut Vec<Skill>) {
        self.chain_from_mask(env.skills_done_mask(), out)
    }

    /// `chain` given which skills are already done (bit g: skill g's goal holds), as the
    /// observation message carries it.
    pub fn chain_from_mask(&mut self, done: u8, out: &mut Vec<Skill>) {
        let is_done = |g: Skill| done & g.bit() != 0;
        while self.position < self.sketch.len() && is_done(self.sketch[self.position]) {
            self.position += 1;
        }
        out.clear();
        let rest = self.sketch[self.position..]
            .iter()
            .copied()
            .filter(|&g| !is_done(g));
        let remaining = rest.clone().count();
        out.extend(rest.take(self.order.len(remaining)));
    }

    /// Advances past the current skill when the step completed it.
    pub fn observe(&mut self, result: &StepResult) {
        if let Some(g) = self.sketch.get(self.position) {
            if result.skill_success & g.bit() != 0 {
                self.position += 1;
            }
        }
    }
}

/// How one episode went.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Episode {
    pub ret: f64,
    pub steps: u32,
    pub success: bool,
}

/// Runs the composite oracle of `order` on `env` from its current state to the episode's end.
pub fn run_composite(
    env: &mut Env,
    order: Order,
    oracle: &mut SkillOracle,
    rng: &mut Rng,
) -> Episode {
    let mut follower = SketchFollower::new(env.task().oracle_sketch(), order);
    let mut chain = Vec::new();
    let mut ep = Episode::default();
    loop {
        follower.chain(env, &mut chain);
        let action = oracle.act(env, &chain, rng).unwrap_or(ACTION_DONE);
        let r = env.step(action);
        follower.observe(&r);
        ep.ret += r.reward;
        ep.steps += 1;
        if r.done() {
            ep.success = r.terminated;
            return ep;
        }
    }
}

mod eval;
pub use eval::*;
