//! Training the high level in one process over frozen skills, without the bus: the high-level
//! stage's pipeline (the `dqn` planner's ε-greedy choice among its actions whenever a chain
//! ends, the greedy skills executing the chain, the SMDP transitions in a prioritized table,
//! double-DQN updates, composed checks) in one deterministic loop, as [`crate::skills`] is for
//! the skills. With a fixed seed a run repeats exactly, so two settings compare on the same
//! episodes, where two runs of the bus's stage differ by their processes' interleaving.
//!
//! The rules are the planner node's: a chain ends by [`chain_ends`]; its transition is s where
//! it started, the action, R = Σ_{t<k} γ^t r_{t+1}, s' where it ended, k and terminated.

use sim::oracle::SkillOracle;
use sim::{Env, EnvConfig, Rng, Task};

use agent::eval::{chain_ends, compose_high, ChainRule, Composed, Skills};
use agent::learner::Item;
use agent::replay::{ReplayConfig, Table};
use agent::{AgentError, Chain, HighActions, Learner, LearnerConfig, Params, Policy, Result, Spec};

#[derive(Clone, Debug)]
pub struct HighLocalConfig {
    /// The composite tasks' environment (its task is replaced by one of `tasks` every episode).
    pub env: EnvConfig,
    /// The composite tasks, drawn uniformly per episode; the checks compose each of them.
    pub tasks: Vec<Task>,
    /// The high-level network and what its actions stand for.
    pub spec: Spec,
    pub actions: HighActions,
    /// The learner's settings (`smdp` is set here).
    pub learner: LearnerConfig,
    /// Threads an update's shards run on (`learner.threads`; the numbers are the same on any).
    pub threads: usize,
    pub rule: ChainRule,
    pub envs: usize,
    pub batch: usize,
    /// Env steps per update.
    pub replay_frequency: u64,
    pub capacity: usize,
    pub alpha: f64,
    pub beta: f64,
    /// Env steps before the first update (uniform choices until then).
    pub learn_start: u64,
    /// ε annealed from `epsilon_start` to `epsilon` over `epsilon_decay_steps` env steps.
    pub epsilon: f64,
    pub epsilon_start: f64,
    pub epsilon_decay_steps: u64,
    /// Updates between refreshes of the acting policy's weights (the bus's publishes).
    pub publish_every: u64,
    pub budget_env_steps: u64,
    pub check_every: u64,
    /// Episodes per task in each check.
    pub check_episodes: usize,
    pub seed: u64,
}

/// One check: the greedy high level over the skills, per task and over all (each task weighing
/// the same).
#[derive(Clone, Debug)]
pub struct HighCheck {
    pub env_steps: u64,
    pub updates: u64,
    pub per_task: Vec<Composed>,
    pub mean: Composed,
}

/// A high-level transition as the table keeps it.
#[derive(Clone)]
struct Stored {
    s: Vec<u8>,
    s_next: Vec<u8>,
    action: u8,
    reward: f32,
    steps: u8,
    terminated: bool,
}

/// One env's chain in force.
struct Running {
    action: u8,
    chain: Chain,
    start: Vec<u8>,
    ret: f64,
    discount: f64,
    steps: u32,
}

/// The greedy composition of `high` over `skills` on each task, `episodes` a task.
pub fn check(
    c: &HighLocalConfig,
    skills: Skills,
    high: &Params,
    episodes: usize,
) -> Result<(Vec<Composed>, Composed)> {
    let mut parts = Vec::with_capacity(c.tasks.len());
    for &t in &c.tasks {
        let mut env = c.env;
        env.set_task(t).map_err(AgentError::Invalid)?;
        parts.push(compose_high(
            skills,
            high,
            &c.actions,
            &env,
            c.rule,
            episodes,
            16,
            c.seed ^ 0xC4EC,
        )?);
    }
    let mean = Composed::mean_over(&parts);
    Ok((parts, mean))
}

/// Trains to the budget; `on_check` sees every check and the weights it checked. Returns the
/// learner.
pub fn train_high(
    c: &HighLocalConfig,
    skills: Skills,
    mut on_check: impl FnMut(&HighCheck, &Params),
) -> Result<Learner> {
    if c.actions.len() != c.spec.actions {
        return Err(AgentError::Invalid(format!(
            "the high-level network chooses among {} actions, {} given",
            c.spec.actions,
            c.actions.len()
        )));
    }
    if c.tasks.is_empty() || c.envs == 0 || c.replay_frequency == 0 {
        return Err(AgentError::Invalid(
            "train_high needs tasks, environments and a positive replay frequency".into(),
        ));
    }
    let lc = LearnerConfig {
        smdp: true,
        ..c.learner
    };
    let mut learner = Learner::new(c.spec, lc, c.seed)?;
    learner.set_threads(c.threads);
    let mut table: Table<Stored> = Table::new(ReplayConfig {
        capacity: c.capacity,
        alpha: c.alpha,
        eps: 1e-6,
    });
    let mut rng = Rng::new(c.seed);
    let mut act_rng = Rng::derived(c.seed, 0xAC7);
    let mut envs: Vec<Env> = (0..c.envs).map(|_| Env::new(&c.env, &mut rng)).collect();
    let new_episode = |env: &mut Env, rng: &mut Rng| -> Result<()> {
        env.set_task(rng.choose(&c.tasks))
            .map_err(AgentError::Invalid)?;
        env.reset(rng);
        Ok(())
    };
    for env in envs.iter_mut() {
        new_episode(env, &mut rng)?;
    }
    let mut running: Vec<Option<Running>> = (0..c.envs).map(|_| None).collect();
    let mut low = match skills {
        Skills::Learned(p) => Some(Policy::new(p.clone(), 0)),
        Skills::Oracle => None,
    };
    let mut oracles: Vec<SkillOracle> = (0..c.envs).map(|_| SkillOracle::new()).collect();
    let mut policy = Policy::new(learner.online_copy()?, 1);
    let obs_len = c.env.obs_len();
    let mut obs = vec![vec![0u8; obs_len]; c.envs];
    let (mut choose, mut chosen, mut actions, mut sampled) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut skill_chain = Vec::new();
    let n_actions = c.actions.len();
    let (mut steps, mut next_check) = (0u64, c.check_every);
    while steps < c.budget_env_steps {
        // Choose a chain wherever none is in force: uniformly until the first update, then
        // ε-greedy, among every action.
        choose.clear();
        for (i, (env, o)) in envs.iter().zip(obs.iter_mut()).enumerate() {
            env.write_obs(o);
            if running[i].is_none() {
                choose.push(i);
            }
        }
        if !choose.is_empty() {
            if learner.updates == 0 {
                chosen.clear();
                chosen.extend(choose.iter().map(|_| act_rng.below(n_actions) as u8));
            } else {
                let epsilon =
                    agent::anneal(c.epsilon_start, c.epsilon, c.epsilon_decay_steps, steps);
                let batch: Vec<(&[u8], Chain)> = choose
                    .iter()
                    .map(|&i| (obs[i].as_slice(), Chain::single(0)))
                    .collect();
                policy.act(&batch, epsilon, &mut act_rng, &mut chosen)?;
            }
            for (&i, &a) in choose.iter().zip(&chosen) {
                running[i] = Some(Running {
                    action: a,
                    chain: c.actions.chain(a as usize),
                    start: obs[i].clone(),
                    ret: 0.0,
                    discount: 1.0,
                    steps: 0,
                });
            }
        }
        // The skills act greedily for the chains in force.
        match low.as_mut() {
            Some(p) => {
                let batch: Vec<(&[u8], Chain)> = (0..c.envs)
                    .map(|i| {
                        (
                            obs[i].as_slice(),
                            running[i].as_ref().expect("chosen above").chain,
                        )
                    })
                    .collect();
                p.act(&batch, 0.0, &mut act_rng, &mut actions)?;
            }
            None => {
                actions.clear();
                for i in 0..c.envs {
                    skill_chain.clear();
                    skill_chain
                        .extend(running[i].as_ref().expect("chosen above").chain.to_skills());
                    actions.push(
                        oracles[i]
                            .act(&envs[i], &skill_chain, &mut rng)
                            .unwrap_or(sim::ACTION_DONE),
                    );
                }
            }
        }
        for i in 0..c.envs {
            let r = envs[i].step(actions[i]);
            steps += 1;
            let run = running[i].as_mut().expect("chosen above");
            run.ret += run.discount * r.reward;
            run.discount *= c.learner.gamma;
            run.steps += 1;
            let r1 = r.skill_rewards[run.chain.first() as usize];
            if chain_ends(r1, r.done(), run.steps, c.rule.rho, c.rule.step_limit) {
                let run = running[i].take().expect("just used");
                let mut next = vec![0u8; obs_len];
                envs[i].write_obs(&mut next);
                let stored = Stored {
                    s: run.start,
                    s_next: next,
                    action: run.action,
                    reward: run.ret as f32,
                    steps: run.steps.min(255) as u8,
                    terminated: r.terminated,
                };
                table.insert_spanning(stored, run.steps as u64);
            }
            if r.done() {
                running[i] = None;
                new_episode(&mut envs[i], &mut rng)?;
            }
            if steps >= c.learn_start && steps % c.replay_frequency == 0 && !table.is_empty() {
                table.sample(c.batch, c.beta, &mut rng, &mut sampled);
                let items: Vec<Item> = sampled
                    .iter()
                    .map(|s| {
                        let t = table.item(s.slot);
                        Item {
                            s: &t.s,
                            s_next: &t.s_next,
                            action: t.action,
                            skill_rewards: [0.0; sim::MAX_SKILLS],
                            chain: Chain::single(0),
                            weight: s.weight,
                            steps: t.steps,
                            reward: t.reward,
                            terminated: t.terminated,
                        }
                    })
                    .collect();
                let stats = learner.update(&items, &[])?;
                for (s, &td) in sampled.iter().zip(&stats.td_abs) {
                    table.update(s.slot, s.key, td as f64);
                }
                if learner.updates % c.publish_every.max(1) == 0 {
                    policy = Policy::new(learner.online_copy()?, learner.updates + 1);
                }
            }
        }
        if steps >= next_check || steps >= c.budget_env_steps {
            next_check += c.check_every.max(1);
            let params = learner.online();
            let (per_task, mean) = check(c, skills, &params, c.check_episodes)?;
            on_check(
                &HighCheck {
                    env_steps: steps,
                    updates: learner.updates,
                    per_task,
                    mean,
                },
                &params,
            );
        }
    }
    Ok(learner)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Over the exact oracle skills on two of Crafting's short tasks (plank, cloth: the oracle's
    /// composition returns 1.12 and 1.16), every one of the 6 skills open at every choice, 60k
    /// env steps lift the greedy high level (the object set encoder) from the untrained
    /// network's 0 to above 1.0 (1.07–1.11 at every check when written), and a run repeats
    /// exactly.
    #[test]
    fn the_high_level_learns_over_oracle_skills_and_repeats() {
        let task = |name: &str| Task::parse(sim::Domain::Crafting, name).unwrap();
        let mut env = EnvConfig::new(task("plank"));
        env.for_composing();
        let tasks = vec![task("plank"), task("cloth")];
        let actions = HighActions::new((0..6).map(Chain::single).collect());
        let spec = Spec::high(&env, actions.len(), 8, 64)
            .unwrap()
            .with_view(agent::View::EgocentricSectors)
            .with_objects(32)
            .with_object_layers(2)
            .with_positions(false)
            .with_object_local(true);
        let mut learner = LearnerConfig {
            target_update: 1000,
            ..Default::default()
        };
        learner.adam.lr = 1e-3;
        let c = HighLocalConfig {
            env,
            tasks,
            spec,
            actions,
            learner,
            threads: 2,
            rule: ChainRule {
                rho: 0.5,
                step_limit: 50,
            },
            envs: 16,
            batch: 32,
            replay_frequency: 1,
            capacity: 50_000,
            alpha: 0.5,
            beta: 0.4,
            learn_start: 1000,
            epsilon: 0.1,
            epsilon_start: 1.0,
            epsilon_decay_steps: 10_000,
            publish_every: 50,
            budget_env_steps: 60_000,
            check_every: 10_000,
            check_episodes: 100,
            seed: 3,
        };
        let untrained = check(
            &c,
            Skills::Oracle,
            &Learner::new(
                c.spec,
                LearnerConfig {
                    smdp: true,
                    ..c.learner
                },
                c.seed,
            )
            .unwrap()
            .online(),
            100,
        )
        .unwrap()
        .1;
        let run = |c: &HighLocalConfig| {
            let mut checks = Vec::new();
            let learner =
                train_high(c, Skills::Oracle, |k, _| checks.push(k.mean.return_mean)).unwrap();
            (checks, learner.updates)
        };
        let (checks, updates) = run(&c);
        let last = *checks.last().unwrap();
        assert!(last > untrained.return_mean + 0.5 && last > 1.0, "the high level over oracle skills on plank and cloth, every 10k steps: {checks:?} (untrained {untrained:?})");
        assert_eq!(updates, 59_001, "an update a step from step 1000 to 60 000");
        let short = HighLocalConfig {
            budget_env_steps: 4000,
            check_every: 4000,
            check_episodes: 20,
            ..c.clone()
        };
        assert_eq!(run(&short), run(&short), "a seeded run repeats");
    }
}
