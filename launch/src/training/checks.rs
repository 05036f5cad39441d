//! Composed checks while an arm trains: every `train.check_every_env_steps`, the launcher
//! composes the arm's newest checkpoint on the composite task with the sketch follower (the
//! composition of `sos eval`, with `train.check_episodes` episodes), prints the success and
//! appends it to `<run>/<arm>/checks.jsonl`: the learning curve of the composed skills, and the
//! env steps they needed. In the high-level stage, every `high.check_every_env_steps` the newest
//! high-level checkpoint runs greedy over the arm's frozen skills (`agent::eval::compose_high`)
//! into `<run>/<arm>/high/checks.jsonl`: the high-level return against env steps (the paper's
//! Figure 3).

use agent::RunSetup;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use config::{Backend, RunConfig};
use serde::{Deserialize, Serialize};
use sim::oracle::Order;
use sim::EnvConfig;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Check {
    pub env_steps: u64,
    pub updates: u64,
    pub order: usize,
    /// Episodes over all eval tasks (the figures are the mean over tasks).
    pub episodes: usize,
    pub success: f64,
    pub return_mean: f64,
    /// Wall time of the check itself.
    pub seconds: f64,
}

/// What a check composes.
enum Composer {
    /// The sketch follower over the newest skills at the arm's order, over the chains they
    /// learned.
    Sketch {
        order: usize,
        trained: Vec<agent::Chain>,
    },
    /// The newest high-level DQN over the frozen skills.
    High {
        skills: Option<Box<agent::Params>>,
        actions: agent::HighActions,
        rule: agent::eval::ChainRule,
    },
}

pub struct Checks {
    every: u64,
    episodes: usize,
    /// One per eval task; a check's figures are the mean over them.
    envs: Vec<EnvConfig>,
    composer: Composer,
    order: usize,
    spec: agent::Spec,
    seed: u64,
    learner_dir: PathBuf,
    path: PathBuf,
    /// `train.keep_checked`: where each checked checkpoint is kept.
    keep: Option<PathBuf>,
    /// The next check runs on the first checkpoint at or past this many env steps.
    next: u64,
    last_look: Option<Instant>,
    last_updates: Option<u64>,
    /// `run.deterministic`: each check composes the first checkpoint past its mark (the oldest
    /// kept), not the newest, so that which one it is does not depend on when the launcher looks.
    first_past_mark: bool,
}

pub fn path(arm_dir: &Path) -> PathBuf {
    arm_dir.join("checks.jsonl")
}

/// The high-level stage's checks live in `<arm>/high/`.
pub fn high_dir(arm_dir: &Path) -> PathBuf {
    arm_dir.join("high")
}

/// Where `train.keep_checked` keeps the checkpoint a check at `env_steps` composed: a learner
/// folder of its own (`dir` is the stage's check folder: the arm's, or its `high/`).
pub fn checked_dir(dir: &Path, env_steps: u64) -> PathBuf {
    dir.join("checked").join(format!("{env_steps:010}"))
}

/// The first checkpoint `train.keep_checked` kept in stage folder `dir` at or past `env_steps`
/// (a check runs on the first checkpoint past its mark, so its folder is named by the steps it
/// composed): its env steps and its folder.
pub fn checked_at_or_past(dir: &Path, env_steps: u64) -> Result<(u64, PathBuf)> {
    let root = dir.join("checked");
    let mut kept: Vec<u64> = std::fs::read_dir(&root)
        .with_context(|| {
            format!(
                "no checked skills in {} (train.keep_checked keeps them)",
                root.display()
            )
        })?
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
        .collect();
    kept.sort_unstable();
    match kept.iter().find(|&&n| n >= env_steps) {
        Some(&n) => Ok((n, checked_dir(dir, n))),
        None => anyhow::bail!(
            "no skills checked at or past {env_steps} env steps in {} (kept: {:?})",
            root.display(),
            kept
        ),
    }
}

/// Copies the checkpoint of `meta_path` (its tensors, then its metadata, as the learner writes
/// them) into `into`, and returns the copy's metadata file. A checkpoint the learner removed
/// meanwhile leaves nothing behind.
fn keep_checkpoint(meta_path: &Path, into: &Path) -> Result<PathBuf> {
    let copy = || -> Result<PathBuf> {
        std::fs::create_dir_all(into).with_context(|| format!("creating {}", into.display()))?;
        let tensors = meta_path.with_extension("safetensors");
        let name = |p: &Path| into.join(p.file_name().expect("a checkpoint file"));
        std::fs::copy(&tensors, name(&tensors))
            .with_context(|| format!("copying {}", tensors.display()))?;
        std::fs::copy(meta_path, name(meta_path))
            .with_context(|| format!("copying {}", meta_path.display()))?;
        Ok(name(meta_path))
    };
    copy().inspect_err(|_| {
        let _ = std::fs::remove_dir_all(into);
    })
}

/// The checks written so far (a run stopped and started again goes on appending).
/// The checks written so far. A line that does not read as a check (a damaged byte, a line cut
/// by a crash) is passed over and said, never the lines around it.
pub fn read(arm_dir: &Path) -> Vec<Check> {
    let file = path(arm_dir);
    let bytes = std::fs::read(&file).unwrap_or_default();
    let (mut checks, mut bad) = (Vec::new(), Vec::new());
    for (i, line) in bytes.split(|&b| b == b'\n').enumerate() {
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        match serde_json::from_slice::<Check>(line) {
            Ok(c) => checks.push(c),
            Err(_) => bad.push((i + 1).to_string()),
        }
    }
    if !bad.is_empty() {
        say!(
            "[sos] {}: line {} not read (not a check); the other {} checks are",
            file.display(),
            bad.join(", "),
            checks.len()
        );
    }
    checks
}

/// The env steps of the first check that reached `level`.
pub fn first_reaching(checks: &[Check], level: f64) -> Option<u64> {
    checks
        .iter()
        .find(|c| c.success >= level)
        .map(|c| c.env_steps)
}

/// What a node set's dqn planner's actions stand for.
pub fn high_actions(config: &RunConfig) -> Result<agent::HighActions> {
    config.high_actions().map_err(anyhow::Error::msg)
}

impl Checks {
    /// The checks of one arm, or None when `train.check_every_env_steps` is 0.
    pub fn new(
        config: &RunConfig,
        arm_config: &RunConfig,
        stage: crate::training::train::Stage,
        arm_dir: &Path,
    ) -> Result<Option<Checks>> {
        let (every, episodes) = match stage {
            crate::training::train::Stage::Skills => (
                config.train.check_every_env_steps,
                config.train.check_episodes,
            ),
            crate::training::train::Stage::High => (
                config.high.check_every_env_steps,
                config.high.check_episodes,
            ),
        };
        if every == 0 {
            return Ok(None);
        }
        let dir = if stage.high() {
            high_dir(arm_dir)
        } else {
            arm_dir.to_path_buf()
        };
        let keep = config.train.keep_checked.then(|| dir.clone());
        let done = read(&dir);
        let next = done
            .last()
            .map_or(every, |c| (c.env_steps / every + 1) * every);
        let order = crate::training::train::own_order(arm_config)?;
        let (composer, spec) = match stage {
            crate::training::train::Stage::Skills => {
                let trained = arm_config
                    .chain_set(&arm_config.planner.chains)
                    .map_err(anyhow::Error::msg)?
                    .iter()
                    .filter_map(|c| agent::Chain::new(c))
                    .collect();
                (
                    Composer::Sketch { order, trained },
                    crate::training::train::node_spec(arm_config)?,
                )
            }
            crate::training::train::Stage::High => {
                let e = &arm_config.executor;
                let skills = if e.backend == Backend::Oracle {
                    None
                } else {
                    let path = Path::new(&e.checkpoint);
                    Some(Box::new(
                        agent::learner::load_policy(
                            path,
                            &crate::training::train::node_spec(arm_config)?,
                        )
                        .with_context(|| format!("the arm's skills, {}", path.display()))?,
                    ))
                };
                let actions = high_actions(arm_config)?;
                let rule = agent::eval::ChainRule {
                    rho: e.rho,
                    step_limit: e.skill_step_limit,
                };
                (
                    Composer::High {
                        skills,
                        actions,
                        rule,
                    },
                    crate::training::train::high_spec(arm_config)?,
                )
            }
        };
        Ok(Some(Checks {
            every,
            episodes,
            envs: crate::training::train::composite_envs(config)?,
            composer,
            order,
            spec,
            seed: config.run.seed ^ 0xC4EC,
            learner_dir: PathBuf::from(&arm_config.run.state_dir).join(stage.learner_node()),
            path: path(&dir),
            keep,
            next,
            last_look: None,
            last_updates: done.last().map(|c| c.updates),
            first_past_mark: arm_config.run.deterministic,
        }))
    }

    /// Runs a check when the newest checkpoint has passed the next threshold (looking at most
    /// every 0.5 s), or with `last` on the newest checkpoint not checked yet (the arm's final
    /// one), and returns it.
    pub fn poll(&mut self, last: bool) -> Result<Option<Check>> {
        if last && self.first_past_mark {
            // Every mark passed gets its check before the final one.
            while self.check(false, true)?.is_some() {}
        }
        self.check(last, last)
    }

    fn check(&mut self, last: bool, now: bool) -> Result<Option<Check>> {
        if !now
            && self
                .last_look
                .is_some_and(|t| t.elapsed() < Duration::from_millis(500))
        {
            return Ok(None);
        }
        self.last_look = Some(Instant::now());
        let read = |path: &Path| -> Option<agent::learner::CheckpointMeta> {
            serde_json::from_slice(&std::fs::read(path).ok()?).ok()
        };
        let steps_of =
            |m: &agent::learner::CheckpointMeta| m.extra["env_steps"].as_u64().unwrap_or(0);
        let listed = agent::learner::list_checkpoints(&self.learner_dir);
        let picked = if self.first_past_mark && !last {
            // Newest first: the oldest at or past the mark.
            listed.iter().rev().find_map(|p| {
                read(p)
                    .filter(|m| steps_of(m) >= self.next)
                    .map(|m| (p.clone(), m))
            })
        } else {
            listed.first().and_then(|p| read(p).map(|m| (p.clone(), m)))
        };
        let Some((meta_path, meta)) = picked else {
            return Ok(None);
        };
        let env_steps = steps_of(&meta);
        if (!last && env_steps < self.next) || self.last_updates == Some(meta.updates) {
            return Ok(None);
        }
        let start = Instant::now();
        // The learner keeps its two newest checkpoints: one may go between listing and loading
        // (or copying; the check then waits for the next one).
        let meta_path = match &self.keep {
            Some(dir) => match keep_checkpoint(&meta_path, &checked_dir(dir, env_steps)) {
                Ok(kept) => kept,
                // The learner removes the tensors first, then the metadata.
                Err(_)
                    if !(meta_path.exists()
                        && meta_path.with_extension("safetensors").exists()) =>
                {
                    return Ok(None)
                }
                Err(e) => return Err(e.context("train.keep_checked")),
            },
            None => meta_path,
        };
        let Ok((params, meta)) = agent::learner::load_policy_with_meta(&meta_path, &self.spec)
        else {
            // A kept copy that no check composed is not kept.
            if let Some(dir) = &self.keep {
                let _ = std::fs::remove_dir_all(checked_dir(dir, env_steps));
            }
            return Ok(None);
        };
        let mut parts = Vec::with_capacity(self.envs.len());
        for env in &self.envs {
            parts.push(match &self.composer {
                Composer::Sketch { order, trained } => agent::eval::compose_trained(
                    &params,
                    env,
                    Order::N(*order as u8),
                    trained,
                    self.episodes,
                    16,
                    self.seed,
                )?,
                Composer::High {
                    skills,
                    actions,
                    rule,
                } => {
                    let skills = skills
                        .as_deref()
                        .map_or(agent::eval::Skills::Oracle, agent::eval::Skills::Learned);
                    agent::eval::compose_high(
                        skills,
                        &params,
                        actions,
                        env,
                        *rule,
                        self.episodes,
                        16,
                        self.seed,
                    )?
                }
            });
        }
        let r = agent::eval::Composed::mean_over(&parts);
        let check = Check {
            env_steps,
            updates: meta.updates,
            order: self.order,
            episodes: r.episodes,
            success: r.success,
            return_mean: r.return_mean,
            seconds: start.elapsed().as_secs_f64(),
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .with_context(|| format!("opening {}", self.path.display()))?;
        writeln!(f, "{}", serde_json::to_string(&check)?)?;
        self.next = (env_steps / self.every + 1) * self.every;
        self.last_updates = Some(meta.updates);
        Ok(Some(check))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_damaged_line_of_the_checks_costs_that_line_alone() {
        let root = std::env::temp_dir().join(format!("sos-checks-bad-{}", std::process::id()));
        std::fs::create_dir_all(&root).unwrap();
        let check = |steps: u64| {
            serde_json::to_string(&Check {
                env_steps: steps,
                updates: 1,
                order: 2,
                episodes: 4,
                success: 0.5,
                return_mean: 0.4,
                seconds: 0.1,
            })
            .unwrap()
        };
        let mut bytes = format!("{}\n{}\n", check(100), check(200)).into_bytes();
        bytes.extend_from_slice(b"{\"env_steps\": 3\xff00}\n");
        bytes.extend_from_slice(format!("{}\n{{\"env_st", check(400)).as_bytes());
        std::fs::write(path(&root), bytes).unwrap();
        assert_eq!(
            read(&root).iter().map(|c| c.env_steps).collect::<Vec<_>>(),
            [100, 200, 400]
        );
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_check_runs_once_per_threshold_on_the_newest_checkpoint_and_once_at_the_end_and_keeps_it() {
        let root = std::env::temp_dir().join(format!("sos-checks-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let text = "[env]\ndomain = \"placement\"\ntask = \"skills\"\ncurriculum = true\n[planner]\nkind = \"sampler\"\n[learner]\nenabled = true\nhidden = 16\nbudget_env_steps = 10000\n[train]\narms = [\"sos\"]\ncheck_every_env_steps = 1000\ncheck_episodes = 4\nkeep_checked = true\n";
        let path = root.join("config.toml");
        std::fs::create_dir_all(&root).unwrap();
        std::fs::write(&path, text).unwrap();
        let config = RunConfig::load(&path, &[]).unwrap();
        let arm_config =
            crate::training::train::arm_config(&config, config::Arm::Sos, &root).unwrap();
        let arm_dir = PathBuf::from(&arm_config.run.state_dir);
        let learner_dir = arm_dir.join("learner");
        let spec = crate::training::train::node_spec(&arm_config).unwrap();
        let mut learner = agent::Learner::new(spec, agent::LearnerConfig::default(), 1).unwrap();
        let mut checks = Checks::new(
            &config,
            &arm_config,
            crate::training::train::Stage::Skills,
            &arm_dir,
        )
        .unwrap()
        .expect("checks are on");
        let checkpoint = |learner: &mut agent::Learner, updates: u64, env_steps: u64| {
            learner.updates = updates;
            learner
                .save_checkpoint(
                    &learner_dir,
                    serde_json::json!({ "env_steps": env_steps }),
                    2,
                )
                .unwrap();
        };
        let poll = |checks: &mut Checks, last: bool| {
            checks.last_look = None;
            checks.poll(last).unwrap().map(|c| (c.env_steps, c.updates))
        };
        assert_eq!(poll(&mut checks, false), None, "no checkpoint yet");
        checkpoint(&mut learner, 10, 900);
        assert_eq!(poll(&mut checks, false), None, "below the first threshold");
        checkpoint(&mut learner, 20, 1800);
        assert_eq!(poll(&mut checks, false), Some((1800, 20)));
        assert_eq!(poll(&mut checks, false), None, "the next threshold is 2000");
        checkpoint(&mut learner, 30, 2500);
        assert_eq!(poll(&mut checks, false), Some((2500, 30)));
        checkpoint(&mut learner, 31, 2600);
        assert_eq!(poll(&mut checks, false), None);
        assert_eq!(
            poll(&mut checks, true),
            Some((2600, 31)),
            "the final checkpoint is checked"
        );
        assert_eq!(poll(&mut checks, true), None, "but only once");
        let written = read(&arm_dir);
        assert_eq!(
            written.iter().map(|c| c.env_steps).collect::<Vec<_>>(),
            [1800, 2500, 2600]
        );
        assert!(written
            .iter()
            .all(|c| c.order == 2 && c.episodes == 4 && (0.0..=1.0).contains(&c.success)));
        // Each check's checkpoint is kept in a learner folder of its own, the learner's
        // folder keeping only its two newest.
        assert_eq!(agent::learner::list_checkpoints(&learner_dir).len(), 2);
        for (env_steps, updates) in [(1800, 20), (2500, 30), (2600, 31)] {
            let kept = checked_dir(&arm_dir, env_steps);
            let (_, meta) = agent::learner::load_policy_with_meta(&kept, &spec).unwrap();
            assert_eq!(
                (meta.updates, meta.extra["env_steps"].as_u64()),
                (updates, Some(env_steps)),
                "{}",
                kept.display()
            );
        }
        assert_eq!(
            std::fs::read_dir(arm_dir.join("checked")).unwrap().count(),
            3,
            "one folder per check"
        );
        // `sos train-high --checked N` takes the first kept at or past N.
        assert_eq!(
            checked_at_or_past(&arm_dir, 2000).unwrap(),
            (2500, checked_dir(&arm_dir, 2500))
        );
        assert_eq!(checked_at_or_past(&arm_dir, 1800).unwrap().0, 1800);
        let e = checked_at_or_past(&arm_dir, 2601).unwrap_err().to_string();
        assert!(
            e.contains("no skills checked at or past 2601 env steps")
                && e.contains("[1800, 2500, 2600]"),
            "{e}"
        );
        // Started again, the checks go on from the file.
        let again = Checks::new(
            &config,
            &arm_config,
            crate::training::train::Stage::Skills,
            &arm_dir,
        )
        .unwrap()
        .unwrap();
        assert_eq!((again.next, again.last_updates), (3000, Some(31)));
        let _ = std::fs::remove_dir_all(&root);
    }
}
