//! Command-line grammar (clap) and dispatch to the subcommands.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

/// Examples under `sos --help`, in the order a user meets them.
const EXAMPLES: &str = "Examples:
  sos run configs/swap-demo.toml                   start a node set (Ctrl-C or `sos stop` ends it)
  sos monitor                                      watch it: nodes, env steps/s, success per task and order
  sos swap planner --set order=2                   replace its planner with a new process, live
  sos logs swap-demo executor -f                   follow one node's log
  sos run configs/placement.toml --set run.seed=2  train first-order and SOS skills, then compose them
  sos eval --run placement                         compose a training run's skills again
  sos experiment configs/experiments/table1.toml --seeds 8   Table 1 and Figures 3-5
  sos oracle --table2                              the exact oracles' Table 2";

#[derive(Parser, Debug)]
#[command(
    name = "sos",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("SOS_CODE_VERSION"), ")"),
    about = "Second-order skills on a zero-copy message bus",
    after_help = EXAMPLES
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Start a node set from a config and supervise it until Ctrl-C or `sos stop`; a config with
    /// `[train] arms` trains them and evaluates them.
    #[command(
        after_help = "Examples:\n  sos run configs/swap-demo.toml --name demo\n  sos run configs/crafting.toml --name c-s2 --set run.seed=2\n  sos run runs/c-s2/config.toml --name c-s2      resume it with the same settings"
    )]
    Run(RunArgs),
    /// Show how a run does: live while it runs, from its files once it has ended.
    #[command(after_help = "Examples:\n  sos monitor\n  sos monitor --run demo --once --json")]
    Monitor(MonitorArgs),
    /// The nodes of every live run, or of one run (live or ended): name, pid, alive, restarts.
    Ps(PsArgs),
    /// Print a run's log: the launcher's, or one node's; `-f` follows it until the run ends.
    #[command(
        after_help = "Examples:\n  sos logs demo\n  sos logs demo learner -n 20\n  sos logs demo executor -f"
    )]
    Logs(LogsArgs),
    /// Replace one running node with a new process built from changed settings.
    #[command(
        after_help = "Examples:\n  sos swap planner --set order=2\n  sos swap executor --set backend=learned --set checkpoint=runs/p/sos/learner"
    )]
    Swap(SwapArgs),
    /// Stop a running node set (SIGTERM, grace period, SIGKILL).
    Stop(RunSel),
    /// Compose the learned skills of a training run on its composite task, per order and arm.
    Eval(EvalArgs),
    /// Write a run's metrics as scalar series (CleanRL's names against global_step) for
    /// TensorBoard or as CSV.
    #[command(
        after_help = "Examples:\n  sos export --run demo --format tensorboard && tensorboard --logdir runs/demo/export\n  sos export --run demo --format csv --out /tmp/demo"
    )]
    Export(ExportArgs),
    /// Train every seed of every domain of an experiment config, then write Table 1 and the
    /// paper's Figures 3, 4 and 5 (resumable: started again, it skips finished runs).
    #[command(
        after_help = "Examples:\n  sos experiment configs/experiments/table1.toml --seeds 8 --jobs 2\n  sos experiment configs/experiments/table1.toml --redraw"
    )]
    Experiment(ExperimentArgs),
    /// Train a config's high level in one process over a finished run's frozen skills,
    /// deterministically (settings of `[high]` compare on the same episodes), and evaluate it.
    TrainHigh(TrainHighArgs),
    /// Every key a run config takes: its default, the paper's value and what it does.
    Keys(KeysArgs),
    /// Read run configs as a run reads them (every default filled in).
    #[command(subcommand)]
    Config(ConfigCommand),
    /// Sample, replay and render layouts of the two domains.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Evaluate the exact n-th order oracles on the composite tasks (paper Table 2).
    Oracle(OracleArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Args, Debug)]
pub struct TrainHighArgs {
    /// The training config whose high-level stage runs (its `[high]`, `[env]`, `[train]`).
    pub config: PathBuf,
    /// The arm whose skills the high level composes.
    #[arg(long, value_enum)]
    pub arm: config::Arm,
    /// The run under runs/ whose arm's skills are composed (not read with `train.skills =
    /// "oracle"`).
    #[arg(long, default_value = "")]
    pub skills: String,
    /// Compose the skills that `train.keep_checked` kept at the skill stage's first check at or
    /// past this many env steps (`runs/RUN/ARM/checked/N/`), rather than the stage's last.
    #[arg(long)]
    pub checked: Option<u64>,
    /// section.key=value settings over the config's (e.g. high.replay_frequency=1).
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// Evaluation episodes per task (default: the config's train.eval_episodes).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Also write the checks and the evaluation to this file, as JSON lines.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the trained high level's checkpoint into this folder (what `planner.checkpoint`
    /// and the `high_trace` example read).
    #[arg(long)]
    pub save: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// An experiment config (configs/experiments/*.toml).
    pub config: PathBuf,
    /// Seeds per domain (default: the config's experiment.seeds).
    #[arg(long)]
    pub seeds: Option<u32>,
    /// Runs training at once (default: the config's experiment.jobs).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// The experiment's name: its folder experiments/<NAME>/ and its runs' prefix (default:
    /// the config file's stem).
    #[arg(long)]
    pub name: Option<String>,
    /// Only gather the finished runs' results and draw the table and figures again.
    #[arg(long)]
    pub redraw: bool,
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// The run config (configs/*.toml, or a run's resolved runs/RUN/config.toml).
    pub config: PathBuf,
    /// The run's name (default: the config file's stem).
    #[arg(long)]
    pub name: Option<String>,
    /// Start only this host's part of a run split over hosts (`[hosts.NAME]`): its nodes and
    /// its bridge, as the part `RUN@NAME` (its run folder, `sos monitor --run RUN@NAME`).
    #[arg(long)]
    pub host: Option<String>,
    /// section.key=value settings over the config's (e.g. run.seed=2, learner.budget_env_steps=600000). The
    /// run's resolved config (runs/RUN/config.toml) holds them; a run resumed with other
    /// settings trains on with those.
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// (Internal: `sos experiment` passes its pid.) The run stops, as on SIGTERM, when the
    /// process that started it ends.
    #[arg(long, hide = true)]
    pub parent_pid: Option<u32>,
}

#[derive(Args, Debug)]
pub struct RunSel {
    /// The run (default: the one running).
    #[arg(long)]
    pub run: Option<String>,
}

#[derive(Args, Debug)]
pub struct PsArgs {
    /// One run, live or ended (default: every live run).
    #[arg(long)]
    pub run: Option<String>,
    /// The nodes as JSON (one run: its nodes; several: one object per run).
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct SwapArgs {
    /// The node to replace with a new process (its settings from `--set` or `--config`).
    #[arg(value_enum)]
    pub node: config::Node,
    /// The run (default: the one running).
    #[arg(long)]
    pub run: Option<String>,
    /// key=value settings of the node's section (e.g. order=2), or section.key=value.
    #[arg(long = "set")]
    pub set: Vec<String>,
    /// Take the node's settings from this config file instead of the running one.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The training run (default: the one running, or the only run in runs/).
    #[arg(long)]
    pub run: Option<String>,
    /// Episodes per arm and order (default: the config's train.eval_episodes).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// The report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// section.key=value settings over the run's config for this evaluation (e.g.
    /// executor.skill_step_limit=100); the report then goes to eval.<settings>.json.
    #[arg(long = "set")]
    pub set: Vec<String>,
}

#[derive(Args, Debug)]
pub struct KeysArgs {
    /// Only the keys that begin with this (e.g. `learner.` or `replay.capacity`).
    pub prefix: Option<String>,
    /// The whole reference as Markdown (docs/configuration.md).
    #[arg(long)]
    pub markdown: bool,
}

#[derive(Subcommand, Debug)]
pub enum ConfigCommand {
    /// Every key whose value differs between two configs, as the runs read them.
    #[command(
        after_help = "Example:\n  sos config diff configs/paper/crafting.toml configs/crafting.toml"
    )]
    Diff(ConfigDiffArgs),
}

#[derive(Args, Debug)]
pub struct ConfigDiffArgs {
    /// The config read first (its values on the left).
    pub a: PathBuf,
    /// The config compared with it (its values on the right).
    pub b: PathBuf,
    /// section.key=value settings applied to both (e.g. train.skills=oracle).
    #[arg(long = "set")]
    pub set: Vec<String>,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// The run, live or ended (default: the one running, or the only run in runs/).
    #[arg(long)]
    pub run: Option<String>,
    /// csv: one file, scalars.csv (global_step, wall_time, tag, value); tensorboard: an event
    /// file TensorBoard reads.
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// The folder to write to (default: runs/RUN/export).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportFormat {
    Csv,
    Tensorboard,
}

#[derive(Args, Debug)]
pub struct LogsArgs {
    /// The run (live or ended), as `sos run --name` named it.
    pub run: String,
    /// The node whose log to print: env, planner, executor, replay, learner, high_learner,
    /// bridge (default: the launcher's, what `sos run` said).
    pub node: Option<String>,
    /// Keep printing what is appended, until the run ends or Ctrl-C.
    #[arg(short, long)]
    pub follow: bool,
    /// Print only the last N lines.
    #[arg(short = 'n', long, value_name = "N")]
    pub lines: Option<usize>,
}

#[derive(Args, Debug)]
pub struct MonitorArgs {
    /// The run (default: the one running, or the only run in runs/).
    #[arg(long)]
    pub run: Option<String>,
    /// Print one snapshot and exit.
    #[arg(long)]
    pub once: bool,
    /// Snapshots as JSON lines (every figure the view shows, and more).
    #[arg(long)]
    pub json: bool,
}

#[derive(Subcommand, Debug)]
pub enum EnvCommand {
    /// Print one sampled layout as a text map.
    Sample(SampleArgs),
    /// Replay actions from a layout, one line (or JSON object) per step.
    Replay(ReplayArgs),
    /// Render a layout in the terminal, or as a PNG with --png.
    Render(RenderArgs),
}

#[derive(Args, Debug)]
pub struct SampleArgs {
    /// placement or crafting
    #[arg(long)]
    pub domain: String,
    /// Task name: placement red|blue|both; crafting a skill (wood, …, factory) or a product.
    #[arg(long)]
    pub task: String,
    /// The layout's seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Placement: the other ball starts in the zone with probability 1/2 (skill tasks).
    #[arg(long)]
    pub curriculum: bool,
    /// Crafting: the distance bonus on skill rewards.
    #[arg(long)]
    pub dist_bonus: bool,
    /// Crafting: objects anywhere, not only next to the wall.
    #[arg(long)]
    pub no_ring: bool,
    /// Grid width (Placement; Crafting: width and height).
    #[arg(long)]
    pub size: Option<usize>,
    /// Episode step limit.
    #[arg(long)]
    pub max_steps: Option<u32>,
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// A text map (`sos env sample` writes one).
    #[arg(long)]
    pub map: PathBuf,
    /// Comma-separated actions 0–6 (left, right, forward, pickup, drop, toggle, done).
    #[arg(long, allow_hyphen_values = true)]
    pub actions: String,
    /// One JSON object per step.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// A text map (`sos env sample` writes one).
    #[arg(long)]
    pub map: PathBuf,
    /// Write a PNG picture here instead of printing to the terminal.
    #[arg(long)]
    pub png: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct OracleArgs {
    /// placement or crafting (not needed with --table2 or --map).
    #[arg(long)]
    pub domain: Option<String>,
    /// Episodes per order.
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Comma-separated orders: 1, 2, 3, 4, inf.
    #[arg(long, default_value = "1,2,3,4,inf")]
    pub orders: String,
    /// The episodes' seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Evaluate from this one layout (its task must be composite) instead of random layouts.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// The paper's Table 2: both domains, 10 000 episodes each, orders 1–4 and ∞.
    #[arg(long)]
    pub table2: bool,
    /// Only this composite task (crafting), instead of all tasks drawn uniformly.
    #[arg(long)]
    pub task: Option<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// One JSON object per domain.
    #[arg(long)]
    pub json: bool,
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Simulator steps per second per core and the wall time of Table 2.
    Sim(BenchSimArgs),
    /// Env steps per second through the bus (random executor) against the same loop in one process.
    Bus(BenchBusArgs),
    /// Learner updates per second (against PyTorch and the matmul bound) and replay speed.
    Learner(BenchLearnerArgs),
}

#[derive(Args, Debug)]
pub struct BenchLearnerArgs {
    /// Seconds to measure each figure for (after a warm-up).
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Also run bench/torch_learner.py (installs torch into bench/.venv on first use).
    #[arg(long)]
    pub torch: bool,
    /// Comma-separated Crafting SOS modes (e.g. `sampled4_quick`): only the Crafting section,
    /// these modes beside its baselines `collected` and `sampled4`. Empty: every section.
    #[arg(long, default_value = "")]
    pub modes: String,
    /// The figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BenchBusArgs {
    /// Seconds to measure each K for (after a warm-up).
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Comma-separated K values.
    #[arg(long, default_value = "1,16,64")]
    pub envs: String,
    /// 2: transitions per second and the weights' latency across the bridge between two host
    /// parts on loopback, against the local bus (1: env steps through one host's bus).
    #[arg(long, default_value_t = 1)]
    pub hosts: usize,
    /// The figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BenchSimArgs {
    /// Seconds to step each domain for.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// Skip the Table 2 timing.
    #[arg(long)]
    pub no_table2: bool,
    /// Also step Minigrid in Python (bench/minigrid_steps.py, which installs minigrid into
    /// bench/.venv on first use) and report ours as ratios against it.
    #[arg(long)]
    pub python: bool,
    /// The figures as one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Env(EnvCommand::Sample(a)) => crate::env_cmd::sample(&a),
        Command::Env(EnvCommand::Replay(a)) => crate::env_cmd::replay(&a),
        Command::Env(EnvCommand::Render(a)) => crate::env_cmd::render(&a),
        Command::Oracle(a) => crate::oracle_cmd::run(&a),
        Command::Bench(BenchCommand::Sim(a)) => crate::bench::sim(&a),
        Command::Bench(BenchCommand::Bus(a)) => match a.hosts {
            1 => crate::bench::bus(&a),
            2 => crate::bench::bridge::run(&a),
            n => anyhow::bail!(
                "--hosts {n}: the bench runs on one host (1) or two host parts on loopback (2)"
            ),
        },
        Command::Bench(BenchCommand::Learner(a)) => crate::bench::learner::run(&a),
        Command::Run(a) => crate::run_cmd::run(
            &a.config,
            a.name.as_deref(),
            a.host.as_deref(),
            &a.set,
            a.parent_pid,
        ),
        Command::Experiment(a) => crate::training::experiment::experiment(&a),
        Command::TrainHigh(a) => crate::train_high_cmd::run(&a),
        Command::Stop(a) => crate::nodeset::control::stop(a.run.as_deref()),
        Command::Ps(a) => crate::nodeset::control::ps(a.run.as_deref(), a.json),
        Command::Swap(a) => {
            crate::nodeset::control::swap(a.node, a.run.as_deref(), &a.set, a.config.as_deref())
        }
        Command::Eval(a) => {
            let run = crate::runs::resolve_any(a.run.as_deref())?;
            crate::eval_cmd::eval(&run, a.episodes, a.json, &a.set)
        }
        Command::Logs(a) => crate::logs_cmd::logs(&a),
        Command::Export(a) => crate::export_cmd::export(&a),
        Command::Config(ConfigCommand::Diff(a)) => crate::config_cmd::diff(&a),
        Command::Keys(a) => {
            if a.markdown {
                crate::say::print(&config::reference::markdown());
                return Ok(());
            }
            let keys: Vec<_> = config::reference::keys()
                .into_iter()
                .filter(|k| a.prefix.as_deref().is_none_or(|p| k.key.starts_with(p)))
                .collect();
            if keys.is_empty() {
                anyhow::bail!("no key begins with '{}'", a.prefix.unwrap_or_default());
            }
            for k in keys {
                let paper = k
                    .paper
                    .iter()
                    .map(|(d, v)| format!("{d} {v}"))
                    .collect::<Vec<_>>()
                    .join(", ");
                let paper = if paper.is_empty() {
                    String::new()
                } else {
                    format!(" (paper: {paper})")
                };
                out!("{} = {}{paper}\n    {}", k.key, k.default, k.meaning);
            }
            Ok(())
        }
        Command::Monitor(a) => {
            crate::nodeset::process::exec_monitor(a.run.as_deref(), a.once, a.json)
        }
    }
}

/// Help and version print as usual (exit 0); a usage error prints as clap writes it, with the
/// usage and the `--help` hint, and exits 2.
pub fn exit_on_clap_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    let _ = e.print();
    match e.kind() {
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => ExitCode::SUCCESS,
        _ => ExitCode::from(2),
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every command and every argument says what it is for in `--help`.
    #[test]
    fn every_command_and_argument_is_described() {
        fn walk(c: &clap::Command, path: &str, missing: &mut Vec<String>) {
            let here = format!("{path} {}", c.get_name());
            if c.get_about().is_none() {
                missing.push(here.clone());
            }
            for a in c.get_arguments() {
                if a.is_hide_set() || ["help", "version"].contains(&a.get_id().as_str()) {
                    continue;
                }
                if a.get_help().is_none() {
                    missing.push(format!("{here} <{}>", a.get_id()));
                }
            }
            for s in c.get_subcommands() {
                walk(s, &here, missing);
            }
        }
        let mut missing = Vec::new();
        walk(&super::Cli::command(), "", &mut missing);
        assert!(missing.is_empty(), "without a description: {missing:?}");
        super::Cli::command().debug_assert();
    }
}
