//! The settings that take one of a fixed set of values: serde enums (snake_case in a file) and
//! clap values, each defined once.

use serde::{Deserialize, Serialize};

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

impl Relabel {
    /// Whether a transition's chains are drawn (`relabel_sample` of them), not all or its own.
    pub fn draws(self) -> bool {
        matches!(self, Relabel::Sampled | Relabel::Singles)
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
        /// A host part's link to the run's other hosts (runs split over hosts only).
        Bridge => "bridge",
    }
}

setting! {
    /// What an actor host's nodes do while its link to the learner host is down
    /// (`bridge.on_link_loss`).
    LinkLoss {
        /// Hold the actors: without the replay's status the executor acts no further.
        Pause => "pause",
        /// Keep the episodes going: the bridge holds what the actors send (up to
        /// `bridge.spool` frames per stream) and sends it in order once the link is back.
        Continue => "continue",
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

/// The high-level network's head (`high.head`; `agent::spec::Parents`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HighHead {
    /// ψ(s, a) = V(s) + A(s, a) − mean A: every action's advantage on its own.
    #[default]
    Dueling,
    /// ψ(s, g1 → g2) = V(s) + A(s, g1) + A(s, g1 → g2) − mean: a chain's advantage adds to its
    /// first skill's alone, so what is learned of one chain moves every chain sharing its first
    /// skill.
    SharedFirst,
}

/// How the network sees the grid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    /// The paper's (A.5): one learned encoding per (cell, object) of the W × H grid.
    #[default]
    Grid,
    /// The same per-(position, object) encodings over the grid seen from the agent: position
    /// (f, r) holds what lies f cells ahead and r to the right, over a (2M−1)² window with
    /// M = max(W, H), so the whole grid is in view from anywhere; cells beyond the grid read
    /// as wall. "Facing wood" is one input wherever the agent stands, so what a skill learns in
    /// one layout holds in every other. Nothing is lost: with the direction (still a dense
    /// input) and the walls in view, the allocentric grid follows.
    Egocentric,
    /// The egocentric view plus, in the dense inputs, how many objects of each kind (ids 4–9)
    /// lie in each quarter around the agent (ahead, right, behind, left: one-hot 1 or ≥ 2):
    /// a summary that holds the same wherever in the window the objects are, which the
    /// per-position encodings have to learn position by position.
    EgocentricSectors,
}

impl View {
    pub fn parse(text: &str) -> std::result::Result<View, String> {
        match text {
            "grid" => Ok(View::Grid),
            "egocentric" => Ok(View::Egocentric),
            "egocentric_sectors" => Ok(View::EgocentricSectors),
            _ => Err(format!(
                "unknown view '{text}' (known: grid, egocentric, egocentric_sectors)"
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            View::Grid => "grid",
            View::Egocentric => "egocentric",
            View::EgocentricSectors => "egocentric_sectors",
        }
    }
}

/// The hand-over reward of a pair's row once its first skill succeeds (`learner.reward_form`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardForm {
    /// r ← 1[r_g1 > ρ]·ψ̄(s, a, rest): the paper's Algorithm 1.
    Paper,
    /// r ← 1[r_g1 > ρ]·γ·max_a' ψ̄(s', a', rest): values the state the next skill starts from.
    NextState,
}

impl RewardForm {
    pub fn parse(s: &str) -> Option<RewardForm> {
        match s {
            "paper" => Some(RewardForm::Paper),
            "next_state" => Some(RewardForm::NextState),
            _ => None,
        }
    }
}
