//! The learner node: pulls prioritized batches from the replay server (request/response),
//! applies the SOS relabelling and takes double-DQN steps, sends the new priorities back with
//! its next request, publishes versioned weights every N updates, checkpoints atomically and
//! resumes from the newest complete checkpoint, and reports td loss, mean Q, updates per second
//! and sample age as metrics. With a budget it checkpoints and exits 0 once the replay has seen
//! that many env steps: the training run is over.
//!
//! Two roles of one binary: the skills' learner (`[learner]`, the `skills` table, weights to the
//! executor) and, with `--role high`, the high-level learner (`[high]`, the `high` table of the
//! planner's SMDP transitions, the network over the planner's chains, weights to the planner,
//! its files in `<state dir>/high_learner`).

pub mod io;

use agent::learner::Item;
use agent::RunSetup;
use agent::{Chain, Learner, Spec, UpdateStats};
use config::{Relabel, RunConfig};
use messages::{PriorityUpdate, SampledTransition, MAX_BATCH};

/// Which learner this process is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Skills,
    High,
}

impl Role {
    pub fn high(self) -> bool {
        self == Role::High
    }

    /// Its node name: its log, its wake-up service, its folder under the state dir.
    pub fn node(self) -> &'static str {
        match self {
            Role::Skills => "learner",
            Role::High => "high_learner",
        }
    }

    pub fn table(self) -> u8 {
        match self {
            Role::Skills => messages::TABLE_SKILLS,
            Role::High => messages::TABLE_HIGH,
        }
    }

    /// The node acting with its weights.
    pub fn actor(self) -> &'static str {
        match self {
            Role::Skills => "executor",
            Role::High => "planner",
        }
    }
}

pub struct LearnerNode {
    pub learner: Learner,
    /// Relabel every transition for all of these (empty: its own chain only).
    pub relabel_chains: Vec<Chain>,
    pub updates_pending: Vec<PriorityUpdate>,
}

/// The network this role trains: the skills' UVFA, or the high level's over the planner's chains.
pub fn spec(config: &RunConfig, role: Role) -> Result<Spec, String> {
    match role {
        Role::Skills => config.skills_spec(),
        Role::High => config.high_spec(),
    }
}

impl LearnerNode {
    pub fn new(learner: Learner, config: &RunConfig, role: Role) -> Result<Self, String> {
        let relabel_chains = if config.learner.relabel != Relabel::Collected && role == Role::Skills
        {
            config
                .chain_set(&config.planner.chains)?
                .iter()
                .map(|c| Chain::new(c).expect("validated chain"))
                .collect()
        } else {
            Vec::new()
        };
        Ok(LearnerNode {
            learner,
            relabel_chains,
            updates_pending: Vec::new(),
        })
    }

    /// One update on a batch as the replay served it; keeps its new priorities for the next
    /// request.
    pub fn train(&mut self, batch: &[SampledTransition]) -> agent::Result<UpdateStats> {
        let items: Vec<Item> = batch
            .iter()
            .map(|b| {
                let t = &b.transition;
                let n = (t.obs_len as usize).min(t.s.len());
                let chain = Chain::new(&t.chain[..(t.chain_len as usize).min(t.chain.len())])
                    .unwrap_or_else(|| Chain::single(0));
                Item {
                    s: &t.s[..n],
                    s_next: &t.s_next[..n],
                    action: t.action,
                    skill_rewards: t.skill_rewards,
                    chain,
                    weight: b.weight,
                    steps: t.steps,
                    reward: t.reward,
                    terminated: t.terminated != 0,
                }
            })
            .collect();
        let stats = self.learner.update(&items, &self.relabel_chains)?;
        self.updates_pending.clear();
        self.updates_pending
            .extend(
                batch
                    .iter()
                    .zip(&stats.td_abs)
                    .take(MAX_BATCH)
                    .map(|(b, &td)| PriorityUpdate {
                        key: b.key,
                        slot: b.slot,
                        td_abs: td,
                    }),
            );
        Ok(stats)
    }
}
