//! `sos train-high CONFIG --arm ARM --skills RUN`: a training config's high-level stage,
//! trained in one process over the frozen skills of a finished run's arm (or the exact oracle's,
//! with `train.skills = "oracle"`), by `inprocess::high`. It runs what the bus's stage runs
//! (the same network, actions, chain rule, ε schedule, table and updates) in one deterministic
//! loop, so two settings of `[high]` compare on the same episodes; on the bus two runs of one
//! setting differ by their processes' interleaving. Prints every check and the final
//! evaluation per task; `--out` also writes them as JSON lines.

use agent::RunSetup;
use std::io::Write;

use anyhow::{Context, Result};
use config::{Arm, RunConfig, SkillSource};

use crate::cli::TrainHighArgs;

pub fn run(a: &TrainHighArgs) -> Result<()> {
    let overrides = config::parse_overrides(&a.set, None).map_err(anyhow::Error::msg)?;
    let config = RunConfig::load(&a.config, &overrides)?;
    if !config.train.arms().contains(&a.arm) {
        anyhow::bail!(
            "{}: arm {} is not among train.arms",
            a.config.display(),
            a.arm
        );
    }
    if a.checked.is_some() && config.train.skills == SkillSource::Oracle {
        anyhow::bail!(
            "{}: --checked composes a run's checked skills, but train.skills is \"oracle\"",
            a.config.display()
        );
    }
    let run_dir = crate::runs::run_dir(&a.skills);
    let high = crate::training::train::high_config(&config, a.arm, &run_dir)?;
    let c = local_config(&config, &high, a.arm)?;
    let params;
    let skills = if config.train.skills == SkillSource::Oracle {
        agent::eval::Skills::Oracle
    } else {
        let arm_config = crate::training::train::arm_config(&config, a.arm, &run_dir)?;
        let arm_dir = std::path::Path::new(&arm_config.run.state_dir);
        let dir = match a.checked {
            Some(n) => {
                let (at, dir) = crate::training::checks::checked_at_or_past(arm_dir, n)
                    .with_context(|| format!("arm {}: the skills of run '{}'", a.arm, a.skills))?;
                say!(
                    "[sos] the skills checked at {at} env steps ({})",
                    dir.display()
                );
                dir
            }
            None => arm_dir.join("learner"),
        };
        params =
            agent::learner::load_policy(&dir, &crate::training::train::node_spec(&arm_config)?)
                .with_context(|| {
                    format!(
                        "arm {}: the skills of run '{}' ({})",
                        a.arm,
                        a.skills,
                        dir.display()
                    )
                })?;
        agent::eval::Skills::Learned(&params)
    };
    let mut out = match &a.out {
        Some(p) => {
            Some(std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?)
        }
        None => None,
    };
    let names: Vec<&str> = c.tasks.iter().map(|t| t.name()).collect();
    say!(
        "[sos] high level of arm {} over {} for {} env steps, in one process ({} actions, batch {}, an update every {} env steps)",
        a.arm,
        if matches!(skills, agent::eval::Skills::Oracle) { "the oracle skills".to_string() } else { format!("run {}'s skills", a.skills) },
        c.budget_env_steps,
        c.actions.len(),
        c.batch,
        c.replay_frequency
    );
    let started = std::time::Instant::now();
    let mut write_err = None;
    let learner = inprocess::high::train_high(&c, skills, |k, _| {
        let per: Vec<String> = names
            .iter()
            .zip(&k.per_task)
            .map(|(n, p)| format!("{n} {:.2}", p.return_mean))
            .collect();
        say!(
            "[sos] {:>8} env steps, {:>7} updates, {:.0} s: return {:.3} (success {:.2}) | {}",
            k.env_steps,
            k.updates,
            started.elapsed().as_secs_f64(),
            k.mean.return_mean,
            k.mean.success,
            per.join(", ")
        );
        if let Some(f) = out.as_mut() {
            let line = serde_json::json!({"kind": "check", "env_steps": k.env_steps, "updates": k.updates, "return": k.mean.return_mean, "success": k.mean.success,
                "per_task": by_task(&names, &k.per_task)});
            if let Err(e) = writeln!(f, "{line}") {
                write_err.get_or_insert(e);
            }
        }
    })?;
    if let Some(e) = write_err {
        return Err(e).context("writing the checks to --out");
    }
    if let Some(dir) = &a.save {
        let path = learner
            .save_checkpoint(
                dir,
                serde_json::json!({"arm": a.arm.to_string(), "env_steps": c.budget_env_steps}),
                1,
            )
            .with_context(|| format!("saving the high level into {}", dir.display()))?;
        say!("[sos] the high level saved as {}", path.display());
    }
    let episodes = a.episodes.unwrap_or(config.train.eval_episodes);
    say!(
        "[sos] trained in {:.0} s; evaluating",
        started.elapsed().as_secs_f64()
    );
    let (per_task, mean) = inprocess::high::check(&c, skills, &learner.online(), episodes)?;
    out!(
        "high level of arm {}, {} env steps, {} updates; greedy, {episodes} episodes a task:",
        a.arm,
        c.budget_env_steps,
        learner.updates
    );
    for (n, p) in names.iter().zip(&per_task) {
        out!(
            "  {n:<10} return {:.3} ± {:.3}  success {:.2}  steps {:.1}",
            p.return_mean,
            p.return_se,
            p.success,
            p.steps_mean
        );
    }
    out!(
        "  {:<10} return {:.3} ± {:.3}  success {:.2}",
        "mean",
        mean.return_mean,
        mean.return_se,
        mean.success
    );
    if let Some(f) = out.as_mut() {
        let line = serde_json::json!({"kind": "eval", "episodes": episodes, "return": mean.return_mean, "return_se": mean.return_se, "success": mean.success,
            "per_task": by_task(&names, &per_task)});
        writeln!(f, "{line}").context("writing the evaluation to --out")?;
    }
    Ok(())
}

/// Each task's mean return, by name (the JSON lines' `per_task`).
fn by_task(
    names: &[&str],
    parts: &[agent::eval::Composed],
) -> serde_json::Map<String, serde_json::Value> {
    names
        .iter()
        .zip(parts)
        .map(|(n, p)| (n.to_string(), p.return_mean.into()))
        .collect()
}

/// The bus stage's settings (`high` is the arm's high-level node set, `train::high_config`) as
/// one loop's.
fn local_config(
    config: &RunConfig,
    high: &RunConfig,
    arm: Arm,
) -> Result<inprocess::high::HighLocalConfig> {
    let d = high.dqn(true);
    let h = &high.high;
    let tasks = crate::training::train::eval_tasks(config)?;
    let env = *crate::training::train::composite_envs(config)?
        .first()
        .context("no composite task to train on")?;
    if d.budget_env_steps == 0 {
        anyhow::bail!("arm {arm}: high.budget_env_steps is 0, nothing to train");
    }
    Ok(inprocess::high::HighLocalConfig {
        env,
        tasks,
        spec: crate::training::train::high_spec(high)?,
        actions: crate::training::checks::high_actions(high)?,
        learner: high.learner_config(true),
        threads: high.learner.threads,
        rule: agent::eval::ChainRule {
            rho: high.executor.rho,
            step_limit: high.executor.skill_step_limit,
        },
        envs: high.env.envs,
        batch: d.batch,
        replay_frequency: d.replay_frequency,
        capacity: h.capacity,
        alpha: high.replay.alpha,
        beta: d.beta,
        learn_start: h.min_size,
        epsilon: h.epsilon,
        epsilon_start: h.epsilon_start,
        epsilon_decay_steps: h.epsilon_decay_steps,
        publish_every: d.publish_every,
        budget_env_steps: d.budget_env_steps,
        check_every: if h.check_every_env_steps > 0 {
            h.check_every_env_steps
        } else {
            d.budget_env_steps
        },
        check_episodes: h.check_episodes,
        seed: config.run.seed,
    })
}
