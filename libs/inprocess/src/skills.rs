//! Training skills in one process, without the bus: the nodes' learning pipeline (ε-greedy
//! acting in one batched forward, a prioritized replay table, double-DQN updates with the SOS
//! relabelling, composed checks) in a single deterministic loop, on a run config's settings. It
//! is what the learning test (`tests/learning.rs`) and `examples/placement_seeds.rs` run.

use sim::oracle::Order;
use sim::{Env, EnvConfig, Rng, Task};

use agent::eval::{compose, Composed};
use agent::learner::Item;
use agent::replay::{ReplayConfig, Table};
use agent::{AgentError, Chain, Learner, Policy, Result, RunSetup};
use config::RunConfig;

/// An in-process run: a run config's skill stage for one arm's chains, with composed checks.
/// Everything it trains with is the run config's: the env (`[env]`), the network and the
/// learner (`[learner]`, through [`RunSetup`]), the replay table (`[replay]`), the ε-greedy
/// acting (`[executor]`) and the checks' cadence (`train.check_every_env_steps`,
/// `train.check_episodes`).
#[derive(Clone, Debug)]
pub struct LocalConfig {
    pub run: RunConfig,
    /// The chains trained; an episode runs one that starts with its task's skill and whose
    /// later skills are not done yet (the sampler planner's rule).
    pub chains: Vec<Chain>,
    /// The skill-task environment (`run.env`; its task is replaced by one of `tasks` every
    /// episode).
    pub env: EnvConfig,
    /// The skill tasks (`env.task`), drawn uniformly per episode.
    pub tasks: Vec<Task>,
    /// The composite task the checks compose on (`train.eval_task`), at the longest chain's
    /// order.
    pub composite: EnvConfig,
    pub check_order: usize,
}

impl LocalConfig {
    /// `run`'s skill stage for `chains`.
    pub fn new(run: RunConfig, chains: Vec<Chain>) -> Result<LocalConfig> {
        let env = run.env.env_config().map_err(AgentError::Invalid)?;
        let tasks = run.env.tasks().map_err(AgentError::Invalid)?;
        let domain = run.env.domain().map_err(AgentError::Invalid)?;
        let eval = match run.train.eval_task.as_str() {
            "" => Task::composite_tasks(domain)
                .first()
                .copied()
                .ok_or_else(|| AgentError::Invalid(format!("{domain:?} has no composite task")))?,
            name => Task::parse(domain, name).map_err(AgentError::Invalid)?,
        };
        // Composed without the curriculum or the distance bonus, as a run's checks compose.
        let mut composite = env;
        composite.for_composing();
        composite.set_task(eval).map_err(AgentError::Invalid)?;
        let check_order = chains.iter().map(|c| c.skills().len()).max().unwrap_or(1);
        Ok(LocalConfig {
            run,
            chains,
            env,
            tasks,
            composite,
            check_order,
        })
    }

    /// `configs/placement.toml`'s skill stage for `chains`, with its seed and budget.
    pub fn placement(chains: Vec<Chain>, seed: u64, budget_env_steps: u64) -> Result<LocalConfig> {
        let overrides = [
            ("run.seed".to_string(), seed.to_string()),
            (
                "learner.budget_env_steps".to_string(),
                budget_env_steps.to_string(),
            ),
        ];
        let run = RunConfig::parse(
            include_str!("../../../configs/placement.toml"),
            "configs/placement.toml",
            &overrides,
        )
        .map_err(|e| AgentError::Invalid(e.to_string()))?;
        LocalConfig::new(run, chains)
    }
}

/// One composed check during a local run.
#[derive(Clone, Copy, Debug)]
pub struct LocalCheck {
    pub env_steps: u64,
    pub updates: u64,
    pub composed: Composed,
}

#[derive(Clone)]
struct Stored {
    s: Vec<u8>,
    s_next: Vec<u8>,
    action: u8,
    rewards: [f32; sim::MAX_SKILLS],
    chain: Chain,
}

/// Trains to the budget; `on_check` sees every composed check and the weights it checked.
/// Returns the learner.
pub fn train(
    c: &LocalConfig,
    mut on_check: impl FnMut(&LocalCheck, &agent::Params),
) -> Result<Learner> {
    let run = &c.run;
    let (l, x) = (&run.learner, &run.executor);
    let spec = run.skills_spec().map_err(AgentError::Invalid)?;
    let mut learner = Learner::new(spec, run.learner_config(false), run.run.seed)?;
    learner.set_threads(l.threads);
    let mut table: Table<Stored> = Table::new(ReplayConfig {
        capacity: run.replay.capacity,
        alpha: run.replay.alpha,
        eps: run.replay.eps,
    });
    let (seed, n_envs, budget) = (run.run.seed, run.env.envs, l.budget_env_steps);
    let (learn_start, success_share) = (run.replay.min_size, run.replay.success_share);
    let rho = x.rho;
    let mut rng = Rng::new(seed);
    let mut envs: Vec<Env> = (0..n_envs).map(|_| Env::new(&c.env, &mut rng)).collect();
    let pick = |env: &mut Env, rng: &mut Rng| -> Result<Chain> {
        let t = rng.choose(&c.tasks);
        env.set_task(t).map_err(AgentError::Invalid)?;
        env.reset(rng);
        let g = t.sketch()[0].0;
        let done = env.skills_done_mask();
        let ok: Vec<Chain> = c
            .chains
            .iter()
            .copied()
            .filter(|ch| sim::chain_fits(ch.skills(), Some(g), done))
            .collect();
        Ok(if ok.is_empty() {
            Chain::single(g)
        } else {
            rng.choose(&ok)
        })
    };
    let mut chains = Vec::with_capacity(n_envs);
    for env in envs.iter_mut() {
        chains.push(pick(env, &mut rng)?);
    }
    let relabel: &[Chain] = if l.relabel == config::Relabel::Collected {
        &[]
    } else {
        &c.chains
    };
    let mut policy = Policy::new(learner.online_copy()?, 0);
    let obs_len = c.env.obs_len();
    let mut obs = vec![vec![0u8; obs_len]; n_envs];
    let (mut actions, mut sampled) = (Vec::new(), Vec::new());
    let check_every = run.train.check_every_env_steps.max(1);
    let (mut steps, mut next_check) = (0u64, check_every);
    while steps < budget {
        for (env, o) in envs.iter().zip(obs.iter_mut()) {
            env.write_obs(o);
        }
        let epsilon = if steps < learn_start {
            1.0
        } else {
            let f = ((steps - learn_start) as f64 / x.epsilon_decay_steps.max(1) as f64).min(1.0);
            x.epsilon_start + (x.epsilon - x.epsilon_start) * f
        };
        let batch: Vec<(&[u8], Chain)> = obs
            .iter()
            .zip(&chains)
            .map(|(o, &ch)| (o.as_slice(), ch))
            .collect();
        policy.act(&batch, epsilon, &mut rng, &mut actions)?;
        for i in 0..n_envs {
            let r = envs[i].step(actions[i]);
            let mut next = vec![0u8; obs_len];
            envs[i].write_obs(&mut next);
            let mut rewards = [0f32; sim::MAX_SKILLS];
            for (x, &y) in rewards.iter_mut().zip(r.skill_rewards.iter()) {
                *x = y as f32;
            }
            let success = success_share > 0.0 && rewards.iter().any(|&r| r as f64 > rho);
            table.insert_marked(
                Stored {
                    s: std::mem::replace(&mut obs[i], next),
                    s_next: obs[i].clone(),
                    action: actions[i],
                    rewards,
                    chain: chains[i],
                },
                1,
                success,
            );
            steps += 1;
            if steps >= learn_start && steps % l.replay_frequency == 0 {
                table.sample_mixed(l.batch, success_share, l.beta, &mut rng, &mut sampled);
                let items: Vec<Item> = sampled
                    .iter()
                    .map(|s| {
                        let t = table.item(s.slot);
                        Item {
                            s: &t.s,
                            s_next: &t.s_next,
                            action: t.action,
                            skill_rewards: t.rewards,
                            chain: t.chain,
                            weight: s.weight,
                            steps: 1,
                            reward: 0.0,
                            terminated: false,
                        }
                    })
                    .collect();
                let stats = learner.update(&items, relabel)?;
                for (s, &td) in sampled.iter().zip(&stats.td_abs) {
                    table.update(s.slot, s.key, td as f64);
                }
                if learner.updates % l.publish_every == 0 {
                    policy = Policy::new(learner.online_copy()?, learner.updates);
                }
            }
            if r.done() {
                chains[i] = pick(&mut envs[i], &mut rng)?;
            }
        }
        if steps >= next_check || steps >= budget {
            next_check += check_every;
            let params = learner.online();
            let composed = compose(
                &params,
                &c.composite,
                Order::N(c.check_order as u8),
                run.train.check_episodes,
                16,
                seed ^ 0xC4EC,
            )?;
            on_check(
                &LocalCheck {
                    env_steps: steps,
                    updates: learner.updates,
                    composed,
                },
                &params,
            );
        }
    }
    Ok(learner)
}
