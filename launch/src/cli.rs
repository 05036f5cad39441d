//! Command-line grammar (clap) and dispatch to the subcommands.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "sos", version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("SOS_CODE_VERSION"), ")"), about = "Second-order skills on a zero-copy message bus")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Sample, replay and render layouts of the two domains.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Evaluate the exact n-th order oracles on the composite tasks (paper Table 2).
    Oracle(OracleArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Start a node set from a config and supervise it until Ctrl-C or `sos stop`.
    Run(RunArgs),
    /// Stop a running node set (SIGTERM, grace period, SIGKILL).
    Stop(RunSel),
    /// The nodes of a running set: name, pid, alive, restarts.
    Ps(PsArgs),
    /// Replace one running node with a new process built from changed settings.
    Swap(SwapArgs),
    /// Attach to a running set and show how it does.
    Monitor(MonitorArgs),
    /// Compose the learned skills of a training run on its composite task, per order and arm.
    Eval(EvalArgs),
    /// Train every seed of every domain of an experiment config, then write Table 1 and the
    /// paper's Figures 3, 4 and 5 (resumable: started again, it skips finished runs).
    Experiment(ExperimentArgs),
    /// Train a config's high level in one process over a finished run's frozen skills,
    /// deterministically (settings of `[high]` compare on the same episodes), and evaluate it.
    HighLocal(HighLocalArgs),
}

#[derive(Args, Debug)]
pub struct HighLocalArgs {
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
    pub config: PathBuf,
    /// The run's name (default: the config file's stem).
    #[arg(long)]
    pub name: Option<String>,
    /// Start only this host's part of a run split over hosts (`[hosts.NAME]`): its nodes and
    /// its bridge, as the part `RUN@NAME` (its run folder, `sos monitor --run RUN@NAME`).
    #[arg(long)]
    pub host: Option<String>,
    /// section.key=value settings over the config's (e.g. run.seed=2, learner.context=8). The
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
    #[arg(long)]
    pub run: Option<String>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct SwapArgs {
    /// The node to replace with a new process (its settings from `--set` or `--config`).
    #[arg(value_enum)]
    pub node: config::Node,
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
    /// The training run (default: the only run in runs/).
    #[arg(long)]
    pub run: Option<String>,
    /// Episodes per arm and order (default: the config's train.eval_episodes).
    #[arg(long)]
    pub episodes: Option<usize>,
    #[arg(long)]
    pub json: bool,
    /// section.key=value settings over the run's config for this evaluation (e.g.
    /// executor.loop_guard=compose); the report then goes to eval.<settings>.json.
    #[arg(long = "set")]
    pub set: Vec<String>,
}

#[derive(Args, Debug)]
pub struct MonitorArgs {
    #[arg(long)]
    pub run: Option<String>,
    /// Print one snapshot and exit.
    #[arg(long)]
    pub once: bool,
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
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Comma-separated orders: 1, 2, 3, 4, inf.
    #[arg(long, default_value = "1,2,3,4,inf")]
    pub orders: String,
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
            2 => crate::bench_bridge::run(&a),
            n => anyhow::bail!("--hosts {n}: the bench runs on one host (1) or two host parts on loopback (2)"),
        },
        Command::Bench(BenchCommand::Learner(a)) => crate::bench_learner::run(&a),
        Command::Run(a) => crate::run_cmd::run(&a.config, a.name.as_deref(), a.host.as_deref(), &a.set, a.parent_pid),
        Command::Experiment(a) => crate::experiment::experiment(&a),
        Command::HighLocal(a) => crate::high_local_cmd::run(&a),
        Command::Stop(a) => crate::control::stop(a.run.as_deref()),
        Command::Ps(a) => crate::control::ps(a.run.as_deref(), a.json),
        Command::Swap(a) => crate::control::swap(a.node, a.run.as_deref(), &a.set, a.config.as_deref()),
        Command::Eval(a) => {
            let run = crate::runs::resolve_run(a.run.as_deref())?;
            crate::eval_cmd::eval(&run, a.episodes, a.json, &a.set)
        }
        Command::Monitor(a) => {
            let run = crate::runs::resolve_run(a.run.as_deref())?;
            monitor::io::run(&run, a.once, a.json)
        }
    }
}

/// Help and version print as usual; a usage error becomes one line on stderr and exit code 2.
pub fn exit_on_clap_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    match e.kind() {
        ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = e.print();
            return ExitCode::from(2);
        }
        _ => {}
    }
    let text = e.render().to_string();
    let line: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with("For more information") && !l.starts_with("Usage:")).collect();
    say!("{}", line.join("; "));
    ExitCode::from(2)
}
