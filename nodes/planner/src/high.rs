//! The `dqn` planner: the learned high-level policy π_HL(g1 → … → gn | s) over a configured set
//! of chains ([`agent::HighActions`]; paper §3 "nth-Order HRL", §4.3), ε-greedy among every
//! chain for all K environments in one forward pass, and the SMDP transitions it learns from.
//!
//! A chain runs until it *ends*: its first skill's reward exceeds ρ (the skill's termination,
//! paper eq. 2), the episode ends, or it has run `skill_step_limit` steps (the executor's limit,
//! counted here the same way). Then one high-level transition goes to the replay server's `high`
//! table: s where the chain started, the chain's index, R = Σ_{t<k} γ^t r_{t+1} over its k
//! steps (the task's reward), s' where it ended, k, terminated, truncated; and, unless the
//! episode is over, the planner chooses the next chain at s'.

use agent::{Chain, HighActions, Policy};
use messages::{EnvCommand, EnvObs, Transition, MAX_OBS_LEN, MAX_ORDER, TABLE_HIGH};
use sim::Rng;

/// When a running chain ends ([`agent::eval::chain_ends`]), given the observation after its
/// k-th step.
pub fn chain_ends(chain: &Chain, o: &EnvObs, k: u32, rho: f64, step_limit: u32) -> bool {
    let r1 = o
        .skill_rewards
        .get(chain.first() as usize)
        .copied()
        .unwrap_or(0.0);
    agent::eval::chain_ends(
        r1 as f64,
        o.terminated != 0 || o.truncated != 0,
        k,
        rho,
        step_limit,
    )
}

/// One environment's running chain.
#[derive(Clone)]
struct Running {
    episode: u64,
    /// The action chosen and the chain it stands for.
    action: usize,
    chain: Chain,
    /// The observation it started from.
    start: [u8; MAX_OBS_LEN],
    obs_len: u16,
    /// R so far, γ^k, k.
    ret: f64,
    discount: f64,
    steps: u32,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HighStats {
    pub decisions: u64,
    /// Decisions taken uniformly because no trained weights had arrived (or by ε).
    pub random_decisions: u64,
    /// Chains that ended by their first skill's success, by the step limit, with the episode.
    pub succeeded: u64,
    pub timed_out: u64,
    pub episode_ends: u64,
    /// Chains left open when their episode was gone without its last observation (the planner
    /// missed ticks): no transition is made of them.
    pub abandoned: u64,
}

pub struct HighLevel {
    actions: HighActions,
    gamma: f64,
    rho: f64,
    step_limit: u32,
    running: Vec<Option<Running>>,
    pub policy: Option<Policy>,
    pub epsilon: f64,
    /// Choose uniformly until the policy has been trained at least once (version > 1).
    pub warmup_random: bool,
    rng: Rng,
    pending: Vec<usize>,
    /// The actions chosen this tick, one per pending env.
    chosen: Vec<u8>,
    pub stats: HighStats,
}

impl HighLevel {
    pub fn new(
        actions: HighActions,
        gamma: f64,
        rho: f64,
        step_limit: u32,
        k: usize,
        seed: u64,
    ) -> HighLevel {
        HighLevel {
            actions,
            gamma,
            rho,
            step_limit,
            running: vec![None; k],
            policy: None,
            epsilon: 0.0,
            warmup_random: false,
            rng: Rng::derived(seed, 0x41_6E),
            pending: Vec::new(),
            chosen: Vec::new(),
            stats: HighStats::default(),
        }
    }

    pub fn policy_version(&self) -> u64 {
        self.policy.as_ref().map_or(0, |p| p.version)
    }

    /// One tick: closes the chains these observations end (their SMDP transitions go to
    /// `transitions`), chooses new chains where needed, and writes every env's command.
    pub fn plan(
        &mut self,
        obs: &[EnvObs],
        out: &mut Vec<EnvCommand>,
        transitions: &mut Vec<Transition>,
    ) {
        out.clear();
        transitions.clear();
        self.pending.clear();
        let version = self.policy_version();
        for (i, o) in obs.iter().enumerate().take(self.running.len()) {
            let same_episode = o.first == 0
                && self.running[i]
                    .as_ref()
                    .is_some_and(|r| r.episode == o.episode);
            if !same_episode {
                if self.running[i].take().is_some() {
                    self.stats.abandoned += 1;
                }
                if o.terminated == 0 && o.truncated == 0 {
                    self.pending.push(i);
                }
                continue;
            }
            let r = self.running[i].as_mut().expect("same episode");
            r.ret += r.discount * o.reward as f64;
            r.discount *= self.gamma;
            r.steps += 1;
            let chain = r.chain;
            if chain_ends(&chain, o, r.steps, self.rho, self.step_limit) {
                let t = smdp_transition(r, o, version);
                let done = o.terminated != 0 || o.truncated != 0;
                let succeeded = o
                    .skill_rewards
                    .get(chain.first() as usize)
                    .is_some_and(|&x| x as f64 > self.rho);
                transitions.push(t);
                if done {
                    self.stats.episode_ends += 1;
                } else if succeeded {
                    self.stats.succeeded += 1;
                } else {
                    self.stats.timed_out += 1;
                }
                self.running[i] = None;
                if !done {
                    self.pending.push(i);
                }
            }
        }
        self.decide(obs);
        for (i, o) in obs.iter().enumerate().take(self.running.len()) {
            let mut cmd = EnvCommand {
                episode: o.episode,
                order: 0,
                ..Default::default()
            };
            if let Some(r) = &self.running[i] {
                let chain = r.chain;
                cmd.chain_len = chain.len;
                cmd.chain[..chain.len as usize].copy_from_slice(chain.skills());
                cmd.order = chain.len;
            }
            out.push(cmd);
        }
    }

    /// Chooses a chain for every pending env in one forward pass (ε-greedy), or uniformly
    /// before the policy is trained.
    fn decide(&mut self, obs: &[EnvObs]) {
        if self.pending.is_empty() {
            return;
        }
        let trained = self
            .policy
            .as_ref()
            .is_some_and(|p| !self.warmup_random || p.version > 1);
        let n = self.actions.len();
        let mut chosen = false;
        if trained {
            let batch: Vec<(&[u8], Chain)> = self
                .pending
                .iter()
                .map(|&i| {
                    (
                        &obs[i].obs[..(obs[i].obs_len as usize).min(MAX_OBS_LEN)],
                        Chain::single(0),
                    )
                })
                .collect();
            let policy = self.policy.as_mut().expect("trained implies a policy");
            chosen = policy
                .act(&batch, self.epsilon, &mut self.rng, &mut self.chosen)
                .is_ok();
        }
        if !chosen {
            self.chosen.clear();
            for _ in &self.pending {
                self.chosen.push(self.rng.below(n) as u8);
            }
            self.stats.random_decisions += self.pending.len() as u64;
        }
        for (&i, &a) in self.pending.iter().zip(&self.chosen) {
            let o = &obs[i];
            let action = (a as usize).min(n - 1);
            let chain = self.actions.chain(action);
            self.running[i] = Some(Running {
                episode: o.episode,
                action,
                chain,
                start: o.obs,
                obs_len: o.obs_len,
                ret: 0.0,
                discount: 1.0,
                steps: 0,
            });
        }
        self.stats.decisions += self.pending.len() as u64;
    }
}

fn smdp_transition(r: &Running, o: &EnvObs, version: u64) -> Transition {
    let chain = &r.chain;
    let mut skills = [0u8; MAX_ORDER];
    skills[..chain.len as usize].copy_from_slice(chain.skills());
    Transition {
        episode: o.episode,
        policy_version: version as u32,
        step: o.step,
        action: r.action as u8,
        chain: skills,
        chain_len: chain.len,
        terminated: o.terminated,
        truncated: o.truncated,
        obs_len: r.obs_len.min(o.obs_len),
        table: TABLE_HIGH,
        steps: r.steps.min(255) as u8,
        reward: r.ret as f32,
        skill_rewards: o.skill_rewards,
        s: r.start,
        s_next: o.obs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(episode: u64, step: u32, first: bool) -> EnvObs {
        let mut o = EnvObs {
            obs_len: 4,
            ..crate::test_obs(episode, step, first)
        };
        o.obs[0] = step as u8;
        o
    }

    fn planner(step_limit: u32) -> HighLevel {
        let chains = vec![
            Chain::single(0),
            Chain::single(1),
            Chain::new(&[0, 1]).unwrap(),
        ];
        HighLevel::new(HighActions::new(chains), 0.9, 0.0, step_limit, 1, 7)
    }

    #[test]
    fn the_chain_end_rule() {
        let red = Chain::single(0);
        let mut o = obs(1, 3, false);
        assert!(!chain_ends(&red, &o, 3, 0.0, 10));
        o.skill_rewards[1] = 1.0;
        assert!(
            !chain_ends(&red, &o, 3, 0.0, 10),
            "only the first skill's reward ends its chain"
        );
        o.skill_rewards[0] = 0.025;
        assert!(
            !chain_ends(&red, &o, 3, 0.5, 10),
            "a distance bonus under ρ is no success"
        );
        assert!(chain_ends(&red, &o, 3, 0.0, 10));
        let o = obs(1, 3, false);
        assert!(chain_ends(&red, &o, 10, 0.0, 10), "the step limit");
        let mut t = obs(1, 3, false);
        t.truncated = 1;
        assert!(chain_ends(&red, &t, 1, 0.0, 10), "the episode's end");
    }

    /// A chain chosen at step 0 runs 3 steps with task rewards 0.5, 0, 2 and ends by its first
    /// skill's success: R = 0.5 + 0.9·0 + 0.81·2, k = 3, s the start, s' the end.
    #[test]
    fn an_smdp_transition_sums_the_discounted_task_reward_over_the_chains_steps() {
        let mut p = planner(50);
        let (mut cmds, mut ts) = (Vec::new(), Vec::new());
        p.plan(&[obs(5, 0, true)], &mut cmds, &mut ts);
        assert!(ts.is_empty() && cmds[0].chain_len >= 1);
        let chain = Chain::new(&cmds[0].chain[..cmds[0].chain_len as usize]).unwrap();
        let g1 = chain.first() as usize;
        for (step, reward) in [(1, 0.5f32), (2, 0.0)] {
            let mut o = obs(5, step, false);
            o.reward = reward;
            p.plan(&[o], &mut cmds, &mut ts);
            assert!(ts.is_empty(), "the chain runs on at step {step}");
            assert_eq!(
                cmds[0].chain[..cmds[0].chain_len as usize],
                *chain.skills(),
                "the same chain stays in force"
            );
        }
        let mut o = obs(5, 3, false);
        o.reward = 2.0;
        o.skill_rewards[g1] = 1.0;
        p.plan(&[o], &mut cmds, &mut ts);
        assert_eq!(ts.len(), 1);
        let t = &ts[0];
        assert!(
            (t.reward - (0.5 + 0.81 * 2.0)).abs() < 1e-6,
            "R = {}",
            t.reward
        );
        assert_eq!(
            (t.steps, t.s[0], t.s_next[0], t.terminated, t.table),
            (3, 0, 3, 0, TABLE_HIGH)
        );
        assert_eq!(p.stats.succeeded, 1);
        assert!(
            cmds[0].chain_len >= 1,
            "a new chain is chosen where the old one ended"
        );
        // The next chain ends with the episode: terminated, and nothing chosen after it.
        let mut o = obs(5, 4, false);
        o.terminated = 1;
        o.reward = 1.0;
        p.plan(&[o], &mut cmds, &mut ts);
        assert_eq!(
            (
                ts.len(),
                ts[0].steps,
                ts[0].terminated,
                ts[0].s[0],
                ts[0].reward
            ),
            (1, 1, 1, 3, 1.0)
        );
        assert_eq!(cmds[0].chain_len, 0);
        // A new episode starts a new chain; no transition spans episodes.
        p.plan(&[obs(6, 0, true)], &mut cmds, &mut ts);
        assert!(ts.is_empty() && cmds[0].chain_len >= 1);
    }

    #[test]
    fn a_chain_ends_at_the_step_limit_and_the_planner_chooses_again() {
        let mut p = planner(2);
        let (mut cmds, mut ts) = (Vec::new(), Vec::new());
        p.plan(&[obs(1, 0, true)], &mut cmds, &mut ts);
        p.plan(&[obs(1, 1, false)], &mut cmds, &mut ts);
        assert!(ts.is_empty());
        p.plan(&[obs(1, 2, false)], &mut cmds, &mut ts);
        assert_eq!(
            (ts.len(), ts[0].steps, ts[0].reward, p.stats.timed_out),
            (1, 2, 0.0, 1)
        );
        assert_eq!(p.stats.decisions, 2);
        // An episode that vanished without its last observation leaves no transition.
        p.plan(&[obs(9, 0, true)], &mut cmds, &mut ts);
        assert!(ts.is_empty() && p.stats.abandoned == 1);
    }
}
