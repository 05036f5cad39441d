//! Training runs: a config with `[train] arms` trains one node set per arm in turn (skill
//! pre-training with the arm's chain set), then composes the learned skills (`sos eval`).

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
    if pairs {
        for task in eval_tasks(config)? {
            for w in task.sketch().windows(2) {
                let c = format!("{}>{}", names[w[0].index()], names[w[1].index()]);
                if w[0] != w[1] && !chains.contains(&c) {
                    chains.push(c);
                }
            }
        }
    }
    Ok(chains)
}

/// The composite tasks the skills are composed on.
pub fn eval_tasks(config: &RunConfig) -> Result<Vec<Task>> {
    let domain = config.env.domain().map_err(anyhow::Error::msg)?;
    if config.train.eval_task.is_empty() {
        Ok(Task::composite_tasks(domain).into_iter().take(1).collect())
    } else {
        Ok(vec![Task::parse(domain, &config.train.eval_task).map_err(anyhow::Error::msg)?])
    }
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

/// The environment the skills are composed in: the first eval task, without the curriculum.
pub fn composite_env(config: &RunConfig) -> Result<EnvConfig> {
    let mut env = config.env.env_config().map_err(anyhow::Error::msg)?;
    env.set_task(eval_tasks(config)?[0]).map_err(anyhow::Error::msg)?;
    if let EnvConfig::Placement(c) = &mut env {
        c.curriculum = false;
    }
    Ok(env)
}

/// The chain order an arm trains for: its longest chain (first order: 1; SOS: 2).
pub fn own_order(arm_config: &RunConfig) -> Result<usize> {
    Ok(arm_config.chain_set(&arm_config.planner.chains).map_err(anyhow::Error::msg)?.iter().map(Vec::len).max().unwrap_or(1))
}

/// The network of a node set's learner.
pub fn node_spec(config: &RunConfig) -> Result<agent::Spec> {
    let env = config.env.env_config().map_err(anyhow::Error::msg)?;
    let l = &config.learner;
    Ok(agent::Spec::new(&env, l.max_order, l.embed, l.hidden)?)
}
