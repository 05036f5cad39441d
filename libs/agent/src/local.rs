//! Training skills in one process, without the bus: the nodes' learning pipeline (ε-greedy
//! acting in one batched forward, a prioritized replay table, double-DQN updates with the SOS
//! relabelling, composed checks) in a single deterministic loop. It is what the learning test
//! and `examples/placement_seeds.rs` run: with a fixed seed a run repeats exactly, which the bus's
//! interleaving of processes cannot promise.

use sim::oracle::Order;
use sim::{Env, EnvConfig, Rng, Task};

use crate::eval::{compose, Composed};
use crate::learner::Item;
use crate::relabel::RewardForm;
use crate::replay::{ReplayConfig, Table};
use crate::{AgentError, Chain, Learner, LearnerConfig, Policy, Result, Spec, View};

#[derive(Clone, Debug)]
pub struct LocalConfig {
    /// The skill-task environment (its task is replaced by one of `tasks` every episode).
    pub env: EnvConfig,
    /// Skill tasks, drawn uniformly per episode.
    pub tasks: Vec<Task>,
    /// The chains trained; an episode runs one that starts with its task's skill and whose later
    /// skills are not done yet (the sampler planner's rule).
    pub chains: Vec<Chain>,
    /// Relabel every transition for every chain (else for the chain it ran under).
    pub relabel_all: bool,
    /// With `relabel_all`: chains per transition, its own included (0: every chain).
    pub relabel_sample: usize,
    /// With `relabel_sample`: every single-skill chain among each item's rows besides.
    pub relabel_singles: bool,
    /// With `relabel_sample`: a transition that finished a skill takes every chain starting with it.
    pub relabel_handovers: bool,
    /// Pending higher-order rows keep the first skill's reward below ρ (its distance bonus).
    pub pending_bonus: bool,
    pub form: RewardForm,
    pub seed: u64,
    pub envs: usize,
    pub budget_env_steps: u64,
    pub hidden: usize,
    /// How the network sees the grid.
    pub view: View,
    /// Units of the object set encoder (`Spec::objects`; 0: none).
    pub objects: usize,
    /// Its layers per object (`Spec::object_layers`).
    pub object_layers: usize,
    /// Whether the first layer keeps the per-position encodings (`Spec::positions`).
    pub positions: bool,
    /// Whether the object set encoder reads the cells around the agent (`Spec::object_local`).
    pub object_local: bool,
    /// Whether the network sees the composite task's sketch and id (see `Spec::task_inputs`).
    pub task_inputs: bool,
    pub max_order: usize,
    pub batch: usize,
    pub lr: f64,
    /// A skill's reward above ρ is its success (the distance bonus pays less).
    pub rho: f64,
    /// Env steps per update.
    pub replay_frequency: u64,
    pub learn_start: u64,
    /// Env steps between target copies.
    pub target_update: u64,
    pub capacity: usize,
    /// ε: 1 until `learn_start`, then `epsilon_start` annealed to `epsilon` over
    /// `epsilon_decay_steps`.
    pub epsilon: f64,
    pub epsilon_start: f64,
    pub epsilon_decay_steps: u64,
    /// Apply a batch's new priorities only after the next batch is sampled, as the bus does
    /// (the learner asks for its next batch before training on this one).
    pub priority_lag: bool,
    /// The share of episodes that run their skill alone, the other chains that fit sharing the
    /// rest; negative: every chain that fits alike (the sampler's default).
    pub single_share: f64,
    /// The share of each batch drawn uniformly from the transitions where some skill succeeded
    /// (a reward above ρ), the rest by priority as usual (0: none).
    pub success_share: f64,
    /// Publish the weights to the acting policy every this many updates.
    pub publish_every: u64,
    /// Compose the network on `composite` at `check_order` every this many env steps.
    pub check_every: u64,
    pub composite: EnvConfig,
    pub check_order: usize,
    pub check_episodes: usize,
}

impl LocalConfig {
    /// The quick config's settings (`configs/placement.toml`) for these chains.
    pub fn placement(chains: Vec<Chain>, seed: u64, budget_env_steps: u64) -> Result<LocalConfig> {
        let task =
            |name: &str| Task::parse(sim::Domain::Placement, name).map_err(AgentError::Invalid);
        let mut env = EnvConfig::new(task("red")?);
        if let EnvConfig::Placement(c) = &mut env {
            c.curriculum = true;
        }
        let check_order = chains.iter().map(|c| c.skills().len()).max().unwrap_or(1);
        Ok(LocalConfig {
            env,
            tasks: vec![task("red")?, task("blue")?],
            chains,
            relabel_all: true,
            relabel_sample: 0,
            relabel_singles: false,
            relabel_handovers: false,
            pending_bonus: false,
            form: RewardForm::NextState,
            seed,
            envs: 16,
            budget_env_steps,
            hidden: 256,
            view: View::Grid,
            objects: 0,
            object_layers: 1,
            positions: true,
            object_local: false,
            task_inputs: true,
            max_order: 2,
            batch: 32,
            lr: 1e-4,
            rho: 0.0,
            replay_frequency: 4,
            learn_start: 20_000,
            target_update: 4000,
            capacity: 500_000,
            epsilon: 0.1,
            epsilon_start: 1.0,
            epsilon_decay_steps: 100_000,
            priority_lag: false,
            single_share: -1.0,
            success_share: 0.0,
            publish_every: 100,
            check_every: 25_000,
            composite: EnvConfig::new(task("both")?),
            check_order,
            check_episodes: 100,
        })
    }
}

impl LocalConfig {
    /// Crafting's skill stage (`configs/crafting.toml`): the six skill tasks with the distance
    /// bonus and ring placement, ρ = 0.5, checked on `composite` (a composite task).
    pub fn crafting(
        chains: Vec<Chain>,
        composite: &str,
        seed: u64,
        budget_env_steps: u64,
    ) -> Result<LocalConfig> {
        let task =
            |name: &str| Task::parse(sim::Domain::Crafting, name).map_err(AgentError::Invalid);
        let mut env = EnvConfig::new(task("wood")?);
        if let EnvConfig::Crafting(c) = &mut env {
            c.dist_bonus = true;
        }
        let tasks = sim::Domain::Crafting
            .skill_names()
            .iter()
            .map(|n| task(n))
            .collect::<Result<Vec<_>>>()?;
        let mut c = LocalConfig::placement(chains, seed, budget_env_steps)?;
        c.env = env;
        c.tasks = tasks;
        c.composite = EnvConfig::new(task(composite)?);
        c.rho = 0.5;
        Ok(c)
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
    mut on_check: impl FnMut(&LocalCheck, &crate::Params),
) -> Result<Learner> {
    let spec = Spec {
        task_inputs: c.task_inputs,
        ..Spec::new(&c.env, c.max_order, 8, c.hidden)?
            .with_view(c.view)
            .with_objects(c.objects)
            .with_object_layers(c.object_layers)
            .with_positions(c.positions)
            .with_object_local(c.object_local)
    };
    let mut lc = LearnerConfig {
        target_update: (c.target_update / c.replay_frequency).max(1),
        form: c.form,
        rho: c.rho,
        relabel_sample: c.relabel_sample,
        relabel_singles: c.relabel_singles,
        relabel_handovers: c.relabel_handovers,
        pending_bonus: c.pending_bonus,
        ..Default::default()
    };
    lc.adam.lr = c.lr;
    let mut learner = Learner::new(spec, lc, c.seed)?;
    // Both halves of a batch at once where a second core is free; the numbers are the same.
    learner.set_threads(crate::learner::SHARDS);
    let mut table: Table<Stored> = Table::new(ReplayConfig {
        capacity: c.capacity,
        alpha: 0.5,
        eps: 1e-6,
    });
    let mut rng = Rng::new(c.seed);
    let mut envs: Vec<Env> = (0..c.envs).map(|_| Env::new(&c.env, &mut rng)).collect();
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
        let single = Chain::single(g);
        if c.single_share >= 0.0 && ok.contains(&single) && ok.len() > 1 {
            if rng.unit_f64() < c.single_share {
                return Ok(single);
            }
            let others: Vec<Chain> = ok.iter().copied().filter(|ch| *ch != single).collect();
            return Ok(rng.choose(&others));
        }
        Ok(if ok.is_empty() {
            single
        } else {
            rng.choose(&ok)
        })
    };
    let mut chains = Vec::with_capacity(c.envs);
    for env in envs.iter_mut() {
        chains.push(pick(env, &mut rng)?);
    }
    let relabel: &[Chain] = if c.relabel_all { &c.chains } else { &[] };
    let mut policy = Policy::new(learner.online_copy()?, 0);
    let obs_len = c.env.obs_len();
    let mut obs = vec![vec![0u8; obs_len]; c.envs];
    let (mut actions, mut sampled) = (Vec::new(), Vec::new());
    let mut lagged: Vec<(usize, u64, f64)> = Vec::new();
    let (mut steps, mut next_check) = (0u64, c.check_every);
    while steps < c.budget_env_steps {
        for (env, o) in envs.iter().zip(obs.iter_mut()) {
            env.write_obs(o);
        }
        let epsilon = if steps < c.learn_start {
            1.0
        } else {
            let f = ((steps - c.learn_start) as f64 / c.epsilon_decay_steps.max(1) as f64).min(1.0);
            c.epsilon_start + (c.epsilon - c.epsilon_start) * f
        };
        let batch: Vec<(&[u8], Chain)> = obs
            .iter()
            .zip(&chains)
            .map(|(o, &ch)| (o.as_slice(), ch))
            .collect();
        policy.act(&batch, epsilon, &mut rng, &mut actions)?;
        for i in 0..c.envs {
            let r = envs[i].step(actions[i]);
            let mut next = vec![0u8; obs_len];
            envs[i].write_obs(&mut next);
            let mut rewards = [0f32; sim::MAX_SKILLS];
            for (x, &y) in rewards.iter_mut().zip(r.skill_rewards.iter()) {
                *x = y as f32;
            }
            let success = c.success_share > 0.0 && rewards.iter().any(|&r| r as f64 > c.rho);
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
            if steps >= c.learn_start && steps % c.replay_frequency == 0 {
                table.sample_mixed(c.batch, c.success_share, 0.4, &mut rng, &mut sampled);
                for (slot, key, td) in lagged.drain(..) {
                    table.update(slot, key, td);
                }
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
                    if c.priority_lag {
                        lagged.push((s.slot, s.key, td as f64));
                    } else {
                        table.update(s.slot, s.key, td as f64);
                    }
                }
                if learner.updates % c.publish_every == 0 {
                    policy = Policy::new(learner.online_copy()?, learner.updates);
                }
            }
            if r.done() {
                chains[i] = pick(&mut envs[i], &mut rng)?;
            }
        }
        if steps >= next_check || steps >= c.budget_env_steps {
            next_check += c.check_every;
            let params = learner.online();
            let composed = compose(
                &params,
                &c.composite,
                Order::N(c.check_order as u8),
                c.check_episodes,
                16,
                c.seed ^ 0xC4EC,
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
