//! The run configuration (`configs/*.toml`): one file describes a node set. Strict: an unknown
//! key is an error naming the key and the file; every field has a default in code.
//!
//! ```toml
//! [run]
//! seed = 0
//! [env]
//! domain = "placement"
//! task = "both"
//! envs = 16
//! [planner]
//! kind = "sketch"
//! order = 1
//! [executor]
//! backend = "oracle"
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};
use sim::crafting::CraftingConfig;
use sim::placement::PlacementConfig;
use sim::{Domain, EnvConfig, Task};

pub use agent::relabel::RewardForm;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// (The io error is in the message, not a `source`: a cause chain would print it twice.)
    #[error("cannot read {path}: {error}")]
    Read { path: String, error: std::io::Error },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

/// A string setting with a fixed set of values: a serde enum (snake_case in the file) and a clap
/// value, named the same in both, with `name()` for messages and paths.
macro_rules! setting {
    ($(#[$meta:meta])* $name:ident { $($(#[$vmeta:meta])* $variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
        #[serde(rename_all = "snake_case")]
        #[value(rename_all = "snake_case")]
        pub enum $name {
            $($(#[$vmeta])* $variant),+
        }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            pub fn name(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl std::str::FromStr for $name {
            type Err = String;

            fn from_str(s: &str) -> Result<Self, String> {
                $name::ALL.iter().copied().find(|v| v.name() == s).ok_or_else(|| {
                    format!("unknown {} '{s}' (expected one of: {})", stringify!($name), $name::ALL.iter().map(|v| v.name()).collect::<Vec<_>>().join(", "))
                })
            }
        }
    };
}

setting! {
    /// What a run's planner node does (`planner.kind`).
    PlannerKind {
        /// Follow the task's sketch.
        Sketch => "sketch",
        /// The sketch as the exact oracle runs it (shears as wood, iron, workbench).
        Oracle => "oracle",
        /// One random chain of the domain per episode.
        Sampler => "sampler",
        /// The learned high-level DQN.
        Dqn => "dqn",
    }
}

setting! {
    /// How the executor acts (`executor.backend`).
    Backend {
        Oracle => "oracle",
        Random => "random",
        Learned => "learned",
    }
}

setting! {
    /// Which chains a transition trains (`learner.relabel`).
    Relabel {
        Collected => "collected",
        All => "all",
        Sampled => "sampled",
        Singles => "singles",
    }
}

setting! {
    /// A training arm (`train.arms`): which chain set its skills learn.
    Arm {
        FirstOrder => "first_order",
        Sos => "sos",
        ThirdOrder => "third_order",
    }
}

setting! {
    /// The skills a training run's high level composes (`train.skills`).
    SkillSource {
        /// Each arm's own skill stage first.
        Learned => "learned",
        /// The exact n-th order skills at the arm's order (no skill stage).
        Oracle => "oracle",
    }
}

setting! {
    /// The SOS arm's default pairs (`train.sos_pairs`).
    SosPairs {
        /// Every consecutive pair of the eval tasks' sketches (Crafting's 11).
        Sketch => "sketch",
        /// Every ordered pair of distinct skills (Crafting's 30).
        All => "all",
    }
}

setting! {
    /// A node a run starts, in start order (`NODES`).
    Node {
        Env => "env",
        Planner => "planner",
        Executor => "executor",
        Replay => "replay",
        Learner => "learner",
        HighLearner => "high_learner",
    }
}

impl Node {
    /// The config section holding this node's settings.
    pub fn section(self) -> &'static str {
        match self {
            Node::HighLearner => "high",
            n => n.name(),
        }
    }
}

impl Arm {
    /// The longest chain the arm's network must take, whatever `learner.max_order` says.
    pub fn min_order(self) -> usize {
        match self {
            Arm::ThirdOrder => 3,
            _ => 0,
        }
    }
}

/// What a node does when its process exits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Restart whenever it exits, except when the run is stopping.
    #[default]
    Always,
    /// Restart only when it exits non-zero or by a signal.
    OnFailure,
    Never,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Base seed; each node derives its own streams from it.
    pub seed: u64,
    /// Seconds a node gets to exit after SIGTERM before SIGKILL.
    pub grace_s: f64,
    /// Stop the run after this many env steps in all (0: run until stopped).
    pub max_env_steps: u64,
    /// Where the learner's checkpoints and the replay's snapshots live ("" = the run folder;
    /// `sos run` sets it for each training arm).
    pub state_dir: String,
    /// Microseconds a node polls for its next message before it sleeps on the event (0: sleep
    /// at once). A wake-up from sleep costs ~40 µs on a VM, more than a tick's work, so a short
    /// poll doubles the bus's throughput; a node that polls in vain sleeps after it. Unset: 50
    /// without a learner, 0 with one (the learner needs the CPU more than the actors need the
    /// latency: its updates set the pace).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub spin_us: Option<u64>,
    /// Seconds without a node's heartbeat (every node reports once a second) after which the
    /// launcher takes it for hung (SIGSTOP, a deadlock), kills it and restarts it by its restart
    /// policy (0: never).
    pub hang_s: f64,
    /// Size in MiB at which the launcher moves `metrics.jsonl` to `metrics.1.jsonl` (replacing
    /// the one before) and starts it afresh.
    pub metrics_rotate_mb: u64,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection { seed: 0, grace_s: 3.0, max_env_steps: 0, state_dir: String::new(), spin_us: None, hang_s: 60.0, metrics_rotate_mb: 64 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvSection {
    pub domain: Domain,
    /// The task every environment runs: a skill task, a composite task, `skills` (skill
    /// pre-training: each episode one of the domain's skill tasks, uniformly), `composites`
    /// (each episode one of the domain's composite tasks, uniformly: the high level's
    /// training on Crafting's 8), or a comma list of tasks drawn the same way.
    pub task: String,
    /// K: environments stepped in lockstep per tick (1–64).
    pub envs: usize,
    /// Grid width (Crafting: width and height); 0 = the domain's default (8).
    pub size: usize,
    pub max_steps: u32,
    /// Placement: balls in the zone cannot be picked up again.
    pub sticky: bool,
    /// Placement skill tasks: the other ball starts in the zone with probability 1/2.
    pub curriculum: bool,
    /// Crafting: objects only next to the wall.
    pub ring: bool,
    /// Crafting: the distance bonus on skill rewards.
    pub dist_bonus: bool,
    /// Crafting skill tasks: episodes start holding random items (other resources with
    /// probability 1/2, products with 1/4), as skills find themselves inside composite tasks.
    pub random_inventory: bool,
    pub restart: RestartPolicy,
}

impl Default for EnvSection {
    fn default() -> Self {
        EnvSection {
            domain: Domain::Placement,
            task: "both".into(),
            envs: 16,
            size: 0,
            max_steps: 50,
            sticky: true,
            curriculum: false,
            ring: true,
            dist_bonus: false,
            random_inventory: false,
            restart: RestartPolicy::Always,
        }
    }
}

impl EnvSection {
    pub fn domain(&self) -> Result<Domain, String> {
        Ok(self.domain)
    }

    /// Skill pre-training: every episode draws one of the domain's skill tasks.
    pub fn skill_tasks(&self) -> bool {
        self.task == "skills"
    }

    /// The tasks episodes draw from, uniformly, one per episode (one task: every episode
    /// runs it). Skill and composite tasks do not mix.
    pub fn tasks(&self) -> Result<Vec<Task>, String> {
        let domain = self.domain()?;
        let tasks = match self.task.as_str() {
            "skills" => domain.skill_names().iter().map(|n| Task::parse(domain, n)).collect::<Result<Vec<_>, _>>()?,
            "composites" => Task::composite_tasks(domain),
            list => list
                .split(',')
                .map(|n| Task::parse(domain, n.trim()).map_err(|e| format!("env.task: {e} (or 'skills', 'composites', or a comma list)")))
                .collect::<Result<Vec<_>, _>>()?,
        };
        if tasks.iter().any(|t| t.is_composite()) && tasks.iter().any(|t| !t.is_composite()) {
            return Err(format!("env.task '{}' mixes skill and composite tasks", self.task));
        }
        Ok(tasks)
    }

    /// The environment configuration, with the first of [`EnvSection::tasks`] (the env node
    /// sets each episode's task when there are several).
    pub fn env_config(&self) -> Result<EnvConfig, String> {
        let task = self.tasks()?[0];
        let config = match task {
            Task::Placement(t) => EnvConfig::Placement(PlacementConfig {
                width: if self.size == 0 { 8 } else { self.size },
                max_steps: self.max_steps,
                sticky: self.sticky,
                curriculum: self.curriculum,
                task: t,
            }),
            Task::Crafting(t) => {
                let size = if self.size == 0 { 8 } else { self.size };
                EnvConfig::Crafting(CraftingConfig {
                    width: size,
                    height: size,
                    max_steps: self.max_steps,
                    ring: self.ring,
                    dist_bonus: self.dist_bonus,
                    random_inventory: self.random_inventory,
                    task: t,
                })
            }
        };
        config.validate().map_err(|e| format!("env: {e}"))?;
        if config.obs_len() > MAX_OBS_LEN {
            return Err(format!("env: observations of {} bytes exceed the bus limit of {MAX_OBS_LEN}", config.obs_len()));
        }
        if !(1..=MAX_ENVS).contains(&self.envs) {
            return Err(format!("env.envs must be in 1..={MAX_ENVS}, got {}", self.envs));
        }
        Ok(config)
    }
}

/// Limits of the message layouts, defined there.
pub use messages::{MAX_ENVS, MAX_OBS_LEN, MAX_ORDER};
/// Most chains the dqn planner chooses among (`agent::spec::MAX_HIGH_ACTIONS`).
pub const MAX_HIGH_CHAINS: usize = 64;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerSection {
    /// sketch: follow the task's sketch; oracle: the sketch as the exact oracle runs it (shears
    /// as wood, iron, workbench); sampler: one random skill of the domain per episode; dqn: the
    /// learned high-level DQN over `chains` (ε-greedy per `[high]`, weights from the high-level
    /// learner or from `checkpoint`).
    pub kind: PlannerKind,
    /// n: how many sketch entries each chain holds (0 = the whole remaining sketch, ∞ order).
    pub order: u8,
    /// The sampler's chain set, e.g. ["red", "blue", "red>blue"]: each episode runs a chain
    /// that starts with the episode's skill and whose later skills are not done yet (uniformly
    /// among them). Empty: every single skill. The dqn planner's actions.
    pub chains: Vec<String>,
    /// dqn: a high-level checkpoint file or folder to act from instead of the high-level
    /// learner's weights.
    pub checkpoint: String,
    pub restart: RestartPolicy,
}

impl Default for PlannerSection {
    fn default() -> Self {
        PlannerSection { kind: PlannerKind::Sketch, order: 1, chains: Vec::new(), checkpoint: String::new(), restart: RestartPolicy::Always }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExecutorSection {
    /// oracle: the exact n-th order skill for the chain; random: uniform actions; learned: the
    /// Q-network (weights from the learner, or from `checkpoint`).
    pub backend: Backend,
    /// Learned backend: ε of the ε-greedy policy once annealed (0 = greedy, for evaluation).
    pub epsilon: f64,
    /// Learned backend: ε at the first trained policy, annealed linearly to `epsilon` over
    /// `epsilon_decay_steps` env steps (as counted by the replay server, so a restarted executor
    /// continues the schedule). Equal to `epsilon` for a constant ε.
    pub epsilon_start: f64,
    pub epsilon_decay_steps: u64,
    /// Learned backend: a checkpoint file or folder to act from instead of the learner's weights.
    pub checkpoint: String,
    /// Learned backend: act uniformly at random until the learner's first update (the replay's
    /// learn-start phase fills with random experience, as in DQN).
    pub warmup_random: bool,
    /// A skill ends when its reward exceeds ρ.
    pub rho: f64,
    /// …or after this many steps.
    pub skill_step_limit: u32,
    pub restart: RestartPolicy,
}

impl Default for ExecutorSection {
    fn default() -> Self {
        ExecutorSection {
            backend: Backend::Oracle,
            epsilon: 0.1,
            epsilon_start: 0.1,
            epsilon_decay_steps: 0,
            checkpoint: String::new(),
            warmup_random: true,
            rho: 0.0,
            skill_step_limit: 50,
            restart: RestartPolicy::Always,
        }
    }
}

/// The prioritized replay server (paper Tables 3/4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplaySection {
    /// Max memory buffer size (FIFO eviction beyond it).
    pub capacity: usize,
    /// Prioritized replay exponent α.
    pub alpha: f64,
    /// Added to |δ| before α.
    pub eps: f64,
    /// Samples may start after this many inserts (learn start).
    pub min_size: u64,
    /// How far (in inserts) either side may run ahead of the samples-per-insert ratio before it
    /// is blocked.
    pub tolerance_inserts: u64,
    /// Seconds between snapshots to disk (0: never).
    pub snapshot_every_s: f64,
    pub restart: RestartPolicy,
}

impl Default for ReplaySection {
    fn default() -> Self {
        ReplaySection { capacity: 1_000_000, alpha: 0.5, eps: 1e-6, min_size: 20_000, tolerance_inserts: 1000, snapshot_every_s: 30.0, restart: RestartPolicy::Always }
    }
}

/// The learner: double DQN with PER and dueling heads, SOS relabelling (paper Tables 3/4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// Start the replay server and the learner with this node set.
    pub enabled: bool,
    pub batch: usize,
    pub lr: f64,
    /// Discount γ.
    pub gamma: f64,
    pub grad_clip: f64,
    /// Env steps per update (the samples-per-insert ratio is batch / replay_frequency).
    pub replay_frequency: u64,
    /// Env steps between copies of the online network into the target network.
    pub target_update: u64,
    /// Prioritized replay weight β.
    pub beta: f64,
    /// paper: r ← 1[r_g1 > ρ]·ψ̄(s, a, rest); next_state: 1[r_g1 > ρ]·γ·max_a' ψ̄(s', a', rest).
    pub reward_form: RewardForm,
    /// collected: relabel each transition for the chain it was collected under (Algorithm 1);
    /// all: for every chain of planner.chains at once; sampled: for its own chain and
    /// `relabel_sample` − 1 others drawn afresh every update (all, at a fraction of the rows);
    /// singles: as sampled, with every single-skill chain always among the rows besides (the
    /// hand-over values of every chain come from the singles).
    pub relabel: Relabel,
    /// Chains per transition with `relabel = "sampled"`, its own included.
    pub relabel_sample: usize,
    /// A higher-order row whose first skill has not succeeded keeps that skill's reward below ρ
    /// (the distance bonus) instead of the paper's 0.
    pub pending_bonus: bool,
    /// n-step returns: the executor sends transitions spanning up to this many env steps, cut
    /// at any skill reward, a chain change and the episode's end; the learner discounts their
    /// targets by γ per step (1: one-step returns, the paper's). More than 1 needs
    /// reward_form next_state.
    pub n_step: usize,
    /// Longest chain the network takes (its chain slots).
    pub max_order: usize,
    pub embed: usize,
    pub hidden: usize,
    /// How the network sees the grid: "grid" (the paper's per-cell encodings) or "egocentric"
    /// (the same encodings over the grid seen from the agent; see `agent::View`).
    pub view: agent::View,
    /// Whether the skills' network sees the composite task (Crafting's sketch slots and task
    /// id, as the paper's A.5 concatenates the sketch). Skill tasks have an empty sketch, so
    /// skills meet these inputs first inside a composite task; false leaves them at 0.
    pub task_inputs: bool,
    /// Publish weights to the executor every this many updates.
    pub publish_every: u64,
    /// Checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// The run's training budget: the learner checkpoints and exits when the replay has seen
    /// this many env steps (0: train until stopped).
    pub budget_env_steps: u64,
    pub restart: RestartPolicy,
}

impl Default for LearnerSection {
    fn default() -> Self {
        LearnerSection {
            enabled: false,
            batch: 32,
            lr: 1e-4,
            gamma: 0.9,
            grad_clip: 10.0,
            replay_frequency: 4,
            target_update: 4000,
            beta: 0.4,
            reward_form: RewardForm::Paper,
            relabel: Relabel::Collected,
            relabel_sample: 4,
            pending_bonus: false,
            n_step: 1,
            max_order: 2,
            embed: 8,
            hidden: 256,
            view: agent::View::Grid,
            task_inputs: true,
            publish_every: 100,
            checkpoint_every: 5000,
            budget_env_steps: 0,
            restart: RestartPolicy::OnFailure,
        }
    }
}

/// The high level (paper §3 "nth-Order HRL", §4.3): a DQN over the planner's chains, trained
/// on the composite task with the skills frozen, from SMDP transitions (R = Σ γ^t r over a
/// chain's k steps, then γ^k). Its learner, its replay table and its ε-greedy acting. Every
/// count is in env steps, as the paper's Tables 3 and 4 count them; the defaults are Table 3's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HighSection {
    /// Start the high-level learner (and the replay server) with this node set.
    pub enabled: bool,
    /// The stage's budget: the learner checkpoints and exits when the high-level transitions
    /// have spanned this many env steps (0: train until stopped; in a training config, 0 skips
    /// the high-level stage).
    pub budget_env_steps: u64,
    pub batch: usize,
    pub lr: f64,
    /// Discount γ (per env step: a chain of k steps is discounted by γ^k).
    pub gamma: f64,
    pub grad_clip: f64,
    /// Env steps per update (samples per env step = batch / replay_frequency).
    pub replay_frequency: u64,
    /// Env steps between copies of the online network into the target network.
    pub target_update: u64,
    /// Prioritized replay weight β (α and ε are the replay's).
    pub beta: f64,
    pub embed: usize,
    pub hidden: usize,
    /// How the high-level network sees the grid (as `learner.view`).
    pub view: agent::View,
    /// What its actions stand for: `chains` (action i runs the i-th of `planner.chains`) or
    /// `sketch_next` (action g runs skill g handed the sketch entries after it in the episode's
    /// task, up to the longest of `planner.chains`: one action per skill at every order).
    pub actions: HighActionKind,
    pub publish_every: u64,
    pub checkpoint_every: u64,
    /// The high-level table: capacity (transitions) and learn start (env steps).
    pub capacity: usize,
    pub min_size: u64,
    /// ε-greedy over chains: `epsilon_start` annealed to `epsilon` over `epsilon_decay_steps`
    /// env steps; uniformly random chains until the learner's first update when
    /// `warmup_random` (0 and 0 for a greedy planner).
    pub epsilon: f64,
    pub epsilon_start: f64,
    pub epsilon_decay_steps: u64,
    pub warmup_random: bool,
    /// In a training run: compose the newest high-level checkpoint every this many env steps
    /// (0: never) into `<arm>/high/checks.jsonl`, over `check_episodes` episodes per eval task.
    pub check_every_env_steps: u64,
    pub check_episodes: usize,
    pub restart: RestartPolicy,
}

impl Default for HighSection {
    fn default() -> Self {
        HighSection {
            enabled: false,
            budget_env_steps: 0,
            batch: 32,
            lr: 1e-4,
            gamma: 0.9,
            grad_clip: 10.0,
            replay_frequency: 4,
            target_update: 4000,
            beta: 0.4,
            embed: 8,
            hidden: 256,
            view: agent::View::Grid,
            actions: HighActionKind::Chains,
            publish_every: 100,
            checkpoint_every: 1000,
            capacity: 100_000,
            min_size: 20_000,
            epsilon: 0.1,
            epsilon_start: 0.1,
            epsilon_decay_steps: 0,
            warmup_random: true,
            check_every_env_steps: 0,
            check_episodes: 100,
            restart: RestartPolicy::OnFailure,
        }
    }
}

/// What the high level's actions stand for (`high.actions`; [`agent::HighActions`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HighActionKind {
    #[default]
    Chains,
    SketchNext,
}

/// An ε schedule: linear from `start` to `end` over the first `over` steps, then `end` (0
/// steps: `end` throughout).
pub fn anneal(start: f64, end: f64, over: u64, steps: u64) -> f64 {
    if over == 0 || steps >= over {
        return end;
    }
    start + (end - start) * (steps as f64 / over as f64)
}

/// The DQN settings a learner node runs with, from `[learner]` or `[high]` (the network's
/// shape comes from [`RunConfig::skills_spec`] and [`RunConfig::high_spec`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dqn {
    pub batch: usize,
    pub lr: f64,
    pub gamma: f64,
    pub grad_clip: f64,
    pub replay_frequency: u64,
    pub target_update: u64,
    pub beta: f64,
    pub publish_every: u64,
    pub checkpoint_every: u64,
    pub budget_env_steps: u64,
}

/// A training run (`sos run` of a config with arms): one node set per arm, trained in turn,
/// then the learned skills composed on the composite task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Arms trained in turn, each with its own chain set: first_order, sos, third_order. Unset:
    /// no training, a plain node set; set, at least one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arms: Option<Vec<Arm>>,
    /// The skills the high-level stage composes: "learned" (each arm's skill stage first) or
    /// "oracle" (the exact n-th order skills at the arm's order; no skill stage).
    pub skills: SkillSource,
    /// Chains of the first-order arm (empty: every single skill).
    pub first_order_chains: Vec<String>,
    /// Chains of the SOS arm (empty: every single skill and the pairs `sos_pairs` names).
    pub sos_chains: Vec<String>,
    /// Chains of the third-order arm (empty: every single skill, and every run of two and of
    /// three consecutive entries of the eval tasks' sketches). Its network takes chains of
    /// three whatever `learner.max_order` says.
    pub third_order_chains: Vec<String>,
    /// The SOS arm's default pairs: "sketch" (every consecutive pair of the eval tasks'
    /// sketches: Crafting's 11) or "all" (every ordered pair of distinct skills: 30).
    pub sos_pairs: SosPairs,
    /// The composite tasks the skills are composed on, and the high level trains on: one task
    /// or a comma list (empty: every composite task of the domain). Checks and `sos eval`
    /// report the mean over them, each task weighing the same, and each task's own figures.
    pub eval_task: String,
    pub eval_episodes: usize,
    /// While an arm trains, compose its newest checkpoint on the composite tasks every this many
    /// env steps (0: never), to see when the composed skills start to work.
    pub check_every_env_steps: u64,
    /// Episodes per check and eval task.
    pub check_episodes: usize,
}

impl TrainSection {
    /// The arms a training run trains (none: the config is a plain node set).
    pub fn arms(&self) -> &[Arm] {
        self.arms.as_deref().unwrap_or(&[])
    }

    /// The configured chain set of an arm (empty: the arm's default).
    pub fn chains(&self, arm: Arm) -> &Vec<String> {
        match arm {
            Arm::FirstOrder => &self.first_order_chains,
            Arm::Sos => &self.sos_chains,
            Arm::ThirdOrder => &self.third_order_chains,
        }
    }
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection {
            arms: None,
            skills: SkillSource::Learned,
            first_order_chains: Vec::new(),
            sos_chains: Vec::new(),
            third_order_chains: Vec::new(),
            sos_pairs: SosPairs::Sketch,
            eval_task: String::new(),
            eval_episodes: 500,
            check_every_env_steps: 25_000,
            check_episodes: 100,
        }
    }
}

/// The whole file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub planner: PlannerSection,
    pub executor: ExecutorSection,
    pub replay: ReplaySection,
    pub learner: LearnerSection,
    pub high: HighSection,
    pub train: TrainSection,
}

/// The node kinds a run can start, in start order.
pub const NODES: [Node; 6] = [Node::Env, Node::Planner, Node::Executor, Node::Replay, Node::Learner, Node::HighLearner];

/// The program a node runs and its role arguments: the high-level learner is the learner
/// binary in its high role.
pub fn node_program(node: Node) -> (&'static str, &'static [&'static str]) {
    match node {
        Node::Env => ("sos-env", &[]),
        Node::Planner => ("sos-planner", &[]),
        Node::Executor => ("sos-executor", &[]),
        Node::Replay => ("sos-replay", &[]),
        Node::Learner => ("sos-learner", &[]),
        Node::HighLearner => ("sos-learner", &["--role", "high"]),
    }
}

impl RunConfig {
    /// How long a node polls before it sleeps (see `RunSection::spin_us`).
    pub fn spin(&self) -> std::time::Duration {
        let default = if self.learner.enabled { 0 } else { 50 };
        std::time::Duration::from_micros(self.run.spin_us.unwrap_or(default))
    }

    /// Reads, applies `overrides` (`section.key=value`), parses strictly and validates.
    pub fn load(path: &Path, overrides: &[(String, String)]) -> Result<RunConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Read { path: path.display().to_string(), error })?;
        Self::parse(&text, &path.display().to_string(), overrides)
    }

    pub fn parse(text: &str, path: &str, overrides: &[(String, String)]) -> Result<RunConfig, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid { path: path.to_string(), message };
        let mut table: toml::Table = toml::from_str(text).map_err(|e| invalid(one_line(&e.to_string())))?;
        for (key, value) in overrides {
            set_key(&mut table, key, value).map_err(invalid)?;
        }
        let config: RunConfig = RunConfig::deserialize(table).map_err(|e| invalid(one_line(&e.to_string())))?;
        config.validate().map_err(invalid)?;
        Ok(config)
    }

    // `!(x > 0.0)` on purpose: NaN must fail every check.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn validate(&self) -> Result<(), String> {
        let env = self.env.env_config()?;
        if self.planner.order as usize > MAX_ORDER {
            return Err(format!("planner.order must be 0 (the whole sketch) or 1..={MAX_ORDER}, got {}", self.planner.order));
        }
        if self.planner.kind == PlannerKind::Dqn && self.executor.skill_step_limit > 255 {
            return Err(format!("executor.skill_step_limit {} over 255: a high-level transition counts its steps in a byte", self.executor.skill_step_limit));
        }
        if self.high.enabled && self.planner.kind != PlannerKind::Dqn {
            return Err("high.enabled needs planner.kind \"dqn\" (the high-level learner trains the dqn planner)".into());
        }
        let h = &self.high;
        if h.batch == 0
            || h.batch > 256
            || h.replay_frequency == 0
            || h.embed == 0
            || h.hidden == 0
            || h.publish_every == 0
            || h.checkpoint_every == 0
            || h.capacity == 0
            || h.check_episodes == 0
        {
            return Err("high: batch (1..=256), replay_frequency, embed, hidden, publish_every, checkpoint_every, capacity and check_episodes must be positive".into());
        }
        if !(h.lr > 0.0) || !(0.0..1.0).contains(&h.gamma) || !(h.grad_clip > 0.0) || !(0.0..=1.0).contains(&h.beta) {
            return Err("high: lr and grad_clip must be positive, gamma in [0, 1), beta in [0, 1]".into());
        }
        if !(0.0..=1.0).contains(&h.epsilon) || !(0.0..=1.0).contains(&h.epsilon_start) {
            return Err("high.epsilon and high.epsilon_start must be in [0, 1]".into());
        }
        if self.planner.kind == PlannerKind::Dqn {
            let n = self.chain_set(&self.planner.chains).map_err(|e| format!("planner.chains: {e}"))?.len();
            if n > MAX_HIGH_CHAINS {
                return Err(format!("planner.chains: the dqn planner takes at most {MAX_HIGH_CHAINS} chains, got {n}"));
            }
        }
        if self.planner.kind != PlannerKind::Sampler && !env.task().is_composite() && self.planner.order > 1 {
            return Err("planner.order above 1 needs a composite env.task".into());
        }
        let e = &self.executor;
        if !(0.0..=1.0).contains(&e.epsilon) || !(0.0..=1.0).contains(&e.epsilon_start) {
            return Err("executor.epsilon and executor.epsilon_start must be in [0, 1]".into());
        }
        if self.env.skill_tasks() && self.planner.kind != PlannerKind::Sampler {
            return Err("env.task 'skills' needs planner.kind 'sampler'".into());
        }
        self.chain_set(&self.planner.chains).map_err(|e| format!("planner.chains: {e}"))?;
        if self.train.arms.as_ref().is_some_and(Vec::is_empty) {
            return Err("train.arms is empty: name at least one arm (first_order, sos, third_order), or leave the key out for a plain node set".into());
        }
        for &arm in self.train.arms() {
            let chains = self.train.chains(arm);
            let mut c = self.clone();
            c.learner.max_order = c.learner.max_order.max(arm.min_order());
            c.chain_set(chains).map_err(|e| format!("train.{arm}_chains: {e}"))?;
        }
        let l = &self.learner;
        if !(1..=32).contains(&l.n_step) {
            return Err(format!("learner.n_step: {} (1..=32)", l.n_step));
        }
        if l.n_step > 1 && l.reward_form != RewardForm::NextState {
            return Err(format!(
                "learner.n_step {} needs learner.reward_form \"next_state\" (the paper's form values the success step, which an n-step transition does not keep)",
                l.n_step
            ));
        }
        if self.train.check_every_env_steps > 0 && self.train.check_episodes == 0 {
            return Err("train.check_episodes must be positive when train.check_every_env_steps is".into());
        }
        if !self.train.eval_task.is_empty() {
            for name in self.train.eval_task.split(',').map(str::trim) {
                let t = Task::parse(self.env.domain()?, name).map_err(|e| format!("train.eval_task: {e}"))?;
                if !t.is_composite() {
                    return Err(format!("train.eval_task: '{name}' is not a composite task"));
                }
            }
        }
        let l = &self.learner;
        if matches!(l.relabel, Relabel::Sampled | Relabel::Singles) && l.relabel_sample == 0 {
            return Err("learner.relabel_sample must be at least 1".into());
        }
        if !(1..=MAX_ORDER).contains(&l.max_order) {
            return Err(format!("learner.max_order must be in 1..={MAX_ORDER}, got {}", l.max_order));
        }
        if l.batch == 0 || l.batch > 256 || l.replay_frequency == 0 || l.embed == 0 || l.hidden == 0 || l.publish_every == 0 || l.checkpoint_every == 0 {
            return Err("learner: batch (1..=256), replay_frequency, embed, hidden, publish_every and checkpoint_every must be positive".into());
        }
        if !(l.lr > 0.0) || !(0.0..1.0).contains(&l.gamma) || !(l.grad_clip > 0.0) {
            return Err("learner: lr and grad_clip must be positive and gamma in [0, 1)".into());
        }
        if !(0.0..=1.0).contains(&l.beta) {
            return Err(format!("learner.beta (the importance-sampling exponent) must be in [0, 1], got {}", l.beta));
        }
        if self.replay.capacity == 0 || !(self.replay.alpha >= 0.0) || self.replay.tolerance_inserts == 0 {
            return Err("replay: capacity and tolerance_inserts must be positive, alpha ≥ 0".into());
        }
        if !(self.replay.snapshot_every_s >= 0.0) || !self.replay.snapshot_every_s.is_finite() {
            return Err(format!("replay.snapshot_every_s must be 0 (never) or a positive number of seconds, got {}", self.replay.snapshot_every_s));
        }
        if self.executor.skill_step_limit == 0 {
            return Err("executor.skill_step_limit must be positive".into());
        }
        if self.run.grace_s.is_nan() || self.run.grace_s <= 0.0 {
            return Err("run.grace_s must be positive".into());
        }
        if self.run.metrics_rotate_mb == 0 {
            return Err("run.metrics_rotate_mb must be at least 1".into());
        }
        if !(self.run.hang_s >= 0.0 && self.run.hang_s.is_finite()) {
            return Err(format!("run.hang_s must be 0 (never) or a positive number of seconds, got {}", self.run.hang_s));
        }
        Ok(())
    }

    /// Parses a chain set ("red>blue" …); empty means every single skill of the domain.
    pub fn chain_set(&self, chains: &[String]) -> Result<Vec<Vec<u8>>, String> {
        let domain = self.env.domain()?;
        if chains.is_empty() {
            return Ok((0..domain.num_skills() as u8).map(|g| vec![g]).collect());
        }
        chains
            .iter()
            .map(|text| {
                let mut out: Vec<u8> = Vec::new();
                for name in text.split('>') {
                    let g =
                        domain.skill(name.trim()).ok_or_else(|| format!("unknown {domain} skill '{}' in '{text}' (known: {})", name.trim(), domain.skill_names().join(", ")))?;
                    if out.last() != Some(&g.0) {
                        out.push(g.0);
                    }
                }
                if out.len() > self.learner.max_order {
                    return Err(format!("chain '{text}' is longer than learner.max_order = {}", self.learner.max_order));
                }
                Ok(out)
            })
            .collect()
    }

    /// The skills' network (`[learner]`).
    pub fn skills_spec(&self) -> Result<agent::Spec, String> {
        let env = self.env.env_config()?;
        let l = &self.learner;
        let spec = agent::Spec::new(&env, l.max_order, l.embed, l.hidden).map_err(|e| e.to_string())?.with_view(l.view);
        Ok(agent::Spec { task_inputs: l.task_inputs, ..spec })
    }

    /// The high-level network (`[high]`) over its actions.
    pub fn high_spec(&self) -> Result<agent::Spec, String> {
        let env = self.env.env_config()?;
        let actions = self.high_actions()?.len();
        let h = &self.high;
        Ok(agent::Spec::high(&env, actions, h.embed, h.hidden).map_err(|e| e.to_string())?.with_view(h.view))
    }

    /// What the high level's actions stand for, over the planner's chains (`high.actions`).
    pub fn high_actions(&self) -> Result<agent::HighActions, String> {
        let chains = self.chain_set(&self.planner.chains)?;
        Ok(match self.high.actions {
            HighActionKind::Chains => {
                agent::HighActions::Chains(chains.iter().map(|c| agent::Chain::new(c).ok_or_else(|| format!("chain {c:?} is empty or too long"))).collect::<Result<_, _>>()?)
            }
            HighActionKind::SketchNext => agent::HighActions::SketchNext { skills: self.env.domain()?.num_skills(), order: chains.iter().map(Vec::len).max().unwrap_or(1) },
        })
    }

    /// Where the learner and the replay keep their files.
    pub fn state_dir(&self, run: &str) -> std::path::PathBuf {
        if self.run.state_dir.is_empty() {
            std::path::PathBuf::from("runs").join(run)
        } else {
            std::path::PathBuf::from(&self.run.state_dir)
        }
    }

    /// The nodes this config starts.
    pub fn nodes(&self) -> Vec<Node> {
        let learning = self.learning();
        NODES
            .iter()
            .copied()
            .filter(|n| match *n {
                Node::Replay => learning,
                Node::Learner => self.learner.enabled,
                Node::HighLearner => self.high.enabled,
                _ => true,
            })
            .collect()
    }

    /// Whether a learner of either level runs (and so the replay server).
    pub fn learning(&self) -> bool {
        self.learner.enabled || self.high.enabled
    }

    /// The DQN settings of the skills' learner, or with `high` of the high level's.
    pub fn dqn(&self, high: bool) -> Dqn {
        if high {
            let h = &self.high;
            Dqn {
                batch: h.batch,
                lr: h.lr,
                gamma: h.gamma,
                grad_clip: h.grad_clip,
                replay_frequency: h.replay_frequency,
                target_update: h.target_update,
                beta: h.beta,
                publish_every: h.publish_every,
                checkpoint_every: h.checkpoint_every,
                budget_env_steps: h.budget_env_steps,
            }
        } else {
            let l = &self.learner;
            Dqn {
                batch: l.batch,
                lr: l.lr,
                gamma: l.gamma,
                grad_clip: l.grad_clip,
                replay_frequency: l.replay_frequency,
                target_update: l.target_update,
                beta: l.beta,
                publish_every: l.publish_every,
                checkpoint_every: l.checkpoint_every,
                budget_env_steps: l.budget_env_steps,
            }
        }
    }

    pub fn restart_policy(&self, node: Node) -> RestartPolicy {
        match node {
            Node::Env => self.env.restart,
            Node::Planner => self.planner.restart,
            Node::Executor => self.executor.restart,
            Node::Replay => self.replay.restart,
            Node::Learner => self.learner.restart,
            Node::HighLearner => self.high.restart,
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }
}

fn one_line(s: &str) -> String {
    s.lines().map(str::trim).filter(|l| !l.is_empty() && *l != "|").collect::<Vec<_>>().join(" ")
}

/// Sets `section.key` (or `key` at the top) to `value`, read as a TOML value where it parses
/// (numbers, booleans) and as a string otherwise.
pub fn set_key(table: &mut toml::Table, key: &str, value: &str) -> Result<(), String> {
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}")).ok().and_then(|mut t| t.remove("v")).unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().filter(|k| !k.is_empty()).ok_or_else(|| format!("bad key '{key}'"))?;
    let mut t = table;
    for p in parts {
        t = t.entry(p.to_string()).or_insert_with(|| toml::Value::Table(Default::default())).as_table_mut().ok_or_else(|| format!("'{p}' in '{key}' is not a section"))?;
    }
    t.insert(last.to_string(), parsed);
    Ok(())
}

/// Parses `key=value` words (the `--set` flags).
pub fn parse_overrides(words: &[String], section: Option<&str>) -> Result<Vec<(String, String)>, String> {
    words
        .iter()
        .map(|w| {
            let (k, v) = w.split_once('=').ok_or_else(|| format!("--set expects key=value, got '{w}'"))?;
            let k = match section {
                Some(s) if !k.contains('.') => format!("{s}.{k}"),
                _ => k.to_string(),
            };
            Ok((k, v.to_string()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_name_the_key_and_file() {
        let e = RunConfig::parse("[planner]\nordr = 2\n", "configs/x.toml", &[]).unwrap_err().to_string();
        assert!(e.starts_with("configs/x.toml: ") && e.contains("ordr"), "{e}");
        let e = RunConfig::parse("[plannr]\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(e.contains("plannr"), "{e}");
        assert!(!e.contains('\n'));
    }

    #[test]
    fn every_shipped_config_loads() {
        let mut dirs = vec![std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs")];
        let mut seen = 0;
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap().flatten() {
                let path = entry.path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.extension().is_some_and(|x| x == "toml") {
                    RunConfig::load(&path, &[]).unwrap_or_else(|e| panic!("{e}"));
                    seen += 1;
                }
            }
        }
        assert!(seen >= 4, "found {seen} configs");
    }

    #[test]
    fn overrides_and_validation() {
        let c = RunConfig::parse("[planner]\norder = 1\n", "x", &[("planner.order".into(), "2".into())]).unwrap();
        assert_eq!(c.planner.order, 2);
        let e = RunConfig::parse("", "x", &[("planner.kind".into(), "psychic".into())]).unwrap_err().to_string();
        assert!(e.contains("planner.kind"), "{e}");
        let e = RunConfig::parse("[env]\nenvs = 65\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("env.envs"), "{e}");
        assert_eq!(parse_overrides(&["order=2".into()], Some("planner")).unwrap(), vec![("planner.order".to_string(), "2".to_string())]);
        let e = RunConfig::parse("[learner]\nn_step = 3\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("learner.n_step") && e.contains("next_state"), "{e}");
        assert!(RunConfig::parse("[learner]\nn_step = 3\nreward_form = \"next_state\"\n", "x", &[]).is_ok());
        let e = RunConfig::parse("[learner]\nn_step = 0\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("learner.n_step"), "{e}");
        let e = RunConfig::parse("[learner]\nbeta = 7\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("learner.beta"), "{e}");
        let e = RunConfig::parse("[replay]\nsnapshot_every_s = -5\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("replay.snapshot_every_s"), "{e}");
        let e = RunConfig::parse("[learner]\nview = \"fisheye\"\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("view") && e.contains("fisheye") && e.contains("egocentric"), "{e}");
        let e = RunConfig::parse("[learner]\nrelabel = \"sampled\"\nrelabel_sample = 0\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("learner.relabel_sample"), "{e}");
        let e = RunConfig::parse("[env]\ndomain = \"crafting\"\ntask = \"plank,wood\"\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("mixes"), "{e}");
        let c = RunConfig::parse("[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[planner]\nkind = \"sketch\"\n", "x", &[]).unwrap();
        assert_eq!(c.env.tasks().unwrap().len(), 8);
        let round = RunConfig::parse(&RunConfig::default().to_toml(), "x", &[]).unwrap();
        assert_eq!(round, RunConfig::default());
    }

    /// Every setting with a fixed set of values is an enum: a wrong value names its key and the
    /// values it takes; `arms = []` is not a plain node set in disguise.
    #[test]
    fn typed_settings_name_the_key_and_the_choices() {
        for (key, bad, choice) in [
            ("planner.kind", "psychic", "sampler"),
            ("executor.backend", "magic", "learned"),
            ("learner.relabel", "some", "singles"),
            ("learner.reward_form", "mine", "next_state"),
            ("train.skills", "borrowed", "oracle"),
            ("train.sos_pairs", "few", "sketch"),
            ("env.domain", "kitchen", "crafting"),
            ("env.restart", "sometimes", "on-failure"),
        ] {
            let e = RunConfig::parse("", "x.toml", &[(key.into(), bad.into())]).unwrap_err().to_string();
            let field = key.split('.').nth(1).unwrap();
            assert!(e.contains(field) && e.contains(bad) && e.contains(choice), "{key}: {e}");
        }
        let e = RunConfig::parse("[train]\narms = [\"second\"]\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(e.contains("arms") && e.contains("second") && e.contains("third_order"), "{e}");
        let e = RunConfig::parse("[train]\narms = []\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(e.contains("train.arms is empty"), "{e}");
        let c = RunConfig::parse("[train]\narms = [\"sos\", \"first_order\"]\n", "x.toml", &[]).unwrap();
        assert_eq!(c.train.arms(), [Arm::Sos, Arm::FirstOrder]);
        assert_eq!(RunConfig::parse(&c.to_toml(), "x", &[]).unwrap(), c);
        assert_eq!("high_learner".parse::<Node>().unwrap().section(), "high");
        let e = "exec".parse::<Node>().unwrap_err();
        assert!(e.contains("exec") && e.contains("executor, replay"), "{e}");
        assert!(NODES.iter().all(|&n| n.name().parse::<Node>() == Ok(n)));
    }

    /// Over chains the high level has one action per chain; over the next skill one per skill,
    /// at the order of the longest chain.
    #[test]
    fn the_high_levels_actions() {
        let text = "[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[planner]\nkind = \"dqn\"\nchains = [\"wood\", \"wood>toolshed\", \"iron\"]\n[learner]\nmax_order = 2\n";
        let c = RunConfig::parse(text, "x", &[]).unwrap();
        assert_eq!((c.high_actions().unwrap().len(), c.high_spec().unwrap().actions), (3, 3));
        let c = RunConfig::parse(text, "x", &[("high.actions".into(), "sketch_next".into())]).unwrap();
        assert_eq!(c.high_actions().unwrap(), agent::HighActions::SketchNext { skills: 6, order: 2 });
        assert_eq!(c.high_spec().unwrap().actions, 6);
        let e = RunConfig::parse(text, "x", &[("high.actions".into(), "options".into())]).unwrap_err().to_string();
        assert!(e.contains("actions") && e.contains("sketch_next"), "{e}");
    }
}
