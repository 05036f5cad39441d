//! Crafting (Andreas et al. 2016 recipes in Minigrid): collect wood, grass and iron, use the
//! toolshed, workbench and factory, and make the 8 products of the composite tasks.

mod model;
pub mod oracle;

use crate::core::*;
use crate::rng::Rng;
use crate::textmap::{bad_bool, check_steps, err, parse_bool, parse_num, MapError, MapParts};

pub const SKILL_NAMES: [&str; 6] = ["wood", "grass", "iron", "toolshed", "workbench", "factory"];
pub const WOOD: u8 = 0;
pub const GRASS: u8 = 1;
pub const IRON: u8 = 2;
pub const TOOLSHED: u8 = 3;
pub const WORKBENCH: u8 = 4;
pub const FACTORY: u8 = 5;

/// Product names in task-id order (task id = index + 1 in the observation).
pub const PRODUCT_NAMES: [&str; 8] = [
    "plank", "stick", "cloth", "rope", "bridge", "bed", "axe", "shears",
];
pub const PLANK: u8 = 0;
pub const STICK: u8 = 1;
pub const CLOTH: u8 = 2;
pub const ROPE: u8 = 3;
pub const BRIDGE: u8 = 4;
pub const BED: u8 = 5;
pub const AXE: u8 = 6;
pub const SHEARS: u8 = 7;

/// The 14 flags of the observation: bits 0–5 the skills (resources held; tools used on this
/// step), bits 6–13 the products.
pub const NUM_FLAGS: usize = 14;
pub const TOOL_BITS: u16 = (1 << TOOLSHED) | (1 << WORKBENCH) | (1 << FACTORY);

#[inline]
pub const fn product_bit(p: u8) -> u16 {
    1 << (6 + p)
}

#[inline]
pub const fn skill_bit(s: u8) -> u16 {
    1 << s
}

/// The distance bonus per cell of Manhattan progress toward a skill's target.
pub const BONUS_PER_CELL: f64 = 0.025;

/// Manhattan distance on a `width`-wide grid from cell `from` to the nearest cell holding `id`,
/// leaving out cell `excluded`; 2W when there is none.
fn nearest_distance(grid: &[u8], width: usize, from: usize, id: u8, excluded: usize) -> i32 {
    let (ax, ay) = ((from % width) as i32, (from / width) as i32);
    let mut best = 2 * width as i32;
    for (c, &g) in grid.iter().enumerate() {
        if g == id && c != excluded {
            best = best.min(((c % width) as i32 - ax).abs() + ((c / width) as i32 - ay).abs());
        }
    }
    best
}

/// Observation id of the object of skill kind `s` (wood 4 … factory 9).
#[inline]
pub const fn object_id(s: u8) -> u8 {
    4 + s
}

/// The skill kind of an object id, if it is one.
#[inline]
pub fn object_kind(id: u8) -> Option<u8> {
    (4..=9).contains(&id).then(|| id - 4)
}

#[inline]
pub fn is_resource(s: u8) -> bool {
    s <= IRON
}

/// How many objects of each kind a random layout holds (wood, grass, iron, toolshed, workbench,
/// factory).
pub const OBJECT_COUNTS: [usize; 6] = [3, 5, 2, 1, 1, 1];

/// Sketch and progress items of each product's composite task (docs/environments.md, "Crafting").
pub struct Recipe {
    pub sketch: &'static [Skill],
    /// Flag bits whose first appearance earns the progress reward.
    pub progress: u16,
}

const fn s(i: u8) -> Skill {
    Skill(i)
}

pub const RECIPES: [Recipe; 8] = [
    Recipe {
        sketch: &[s(WOOD), s(TOOLSHED)],
        progress: skill_bit(WOOD),
    },
    Recipe {
        sketch: &[s(WOOD), s(WORKBENCH)],
        progress: skill_bit(WOOD),
    },
    Recipe {
        sketch: &[s(GRASS), s(FACTORY)],
        progress: skill_bit(GRASS),
    },
    Recipe {
        sketch: &[s(GRASS), s(TOOLSHED)],
        progress: skill_bit(GRASS),
    },
    Recipe {
        sketch: &[s(IRON), s(WOOD), s(FACTORY)],
        progress: skill_bit(IRON) | skill_bit(WOOD),
    },
    Recipe {
        sketch: &[s(WOOD), s(TOOLSHED), s(GRASS), s(WORKBENCH)],
        progress: skill_bit(WOOD) | product_bit(PLANK) | skill_bit(GRASS),
    },
    Recipe {
        sketch: &[s(WOOD), s(WORKBENCH), s(IRON), s(TOOLSHED)],
        progress: skill_bit(WOOD) | product_bit(STICK) | skill_bit(IRON),
    },
    Recipe {
        sketch: &[s(WOOD), s(WORKBENCH), s(IRON), s(WORKBENCH)],
        progress: skill_bit(WOOD) | product_bit(STICK) | skill_bit(IRON),
    },
];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CraftTask {
    /// One of the 6 low-level skill tasks.
    Skill(u8),
    /// A composite task: make this product.
    Make(u8),
}

impl CraftTask {
    pub fn parse(name: &str) -> Option<Self> {
        if let Some(i) = SKILL_NAMES.iter().position(|n| *n == name) {
            return Some(CraftTask::Skill(i as u8));
        }
        PRODUCT_NAMES
            .iter()
            .position(|n| *n == name)
            .map(|i| CraftTask::Make(i as u8))
    }

    pub fn name(self) -> &'static str {
        match self {
            CraftTask::Skill(i) => SKILL_NAMES[i as usize],
            CraftTask::Make(p) => PRODUCT_NAMES[p as usize],
        }
    }

    pub fn is_composite(self) -> bool {
        matches!(self, CraftTask::Make(_))
    }

    pub fn sketch(self) -> &'static [Skill] {
        const SKILLS: [Skill; 6] = [s(0), s(1), s(2), s(3), s(4), s(5)];
        match self {
            CraftTask::Skill(i) => std::slice::from_ref(&SKILLS[i as usize]),
            CraftTask::Make(p) => RECIPES[p as usize].sketch,
        }
    }

    /// The observation's task id: 0 for skill tasks, product index + 1 for composite ones.
    pub fn obs_id(self) -> u8 {
        match self {
            CraftTask::Skill(_) => 0,
            CraftTask::Make(p) => p + 1,
        }
    }

    pub fn all_composite() -> impl Iterator<Item = CraftTask> {
        (0..8).map(CraftTask::Make)
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CraftingConfig {
    pub width: usize,
    pub height: usize,
    pub max_steps: u32,
    /// Objects only on the cells next to the wall; composite tasks start the agent in the centre.
    pub ring: bool,
    /// Skill pre-training shaping: 0.025 per step of Manhattan progress toward the goal kind.
    pub dist_bonus: bool,
    pub task: CraftTask,
}

impl Default for CraftingConfig {
    fn default() -> Self {
        CraftingConfig {
            width: 8,
            height: 8,
            max_steps: 50,
            ring: true,
            dist_bonus: false,
            task: CraftTask::Make(PLANK),
        }
    }
}

impl CraftingConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(6..=64).contains(&self.width) || !(6..=64).contains(&self.height) {
            return Err(format!(
                "crafting width and height must be in 6..=64, got {}x{}",
                self.width, self.height
            ));
        }
        if self.max_steps == 0 {
            return Err("max_steps must be positive".into());
        }
        let objects: usize = OBJECT_COUNTS.iter().sum();
        let cells = self.placement_cells().len();
        let agent_elsewhere = !(self.ring && self.task.is_composite());
        if cells < objects || (agent_elsewhere && (self.width - 2) * (self.height - 2) <= objects) {
            return Err(format!(
                "a {}x{} grid{} has {cells} cells for {objects} objects and the agent",
                self.width,
                self.height,
                if self.ring {
                    " with ring placement"
                } else {
                    ""
                }
            ));
        }
        Ok(())
    }

    fn placement_cells(&self) -> Vec<u16> {
        let (w, h) = (self.width, self.height);
        let mut cells = Vec::new();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let ring = x < 2 || y < 2 || x > w - 3 || y > h - 3;
                if !self.ring || ring {
                    cells.push((y * w + x) as u16);
                }
            }
        }
        cells
    }
}

/// One Crafting environment. `grid` holds observation ids without the agent (1 empty, 2 wall,
/// 4–9 objects); objects can be walked over, only walls block.
#[derive(Clone, Debug, PartialEq)]
pub struct Crafting {
    pub config: CraftingConfig,
    pub grid: Vec<u8>,
    pub agent: u16,
    pub dir: u8,
    /// The 14 flags (see `NUM_FLAGS`); tool bits hold only on the step the tool was used.
    pub flags: u16,
    pub step_count: u32,
    /// Scratch for layout sampling, kept to avoid allocating on reset.
    free: Vec<u16>,
}

impl Crafting {
    pub fn new(config: CraftingConfig, rng: &mut Rng) -> Self {
        let grid = vec![OBS_EMPTY; config.width * config.height];
        let mut env = Crafting {
            config,
            grid,
            agent: 0,
            dir: 0,
            flags: 0,
            step_count: 0,
            free: Vec::new(),
        };
        env.reset(rng);
        env
    }

    /// An environment in a given state (text maps).
    pub fn from_parts(
        config: CraftingConfig,
        grid: Vec<u8>,
        agent: u16,
        dir: u8,
        flags: u16,
        step_count: u32,
    ) -> Self {
        Crafting {
            config,
            grid,
            agent,
            dir,
            flags,
            step_count,
            free: Vec::new(),
        }
    }

    /// Samples a layout (docs/environments.md, "Crafting"): each object on a uniformly random
    /// free cell, then the agent.
    pub fn reset(&mut self, rng: &mut Rng) {
        let (w, h) = (self.config.width, self.config.height);
        for y in 0..h {
            for x in 0..w {
                let wall = x == 0 || y == 0 || x == w - 1 || y == h - 1;
                self.grid[y * w + x] = if wall { OBS_WALL } else { OBS_EMPTY };
            }
        }
        let mut free = std::mem::take(&mut self.free);
        free.clear();
        free.extend(self.config.placement_cells());
        for (kind, &count) in OBJECT_COUNTS.iter().enumerate() {
            for _ in 0..count {
                let i = rng.below(free.len());
                let cell = free.swap_remove(i);
                self.grid[cell as usize] = object_id(kind as u8);
            }
        }
        free.clear();
        if self.config.ring && self.config.task.is_composite() {
            let (x0, y0) = (w / 2 - 1, h / 2 - 1);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let c = (y0 + dy) * w + x0 + dx;
                if self.grid[c] == OBS_EMPTY {
                    free.push(c as u16);
                }
            }
        }
        if free.is_empty() {
            free.extend(
                (0..w * h)
                    .filter(|&c| self.grid[c] == OBS_EMPTY)
                    .map(|c| c as u16),
            );
        }
        self.agent = free[rng.below(free.len())];
        self.dir = rng.below(4) as u8;
        self.flags = 0;
        self.step_count = 0;
        self.free = free;
    }

    #[inline]
    pub fn width(&self) -> usize {
        self.config.width
    }

    #[inline]
    pub fn xy(&self, cell: u16) -> (usize, usize) {
        (
            cell as usize % self.config.width,
            cell as usize / self.config.width,
        )
    }

    /// The front cell of an agent at `cell` facing `dir` (the border keeps it on the grid).
    #[inline]
    pub fn front_of(&self, cell: u16, dir: u8) -> u16 {
        let w = self.config.width as i32;
        let (dx, dy) = DIR_VEC[dir as usize];
        (cell as i32 + dx + dy * w) as u16
    }

    /// The flags after toggling an object of skill kind `kind` with flags `flags`: the kind's
    /// flag, then the tool's recipes in order, each seeing the flags as already updated.
    pub fn apply_toggle(flags: u16, kind: u8) -> u16 {
        let mut f = flags | skill_bit(kind);
        let has = |f: u16, b: u16| f & b != 0;
        match kind {
            TOOLSHED => {
                if has(f, skill_bit(WOOD)) {
                    f |= product_bit(PLANK);
                }
                if has(f, skill_bit(GRASS)) {
                    f |= product_bit(ROPE);
                }
                if has(f, product_bit(STICK)) && has(f, skill_bit(IRON)) {
                    f |= product_bit(AXE);
                }
            }
            WORKBENCH => {
                if has(f, skill_bit(WOOD)) {
                    f |= product_bit(STICK);
                }
                if has(f, product_bit(PLANK)) && has(f, skill_bit(GRASS)) {
                    f |= product_bit(BED);
                }
                if has(f, product_bit(STICK)) && has(f, skill_bit(IRON)) {
                    f |= product_bit(SHEARS);
                }
            }
            FACTORY => {
                if has(f, skill_bit(GRASS)) {
                    f |= product_bit(CLOTH);
                }
                if has(f, skill_bit(IRON)) && has(f, skill_bit(WOOD)) {
                    f |= product_bit(BRIDGE);
                }
            }
            _ => {}
        }
        f
    }

    /// Manhattan distance from `from` to the nearest cell holding an object of `kind`, leaving
    /// out the cell `excluded` (2W when there is none): the distance bonus's d. The bonus measures
    /// both distances against one target set, the grid after the step minus the agent's new cell.
    pub fn distance_to_kind(&self, from: u16, kind: u8, excluded: u16) -> i32 {
        nearest_distance(
            &self.grid,
            self.config.width,
            from as usize,
            object_id(kind),
            excluded as usize,
        )
    }

    #[inline]
    pub fn step(&mut self, action: u8) -> StepResult {
        self.step_count += 1;
        let t = self.step_count as f64;
        let old_agent = self.agent;
        let before = self.flags & !TOOL_BITS;
        self.flags = before;
        match action {
            ACTION_LEFT => self.dir = turn_left(self.dir),
            ACTION_RIGHT => self.dir = turn_right(self.dir),
            ACTION_FORWARD => {
                let f = self.front_of(self.agent, self.dir);
                if self.grid[f as usize] != OBS_WALL {
                    self.agent = f;
                }
            }
            ACTION_TOGGLE => {
                let f = self.front_of(self.agent, self.dir) as usize;
                if let Some(kind) = object_kind(self.grid[f]) {
                    if is_resource(kind) {
                        self.grid[f] = OBS_EMPTY;
                    }
                    self.flags = Self::apply_toggle(self.flags, kind);
                }
            }
            _ => {} // nothing can be picked up or dropped; done is a no-op
        }
        let gained = self.flags & !before;
        let mut r = StepResult {
            skill_success: (gained & 0x3f) as u8,
            ..Default::default()
        };
        for g in 0..6u8 {
            let mut rg = if gained & skill_bit(g) != 0 { 1.0 } else { 0.0 };
            if self.config.dist_bonus {
                let d_before = self.distance_to_kind(old_agent, g, self.agent);
                let d_after = self.distance_to_kind(self.agent, g, self.agent);
                rg += BONUS_PER_CELL * (d_before - d_after).max(0) as f64;
            }
            r.skill_rewards[g as usize] = rg;
        }
        match self.config.task {
            CraftTask::Skill(g) => {
                r.reward = r.skill_rewards[g as usize];
                r.terminated = gained & skill_bit(g) != 0;
            }
            CraftTask::Make(p) => {
                let items = (gained & RECIPES[p as usize].progress).count_ones() as f64;
                r.reward = 0.1 * (-t / 20.0).exp() * items;
                if gained & product_bit(p) != 0 {
                    r.reward += (-(t - 10.0) / 10.0).exp();
                }
                r.terminated = self.flags & product_bit(p) != 0;
            }
        }
        r.truncated = self.step_count >= self.config.max_steps;
        r
    }

    /// Whether a skill's item is already held (the sketch follower skips such resource skills;
    /// a tool skill is never "held").
    pub fn skill_done(&self, skill: Skill) -> bool {
        is_resource(skill.0) && self.flags & skill_bit(skill.0) != 0
    }

    pub fn obs_len(&self) -> usize {
        self.grid.len() + 1 + NUM_FLAGS + 5
    }

    /// Grid ids (agent drawn over its cell), direction, the 14 flags, then the sketch as 4 slots
    /// of skill id + 1 (0 = empty) and the task id (0 for skill tasks).
    pub fn write_obs(&self, out: &mut [u8]) {
        let n = self.grid.len();
        out[..n].copy_from_slice(&self.grid);
        out[self.agent as usize] = OBS_AGENT;
        out[n] = self.dir;
        for i in 0..NUM_FLAGS {
            out[n + 1 + i] = ((self.flags >> i) & 1) as u8;
        }
        let slots = &mut out[n + 1 + NUM_FLAGS..n + 5 + NUM_FLAGS];
        slots.fill(0);
        if self.config.task.is_composite() {
            for (slot, g) in slots.iter_mut().zip(self.config.task.sketch()) {
                *slot = g.0 + 1;
            }
        }
        out[n + 5 + NUM_FLAGS] = self.config.task.obs_id();
    }

    /// Items held, sorted by name (wood, grass, iron and the products; tools are not items).
    pub fn inventory(&self) -> Vec<&'static str> {
        let mut items: Vec<&str> = (0..3)
            .filter(|&g| self.flags & skill_bit(g) != 0)
            .map(|g| SKILL_NAMES[g as usize])
            .collect();
        items.extend(
            (0..8)
                .filter(|&p| self.flags & product_bit(p) != 0)
                .map(|p| PRODUCT_NAMES[p as usize]),
        );
        items.sort_unstable();
        items
    }
}

/// Text maps of Crafting (`textmap`): its rows, its header and its parser.
impl Crafting {
    /// The rows, agent drawn as `>v<^` over what it stands on.
    pub(crate) fn map_rows(&self) -> Vec<String> {
        let w = self.width();
        self.grid
            .chunks(w)
            .enumerate()
            .map(|(y, row)| {
                row.iter()
                    .enumerate()
                    .map(|(x, &id)| {
                        if y * w + x == self.agent as usize {
                            AGENT_CHARS[self.dir as usize]
                        } else {
                            crafting_char(id)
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
            "crafting task={} max_steps={} ring={} dist_bonus={}",
            c.task.name(),
            c.max_steps,
            c.ring,
            c.dist_bonus
        );
        if self.step_count > 0 {
            h.push_str(&format!(" step={}", self.step_count));
        }
        let inv = self.inventory();
        if !inv.is_empty() {
            h.push_str(&format!(" inventory={}", inv.join(",")));
        }
        let used: Vec<&str> = (3..6u8)
            .filter(|&g| self.flags & skill_bit(g) != 0)
            .map(|g| SKILL_NAMES[g as usize])
            .collect();
        if !used.is_empty() {
            h.push_str(&format!(" used={}", used.join(",")));
        }
        let under = self.grid[self.agent as usize];
        if under != OBS_EMPTY {
            h.push_str(&format!(" under={}", crafting_char(under)));
        }
        h
    }

    /// The environment a map's cells and options describe.
    pub(crate) fn from_map(m: &MapParts) -> Result<Crafting, MapError> {
        let (width, height, agent, dir, cells) = (m.width, m.height, m.agent, m.dir, &m.cells);
        let at = |cell: usize| m.at(cell);
        let mut config = CraftingConfig {
            width,
            height,
            ..Default::default()
        };
        let mut step_count = 0;
        let mut flags = 0u16;
        let mut under = OBS_EMPTY;
        for &(k, v, c) in m.options {
            match k {
                "task" => {
                    config.task = CraftTask::parse(v).ok_or_else(|| MapError {
                        line: 1,
                        column: c,
                        message: format!("unknown crafting task '{v}' (known: {}, {})", SKILL_NAMES.join(", "), PRODUCT_NAMES.join(", ")),
                    })?
                }
                "max_steps" => config.max_steps = parse_num(v, c)?,
                "step" => step_count = parse_num(v, c)?,
                "ring" => config.ring = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                "dist_bonus" => config.dist_bonus = parse_bool(v).ok_or_else(|| bad_bool(k, v, c))?,
                "inventory" => {
                    for item in v.split(',').filter(|s| !s.is_empty()) {
                        if let Some(g) = SKILL_NAMES[..3].iter().position(|n| *n == item) {
                            flags |= skill_bit(g as u8);
                        } else if let Some(p) = PRODUCT_NAMES.iter().position(|n| *n == item) {
                            flags |= product_bit(p as u8);
                        } else {
                            return err(1, c, format!("unknown inventory item '{item}'"));
                        }
                    }
                }
                "used" => {
                    for tool in v.split(',').filter(|s| !s.is_empty()) {
                        match SKILL_NAMES[3..].iter().position(|n| *n == tool) {
                            Some(t) => flags |= skill_bit(3 + t as u8),
                            None => return err(1, c, format!("unknown tool '{tool}' (known: toolshed, workbench, factory)")),
                        }
                    }
                }
                "under" => {
                    under = match v.chars().next().and_then(crafting_id) {
                        Some(id) if v.len() == 1 && id != OBS_WALL => id,
                        _ => return err(1, c, format!("under must be one of . w g i T W F, got '{v}'")),
                    }
                }
                _ => return err(1, c, format!("unknown crafting option '{k}' (known: task, max_steps, ring, dist_bonus, step, inventory, used, under)")),
            }
        }
        check_steps(config.max_steps, step_count)?;
        let mut grid = Vec::with_capacity(width * height);
        for (i, &ch) in cells.iter().enumerate() {
            let (line, column) = at(i);
            match crafting_id(ch) {
                Some(id) => grid.push(id),
                None => {
                    return err(
                        line,
                        column,
                        format!(
                            "unknown crafting cell '{ch}' (expected # . w g i T W F or > v < ^)"
                        ),
                    )
                }
            }
        }
        grid[agent as usize] = under;
        Ok(Crafting::from_parts(
            config, grid, agent, dir, flags, step_count,
        ))
    }
}

/// A map's character for an object id, and back.
pub(crate) fn crafting_char(id: u8) -> char {
    match id {
        OBS_WALL => '#',
        4 => 'w',
        5 => 'g',
        6 => 'i',
        7 => 'T',
        8 => 'W',
        9 => 'F',
        _ => '.',
    }
}

pub(crate) fn crafting_id(c: char) -> Option<u8> {
    Some(match c {
        '#' => OBS_WALL,
        '.' => OBS_EMPTY,
        'w' => 4,
        'g' => 5,
        'i' => 6,
        'T' => 7,
        'W' => 8,
        'F' => 9,
        _ => return None,
    })
}
