//! `sos eval --run RUN`: composes the learned skills of each training arm on the composite task
//! with the sketch-following high-level policy, at every chain order the arm's network takes.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use config::RunConfig;
use serde::Serialize;
use sim::oracle::Order;

use crate::runs::{run_dir, write_atomic};

#[derive(Serialize)]
pub struct ArmReport {
    /// At the arm's own order (first order: 1; SOS: its longest chain).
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
    for arm in &config.train.arms {
        let arm_config = crate::train::arm_config(&config, arm, &dir)?;
        let spec = crate::train::node_spec(&arm_config)?;
        let learner_dir = dir.join(arm).join("learner");
        let (params, meta) = agent::learner::load_policy_with_meta(&learner_dir, &spec).with_context(|| format!("arm {arm}: no checkpoint to evaluate (train it with `sos run`)"))?;
        let env_steps = meta.extra["env_steps"].as_u64().unwrap_or(0);
        let updates = meta.updates;
        let own_order = crate::train::own_order(&arm_config)?;
        let mut by_order = BTreeMap::new();
        for n in 1..=spec.max_order {
            let r = agent::eval::compose(&params, &env_config, Order::N(n as u8), episodes, 16, config.run.seed ^ 0xE7A1)?;
            by_order.insert(n.to_string(), r);
        }
        let own = by_order[&own_order.to_string()];
        let checks = crate::checks::read(&dir.join(arm));
        let first_env_steps_at_0_9 = crate::checks::first_reaching(&checks, 0.9);
        let arm_report = ArmReport { success: own.success, return_mean: own.return_mean, return_se: own.return_se, order: own_order, env_steps, updates, by_order, first_env_steps_at_0_9, checks };
        report.env_steps += env_steps;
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
    println!("run {run}: learned skills composed on '{}' by the sketch follower, {episodes} episodes per row", report.task);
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
