//! Training runs: a config with `[train] arms` trains each arm in two stages, one node set
//! each: (1) skill pre-training with the arm's chain set, (2) the high-level DQN over the arm's
//! chains on the composite task, with the arm's skills frozen (greedy from their checkpoint, or
//! the exact oracle with `train.skills = "oracle"`, which skips stage 1). Then `sos eval`.

use std::path::Path;

use anyhow::{bail, Result};
use config::RunConfig;
use sim::{EnvConfig, Task};

/// The chain set of an arm: the configured one, or by default every single skill (first
/// order) plus, for SOS, every consecutive pair of the composite tasks' sketches.
pub fn arm_chains(config: &RunConfig, arm: &str) -> Result<Vec<String>> {
    let domain = config.env.domain().map_err(anyhow::Error::msg)?;
    let names = domain.skill_names();
    let (given, pairs) = match arm {
        "first_order" => (&config.train.first_order_chains, false),
        "sos" => (&config.train.sos_chains, true),
        a => bail!("train.arms: unknown arm '{a}' (first_order, sos)"),
    };
    if !given.is_empty() {
        return Ok(given.clone());
    }
    let mut chains: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    let mut add = |a: usize, b: usize| {
        let c = format!("{}>{}", names[a], names[b]);
        if a != b && !chains.contains(&c) {
            chains.push(c);
        }
    };
    if pairs && config.train.sos_pairs == "all" {
        for a in 0..names.len() {
            for b in 0..names.len() {
                add(a, b);
            }
        }
    } else if pairs {
        for task in eval_tasks(config)? {
            for w in task.sketch().windows(2) {
                add(w[0].index(), w[1].index());
            }
        }
    }
    Ok(chains)
}

/// The composite tasks the skills are composed on: `train.eval_task` (one task or a comma
/// list), or every composite task of the domain (Crafting's 8).
pub fn eval_tasks(config: &RunConfig) -> Result<Vec<Task>> {
    let domain = config.env.domain().map_err(anyhow::Error::msg)?;
    if config.train.eval_task.is_empty() {
        return Ok(Task::composite_tasks(domain));
    }
    config.train.eval_task.split(',').map(|n| Task::parse(domain, n.trim()).map_err(|e| anyhow::anyhow!("train.eval_task: {e}"))).collect()
}

/// The node set of one arm: skill tasks, the sampler over the arm's chains, the learned
/// executor, and the replay server and learner, keeping their files in `<run dir>/<arm>`.
pub fn arm_config(config: &RunConfig, arm: &str, run_dir: &Path) -> Result<RunConfig> {
    let mut c = config.clone();
    c.train = Default::default();
    c.env.task = "skills".into();
    c.planner.kind = "sampler".into();
    c.planner.chains = arm_chains(config, arm)?;
    c.executor.backend = "learned".into();
    c.executor.checkpoint.clear();
    c.learner.enabled = true;
    let dir = std::env::current_dir()?.join(run_dir).join(arm);
    c.run.state_dir = dir.display().to_string();
    c.validate().map_err(|e| anyhow::anyhow!("arm {arm}: {e}"))?;
    Ok(c)
}

/// One stage of an arm's training.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    Skills,
    High,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Skills => "skills",
            Stage::High => "high level",
        }
    }

    pub fn high(self) -> bool {
        self == Stage::High
    }

    /// The learner node whose `finished.json` marks the stage done.
    pub fn learner_node(self) -> &'static str {
        match self {
            Stage::Skills => "learner",
            Stage::High => "high_learner",
        }
    }
}

/// The stages every arm of `config` runs, in order.
pub fn stages(config: &RunConfig) -> Vec<Stage> {
    let mut v = Vec::new();
    if config.train.skills != "oracle" {
        v.push(Stage::Skills);
    }
    if config.high.budget_env_steps > 0 {
        v.push(Stage::High);
    }
    v
}

pub fn stage_config(config: &RunConfig, arm: &str, stage: Stage, run_dir: &Path) -> Result<RunConfig> {
    match stage {
        Stage::Skills => arm_config(config, arm, run_dir),
        Stage::High => high_config(config, arm, run_dir),
    }
}

/// The high-level stage's node set: the composite task, the dqn planner over the arm's chains
/// with the high-level learner, and the arm's skills frozen: the greedy learned executor from
/// the arm's newest checkpoint, or the oracle.
pub fn high_config(config: &RunConfig, arm: &str, run_dir: &Path) -> Result<RunConfig> {
    let skills = arm_config(config, arm, run_dir)?;
    let mut c = skills.clone();
    c.env.task = eval_tasks(config)?.iter().map(|t| t.name()).collect::<Vec<_>>().join(",");
    (c.env.curriculum, c.env.dist_bonus) = (false, false);
    c.planner.kind = "dqn".into();
    c.planner.checkpoint.clear();
    let e = &mut c.executor;
    if config.train.skills == "oracle" {
        e.backend = "oracle".into();
    } else {
        e.checkpoint = std::path::Path::new(&skills.run.state_dir).join("learner").display().to_string();
    }
    (e.epsilon, e.epsilon_start, e.epsilon_decay_steps, e.warmup_random) = (0.0, 0.0, 0, false);
    c.learner.enabled = false;
    c.high.enabled = true;
    c.validate().map_err(|e| anyhow::anyhow!("arm {arm}, high level: {e}"))?;
    Ok(c)
}

/// The environments the skills are composed in, one per eval task, without the curriculum or
/// the distance bonus (skill pre-training's options).
pub fn composite_envs(config: &RunConfig) -> Result<Vec<EnvConfig>> {
    let mut env = config.env.env_config().map_err(anyhow::Error::msg)?;
    match &mut env {
        EnvConfig::Placement(c) => c.curriculum = false,
        EnvConfig::Crafting(c) => c.dist_bonus = false,
    }
    eval_tasks(config)?
        .into_iter()
        .map(|t| {
            let mut e = env.clone();
            e.set_task(t).map_err(anyhow::Error::msg)?;
            Ok(e)
        })
        .collect()
}

/// The chain order an arm trains for: its longest chain (first order: 1; SOS: 2).
pub fn own_order(arm_config: &RunConfig) -> Result<usize> {
    Ok(arm_config.chain_set(&arm_config.planner.chains).map_err(anyhow::Error::msg)?.iter().map(Vec::len).max().unwrap_or(1))
}

/// The high-level network of a node set (its dqn planner's chains).
pub fn high_spec(config: &RunConfig) -> Result<agent::Spec> {
    config.high_spec().map_err(anyhow::Error::msg)
}

/// The network of a node set's learner.
pub fn node_spec(config: &RunConfig) -> Result<agent::Spec> {
    config.skills_spec().map_err(anyhow::Error::msg)
}
