//! The executor node: the low-level policy π(a | s, g1 → … → gn). Subscribes to `obs` and
//! `command`; publishes `action` (one per environment, tagged with the chain it served) and
//! `transition` (s, a, every skill's reward, s', terminated, truncated, chain) for the replay
//! server. Backends: the exact oracle (the n-th order skill for the chain), uniform random, and
//! the learned Q-network (ε-greedy over the whole batch of K environments in one forward pass).
//! A skill ends when its reward exceeds ρ or after `skill_step_limit` steps of its chain (the
//! planner ends the chain there too: the dqn planner then chooses again); the counts are
//! reported as metrics.

pub mod io;

use agent::{Chain, Policy};
use messages::{EnvAction, EnvCommand, EnvObs, Transition};
use sim::oracle::SkillOracle;
use sim::{Env, EnvConfig, Rng, Skill, ACTION_DONE, NUM_ACTIONS};

pub use config::Backend;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SkillStats {
    pub succeeded: u64,
    pub timed_out: u64,
    pub stale_commands: u64,
    /// Commands naming more than MAX_ORDER skills or a skill the domain does not have (dropped:
    /// the env gets no chain for that tick).
    pub bad_commands: u64,
    pub bad_observations: u64,
    /// Learned backend: actions taken uniformly because no (trained) weights had arrived yet.
    pub without_policy: u64,
}

pub struct Executor {
    backend: Backend,
    config: EnvConfig,
    rho: f64,
    skill_step_limit: u32,
    oracles: Vec<SkillOracle>,
    rngs: Vec<Rng>,
    /// Per env: the previous observation, the action taken on it and its command.
    previous: Vec<Option<(EnvObs, EnvAction)>>,
    /// Per env: steps of the chain in force, and which (episode, chain) they count.
    skill_steps: Vec<u32>,
    skill_key: Vec<(u64, [u8; messages::MAX_ORDER], u8)>,
    pub stats: SkillStats,
    chain: Vec<Skill>,
    /// Learned backend: the policy in force and its ε.
    pub policy: Option<Policy>,
    pub epsilon: f64,
    /// Act uniformly until the policy has been trained at least once (version > 1).
    pub warmup_random: bool,
    act_rng: Rng,
    pending: Vec<(usize, Chain)>,
    learned_actions: Vec<u8>,
}

impl Executor {
    pub fn new(
        backend: Backend,
        config: EnvConfig,
        rho: f64,
        skill_step_limit: u32,
        k: usize,
        seed: u64,
    ) -> Self {
        Executor {
            backend,
            config,
            rho,
            skill_step_limit,
            oracles: (0..k).map(|_| SkillOracle::new()).collect(),
            rngs: (0..k as u64)
                .map(|i| Rng::derived(seed ^ 0xE_C0DE, i))
                .collect(),
            previous: vec![None; k],
            skill_steps: vec![0; k],
            skill_key: vec![(u64::MAX, [0; messages::MAX_ORDER], 0); k],
            stats: SkillStats::default(),
            chain: Vec::new(),
            policy: None,
            epsilon: 0.0,
            warmup_random: false,
            act_rng: Rng::derived(seed, 0xE95),
            pending: Vec::new(),
            learned_actions: Vec::new(),
        }
    }

    /// The version of the policy in force (0 without one).
    pub fn policy_version(&self) -> u64 {
        self.policy.as_ref().map_or(0, |p| p.version)
    }

    /// Acts on one tick: `obs` and `commands` of the same tick. Writes the actions and the
    /// transitions completed by these observations.
    pub fn act(
        &mut self,
        obs: &[EnvObs],
        commands: &[EnvCommand],
        actions: &mut Vec<EnvAction>,
        transitions: &mut Vec<Transition>,
    ) {
        actions.clear();
        transitions.clear();
        for (i, o) in obs.iter().enumerate().take(self.oracles.len()) {
            if let Some((prev, a)) = self.previous[i].take() {
                if prev.episode == o.episode && o.first == 0 {
                    transitions.push(transition(&prev, a, o));
                    self.track_skill(i, &a, o);
                }
            }
            let cmd = commands.get(i).filter(|c| c.episode == o.episode);
            if cmd.is_none() {
                self.stats.stale_commands += 1;
            }
            let mut cmd = cmd.copied().unwrap_or_default();
            let skills = self.config.domain().num_skills();
            let len = cmd.chain_len as usize;
            if len > cmd.chain.len() || cmd.chain[..len].iter().any(|&g| g as usize >= skills) {
                self.stats.bad_commands += 1;
                cmd = EnvCommand {
                    episode: cmd.episode,
                    ..Default::default()
                };
            }
            let bad_obs = o.obs_len as usize != self.config.obs_len();
            if bad_obs {
                self.stats.bad_observations += 1;
            }
            let done = o.terminated != 0 || o.truncated != 0 || bad_obs;
            let trained = self
                .policy
                .as_ref()
                .is_some_and(|p| !self.warmup_random || p.version > 1);
            let learned = self.backend == Backend::Learned && trained && !done;
            let action = if done {
                ACTION_DONE
            } else if learned {
                // Chosen below for the whole batch in one forward pass.
                let chain = Chain::new(&cmd.chain[..cmd.chain_len as usize])
                    .unwrap_or_else(|| Chain::single(0));
                self.pending.push((i, chain));
                ACTION_DONE
            } else {
                self.choose(i, o, &cmd)
            };
            let version = self.policy_version() as u32;
            let a = EnvAction {
                episode: o.episode,
                action,
                order: cmd.order,
                chain_len: cmd.chain_len,
                chain: cmd.chain,
                policy_version: version,
                ..Default::default()
            };
            actions.push(a);
        }
        if !self.pending.is_empty() {
            let batch: Vec<(&[u8], Chain)> = self
                .pending
                .iter()
                .map(|&(i, c)| (&obs[i].obs[..obs[i].obs_len as usize], c))
                .collect();
            let policy = self.policy.as_mut().expect("pending implies a policy");
            match policy.act(
                &batch,
                self.epsilon,
                &mut self.act_rng,
                &mut self.learned_actions,
            ) {
                Ok(()) => {
                    for (&(i, _), &a) in self.pending.iter().zip(&self.learned_actions) {
                        actions[i].action = a;
                    }
                }
                Err(_) => self.stats.bad_observations += self.pending.len() as u64,
            }
            self.pending.clear();
        }
        for (i, o) in obs.iter().enumerate().take(actions.len()) {
            if o.terminated == 0 && o.truncated == 0 && o.obs_len as usize == self.config.obs_len()
            {
                self.previous[i] = Some((*o, actions[i]));
            }
        }
    }

    fn track_skill(&mut self, i: usize, a: &EnvAction, o: &EnvObs) {
        if a.chain_len == 0 {
            return;
        }
        let g1 = a.chain[0] as usize;
        let key = (a.episode, a.chain, a.chain_len);
        if self.skill_key[i] != key {
            // A new episode or a new chain: its steps count from 0.
            self.skill_key[i] = key;
            self.skill_steps[i] = 0;
        }
        self.skill_steps[i] += 1;
        if o.skill_rewards
            .get(g1)
            .is_some_and(|&r| r as f64 > self.rho)
        {
            self.stats.succeeded += 1;
            self.skill_steps[i] = 0;
        } else if self.skill_steps[i] >= self.skill_step_limit {
            self.stats.timed_out += 1;
            self.skill_steps[i] = 0;
        }
    }

    fn choose(&mut self, i: usize, o: &EnvObs, cmd: &EnvCommand) -> u8 {
        match self.backend {
            Backend::Random => self.rngs[i].below(NUM_ACTIONS) as u8,
            Backend::Learned => {
                self.stats.without_policy += 1;
                self.rngs[i].below(NUM_ACTIONS) as u8
            }
            Backend::Oracle => {
                if cmd.chain_len == 0 {
                    return ACTION_DONE;
                }
                self.chain.clear();
                self.chain.extend(
                    cmd.chain[..cmd.chain_len as usize]
                        .iter()
                        .map(|&g| Skill(g)),
                );
                let n = o.obs_len as usize;
                match Env::from_observation(
                    &self.config,
                    &o.obs[..n.min(o.obs.len())],
                    o.step,
                    o.under,
                ) {
                    Ok(env) => self.oracles[i]
                        .act(&env, &self.chain, &mut self.rngs[i])
                        .unwrap_or(ACTION_DONE),
                    Err(_) => {
                        self.stats.bad_observations += 1;
                        ACTION_DONE
                    }
                }
            }
        }
    }
}

fn transition(prev: &EnvObs, a: EnvAction, o: &EnvObs) -> Transition {
    Transition {
        episode: o.episode,
        policy_version: a.policy_version,
        step: o.step,
        action: a.action,
        chain: a.chain,
        chain_len: a.chain_len,
        terminated: o.terminated,
        truncated: o.truncated,
        obs_len: o.obs_len,
        table: messages::TABLE_SKILLS,
        steps: 1,
        reward: o.reward,
        skill_rewards: o.skill_rewards,
        s: prev.obs,
        s_next: o.obs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The first observation of episode 1 of a layout of `config`.
    fn first_obs(config: &EnvConfig) -> EnvObs {
        let env = Env::new(config, &mut Rng::new(1));
        let mut o = EnvObs {
            episode: 1,
            step: 0,
            obs_len: config.obs_len() as u16,
            skills_done: 0,
            skill_success: 0,
            terminated: 0,
            truncated: 0,
            first: 1,
            under: 1,
            task_skill: messages::NO_SKILL,
            task: 2,
            _pad: [0; 2],
            reward: 0.0,
            skill_rewards: [0.0; messages::MAX_SKILLS],
            obs: [0; messages::MAX_OBS_LEN],
        };
        env.write_obs(&mut o.obs[..config.obs_len()]);
        o
    }

    /// Whatever lengths and skill ids arrive, the executor neither panics nor acts on them: it
    /// counts them and sends no chain for that env.
    #[test]
    fn malformed_commands_and_observations_are_counted_not_acted_on() {
        let config = EnvConfig::new(sim::Task::parse(sim::Domain::Placement, "both").unwrap());
        for backend in [Backend::Oracle, Backend::Random, Backend::Learned] {
            let mut exec = Executor::new(backend, config, 0.0, 50, 1, 3);
            let mut o = first_obs(&config);
            let (mut actions, mut transitions) = (Vec::new(), Vec::new());
            for (len, skill) in [(9u8, 0u8), (1, 200), (4, 1)] {
                let cmd = EnvCommand {
                    episode: 1,
                    chain: [skill; messages::MAX_ORDER],
                    chain_len: len,
                    order: 1,
                    _pad: [0; 2],
                };
                exec.act(&[o], &[cmd], &mut actions, &mut transitions);
                assert_eq!(actions.len(), 1);
            }
            assert_eq!(exec.stats.bad_commands, 2, "{backend:?}");
            o.obs_len = 999;
            exec.act(
                &[o],
                &[EnvCommand {
                    episode: 1,
                    chain_len: 1,
                    ..Default::default()
                }],
                &mut actions,
                &mut transitions,
            );
            assert_eq!(
                (exec.stats.bad_observations, actions[0].action),
                (1, ACTION_DONE),
                "{backend:?}"
            );
        }
    }
}
