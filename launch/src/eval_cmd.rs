//! `sos eval --run RUN`: per training arm, the greedy high-level DQN over the greedy skills on the
//! composite task (the paper's Table 1 figure: `hl_return_mean`, `hl_success`, per task), and
//! beside it the sketch-following composition of the skills at every chain order their network
//! takes (`sketch_success` at the arm's own order, `by_order`).

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use config::RunConfig;
use serde::Serialize;
use sim::oracle::Order;

use crate::runs::{run_dir, write_atomic};

/// The high-level DQN's figures on one composite task.
#[derive(Serialize, Clone, Copy)]
pub struct TaskReport {
    pub hl_return_mean: f64,
    pub hl_return_se: f64,
    pub hl_success: f64,
    pub hl_steps_mean: f64,
    pub episodes: usize,
}

#[derive(Serialize)]
pub struct ArmReport {
    /// The greedy high-level DQN over the greedy skills (Table 1): mean return, its standard
    /// error and success over the episodes (None before the high-level stage has a checkpoint).
    pub hl_return_mean: Option<f64>,
    pub hl_return_se: Option<f64>,
    pub hl_success: Option<f64>,
    pub per_task: BTreeMap<String, TaskReport>,
    /// The high-level stage's env steps and updates, and its checks (the return against env steps).
    pub high_env_steps: u64,
    pub high_updates: u64,
    pub high_checks: Vec<crate::checks::Check>,
    /// The skills: "learned" or "oracle".
    pub skills: String,
    /// The sketch follower's composition at the arm's own order (= `success`).
    pub sketch_success: f64,
    /// At the arm's own order (first order: 1; SOS: its longest chain), by the sketch follower.
    pub success: f64,
    pub return_mean: f64,
    pub return_se: f64,
    pub order: usize,
    pub env_steps: u64,
    pub updates: u64,
    pub by_order: BTreeMap<String, agent::eval::Composed>,
    /// The env steps of the first composed check during training that reached 0.9 (at the
    /// arm's own order), if any did.
    pub first_env_steps_at_0_9: Option<u64>,
    /// The composed checks during training (`train.check_every_env_steps`).
    pub checks: Vec<crate::checks::Check>,
}

/// The exact oracle's sketch-following composition at order `n` (oracle skills' reference).
fn oracle_composition(env: &sim::EnvConfig, n: usize, episodes: usize, seed: u64) -> agent::eval::Composed {
    let source = sim::oracle::EvalSource::Random { config: env.clone(), tasks: vec![env.task()] };
    let r = sim::oracle::evaluate(&source, &[Order::N(n as u8)], episodes as u64, seed, 1).remove(0);
    agent::eval::Composed { episodes: episodes.max(1), success: r.all.success_rate(), return_mean: r.all.return_mean(), return_se: r.all.return_se(), steps_mean: r.all.steps_mean() }
}

#[derive(Serialize)]
pub struct EvalReport {
    pub run: String,
    pub task: String,
    pub episodes: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_order: Option<ArmReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sos: Option<ArmReport>,
    /// Env steps of all arms together.
    pub env_steps: u64,
}

pub fn eval(run: &str, episodes: Option<usize>, json: bool) -> Result<()> {
    let dir = run_dir(run);
    let path = dir.join("config.toml");
    if !path.exists() {
        bail!("no run named '{run}' here ({} is missing)", path.display());
    }
    let config = RunConfig::load(&path, &[])?;
    if config.train.arms.is_empty() {
        bail!("run '{run}' has no training arms ([train] arms in its config)");
    }
    let episodes = episodes.unwrap_or(config.train.eval_episodes).max(1);
    let task = crate::train::eval_tasks(&config)?[0];
    let env_config = crate::train::composite_env(&config)?;
    let mut report = EvalReport { run: run.into(), task: task.name().into(), episodes, first_order: None, sos: None, env_steps: 0 };
    let oracle_skills = config.train.skills == "oracle";
    let seed = config.run.seed ^ 0xE7A1;
    for arm in &config.train.arms {
        let arm_config = crate::train::arm_config(&config, arm, &dir)?;
        let spec = crate::train::node_spec(&arm_config)?;
        let own_order = crate::train::own_order(&arm_config)?;
        let mut by_order = BTreeMap::new();
        let (mut skills, mut env_steps, mut updates) = (None, 0, 0);
        if oracle_skills {
            for n in 1..=own_order {
                by_order.insert(n.to_string(), oracle_composition(&env_config, n, episodes, seed));
            }
        } else {
            let learner_dir = dir.join(arm).join("learner");
            let (params, meta) = agent::learner::load_policy_with_meta(&learner_dir, &spec).with_context(|| format!("arm {arm}: no checkpoint to evaluate (train it with `sos run`)"))?;
            env_steps = meta.extra["env_steps"].as_u64().unwrap_or(0);
            updates = meta.updates;
            for n in 1..=spec.max_order {
                by_order.insert(n.to_string(), agent::eval::compose(&params, &env_config, Order::N(n as u8), episodes, 16, seed)?);
            }
            skills = Some(params);
        }
        let own = by_order[&own_order.to_string()];
        let checks = crate::checks::read(&dir.join(arm));
        let first_env_steps_at_0_9 = crate::checks::first_reaching(&checks, 0.9);
        let high = crate::train::high_config(&config, arm, &dir)?;
        let high_dir = dir.join(arm).join("high_learner");
        let (mut hl, mut per_task, mut high_env_steps, mut high_updates) = (None, BTreeMap::new(), 0, 0);
        if !agent::learner::list_checkpoints(&high_dir).is_empty() {
            let (params, meta) = agent::learner::load_policy_with_meta(&high_dir, &crate::train::high_spec(&high)?).with_context(|| format!("arm {arm}: the high-level checkpoint in {}", high_dir.display()))?;
            high_env_steps = meta.extra["env_steps"].as_u64().unwrap_or(0);
            high_updates = meta.updates;
            let chains = crate::checks::arm_chain_list(&high)?;
            let rule = agent::eval::ChainRule { rho: high.executor.rho, step_limit: high.executor.skill_step_limit };
            let with = skills.as_ref().map_or(agent::eval::Skills::Oracle, agent::eval::Skills::Learned);
            let r = agent::eval::compose_high(with, &params, &chains, &env_config, rule, episodes, 16, seed)?;
            per_task.insert(task.name().to_string(), TaskReport { hl_return_mean: r.return_mean, hl_return_se: r.return_se, hl_success: r.success, hl_steps_mean: r.steps_mean, episodes: r.episodes });
            hl = Some(r);
        }
        let high_checks = crate::checks::read(&crate::checks::high_dir(&dir.join(arm)));
        let arm_report = ArmReport {
            hl_return_mean: hl.map(|r| r.return_mean),
            hl_return_se: hl.map(|r| r.return_se),
            hl_success: hl.map(|r| r.success),
            per_task,
            high_env_steps,
            high_updates,
            high_checks,
            skills: config.train.skills.clone(),
            sketch_success: own.success,
            success: own.success,
            return_mean: own.return_mean,
            return_se: own.return_se,
            order: own_order,
            env_steps,
            updates,
            by_order,
            first_env_steps_at_0_9,
            checks,
        };
        report.env_steps += env_steps + high_env_steps;
        match arm.as_str() {
            "first_order" => report.first_order = Some(arm_report),
            _ => report.sos = Some(arm_report),
        }
    }
    let text = serde_json::to_string_pretty(&report)?;
    write_atomic(&dir.join("eval.json"), &text)?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!("run {run}: the high-level DQN over the {} skills on '{}' (Table 1), {episodes} episodes per row", config.train.skills, report.task);
    println!("{:<12} {:>9} {:>16} {:>12} {:>8}", "skills", "success", "return", "env steps", "updates");
    for (name, arm) in [("first_order", &report.first_order), ("sos", &report.sos)] {
        let Some(a) = arm else { continue };
        match (a.hl_success, a.hl_return_mean, a.hl_return_se) {
            (Some(s), Some(r), Some(se)) => println!("{:<12} {:>9.3} {:>9.3} ± {:.3} {:>12} {:>8}", name, s, r, se, a.high_env_steps, a.high_updates),
            _ => println!("{name:<12} (no high-level checkpoint: the high-level stage has not run)"),
        }
    }
    for (name, arm) in [("first_order", &report.first_order), ("sos", &report.sos)] {
        let Some(a) = arm else { continue };
        if a.high_checks.is_empty() {
            continue;
        }
        let curve: Vec<String> = a.high_checks.iter().map(|c| format!("{}k {:.2}", c.env_steps / 1000, c.return_mean)).collect();
        println!("{name} high-level return during training ({} episodes each): {}", a.high_checks[0].episodes, curve.join(", "));
    }
    println!("the {} skills composed by the sketch follower:", config.train.skills);
    println!("{:<12} {:>6} {:>9} {:>16} {:>10} {:>8}", "skills", "order", "success", "return", "env steps", "updates");
    for (name, arm) in [("first_order", &report.first_order), ("sos", &report.sos)] {
        let Some(a) = arm else { continue };
        for (order, r) in &a.by_order {
            let mark = if *order == a.order.to_string() { "*" } else { " " };
            println!("{:<12} {:>5}{mark} {:>9.3} {:>9.3} ± {:.3} {:>10} {:>8}", name, order, r.success, r.return_mean, r.return_se, a.env_steps, a.updates);
        }
    }
    for (name, arm) in [("first_order", &report.first_order), ("sos", &report.sos)] {
        let Some(a) = arm else { continue };
        if a.checks.is_empty() {
            continue;
        }
        let curve: Vec<String> = a.checks.iter().map(|c| format!("{}k {:.2}", c.env_steps / 1000, c.success)).collect();
        let first = a.first_env_steps_at_0_9.map_or("never reached 0.90".to_string(), |s| format!("first ≥ 0.90 at {s} env steps"));
        println!("{name} composed during training (order {}, {} episodes each): {first}; {}", a.order, a.checks[0].episodes, curve.join(", "));
    }
    println!("(* the arm's own order; written to {})", dir.join("eval.json").display());
    Ok(())
}
