//! Training runs: a config with `[train] arms` trains each arm in two stages, one node set
//! each: (1) skill pre-training with the arm's chain set, (2) the high-level DQN over the arm's
//! chains on the composite task, with the arm's skills frozen (greedy from their checkpoint, or
//! the exact oracle with `train.skills = "oracle"`, which skips stage 1). Then `sos eval`.

use agent::RunSetup;
use std::path::Path;

use anyhow::Result;
use config::{Arm, Backend, PlannerKind, RunConfig, SkillSource, SosPairs};
use sim::{EnvConfig, Task};

/// The chain set of an arm: the configured one, or by default every single skill (first
/// order) plus, for SOS, every consecutive pair of the composite tasks' sketches.
pub fn arm_chains(config: &RunConfig, arm: Arm) -> Result<Vec<String>> {
    let domain = config.env.domain().map_err(anyhow::Error::msg)?;
    let names = domain.skill_names();
    let given = config.train.chains(arm);
    let (pairs, triples) = (arm != Arm::FirstOrder, arm == Arm::ThirdOrder);
    if !given.is_empty() {
        return Ok(given.clone());
    }
    let mut chains: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    let mut add = |skills: &[usize]| {
        let c = skills
            .iter()
            .map(|&g| names[g])
            .collect::<Vec<_>>()
            .join(">");
        if skills.windows(2).all(|w| w[0] != w[1]) && !chains.contains(&c) {
            chains.push(c);
        }
    };
    if pairs && config.train.sos_pairs == SosPairs::All {
        for a in 0..names.len() {
            for b in 0..names.len() {
                add(&[a, b]);
            }
        }
    } else if pairs {
        for task in eval_tasks(config)? {
            for w in task.sketch().windows(2) {
                add(&[w[0].index(), w[1].index()]);
            }
        }
    }
    if triples {
        for task in eval_tasks(config)? {
            for w in task.sketch().windows(3) {
                add(&[w[0].index(), w[1].index(), w[2].index()]);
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
    config
        .train
        .eval_task
        .split(',')
        .map(|n| Task::parse(domain, n.trim()).map_err(|e| anyhow::anyhow!("train.eval_task: {e}")))
        .collect()
}

/// The node set of one arm: skill tasks, the sampler over the arm's chains, the learned
/// executor, and the replay server and learner, keeping their files in `<run dir>/<arm>`.
pub fn arm_config(config: &RunConfig, arm: Arm, run_dir: &Path) -> Result<RunConfig> {
    let mut c = config.clone();
    c.train = Default::default();
    c.env.task = "skills".into();
    c.planner.kind = PlannerKind::Sampler;
    c.planner.chains = arm_chains(config, arm)?;
    c.learner.max_order = c.learner.max_order.max(arm.min_order());
    c.executor.backend = Backend::Learned;
    c.executor.checkpoint.clear();
    c.learner.enabled = true;
    let dir = std::env::current_dir()?.join(run_dir).join(arm.name());
    c.run.state_dir = dir.display().to_string();
    c.validate()
        .map_err(|e| anyhow::anyhow!("arm {arm}: {e}"))?;
    Ok(c)
}

/// The run an arm's node sets run as: the training run itself when its arms train one after
/// another, `RUN-ARM` when they train at once (`train.jobs` above 1), each with its own bus,
/// run folder (logs, state, control requests) and launcher lock.
pub fn arm_run(run: &str, config: &RunConfig, arm: Arm) -> String {
    if arms_at_once(config) {
        format!("{run}-{}", arm.name())
    } else {
        run.to_string()
    }
}

/// Whether a training run trains its arms at once (`train.jobs` above 1, and more than one arm).
pub fn arms_at_once(config: &RunConfig) -> bool {
    config.train.jobs > 1 && config.train.arms().len() > 1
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
    if config.train.skills != SkillSource::Oracle {
        v.push(Stage::Skills);
    }
    if config.high.budget_env_steps > 0 {
        v.push(Stage::High);
    }
    v
}

/// Whether an arm's stage has spent its budget (its learner wrote `finished.json`).
pub fn stage_done(stage_config: &RunConfig, stage: Stage) -> bool {
    Path::new(&stage_config.run.state_dir)
        .join(stage.learner_node())
        .join("finished.json")
        .exists()
}

/// The wall seconds an arm's stages took, summed over the starts of the run, and the seconds of
/// them the actors waited on the learner (`<arm>/wall.json`: {"skills": s, "high": s,
/// "skills_held": s, "high_held": s}).
pub fn wall_time(arm_dir: &Path) -> serde_json::Map<String, serde_json::Value> {
    std::fs::read_to_string(arm_dir.join("wall.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

/// The wall seconds of an arm's stages, both together.
pub fn stage_seconds(wall: &serde_json::Map<String, serde_json::Value>) -> f64 {
    ["skills", "high"]
        .iter()
        .filter_map(|k| wall.get(*k).and_then(|v| v.as_f64()))
        .sum()
}

/// Adds `seconds` to the stage's wall time (a failure to write is said, never fatal).
pub fn add_wall_time(arm_dir: &Path, stage: Stage, seconds: f64) {
    add_seconds(
        arm_dir,
        if stage.high() { "high" } else { "skills" },
        seconds,
    );
}

/// Adds `seconds` to the time the stage's actors waited on its learner.
pub fn add_held_time(arm_dir: &Path, stage: Stage, seconds: f64) {
    add_seconds(
        arm_dir,
        if stage.high() {
            "high_held"
        } else {
            "skills_held"
        },
        seconds,
    );
}

/// Where an arm's wall time went, in a line: each stage's seconds and the share of them its
/// actors waited on the learner.
pub fn wall_line(arm_dir: &Path) -> String {
    let wall = wall_time(arm_dir);
    let f = |k: &str| wall.get(k).and_then(|v| v.as_f64());
    ["skills", "high"]
        .iter()
        .filter_map(|&stage| {
            let s = f(stage)?;
            let held = f(&format!("{stage}_held")).map_or(String::new(), |h| {
                format!(", learner-bound {:.0}%", 100.0 * (h / s.max(1e-9)).min(1.0))
            });
            Some(format!("{stage} {s:.0} s{held}"))
        })
        .collect::<Vec<_>>()
        .join("; ")
}

fn add_seconds(arm_dir: &Path, key: &str, seconds: f64) {
    let mut wall = wall_time(arm_dir);
    let total = wall.get(key).and_then(|v| v.as_f64()).unwrap_or(0.0) + seconds;
    wall.insert(key.into(), total.into());
    if let Err(e) = crate::runs::write_atomic(
        &arm_dir.join("wall.json"),
        &serde_json::Value::Object(wall).to_string(),
    ) {
        say!("[sos] the stage's wall time is not recorded: {e:#}");
    }
}

pub fn stage_config(
    config: &RunConfig,
    arm: Arm,
    stage: Stage,
    run_dir: &Path,
) -> Result<RunConfig> {
    match stage {
        Stage::Skills => arm_config(config, arm, run_dir),
        Stage::High => high_config(config, arm, run_dir),
    }
}

/// The high-level stage's node set: the composite task, the dqn planner over the arm's chains
/// with the high-level learner, and the arm's skills frozen: the greedy learned executor from
/// the arm's newest checkpoint, or the oracle.
pub fn high_config(config: &RunConfig, arm: Arm, run_dir: &Path) -> Result<RunConfig> {
    let skills = arm_config(config, arm, run_dir)?;
    let mut c = skills.clone();
    c.env.task = eval_tasks(config)?
        .iter()
        .map(|t| t.name())
        .collect::<Vec<_>>()
        .join(",");
    (c.env.curriculum, c.env.dist_bonus) = (false, false);
    c.planner.kind = PlannerKind::Dqn;
    c.planner.checkpoint.clear();
    let e = &mut c.executor;
    if config.train.skills == SkillSource::Oracle {
        e.backend = Backend::Oracle;
    } else {
        e.checkpoint = std::path::Path::new(&skills.run.state_dir)
            .join("learner")
            .display()
            .to_string();
    }
    (
        e.epsilon,
        e.epsilon_start,
        e.epsilon_decay_steps,
        e.warmup_random,
    ) = (0.0, 0.0, 0, false);
    if config.high.skill_step_limit > 0 {
        e.skill_step_limit = config.high.skill_step_limit;
    }
    c.learner.enabled = false;
    c.high.enabled = true;
    c.validate()
        .map_err(|e| anyhow::anyhow!("arm {arm}, high level: {e}"))?;
    Ok(c)
}

/// The environments the skills are composed in, one per eval task, without the curriculum or
/// the distance bonus (skill pre-training's options).
pub fn composite_envs(config: &RunConfig) -> Result<Vec<EnvConfig>> {
    let mut env = config.env.env_config().map_err(anyhow::Error::msg)?;
    env.for_composing();
    eval_tasks(config)?
        .into_iter()
        .map(|t| {
            let mut e = env;
            e.set_task(t).map_err(anyhow::Error::msg)?;
            Ok(e)
        })
        .collect()
}

/// The chain order an arm trains for: its longest chain (first order: 1; SOS: 2).
pub fn own_order(arm_config: &RunConfig) -> Result<usize> {
    Ok(arm_config
        .chain_set(&arm_config.planner.chains)
        .map_err(anyhow::Error::msg)?
        .iter()
        .map(Vec::len)
        .max()
        .unwrap_or(1))
}

/// The high-level network of a node set (its dqn planner's chains).
pub fn high_spec(config: &RunConfig) -> Result<agent::Spec> {
    config.high_spec().map_err(anyhow::Error::msg)
}

/// The network of a node set's learner.
pub fn node_spec(config: &RunConfig) -> Result<agent::Spec> {
    config.skills_spec().map_err(anyhow::Error::msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crafting_arms_default_to_the_sketches_chains() {
        let config = RunConfig::parse(
            "[env]\ndomain = \"crafting\"\ntask = \"skills\"\n[planner]\nkind = \"sampler\"\n[learner]\nbudget_env_steps = 1000\n[train]\narms = [\"first_order\", \"sos\", \"third_order\"]\n",
            "x",
            &[],
        )
        .unwrap();
        assert_eq!(
            eval_tasks(&config).unwrap().len(),
            8,
            "no eval_task: all 8 composite tasks"
        );
        let fo = arm_chains(&config, Arm::FirstOrder).unwrap();
        assert_eq!(
            fo,
            ["wood", "grass", "iron", "toolshed", "workbench", "factory"]
        );
        let sos = arm_chains(&config, Arm::Sos).unwrap();
        let pairs = [
            "wood>toolshed",
            "wood>workbench",
            "grass>factory",
            "grass>toolshed",
            "iron>wood",
            "wood>factory",
            "toolshed>grass",
            "grass>workbench",
            "workbench>iron",
            "iron>toolshed",
            "iron>workbench",
        ];
        assert_eq!(sos.len(), 17);
        assert!(
            pairs.iter().all(|p| sos.contains(&p.to_string())),
            "{sos:?}"
        );
        let third = arm_chains(&config, Arm::ThirdOrder).unwrap();
        assert_eq!(third.len(), 23, "{third:?}");
        assert!(
            third.contains(&"workbench>iron>workbench".to_string())
                && third.contains(&"iron>wood>factory".to_string())
        );
        let dir = std::env::temp_dir().join(format!("sos-train-{}", std::process::id()));
        assert_eq!(
            arm_config(&config, Arm::ThirdOrder, &dir)
                .unwrap()
                .learner
                .max_order,
            3
        );
        let all = RunConfig::parse("[env]\ndomain = \"crafting\"\ntask = \"skills\"\n[planner]\nkind = \"sampler\"\n[train]\nsos_pairs = \"all\"\n", "x", &[]).unwrap();
        assert_eq!(
            arm_chains(&all, Arm::Sos).unwrap().len(),
            36,
            "6 skills and the 30 ordered pairs"
        );
        let high = high_config(&config, Arm::Sos, &dir).unwrap();
        assert_eq!(high.env.tasks().unwrap().len(), 8);
        assert!(!high.env.dist_bonus);
        assert_eq!(high.executor.skill_step_limit, 50, "unset: the executor's");
        let capped = RunConfig::parse("[env]\ndomain = \"crafting\"\ntask = \"skills\"\n[planner]\nkind = \"sampler\"\n[high]\nskill_step_limit = 20\n", "x", &[]).unwrap();
        assert_eq!(
            high_config(&capped, Arm::Sos, &dir)
                .unwrap()
                .executor
                .skill_step_limit,
            20,
            "the high-level stage's chains"
        );
        assert_eq!(
            arm_config(&capped, Arm::Sos, &dir)
                .unwrap()
                .executor
                .skill_step_limit,
            50,
            "the skill stage keeps the executor's"
        );
    }
}
