//! What both domains share: Minigrid's actions and directions, a step's outcome, object ids.

/// Minigrid's action numbering (docs/environments.md, "What both share").
pub const NUM_ACTIONS: usize = 7;
pub const ACTION_LEFT: u8 = 0;
pub const ACTION_RIGHT: u8 = 1;
pub const ACTION_FORWARD: u8 = 2;
pub const ACTION_PICKUP: u8 = 3;
pub const ACTION_DROP: u8 = 4;
pub const ACTION_TOGGLE: u8 = 5;
pub const ACTION_DONE: u8 = 6;

pub const ACTION_NAMES: [&str; NUM_ACTIONS] = [
    "left", "right", "forward", "pickup", "drop", "toggle", "done",
];

/// The largest number of skills a domain has (Crafting: 6); sizes the per-skill reward vector.
pub const MAX_SKILLS: usize = 6;
/// The longest skill chain g1 → … → gn anything here takes: the networks' chain slots and the
/// wire's chain fields (`messages` and `agent` use this one).
pub const MAX_ORDER: usize = 4;

/// Direction vectors for 0 = east, 1 = south, 2 = west, 3 = north (y grows downward).
pub const DIR_VEC: [(i32, i32); 4] = [(1, 0), (0, 1), (-1, 0), (0, -1)];

/// The agent as drawn in text maps, indexed by direction.
pub const AGENT_CHARS: [char; 4] = ['>', 'v', '<', '^'];

/// Observation ids shared by both domains (docs/environments.md, "What the networks observe").
pub const OBS_EMPTY: u8 = 1;
pub const OBS_WALL: u8 = 2;
pub const OBS_AGENT: u8 = 3;

#[inline]
pub fn turn_left(dir: u8) -> u8 {
    (dir + 3) & 3
}

#[inline]
pub fn turn_right(dir: u8) -> u8 {
    (dir + 1) & 3
}

pub use crate::registry::Domain;

/// A low-level skill, as an index into its domain's skill list
/// (Placement: red, blue; Crafting: wood, grass, iron, toolshed, workbench, factory).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Skill(pub u8);

impl Skill {
    #[inline]
    pub fn index(self) -> usize {
        self.0 as usize
    }

    #[inline]
    pub fn bit(self) -> u8 {
        1 << self.0
    }
}

/// What one step did: the task's reward, the two ways an episode ends, and the reward and success
/// of *every* skill of the domain (the executor and the SOS relabelling need r_g for all g).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepResult {
    pub reward: f64,
    /// The task's goal holds (no bootstrapping past this step).
    pub terminated: bool,
    /// The step counter reached `max_steps` (bootstrapping continues).
    pub truncated: bool,
    /// r_g(s, a) for each skill g of the domain; entries past `num_skills` stay 0.
    pub skill_rewards: [f64; MAX_SKILLS],
    /// Bit g is set when skill g succeeded on this step (its goal event happened).
    pub skill_success: u8,
}

impl StepResult {
    #[inline]
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}
