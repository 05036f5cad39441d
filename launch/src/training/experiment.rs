//! `sos experiment CONFIG [--seeds N] [--jobs J] [--name EXP] [--redraw]`: every (domain, seed)
//! of an experiment config as an ordinary training run (`sos run` in a child process, named
//! `<EXP>-<domain>-s<seed>`), up to J at once, then the results, Table 1 and the figures in
//! `experiments/<EXP>/` (`results`).
//!
//! Resumable: a run whose stages are all trained and evaluated is skipped; any other is started
//! again and resumes from its checkpoints (`sos run` does). A run started by the experiment
//! stops when the experiment ends, even by kill -9 (its parent-death signal is SIGTERM), so a
//! crash loses at most what the unfinished runs did since their last checkpoints.

use std::collections::VecDeque;
use std::fs::{self, OpenOptions};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use config::{ExperimentConfig, RunConfig};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::cli::ExperimentArgs;
use crate::runs::{run_dir, write_atomic};
use crate::training::train::{stage_config, stage_done, stages};

/// Where experiments keep their files.
pub const EXPERIMENTS_DIR: &str = "experiments";

/// One (domain, seed) of the experiment.
#[derive(Clone, Debug)]
pub struct Job {
    /// The experiment entry (its domain's name unless it names itself).
    pub entry: String,
    pub domain: sim::Domain,
    pub seed: u64,
    pub run: String,
    pub config_path: PathBuf,
    pub config: RunConfig,
}

impl Job {
    /// Every stage of every arm trained, and `sos eval` written and readable (a damaged one
    /// makes the run unfinished: starting it again evaluates it again).
    pub fn finished(&self) -> bool {
        crate::training::results::read_eval(self).is_ok()
            && self.stages().iter().all(|(_, c, s)| stage_done(c, *s))
    }

    /// (arm, stage config, stage) of every arm, in training order.
    fn stages(&self) -> Vec<(config::Arm, RunConfig, crate::training::train::Stage)> {
        let dir = run_dir(&self.run);
        let mut out = Vec::new();
        for &arm in self.config.train.arms() {
            for stage in stages(&self.config) {
                if let Ok(c) = stage_config(&self.config, arm, stage, &dir) {
                    out.push((arm, c, stage));
                }
            }
        }
        out
    }

    /// Env steps done and budgeted over all stages, and what the run is doing now: the first
    /// unfinished stage, or each arm's when the arms train at once.
    fn progress(&self) -> (u64, u64, String) {
        let (mut done, mut total, mut now) = (0, 0, Vec::<String>::new());
        let at_once = crate::training::train::arms_at_once(&self.config);
        let mut arms_now = Vec::new();
        for (arm, c, stage) in self.stages() {
            let budget = c.dqn(stage.high()).budget_env_steps;
            total += budget;
            if stage_done(&c, stage) {
                done += budget;
                continue;
            }
            let learner_dir = Path::new(&c.run.state_dir).join(stage.learner_node());
            let live = live_steps(
                &crate::training::train::arm_run(&self.run, &self.config, arm),
                arm,
                stage,
            );
            let steps = newest_checkpoint_steps(&learner_dir).max(live);
            done += steps.min(budget);
            if now.is_empty()
                || (at_once && !arms_now.contains(&arm) && arms_now.len() < self.config.train.jobs)
            {
                arms_now.push(arm);
                let arm_dir = Path::new(&c.run.state_dir);
                let checks = crate::training::checks::read(&if stage.high() {
                    crate::training::checks::high_dir(arm_dir)
                } else {
                    arm_dir.to_path_buf()
                });
                now.push(match checks.last() {
                    Some(k) if stage.high() => {
                        format!("{arm} high level, return {:.2}", k.return_mean)
                    }
                    Some(k) => format!("{arm} skills, composed {:.2}", k.success),
                    None => format!("{arm} {}", stage.name()),
                });
            }
        }
        let now = match now.is_empty() {
            true if self.finished() => "done".into(),
            true => "evaluating".into(),
            false => now.join("; "),
        };
        (done, total.max(1), now)
    }
}

fn newest_checkpoint_steps(learner_dir: &Path) -> u64 {
    let Some(meta) = agent::learner::list_checkpoints(learner_dir)
        .into_iter()
        .next()
    else {
        return 0;
    };
    fs::read(&meta)
        .ok()
        .and_then(|t| serde_json::from_slice::<agent::learner::CheckpointMeta>(&t).ok())
        .and_then(|m| m.extra["env_steps"].as_u64())
        .unwrap_or(0)
}

/// The env steps of the stage now running, from the launcher's status of the run its arm runs
/// as (0 if another stage runs there).
fn live_steps(run: &str, arm: config::Arm, stage: crate::training::train::Stage) -> u64 {
    let Ok(text) = fs::read_to_string(run_dir(run).join("status.json")) else {
        return 0;
    };
    let Ok(snap) = serde_json::from_str::<serde_json::Value>(&text) else {
        return 0;
    };
    if snap["arm"].as_str() != Some(arm.name()) {
        return 0;
    }
    snap[if stage.high() {
        "high_learner"
    } else {
        "learner"
    }]["env_steps"]
        .as_u64()
        .unwrap_or(0)
}

/// The experiment's name, folder and jobs.
pub struct Experiment {
    pub name: String,
    pub dir: PathBuf,
    pub config: ExperimentConfig,
    pub jobs: Vec<Job>,
}

impl Experiment {
    /// Loads the experiment config and every run config it names, and checks the run names.
    pub fn load(config_path: &Path, name: Option<&str>, seeds: Option<u32>) -> Result<Experiment> {
        let config = ExperimentConfig::load(config_path)?;
        if seeds == Some(0) {
            bail!("--seeds must be at least 1");
        }
        let name = match name {
            Some(n) => n.to_string(),
            None => config_path
                .file_stem()
                .map(|s| s.to_string_lossy().replace('.', "_"))
                .unwrap_or_else(|| "experiment".into()),
        };
        let domains = config.domains(config_path)?;
        let mut jobs = Vec::new();
        for d in &domains {
            for seed in config.seeds(seeds) {
                // NAME-ENTRY-sSEED; an experiment of one entry leaves the entry out.
                let run = if domains.len() == 1 {
                    format!("{name}-s{seed}")
                } else {
                    format!("{name}-{}-s{seed}", d.name)
                };
                messages::check_run_name(&run)
                    .map_err(|_| anyhow::anyhow!("experiment name '{name}' makes the run name '{run}': names take letters, digits, '-' and '_', 40 at most"))?;
                let c = d.run_config(seed)?;
                // Arms trained at once run as RUN-ARM: refused here, before anything starts.
                if crate::training::train::arms_at_once(&c) {
                    for &arm in c.train.arms() {
                        let part = crate::training::train::arm_run(&run, &c, arm);
                        messages::check_run_name(&part).map_err(|_| {
                            anyhow::anyhow!("experiment name '{name}' makes arm {arm}'s run name '{part}' (train.jobs > 1 runs each arm as RUN-ARM): names take letters, digits, '-' and '_', 40 at most; choose a shorter --name")
                        })?;
                    }
                }
                jobs.push(Job {
                    entry: d.name.clone(),
                    domain: d.domain,
                    seed,
                    config_path: Path::new(EXPERIMENTS_DIR)
                        .join(&name)
                        .join("configs")
                        .join(format!("{run}.toml")),
                    run,
                    config: c,
                });
            }
        }
        Ok(Experiment {
            dir: Path::new(EXPERIMENTS_DIR).join(&name),
            name,
            config,
            jobs,
        })
    }
}

pub fn experiment(args: &ExperimentArgs) -> Result<()> {
    // The experiment's runs outlive its output (their starter's end stops them).
    crate::say::keep_going();
    nix::sys::stat::umask(nix::sys::stat::Mode::from_bits_truncate(0o077));
    let exp = Experiment::load(&args.config, args.name.as_deref(), args.seeds)?;
    if args.redraw {
        return crate::training::results::write(&exp);
    }
    let jobs = args.jobs.unwrap_or(exp.config.experiment.jobs);
    if jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    for sub in ["configs", "logs"] {
        fs::create_dir_all(exp.dir.join(sub))
            .with_context(|| format!("creating {}", exp.dir.join(sub).display()))?;
    }
    // One experiment command at a time: a second would start the same runs.
    let lock_file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(exp.dir.join("experiment.lock"))?;
    let _lock = nix::fcntl::Flock::lock(lock_file, nix::fcntl::FlockArg::LockExclusiveNonblock)
        .map_err(|_| {
            anyhow::anyhow!(
                "experiment '{}' is already running (another `sos experiment` holds {})",
                exp.name,
                exp.dir.join("experiment.lock").display()
            )
        })?;
    // A run keeps the config it started with: a changed experiment is a new experiment.
    // (Compared as configs, not as text: a setting added to the code since, at its default,
    // changes nothing.)
    for job in &exp.jobs {
        let text = job.config.to_toml();
        match fs::read_to_string(&job.config_path) {
            Ok(old) if RunConfig::parse(&old, &job.config_path.display().to_string(), &[]).ok().as_ref() != Some(&job.config) => bail!(
                "run {} of experiment '{}' was started with another config ({}); give the changed experiment a new --name, or delete {} and the runs/{}-* folders to start over",
                job.run,
                exp.name,
                job.config_path.display(),
                exp.dir.display(),
                exp.name
            ),
            Ok(_) => {}
            Err(_) => write_atomic(&job.config_path, &text)?,
        }
    }
    let todo: VecDeque<&Job> = exp.jobs.iter().filter(|j| !j.finished()).collect();
    let started = Instant::now();
    let out = Progress::new(&exp, &todo);
    out.line(&format!(
        "experiment {}: {} runs ({} configs × {} seeds), {} to train, {jobs} at a time; logs in {}",
        exp.name,
        exp.jobs.len(),
        exp.jobs
            .iter()
            .map(|j| &j.entry)
            .collect::<std::collections::BTreeSet<_>>()
            .len(),
        exp.config.seeds(args.seeds).len(),
        todo.len(),
        exp.dir.join("logs").display()
    ));
    let failed = schedule(&exp, todo, jobs, &out)?;
    out.finish();
    crate::training::results::write(&exp)?;
    if !failed.is_empty() {
        bail!(
            "{} of {} runs failed: {}; start the experiment again to retry them",
            failed.len(),
            exp.jobs.len(),
            failed.join("; ")
        );
    }
    let unfinished: Vec<&str> = exp
        .jobs
        .iter()
        .filter(|j| !j.finished())
        .map(|j| j.run.as_str())
        .collect();
    if !unfinished.is_empty() {
        bail!(
            "{} of {} runs are not finished after their start: {}; see their logs in {}",
            unfinished.len(),
            exp.jobs.len(),
            unfinished.join(", "),
            exp.dir.join("logs").display()
        );
    }
    out!(
        "experiment {}: every run finished in {:.0} s (this start); results in {}",
        exp.name,
        started.elapsed().as_secs_f64(),
        exp.dir.display()
    );
    Ok(())
}

/// Runs the jobs, `jobs` at a time, until every one has ended. Returns the failures, each with
/// the last line of its log.
fn schedule(
    exp: &Experiment,
    mut todo: VecDeque<&Job>,
    jobs: usize,
    out: &Progress,
) -> Result<Vec<String>> {
    let mut running: Vec<(&Job, Child)> = Vec::new();
    let mut failed = Vec::new();
    let mut last_progress = Instant::now() - Duration::from_secs(3600);
    loop {
        while running.len() < jobs {
            let Some(job) = todo.pop_front() else { break };
            match start(exp, job) {
                Ok(child) => {
                    out.line(&format!("{}: started (pid {})", job.run, child.id()));
                    running.push((job, child));
                }
                Err(e) => {
                    out.line(&format!("{}: not started: {e:#}", job.run));
                    failed.push(format!("{}: {e:#}", job.run));
                }
            }
        }
        let mut i = 0;
        while i < running.len() {
            match running[i].1.try_wait()? {
                None => i += 1,
                Some(status) => {
                    let (job, _) = running.remove(i);
                    if status.success() && job.finished() {
                        out.done(job);
                    } else {
                        let log = exp.dir.join("logs").join(format!("{}.log", job.run));
                        let why = crate::nodeset::process::last_line(&log)
                            .unwrap_or_else(|| format!("exited with {status}"));
                        out.line(&format!("{}: failed ({status}): {why}", job.run));
                        failed.push(format!("{}: {why}", job.run));
                    }
                }
            }
        }
        if running.is_empty() && todo.is_empty() {
            return Ok(failed);
        }
        if last_progress.elapsed() >= Duration::from_secs(1) {
            last_progress = Instant::now();
            out.update(running.iter().map(|(j, _)| *j));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Starts `sos run` for the job, its output appended to the experiment's log of the run. A
/// launcher of the run still shutting down (the previous experiment's, after a crash) is
/// waited for first.
fn start(exp: &Experiment, job: &Job) -> Result<Child> {
    let waited = Instant::now();
    while let Some(pid) = crate::runs::launcher_of(&job.run) {
        if waited.elapsed() > Duration::from_secs(120) {
            bail!("run {} is running already (launcher pid {pid}), not under this experiment; stop it with `sos stop --run {}`", job.run, job.run);
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(exp.dir.join("logs").join(format!("{}.log", job.run)))?;
    let exe = std::env::current_exe().context("locating the sos binary")?;
    Command::new(exe)
        .arg("run")
        .arg(&job.config_path)
        .arg("--name")
        .arg(&job.run)
        .arg("--parent-pid")
        .arg(std::process::id().to_string())
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting `sos run` for {}", job.run))
}

/// The terminal's bars: all of them, the overall one, and one per run to train.
type Bars = (MultiProgress, ProgressBar, Vec<(String, ProgressBar)>);

/// Progress: a bar per run and one overall on a terminal; otherwise a line per running run every
/// minute and one per event.
struct Progress {
    bars: Option<Bars>,
    all: Vec<Job>,
    last_lines: std::cell::Cell<Instant>,
}

impl Progress {
    fn new(exp: &Experiment, todo: &VecDeque<&Job>) -> Progress {
        let all: Vec<Job> = exp.jobs.clone();
        let last_lines = std::cell::Cell::new(Instant::now());
        if !std::io::stdout().is_terminal() {
            return Progress {
                bars: None,
                all,
                last_lines,
            };
        }
        let multi = MultiProgress::with_draw_target(ProgressDrawTarget::stdout());
        let style = ProgressStyle::with_template("{prefix:>24} [{bar:30}] {percent:>3}% {human_pos}/{human_len} steps, eta {eta} | {msg}").unwrap().progress_chars("=> ");
        let total: u64 = all.iter().map(|j| j.progress().1).sum();
        let overall = multi.add(
            ProgressBar::new(total)
                .with_style(style.clone())
                .with_prefix(format!("experiment {}", exp.name)),
        );
        let bars = todo
            .iter()
            .map(|j| {
                let (done, len, now) = j.progress();
                let bar = multi.add(
                    ProgressBar::new(len)
                        .with_style(style.clone())
                        .with_prefix(j.run.clone())
                        .with_message(now),
                );
                bar.set_position(done);
                (j.run.clone(), bar)
            })
            .collect();
        Progress {
            bars: Some((multi, overall, bars)),
            all,
            last_lines,
        }
    }

    fn line(&self, text: &str) {
        match &self.bars {
            Some((multi, _, _)) => {
                let _ = multi.println(text);
            }
            None => out!("[experiment] {text}"),
        }
    }

    fn update<'a>(&self, running: impl Iterator<Item = &'a Job>) {
        let running: Vec<&Job> = running.collect();
        match &self.bars {
            Some((_, overall, bars)) => {
                let (mut done, mut total) = (0, 0);
                for j in &self.all {
                    let (d, t, now) = j.progress();
                    (done, total) = (done + d, total + t);
                    if let Some((_, bar)) = bars.iter().find(|(r, _)| *r == j.run) {
                        if running.iter().any(|r| r.run == j.run) {
                            bar.set_position(d);
                            bar.set_message(now);
                        }
                    }
                }
                overall.set_length(total);
                overall.set_position(done);
                overall.set_message(format!("{} running", running.len()));
            }
            None if self.last_lines.get().elapsed() >= Duration::from_secs(60) => {
                self.last_lines.set(Instant::now());
                for j in running {
                    let (d, t, now) = j.progress();
                    out!(
                        "[experiment] {}: {d}/{t} env steps ({:.0}%), {now}",
                        j.run,
                        100.0 * d as f64 / t as f64
                    );
                }
            }
            None => {}
        }
    }

    fn done(&self, job: &Job) {
        if let Some((_, _, bars)) = &self.bars {
            if let Some((_, bar)) = bars.iter().find(|(r, _)| *r == job.run) {
                bar.set_position(bar.length().unwrap_or(0));
                bar.finish_with_message("done");
            }
        }
        self.line(&format!("{}: finished", job.run));
    }

    fn finish(&self) {
        if let Some((_, overall, _)) = &self.bars {
            overall.finish();
        }
    }
}
