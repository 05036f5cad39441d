//! The seam a domain plugs into. A domain is one module that implements [`DomainModel`] for
//! its environment type, and one line in `registry.rs`'s `domains!` list. The list generates
//! the types everything else uses ([`crate::Domain`], [`crate::Task`], [`crate::EnvConfig`],
//! [`crate::Env`] and the oracle's caches) with their dispatch, so the env node, the planner,
//! the executor, the network's input encoding, the config's `[env]` section, text maps,
//! rendering, the exact oracle and every command reach the new domain through them.

use std::fmt::Debug;
use std::hash::Hash;

use crate::core::{Skill, StepResult, OBS_EMPTY};
use crate::oracle::solver::Solver;
use crate::rng::Rng;
use crate::textmap::{MapError, MapParts};

/// An RGB colour (terminal and PNG rendering).
pub type Rgb = [u8; 3];

/// How a text map's cell is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Glyph {
    Floor,
    Wall,
    /// A ball or other object one picks up: a large disc.
    Disc(Rgb),
    /// A resource: a small disc.
    Item(Rgb),
    /// A fixed station: a square.
    Block(Rgb),
}

/// How the network reads one byte of an observation after the grid (the first of them is the
/// agent's direction).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dense {
    /// `k` inputs, one-hot, the byte clamped to `k − 1`.
    OneHot(usize),
    /// One input: the byte is not 0.
    Flag,
    /// One-hot over `k` like `OneHot`, but part of the composite task's description (a sketch
    /// slot, a task id): left at 0 by a network that does not see the task.
    Task(usize),
}

impl Dense {
    /// The inputs the byte takes.
    pub const fn width(self) -> usize {
        match self {
            Dense::OneHot(k) | Dense::Task(k) => k,
            Dense::Flag => 1,
        }
    }
}

/// The `[env]` options of a config (and `sos env sample`'s flags) a domain builds its config
/// from; each domain takes the ones it has ([`DomainModel::OPTIONS`]). The defaults are every
/// domain's defaults.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnvOptions {
    /// Grid side (0: the domain's default).
    pub size: usize,
    pub max_steps: u32,
    pub sticky: bool,
    pub curriculum: bool,
    pub ring: bool,
    pub dist_bonus: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            size: 0,
            max_steps: 50,
            sticky: true,
            curriculum: false,
            ring: true,
            dist_bonus: false,
        }
    }
}

/// What the exact oracle shares across domains: the solver's buffers, the stages that cannot
/// complete, and the count of plans made.
#[derive(Default)]
pub struct OracleScratch {
    pub solver: Solver,
    pub impossible: Vec<bool>,
    pub plans: u64,
}

/// One domain: its tasks, its configuration, its dynamics and observation, its text map and
/// look, its network input layout and its exact oracle.
pub trait DomainModel: Clone + Debug + PartialEq + Sized + 'static {
    type Task: Copy + Debug + PartialEq + Eq + Hash + 'static;
    type Config: Copy + Debug + PartialEq + 'static;
    /// What the exact oracle keeps between plans (graphs, values).
    type Oracle: Default;

    /// The name configs, text maps and commands use (the lower-cased `domains!` variant).
    const NAME: &'static str;
    const SKILL_NAMES: &'static [&'static str];
    /// The observation bytes after the grid, as the network reads them.
    const DENSE: &'static [Dense];
    /// The [`EnvOptions`] this domain takes besides `size` and `max_steps` (by field name).
    const OPTIONS: &'static [&'static str];

    // Tasks.
    fn parse_task(name: &str) -> Option<Self::Task>;
    fn task_name(task: Self::Task) -> &'static str;
    fn is_composite(task: Self::Task) -> bool;
    /// The skills that solve the task, in order (a skill task's sketch is the skill itself).
    fn sketch(task: Self::Task) -> &'static [Skill];
    /// The sketch the composite oracle follows (default: the task's).
    fn oracle_sketch(task: Self::Task) -> &'static [Skill] {
        Self::sketch(task)
    }
    /// Every task, skill tasks first: a task's index is its one-byte code on the bus.
    fn tasks() -> Vec<Self::Task>;
    /// The task's index in [`DomainModel::tasks`], without building the list (the env node
    /// writes it into every observation).
    fn task_code(task: Self::Task) -> u8;
    fn task_from_code(code: u8) -> Option<Self::Task> {
        Self::tasks().get(code as usize).copied()
    }

    // Configurations.
    fn default_config(task: Self::Task) -> Self::Config;
    fn configure(task: Self::Task, options: &EnvOptions) -> Self::Config;
    fn config_task(config: &Self::Config) -> Self::Task;
    fn set_config_task(config: &mut Self::Config, task: Self::Task);
    fn max_steps(config: &Self::Config) -> u32;
    fn validate(config: &Self::Config) -> Result<(), String>;
    /// The observation's length: the grid, then one byte per [`DomainModel::DENSE`] entry.
    fn obs_len(config: &Self::Config) -> usize {
        let (w, h) = Self::grid_size(config);
        w * h + Self::DENSE.len()
    }
    /// The grid's width and height (the first W·H bytes of an observation).
    fn grid_size(config: &Self::Config) -> (usize, usize);
    /// Turns off the options that only skill pre-training uses (the composite tasks' setting).
    fn for_composing(config: &mut Self::Config);

    // The environment.
    fn new(config: &Self::Config, rng: &mut Rng) -> Self;
    fn config(&self) -> Self::Config;
    fn set_config(&mut self, config: Self::Config);
    fn reset(&mut self, rng: &mut Rng);
    /// One step. Actions outside 0..7 act as `done`.
    fn step(&mut self, action: u8) -> StepResult;
    fn step_count(&self) -> u32;
    /// Whether the skill's goal already holds.
    fn skill_done(&self, skill: Skill) -> bool;
    /// Writes the observation into `out[..obs_len]`.
    fn write_obs(&self, out: &mut [u8]);
    /// Agent cell (x, y) and direction.
    fn agent(&self) -> (usize, usize, u8);
    /// The object id the agent stands on (what the observation's agent id hides).
    fn under_agent(&self) -> u8 {
        OBS_EMPTY
    }
    /// Rebuilds the state from an observation, the step counter and the object under the agent.
    fn from_observation(
        config: &Self::Config,
        obs: &[u8],
        step_count: u32,
        under: u8,
    ) -> Result<Self, String>;
    /// What the agent carries in its hands (a ball), by name.
    fn carrying(&self) -> Option<&'static str> {
        None
    }
    /// What the agent holds in its inventory, by name, sorted.
    fn inventory(&self) -> Vec<&'static str> {
        Vec::new()
    }

    // Text maps and rendering.
    /// The header line: the domain's name, its options, and the state the grid cannot show.
    fn map_header(&self) -> String;
    /// The rows, the agent drawn as `>v<^`.
    fn map_rows(&self) -> Vec<String>;
    fn from_map(parts: &MapParts) -> Result<Self, MapError>;
    /// How the character `ch` at (x, y) of [`DomainModel::map_rows`] is drawn.
    fn glyph(&self, ch: char, x: usize, y: usize) -> Glyph;
    /// Whether the floor at (x, y) is a goal zone (drawn tinted).
    fn is_zone(&self, _x: usize, _y: usize) -> bool {
        false
    }
    /// The inventory strip under a PNG: one colour per carried or held thing.
    fn inventory_colors(&self) -> Vec<Rgb>;
    /// A mark for what the agent stands on, if anything.
    fn under_agent_color(&self) -> Option<Rgb> {
        None
    }

    // The exact oracle.
    /// The optimal action for `chain` (normalised, g1 first), ties broken by `rng`; None when
    /// g1 cannot complete from here.
    fn oracle_act(
        cache: &mut Self::Oracle,
        scratch: &mut OracleScratch,
        env: &Self,
        chain: &[Skill],
        rng: &mut Rng,
    ) -> Option<u8>;
    /// The steps the chain just planned by `oracle_act` needs from this state.
    fn oracle_steps(cache: &Self::Oracle, env: &Self, chain: &[Skill]) -> u32;
}
