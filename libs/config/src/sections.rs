//! The sections of a run config, one struct each: every field documented, its default in code.

use serde::{Deserialize, Serialize};
use sim::{Domain, EnvConfig, Task};

use crate::*;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Base seed; each node derives its own streams from it.
    pub seed: u64,
    /// Seconds a node gets to exit after SIGTERM before SIGKILL.
    pub grace_s: f64,
    /// Stop the run after this many env steps in all (0: run until stopped).
    pub max_env_steps: u64,
    /// Lockstep between the actors and the learners ([`crate::Lockstep`]): every checkpoint,
    /// `eval.json` and episode record is a function of the config and the seed alone, under any
    /// load. Off, the actors run as fast as the replay's rate limiter lets them and the weights
    /// they act with depend on timing. One host only.
    pub deterministic: bool,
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
    /// The host part this node set is (`[hosts]`; set by `sos run --host`): "" runs every node
    /// on this host.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub host: String,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            seed: 0,
            grace_s: 3.0,
            max_env_steps: 0,
            deterministic: false,
            state_dir: String::new(),
            spin_us: None,
            hang_s: 60.0,
            metrics_rotate_mb: 64,
            host: String::new(),
        }
    }
}

/// One host of a run split over hosts (`[hosts.NAME]`): the nodes it runs. The host with the
/// replay server (and so the learners, which ask it for batches on the same host) is the
/// learner host; the others are actor hosts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct HostSection {
    /// The nodes this host runs (every node of the run on exactly one host; the replay and the
    /// learners on the same one).
    pub nodes: Vec<Node>,
    /// An actor host's way to the learner host's bridge when it is not `bridge.endpoint` (a
    /// forwarded port, a tunnel); empty: `bridge.endpoint`.
    pub connect: String,
}

/// The link between the hosts of a run split over hosts (`[hosts]`): each host part runs a bridge
/// node, which carries the actors' transitions and metrics to the learner host and the
/// learners' weights and the replay's status back, over Zenoh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeSection {
    /// The Zenoh endpoint the learner host's bridge listens on and the actor hosts' bridges
    /// connect to, e.g. "tcp/127.0.0.1:7447" (explicit: multicast scouting and gossip are off).
    pub endpoint: String,
    /// Messages of one stream the bridge buffers towards the link before it holds its senders
    /// back (transitions: the executor then waits; weights and status keep only the newest).
    pub queue: usize,
    /// Samples the actor side's publisher keeps for the learner side to recover what a broken
    /// link lost (Zenoh's advanced publisher cache).
    pub cache: usize,
    /// What an actor host does while its link is down: `pause` its actors, or let them
    /// `continue` into the bridge's spool.
    pub on_link_loss: LinkLoss,
    /// Frames per stream an actor host's bridge holds while the link is down
    /// (`on_link_loss = "continue"`); full, the actors wait.
    pub spool: usize,
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
    pub restart: RestartPolicy,
}

impl Default for BridgeSection {
    fn default() -> Self {
        BridgeSection {
            endpoint: "tcp/127.0.0.1:7447".into(),
            queue: 256,
            cache: 4096,
            on_link_loss: LinkLoss::Pause,
            spool: 8192,
            restart: RestartPolicy::Always,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvSection {
    /// `placement` or `crafting`.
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
    /// Steps after which an episode ends unfinished.
    pub max_steps: u32,
    /// Placement: balls in the zone cannot be picked up again.
    pub sticky: bool,
    /// Placement skill tasks: the other ball starts in the zone with probability 1/2.
    pub curriculum: bool,
    /// Crafting: objects only next to the wall.
    pub ring: bool,
    /// Crafting: the distance bonus on skill rewards.
    pub dist_bonus: bool,
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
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
            "skills" => domain
                .skill_names()
                .iter()
                .map(|n| Task::parse(domain, n))
                .collect::<Result<Vec<_>, _>>()?,
            "composites" => Task::composite_tasks(domain),
            list => list
                .split(',')
                .map(|n| {
                    Task::parse(domain, n.trim()).map_err(|e| {
                        format!("env.task: {e} (or 'skills', 'composites', or a comma list)")
                    })
                })
                .collect::<Result<Vec<_>, _>>()?,
        };
        if tasks.iter().any(|t| t.is_composite()) && tasks.iter().any(|t| !t.is_composite()) {
            return Err(format!(
                "env.task '{}' mixes skill and composite tasks",
                self.task
            ));
        }
        Ok(tasks)
    }

    /// The environment configuration, with the first of [`EnvSection::tasks`] (the env node
    /// sets each episode's task when there are several).
    pub fn env_config(&self) -> Result<EnvConfig, String> {
        let task = self.tasks()?[0];
        let options = sim::domain::EnvOptions {
            size: self.size,
            max_steps: self.max_steps,
            sticky: self.sticky,
            curriculum: self.curriculum,
            ring: self.ring,
            dist_bonus: self.dist_bonus,
        };
        let config = EnvConfig::configure(task, &options);
        config.validate().map_err(|e| format!("env: {e}"))?;
        if config.obs_len() > MAX_OBS_LEN {
            return Err(format!(
                "env: observations of {} bytes exceed the bus limit of {MAX_OBS_LEN}",
                config.obs_len()
            ));
        }
        if !(1..=MAX_ENVS).contains(&self.envs) {
            return Err(format!(
                "env.envs must be in 1..={MAX_ENVS}, got {}",
                self.envs
            ));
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
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
    pub restart: RestartPolicy,
}

impl Default for PlannerSection {
    fn default() -> Self {
        PlannerSection {
            kind: PlannerKind::Sketch,
            order: 1,
            chains: Vec::new(),
            checkpoint: String::new(),
            restart: RestartPolicy::Always,
        }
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
    /// Learned backend: env steps over which ε anneals from `epsilon_start` to `epsilon`.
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
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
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
    /// The share of each skills' batch drawn uniformly from the transitions where some skill
    /// succeeded (a skill reward above `executor.rho`), with importance weight 1; the rest by
    /// priority (0: all by priority, as the paper's PER).
    pub success_share: f64,
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
    pub restart: RestartPolicy,
}

impl Default for ReplaySection {
    fn default() -> Self {
        ReplaySection {
            capacity: 1_000_000,
            alpha: 0.5,
            eps: 1e-6,
            min_size: 20_000,
            tolerance_inserts: 1000,
            snapshot_every_s: 30.0,
            success_share: 0.0,
            restart: RestartPolicy::Always,
        }
    }
}

/// The learner: double DQN with PER and dueling heads, SOS relabelling (paper Tables 3/4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// Start the replay server and the learner with this node set.
    pub enabled: bool,
    /// Transitions per update (before relabelling adds rows).
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Discount γ.
    pub gamma: f64,
    /// The gradients' global norm is clipped to this.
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
    /// With `sampled` or `singles`: a transition that finished a skill takes every chain
    /// starting with that skill (their hand-over rows) among its drawn chains, before the draw.
    pub relabel_handovers: bool,
    /// A higher-order row whose first skill has not succeeded keeps that skill's reward below ρ
    /// (the distance bonus) instead of the paper's 0.
    pub pending_bonus: bool,
    /// Longest chain the network takes (its chain slots).
    pub max_order: usize,
    /// Width of each cell's learned embedding (the paper's per-cell encodings).
    pub embed: usize,
    /// Units of the hidden layer.
    pub hidden: usize,
    /// How the network sees the grid: "grid" (the paper's per-cell encodings) or "egocentric"
    /// (the same encodings over the grid seen from the agent; see `View`).
    pub view: View,
    /// Units of the object set encoder (0: none, the paper's network): every object of the
    /// egocentric view valued on its own under the row's chain, from its kind, its place from
    /// the agent and the steps to the nearest object of each kind, then pooled into the first
    /// layer (`agent::Spec::objects`). Needs an egocentric view; at most 256.
    pub objects: usize,
    /// Layers of the object set encoder's per-object MLP: 1 (the units that read the chain are
    /// pooled) or 2 (a second layer of as many units per object; `agent::Spec::object_layers`).
    pub object_layers: usize,
    /// Whether the first layer keeps the paper's per-position encodings (a projection of each
    /// cell's object at each position; `agent::Spec::positions`). False leaves the object set
    /// encoder alone to read the view, which in the exact-target fit of Crafting's pairs learns
    /// faster and further. False needs `objects` > 0.
    pub positions: bool,
    /// Whether the object set encoder also reads the 3 × 3 cells around the agent, one-hot
    /// (`agent::Spec::object_local`): the walls and what lies beside the agent, which the
    /// objects alone do not show, for `positions = false`. Needs `objects` > 0.
    pub object_local: bool,
    /// Whether the skills' network sees the composite task (Crafting's sketch slots and task
    /// id, as the paper's A.5 concatenates the sketch). Skill tasks have an empty sketch, so
    /// skills meet these inputs first inside a composite task; false leaves them at 0.
    pub task_inputs: bool,
    /// Threads an update runs on, the skills' learner's and the high level's (1 or 2): a
    /// batch's items are cut in two halves whose forward and backward passes run on their own
    /// and whose gradients are summed, so the numbers are the same on 1 and 2. Not in the
    /// paper; 2 takes a second core when one is free.
    pub threads: usize,
    /// Publish weights to the executor every this many updates.
    pub publish_every: u64,
    /// Checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// The run's training budget: the learner checkpoints and exits when the replay has seen
    /// this many env steps (0: train until stopped).
    pub budget_env_steps: u64,
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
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
            relabel_handovers: false,
            pending_bonus: false,
            max_order: 2,
            embed: 8,
            hidden: 256,
            view: View::Grid,
            objects: 0,
            object_layers: 1,
            positions: true,
            object_local: false,
            task_inputs: true,
            threads: 2,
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
    /// Transitions per update.
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Discount γ (per env step: a chain of k steps is discounted by γ^k).
    pub gamma: f64,
    /// The gradients' global norm is clipped to this.
    pub grad_clip: f64,
    /// Env steps per update (samples per env step = batch / replay_frequency).
    pub replay_frequency: u64,
    /// Env steps between copies of the online network into the target network.
    pub target_update: u64,
    /// Prioritized replay weight β (α and ε are the replay's).
    pub beta: f64,
    /// Width of each cell's learned embedding.
    pub embed: usize,
    /// Units of the hidden layer.
    pub hidden: usize,
    /// How the high-level network sees the grid (as `learner.view`).
    pub view: View,
    /// Units of an object set encoder in the high-level network, as the skills'
    /// `learner.objects` (0: none, the paper's network): each object of the egocentric view is
    /// valued on its own under the task, the sketch and the items held, then pooled. Not in the
    /// paper.
    pub objects: usize,
    /// Layers of its per-object MLP (1 or 2), as `learner.object_layers`.
    pub object_layers: usize,
    /// Whether the first layer reads the paper's per-position encodings of the cells (false:
    /// only the dense inputs and the object set encoder), as `learner.positions`.
    pub positions: bool,
    /// Whether the encoder's units also read the 3 × 3 cells around the agent, as
    /// `learner.object_local`.
    pub object_local: bool,
    /// The network's head: `dueling` (every action's advantage on its own) or `shared_first`
    /// (ψ(s, g1 → g2) = V(s) + A(s, g1) + A(s, g1 → g2), a chain's advantage added
    /// to its first skill's). Both are dueling heads of the same function class; the paper does
    /// not say which its high level has.
    pub head: HighHead,
    /// Publish weights to the planner every this many updates.
    pub publish_every: u64,
    /// Checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// The high-level table: capacity (transitions) and learn start (env steps).
    pub capacity: usize,
    /// Learn start: updates begin after this many env steps of high-level transitions.
    pub min_size: u64,
    /// ε-greedy over chains: `epsilon_start` annealed to `epsilon` over `epsilon_decay_steps`
    /// env steps; uniformly random chains until the learner's first update when
    /// `warmup_random` (0 and 0 for a greedy planner).
    pub epsilon: f64,
    /// ε at the first trained policy (see `epsilon`).
    pub epsilon_start: f64,
    /// Env steps over which ε anneals from `epsilon_start` to `epsilon`.
    pub epsilon_decay_steps: u64,
    /// Uniformly random chains until the learner's first update.
    pub warmup_random: bool,
    /// In a training run: compose the newest high-level checkpoint every this many env steps
    /// (0: never) into `<arm>/high/checks.jsonl`, over `check_episodes` episodes per eval task.
    pub check_every_env_steps: u64,
    /// Episodes per eval task of each check.
    pub check_episodes: usize,
    /// In a training run's high-level stage, its checks and `sos eval`: a chain the high level
    /// chose ends after this many steps if its first skill has not succeeded, and the high
    /// level chooses again (0: `executor.skill_step_limit`, whose 50 is a Crafting episode).
    pub skill_step_limit: u32,
    /// What the launcher does when the node exits: `always` restart it, `on_failure` (a non-zero exit) or `never`.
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
            view: View::Grid,
            head: HighHead::Dueling,
            objects: 0,
            object_layers: 1,
            positions: true,
            object_local: false,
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
            skill_step_limit: 0,
            restart: RestartPolicy::OnFailure,
        }
    }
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
    /// Episodes per eval task of `sos eval` at the end of training.
    pub eval_episodes: usize,
    /// While an arm trains, compose its newest checkpoint on the composite tasks every this many
    /// env steps (0: never), to see when the composed skills start to work.
    pub check_every_env_steps: u64,
    /// Episodes per check and eval task.
    pub check_episodes: usize,
    /// Keep the checkpoint every check composed, in `<arm>/checked/<env steps>/` (the high
    /// stage's in `<arm>/high/checked/`): a learner folder that the examples (`crafting_lookahead`,
    /// …) read like the arm's own, so any check can be measured again later. About 9 MB each for
    /// the quick Crafting config. Needs the checks of at least one stage on.
    pub keep_checked: bool,
    /// Arms trained at once, each its own node set (1: one after another). Above 1, arm ARM's
    /// node sets run as run `RUN-ARM` (its bus, logs, `sos ps`/`monitor`/`swap`/`stop`); its
    /// checkpoints stay in `runs/RUN/ARM`, and `sos stop --run RUN` stops every arm.
    pub jobs: usize,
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
            keep_checked: false,
            jobs: 1,
        }
    }
}
