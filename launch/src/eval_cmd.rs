//! `sos eval --run RUN`: per training arm, the greedy high-level DQN over the greedy skills on the
//! composite task (the paper's Table 1 figure: `hl_return_mean`, `hl_success`, per task), and
//! beside it the sketch-following composition of the skills at every chain order their network
//! takes (`sketch_success` at the arm's own order, `by_order`).

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use config::{Arm, RunConfig, SkillSource};
use serde::Serialize;
use sim::oracle::Order;

use crate::runs::{run_dir, write_atomic};

/// One composite task's figures: the high-level DQN's (None before the high-level stage has a
/// checkpoint), and for reference the sketch follower over the same skills and over the exact
/// oracle skills, both at the arm's own order.
#[derive(Serialize, Clone, Copy)]
pub struct TaskReport {
    pub hl_return_mean: Option<f64>,
    pub hl_return_se: Option<f64>,
    pub hl_success: Option<f64>,
    pub hl_steps_mean: Option<f64>,
    pub episodes: usize,
    pub sketch_return_mean: f64,
    pub sketch_success: f64,
    pub oracle_sketch_return_mean: f64,
    pub oracle_sketch_success: f64,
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
    pub high_checks: Vec<crate::training::checks::Check>,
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
    pub checks: Vec<crate::training::checks::Check>,
}

/// The exact oracle's sketch-following composition at order `n` (oracle skills' reference).
fn oracle_composition(
    env: &sim::EnvConfig,
    n: usize,
    episodes: usize,
    seed: u64,
) -> agent::eval::Composed {
    let source = sim::oracle::EvalSource::Random {
        config: *env,
        tasks: vec![env.task()],
    };
    let r =
        sim::oracle::evaluate(&source, &[Order::N(n as u8)], episodes as u64, seed, 1).remove(0);
    agent::eval::Composed {
        episodes: episodes.max(1),
        success: r.all.success_rate(),
        return_mean: r.all.return_mean(),
        return_se: r.all.return_se(),
        steps_mean: r.all.steps_mean(),
    }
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
    #[serde(skip_serializing_if = "Option::is_none")]
    pub third_order: Option<ArmReport>,
    /// Env steps of all arms together.
    pub env_steps: u64,
    /// The commit of the `sos` that evaluated (and, in an experiment, trained) the run.
    pub code_version: String,
    /// `--set` settings over the run's config for this evaluation (then written to
    /// `eval.<settings>.json`, leaving the run's `eval.json` as it was).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub settings: Vec<String>,
}

impl EvalReport {
    /// The arms trained, in table order.
    fn arms(&self) -> Vec<(&'static str, &Option<ArmReport>)> {
        [
            (Arm::FirstOrder.name(), &self.first_order),
            (Arm::Sos.name(), &self.sos),
            (Arm::ThirdOrder.name(), &self.third_order),
        ]
        .into_iter()
        .filter(|(_, a)| a.is_some())
        .collect()
    }
}

/// Evaluates run `run`; `set`: section.key=value settings over its config (e.g.
/// executor.skill_step_limit=100), which send the report to `eval.<settings>.json`.
pub fn eval(run: &str, episodes: Option<usize>, json: bool, set: &[String]) -> Result<()> {
    let dir = run_dir(run);
    let path = dir.join("config.toml");
    if !path.exists() {
        bail!("no run named '{run}' here ({} is missing)", path.display());
    }
    let overrides = config::parse_overrides(set, None).map_err(anyhow::Error::msg)?;
    let config = RunConfig::load(&path, &overrides)?;
    let out_name = if set.is_empty() {
        "eval.json".to_string()
    } else {
        format!("eval.{}.json", set.join(",").replace(['/', ' '], "_"))
    };
    if config.train.arms().is_empty() {
        bail!("run '{run}' has no training arms ([train] arms in its config)");
    }
    if episodes == Some(0) {
        anyhow::bail!("--episodes must be at least 1");
    }
    let episodes = episodes.unwrap_or(config.train.eval_episodes).max(1);
    let tasks = crate::training::train::eval_tasks(&config)?;
    let envs = crate::training::train::composite_envs(&config)?;
    let names: Vec<&str> = tasks.iter().map(|t| t.name()).collect();
    let mut report = EvalReport {
        run: run.into(),
        task: names.join(","),
        episodes,
        first_order: None,
        sos: None,
        third_order: None,
        env_steps: 0,
        code_version: env!("SOS_CODE_VERSION").into(),
        settings: set.to_vec(),
    };
    let oracle_skills = config.train.skills == SkillSource::Oracle;
    let seed = config.run.seed ^ 0xE7A1;
    for &arm in config.train.arms() {
        let arm_config = crate::training::train::arm_config(&config, arm, &dir)?;
        let spec = crate::training::train::node_spec(&arm_config)?;
        let own_order = crate::training::train::own_order(&arm_config)?;
        // The chains the arm's skills learned: the sketch follower runs no other.
        let trained: Vec<agent::Chain> = arm_config
            .chain_set(&arm_config.planner.chains)
            .map_err(anyhow::Error::msg)?
            .iter()
            .filter_map(|c| agent::Chain::new(c))
            .collect();
        // Per order, per task: the sketch follower over the arm's skills.
        let mut by_order_task: BTreeMap<usize, Vec<agent::eval::Composed>> = BTreeMap::new();
        let (mut skills, mut env_steps, mut updates) = (None, 0, 0);
        let oracle_own: Vec<agent::eval::Composed> = envs
            .iter()
            .map(|e| oracle_composition(e, own_order, episodes, seed))
            .collect();
        if oracle_skills {
            for n in 1..=own_order {
                by_order_task.insert(
                    n,
                    if n == own_order {
                        oracle_own.clone()
                    } else {
                        envs.iter()
                            .map(|e| oracle_composition(e, n, episodes, seed))
                            .collect()
                    },
                );
            }
        } else {
            let learner_dir = dir.join(arm.name()).join("learner");
            let (params, meta) = agent::learner::load_policy_with_meta(&learner_dir, &spec)
                .with_context(|| {
                    format!("arm {arm}: no checkpoint to evaluate (train it with `sos run`)")
                })?;
            env_steps = meta.extra["env_steps"].as_u64().unwrap_or(0);
            updates = meta.updates;
            for n in 1..=spec.max_order {
                let parts = envs
                    .iter()
                    .map(|e| {
                        agent::eval::compose_trained(
                            &params,
                            e,
                            Order::N(n as u8),
                            &trained,
                            episodes,
                            16,
                            seed,
                        )
                    })
                    .collect::<agent::Result<Vec<_>>>()?;
                by_order_task.insert(n, parts);
            }
            skills = Some(params);
        }
        let by_order: BTreeMap<String, agent::eval::Composed> = by_order_task
            .iter()
            .map(|(n, parts)| (n.to_string(), agent::eval::Composed::mean_over(parts)))
            .collect();
        let own = by_order[&own_order.to_string()];
        let sketch_own = &by_order_task[&own_order];
        let checks = crate::training::checks::read(&dir.join(arm.name()));
        let first_env_steps_at_0_9 = crate::training::checks::first_reaching(&checks, 0.9);
        let high = crate::training::train::high_config(&config, arm, &dir)?;
        let high_dir = dir.join(arm.name()).join("high_learner");
        let (mut hl, mut high_env_steps, mut high_updates) = (None, 0, 0);
        let mut hl_parts: Vec<Option<agent::eval::Composed>> = vec![None; envs.len()];
        if !agent::learner::list_checkpoints(&high_dir).is_empty() {
            let (params, meta) = agent::learner::load_policy_with_meta(
                &high_dir,
                &crate::training::train::high_spec(&high)?,
            )
            .with_context(|| {
                format!(
                    "arm {arm}: the high-level checkpoint in {}",
                    high_dir.display()
                )
            })?;
            high_env_steps = meta.extra["env_steps"].as_u64().unwrap_or(0);
            high_updates = meta.updates;
            let actions = crate::training::checks::high_actions(&high)?;
            let rule = agent::eval::ChainRule {
                rho: high.executor.rho,
                step_limit: high.executor.skill_step_limit,
            };
            let with = skills
                .as_ref()
                .map_or(agent::eval::Skills::Oracle, agent::eval::Skills::Learned);
            let mut parts = Vec::with_capacity(envs.len());
            for (e, slot) in envs.iter().zip(hl_parts.iter_mut()) {
                let r = agent::eval::compose_high(
                    with, &params, &actions, e, rule, episodes, 16, seed,
                )?;
                *slot = Some(r);
                parts.push(r);
            }
            hl = Some(agent::eval::Composed::mean_over(&parts));
        }
        let per_task: BTreeMap<String, TaskReport> = names
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let h = hl_parts[i];
                let report = TaskReport {
                    hl_return_mean: h.map(|r| r.return_mean),
                    hl_return_se: h.map(|r| r.return_se),
                    hl_success: h.map(|r| r.success),
                    hl_steps_mean: h.map(|r| r.steps_mean),
                    episodes,
                    sketch_return_mean: sketch_own[i].return_mean,
                    sketch_success: sketch_own[i].success,
                    oracle_sketch_return_mean: oracle_own[i].return_mean,
                    oracle_sketch_success: oracle_own[i].success,
                };
                (name.to_string(), report)
            })
            .collect();
        let high_checks = crate::training::checks::read(&crate::training::checks::high_dir(
            &dir.join(arm.name()),
        ));
        let arm_report = ArmReport {
            hl_return_mean: hl.map(|r| r.return_mean),
            hl_return_se: hl.map(|r| r.return_se),
            hl_success: hl.map(|r| r.success),
            per_task,
            high_env_steps,
            high_updates,
            high_checks,
            skills: config.train.skills.name().to_string(),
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
        *match arm {
            Arm::FirstOrder => &mut report.first_order,
            Arm::Sos => &mut report.sos,
            Arm::ThirdOrder => &mut report.third_order,
        } = Some(arm_report);
    }
    let text = serde_json::to_string_pretty(&report)?;
    write_atomic(&dir.join(&out_name), &text)?;
    if json {
        out!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    let over = if names.len() > 1 {
        format!("the mean over {} tasks", names.len())
    } else {
        format!("'{}'", report.task)
    };
    out!("run {run}: the high-level DQN over the {} skills on {over} (Table 1), {episodes} episodes per task", config.train.skills);
    if !set.is_empty() {
        out!("with {} over the run's config", set.join(", "));
    }
    out!(
        "{:<12} {:>9} {:>16} {:>12} {:>8}",
        "skills",
        "success",
        "return",
        "env steps",
        "updates"
    );
    for (name, arm) in report.arms() {
        let Some(a) = arm else { continue };
        match (a.hl_success, a.hl_return_mean, a.hl_return_se) {
            (Some(s), Some(r), Some(se)) => out!(
                "{:<12} {:>9.3} {:>9.3} ± {:.3} {:>12} {:>8}",
                name,
                s,
                r,
                se,
                a.high_env_steps,
                a.high_updates
            ),
            _ => out!("{name:<12} (no high-level checkpoint: the high-level stage has not run)"),
        }
    }
    if names.len() > 1 {
        out!("per task: high-level return (success, steps) | the sketch follower over the same skills | over the oracle skills");
        for name in &names {
            let cell = |arm: &Option<ArmReport>| -> String {
                let Some(t) = arm.as_ref().and_then(|a| a.per_task.get(*name)) else {
                    return String::new();
                };
                let hl = match (t.hl_return_mean, t.hl_success, t.hl_steps_mean) {
                    (Some(r), Some(s), Some(n)) => format!("{r:.3} ({s:.2}, {n:.1})"),
                    _ => "-".into(),
                };
                format!(
                    "{hl:>20} | {:.3} | {:.3}",
                    t.sketch_return_mean, t.oracle_sketch_return_mean
                )
            };
            let cells: Vec<String> = report
                .arms()
                .into_iter()
                .map(|(arm, a)| format!("{arm} {}", cell(a)))
                .collect();
            out!("  {name:<9} {}", cells.join("   "));
        }
    }
    for (name, arm) in report.arms() {
        let Some(a) = arm else { continue };
        if a.high_checks.is_empty() {
            continue;
        }
        let curve: Vec<String> = a
            .high_checks
            .iter()
            .map(|c| format!("{}k {:.2}", c.env_steps / 1000, c.return_mean))
            .collect();
        out!(
            "{name} high-level return during training ({} episodes each): {}",
            a.high_checks[0].episodes,
            curve.join(", ")
        );
    }
    out!(
        "the {} skills composed by the sketch follower:",
        config.train.skills
    );
    out!(
        "{:<12} {:>6} {:>9} {:>16} {:>10} {:>8}",
        "skills",
        "order",
        "success",
        "return",
        "env steps",
        "updates"
    );
    for (name, arm) in report.arms() {
        let Some(a) = arm else { continue };
        for (order, r) in &a.by_order {
            let mark = if *order == a.order.to_string() {
                "*"
            } else {
                " "
            };
            out!(
                "{:<12} {:>5}{mark} {:>9.3} {:>9.3} ± {:.3} {:>10} {:>8}",
                name,
                order,
                r.success,
                r.return_mean,
                r.return_se,
                a.env_steps,
                a.updates
            );
        }
    }
    for (name, arm) in report.arms() {
        let Some(a) = arm else { continue };
        if a.checks.is_empty() {
            continue;
        }
        let curve: Vec<String> = a
            .checks
            .iter()
            .map(|c| format!("{}k {:.2}", c.env_steps / 1000, c.success))
            .collect();
        let first = a
            .first_env_steps_at_0_9
            .map_or("never reached 0.90".to_string(), |s| {
                format!("first ≥ 0.90 at {s} env steps")
            });
        out!(
            "{name} composed during training (order {}, {} episodes each): {first}; {}",
            a.order,
            a.checks[0].episodes,
            curve.join(", ")
        );
    }
    out!(
        "(* the arm's own order; written to {})",
        dir.join(&out_name).display()
    );
    Ok(())
}
