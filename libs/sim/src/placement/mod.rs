//! Minigrid Placement (the authors' `Loading`): put the red and the blue ball into the goal zone
//! (x ≤ 2). A ball dropped at the entrance (2,2) first blocks the deep cell (1,2) for ever, so
//! only a skill that looks ahead to the next ball solves the composite task.

mod model;
pub mod oracle;

use crate::core::*;
use crate::rng::Rng;
use crate::textmap::{bad_bool, check_steps, err, parse_bool, parse_num, MapError, MapParts};

pub const SKILL_NAMES: [&str; 2] = ["red", "blue"];
pub const RED: usize = 0;
pub const BLUE: usize = 1;
/// `PlacementState::balls[i]` when ball i is carried by the agent.
pub const CARRIED: u16 = u16::MAX;
/// A cell with x ≤ ZONE_MAX_X is in the goal zone.
pub const ZONE_MAX_X: usize = 2;
pub const HEIGHT: usize = 4;
pub const MIN_WIDTH: usize = 7;

/// Observation ids of Placement's own objects (1–3 are shared, see `core`).
pub const OBS_RED: u8 = 4;
pub const OBS_BLUE: u8 = 5;
pub const OBS_ZONE: u8 = 6;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PlacementTask {
    /// Skill task: put this ball (RED or BLUE) in the goal.
    Ball(usize),
    /// Composite task: both balls in the goal (sketch red, blue).
    Both,
}

impl PlacementTask {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "red" => Some(PlacementTask::Ball(RED)),
            "blue" => Some(PlacementTask::Ball(BLUE)),
            "both" => Some(PlacementTask::Both),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            PlacementTask::Ball(b) => SKILL_NAMES[b],
            PlacementTask::Both => "both",
        }
    }

    pub fn is_composite(self) -> bool {
        self == PlacementTask::Both
    }

    pub fn sketch(self) -> &'static [Skill] {
        match self {
            PlacementTask::Ball(RED) => &[Skill(0)],
            PlacementTask::Ball(_) => &[Skill(1)],
            PlacementTask::Both => &[Skill(0), Skill(1)],
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlacementConfig {
    pub width: usize,
    pub max_steps: u32,
    /// A ball inside the zone cannot be picked up again (the paper's setting).
    pub sticky: bool,
    /// Skill pre-training: with probability 1/2 the other ball starts inside the zone.
    pub curriculum: bool,
    pub task: PlacementTask,
}

impl Default for PlacementConfig {
    fn default() -> Self {
        PlacementConfig {
            width: 8,
            max_steps: 50,
            sticky: true,
            curriculum: false,
            task: PlacementTask::Both,
        }
    }
}

impl PlacementConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.width < MIN_WIDTH || self.width > 64 {
            return Err(format!(
                "placement width must be in {MIN_WIDTH}..=64, got {}",
                self.width
            ));
        }
        if self.max_steps == 0 {
            return Err("max_steps must be positive".into());
        }
        if self.curriculum && self.task.is_composite() {
            return Err(
                "the curriculum option applies to the skill tasks red and blue, not to both".into(),
            );
        }
        Ok(())
    }
}

/// The part of a Placement state that changes: agent cell, direction and where each ball is
/// (a cell index `y * width + x`, or `CARRIED`). Small and `Copy`, so the oracle can search it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PlacementState {
    pub agent: u16,
    pub dir: u8,
    pub balls: [u16; 2],
}

impl PlacementState {
    #[inline]
    pub fn carrying(&self) -> Option<usize> {
        self.balls.iter().position(|&b| b == CARRIED)
    }

    #[inline]
    pub fn ball_at(&self, cell: u16) -> Option<usize> {
        self.balls.iter().position(|&b| b == cell)
    }
}

/// The fixed part of a layout (walls) plus the rules in force; `step` is the real dynamics,
/// shared by the environment and the oracle's search.
#[derive(Clone, Debug, PartialEq)]
pub struct PlacementLayout {
    pub width: usize,
    pub height: usize,
    pub walls: Vec<bool>,
    pub sticky: bool,
}

impl PlacementLayout {
    /// The standard layout (docs/environments.md): border walls plus (1,1) and (2,1).
    pub fn standard(width: usize, sticky: bool) -> Self {
        let mut walls = vec![false; width * HEIGHT];
        for y in 0..HEIGHT {
            for x in 0..width {
                if x == 0 || y == 0 || x == width - 1 || y == HEIGHT - 1 {
                    walls[y * width + x] = true;
                }
            }
        }
        walls[width + 1] = true;
        walls[width + 2] = true;
        PlacementLayout {
            width,
            height: HEIGHT,
            walls,
            sticky,
        }
    }

    #[inline]
    pub fn cell(&self, x: usize, y: usize) -> u16 {
        (y * self.width + x) as u16
    }

    #[inline]
    pub fn xy(&self, cell: u16) -> (usize, usize) {
        (cell as usize % self.width, cell as usize / self.width)
    }

    #[inline]
    pub fn in_zone(&self, cell: u16) -> bool {
        cell != CARRIED && (cell as usize % self.width) <= ZONE_MAX_X
    }

    #[inline]
    pub fn ball_in_goal(&self, s: &PlacementState, ball: usize) -> bool {
        self.in_zone(s.balls[ball])
    }

    /// The front cell, or None when it would leave the grid.
    #[inline]
    pub fn front(&self, s: &PlacementState) -> Option<u16> {
        let (x, y) = self.xy(s.agent);
        let (dx, dy) = DIR_VEC[s.dir as usize];
        let (fx, fy) = (x as i32 + dx, y as i32 + dy);
        if fx < 0 || fy < 0 || fx >= self.width as i32 || fy >= self.height as i32 {
            return None;
        }
        Some(self.cell(fx as usize, fy as usize))
    }

    /// Applies one action (Minigrid semantics) and returns the skill-success bits of the step.
    #[inline]
    pub fn step(&self, s: &mut PlacementState, action: u8) -> u8 {
        let before = [self.ball_in_goal(s, RED), self.ball_in_goal(s, BLUE)];
        match action {
            ACTION_LEFT => s.dir = turn_left(s.dir),
            ACTION_RIGHT => s.dir = turn_right(s.dir),
            ACTION_FORWARD => {
                if let Some(f) = self.front(s) {
                    if !self.walls[f as usize] && s.ball_at(f).is_none() {
                        s.agent = f;
                    }
                }
            }
            ACTION_PICKUP => {
                if let Some(f) = self.front(s) {
                    if let Some(b) = s.ball_at(f) {
                        let stuck = self.sticky && self.in_zone(f);
                        if s.carrying().is_none() && !stuck {
                            s.balls[b] = CARRIED;
                        }
                    }
                }
            }
            ACTION_DROP => {
                if let (Some(f), Some(b)) = (self.front(s), s.carrying()) {
                    if !self.walls[f as usize] && s.ball_at(f).is_none() {
                        s.balls[b] = f;
                    }
                }
            }
            _ => {} // toggle and done do nothing here
        }
        let mut success = 0;
        for (b, was) in before.into_iter().enumerate() {
            if !was && self.ball_in_goal(s, b) {
                success |= 1 << b;
            }
        }
        success
    }
}

/// One Placement environment: layout, state, step counter and task.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    pub config: PlacementConfig,
    pub layout: PlacementLayout,
    pub state: PlacementState,
    pub step_count: u32,
}

impl Placement {
    /// A new environment with a freshly sampled layout.
    pub fn new(config: PlacementConfig, rng: &mut Rng) -> Self {
        let layout = PlacementLayout::standard(config.width, config.sticky);
        let state = PlacementState {
            agent: 0,
            dir: 2,
            balls: [0, 0],
        };
        let mut env = Placement {
            config,
            layout,
            state,
            step_count: 0,
        };
        env.reset(rng);
        env
    }

    /// Samples a start state (docs/environments.md, "Placement").
    pub fn reset(&mut self, rng: &mut Rng) {
        let w = self.config.width;
        let l = &self.layout;
        let mut balls = [l.cell(4, 1), l.cell(5, 1)];
        if self.config.curriculum {
            if let PlacementTask::Ball(task_ball) = self.config.task {
                if rng.chance(0.5) {
                    balls[1 - task_ball] = l.cell(1 + rng.below(2), 2);
                }
            }
        }
        let agent = l.cell(3 + rng.below(w - 5), 2);
        self.state = PlacementState {
            agent,
            dir: 2,
            balls,
        };
        self.step_count = 0;
    }

    #[inline]
    pub fn step(&mut self, action: u8) -> StepResult {
        self.step_count += 1;
        let before_both = self.both_in_goal();
        let success = self.layout.step(&mut self.state, action);
        let mut r = StepResult {
            skill_success: success,
            ..Default::default()
        };
        for b in 0..2 {
            if success & (1 << b) != 0 {
                r.skill_rewards[b] = 1.0;
            }
        }
        match self.config.task {
            PlacementTask::Ball(b) => {
                r.reward = r.skill_rewards[b];
                r.terminated = self.layout.ball_in_goal(&self.state, b);
            }
            PlacementTask::Both => {
                let both = self.both_in_goal();
                r.reward = if both && !before_both { 1.0 } else { 0.0 };
                r.terminated = both;
            }
        }
        r.truncated = self.step_count >= self.config.max_steps;
        r
    }

    pub fn both_in_goal(&self) -> bool {
        self.layout.ball_in_goal(&self.state, RED) && self.layout.ball_in_goal(&self.state, BLUE)
    }

    /// Whether the skill's goal already holds (the sketch follower skips such skills).
    pub fn skill_done(&self, skill: Skill) -> bool {
        self.layout.ball_in_goal(&self.state, skill.index())
    }

    pub fn obs_len(&self) -> usize {
        self.layout.width * self.layout.height + 2
    }

    /// Grid ids (row-major, agent drawn over its cell), then direction, then carrying
    /// (0 nothing, 1 red, 2 blue).
    pub fn write_obs(&self, out: &mut [u8]) {
        let l = &self.layout;
        let n = l.width * l.height;
        let grid = &mut out[..n];
        for (i, g) in grid.iter_mut().enumerate() {
            *g = if l.walls[i] {
                OBS_WALL
            } else if i % l.width <= ZONE_MAX_X {
                OBS_ZONE
            } else {
                OBS_EMPTY
            };
        }
        for (b, id) in [(RED, OBS_RED), (BLUE, OBS_BLUE)] {
            if self.state.balls[b] != CARRIED {
                grid[self.state.balls[b] as usize] = id;
            }
        }
        grid[self.state.agent as usize] = OBS_AGENT;
        out[n] = self.state.dir;
        out[n + 1] = self.state.carrying().map_or(0, |b| b as u8 + 1);
    }
}

/// Text maps of Placement (`textmap`): its rows, its header and its parser.
impl Placement {
    /// The rows, agent drawn as `>v<^`.
    pub(crate) fn map_rows(&self) -> Vec<String> {
        let l = &self.layout;
        (0..l.height)
            .map(|y| {
                (0..l.width)
                    .map(|x| {
                        let c = l.cell(x, y);
                        if c == self.state.agent {
                            AGENT_CHARS[self.state.dir as usize]
                        } else if l.walls[c as usize] {
                            '#'
                        } else {
                            match self.state.ball_at(c) {
                                Some(RED) => 'r',
                                Some(_) => 'b',
                                None => '.',
                            }
                        }
                    })
                    .collect()
            })
            .collect()
    }

    /// The header line: the options, and the state the grid cannot show.
    pub(crate) fn map_header(&self) -> String {
        let c = &self.config;
        let mut h = format!(
            "placement task={} max_steps={} sticky={}",
            c.task.name(),
            c.max_steps,
            c.sticky
        );
        if c.curriculum {
            h.push_str(" curriculum=true");
        }
        if self.step_count > 0 {
            h.push_str(&format!(" step={}", self.step_count));
        }
        if let Some(b) = self.state.carrying() {
            h.push_str(&format!(" carrying={}", SKILL_NAMES[b]));
        }
        h
    }

    /// The environment a map's cells and options describe.
    pub(crate) fn from_map(m: &MapParts) -> Result<Placement, MapError> {
        let (width, height, agent, dir, cells) = (m.width, m.height, m.agent, m.dir, &m.cells);
        let at = |cell: usize| m.at(cell);
        let mut config = PlacementConfig {
            width,
            ..Default::default()
        };
        let mut step_count = 0;
        let mut carrying = None;
        for &(k, v, c) in m.options {
            match k {
                "task" => {
                    config.task =
                        PlacementTask::parse(v).ok_or_else(|| MapError { line: 1, column: c, message: format!("unknown placement task '{v}' (known: red, blue, both)") })?
                }
                "max_steps" => config.max_steps = parse_num(v, c)?,
                "step" => step_count = parse_num(v, c)?,
                "sticky" => config.sticky = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                "curriculum" => config.curriculum = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                "carrying" => {
                    carrying = Some(match v {
                        "red" => RED,
                        "blue" => BLUE,
                        _ => return err(1, c, format!("carrying must be red or blue, got '{v}'")),
                    })
                }
                _ => return err(1, c, format!("unknown placement option '{k}' (known: task, max_steps, sticky, curriculum, step, carrying)")),
            }
        }
        check_steps(config.max_steps, step_count)?;
        let mut walls = vec![false; width * height];
        let mut balls = [None, None];
        for (i, &ch) in cells.iter().enumerate() {
            let (line, column) = at(i);
            match ch {
                '#' => walls[i] = true,
                '.' => {}
                'r' | 'b' => {
                    let b = if ch == 'r' { RED } else { BLUE };
                    if balls[b].is_some() {
                        return err(line, column, format!("a second {} ball", SKILL_NAMES[b]));
                    }
                    balls[b] = Some(i as u16);
                }
                _ => {
                    return err(
                        line,
                        column,
                        format!("unknown placement cell '{ch}' (expected # . r b or > v < ^)"),
                    )
                }
            }
        }
        let mut state = PlacementState {
            agent,
            dir,
            balls: [CARRIED, CARRIED],
        };
        for (b, &ball) in balls.iter().enumerate() {
            match (ball, carrying == Some(b)) {
                (Some(cell), false) => state.balls[b] = cell,
                (None, true) => {}
                (Some(cell), true) => {
                    let (line, column) = at(cell as usize);
                    return err(
                        line,
                        column,
                        format!("the {} ball is on the grid and carried", SKILL_NAMES[b]),
                    );
                }
                (None, false) => {
                    return err(
                        2,
                        1,
                        format!(
                            "no {} ball ('{}')",
                            SKILL_NAMES[b],
                            if b == 0 { 'r' } else { 'b' }
                        ),
                    )
                }
            }
        }
        let layout = PlacementLayout {
            width,
            height,
            walls,
            sticky: config.sticky,
        };
        Ok(Placement {
            config,
            layout,
            state,
            step_count,
        })
    }
}
