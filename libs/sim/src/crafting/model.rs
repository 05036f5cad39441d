//! Crafting as a [`DomainModel`]: its tasks, its `[env]` options, its observation read back,
//! its look and its oracle hook.

use super::*;
use crate::domain::{Dense, DomainModel, EnvOptions, Glyph, OracleScratch, Rgb};

/// Wood, grass, iron, toolshed, workbench, factory.
const CRAFT_RGB: [Rgb; 6] = [
    [139, 90, 43],
    [60, 200, 60],
    [190, 190, 200],
    [230, 140, 30],
    [150, 70, 200],
    [210, 200, 40],
];
/// Products, for the inventory strip.
const PRODUCT_RGB: Rgb = [240, 240, 240];

const F: Dense = Dense::Flag;
const SLOT: Dense = Dense::Task(crate::core::MAX_SKILLS + 1);

impl DomainModel for Crafting {
    type Task = CraftTask;
    type Config = CraftingConfig;
    type Oracle = oracle::CraftingOracle;

    const NAME: &'static str = "crafting";
    const SKILL_NAMES: &'static [&'static str] = &SKILL_NAMES;
    /// Direction, the 14 held-item flags, the sketch's 4 slots (skill id + 1) and the task id.
    const DENSE: &'static [Dense] = &[
        Dense::OneHot(4),
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        F,
        SLOT,
        SLOT,
        SLOT,
        SLOT,
        Dense::Task(16),
    ];

    const OPTIONS: &'static [&'static str] = &["ring", "dist_bonus"];

    fn parse_task(name: &str) -> Option<CraftTask> {
        CraftTask::parse(name)
    }

    fn task_name(task: CraftTask) -> &'static str {
        task.name()
    }

    fn is_composite(task: CraftTask) -> bool {
        task.is_composite()
    }

    fn sketch(task: CraftTask) -> &'static [Skill] {
        task.sketch()
    }

    /// The authors' oracle runs shears as wood, iron, workbench (one workbench use then makes
    /// stick and shears).
    fn oracle_sketch(task: CraftTask) -> &'static [Skill] {
        const SHEARS_SKETCH: [Skill; 3] = [Skill(WOOD), Skill(IRON), Skill(WORKBENCH)];
        match task {
            CraftTask::Make(SHEARS) => &SHEARS_SKETCH,
            t => t.sketch(),
        }
    }

    fn tasks() -> Vec<CraftTask> {
        (0..SKILL_NAMES.len() as u8)
            .map(CraftTask::Skill)
            .chain(CraftTask::all_composite())
            .collect()
    }

    fn task_code(task: CraftTask) -> u8 {
        match task {
            CraftTask::Skill(i) => i,
            CraftTask::Make(p) => SKILL_NAMES.len() as u8 + p,
        }
    }

    fn task_from_code(code: u8) -> Option<CraftTask> {
        let skills = SKILL_NAMES.len() as u8;
        if code < skills {
            Some(CraftTask::Skill(code))
        } else {
            CraftTask::all_composite().nth((code - skills) as usize)
        }
    }

    fn default_config(task: CraftTask) -> CraftingConfig {
        CraftingConfig {
            task,
            ..Default::default()
        }
    }

    fn configure(task: CraftTask, o: &EnvOptions) -> CraftingConfig {
        let size = if o.size == 0 { 8 } else { o.size };
        CraftingConfig {
            width: size,
            height: size,
            max_steps: o.max_steps,
            ring: o.ring,
            dist_bonus: o.dist_bonus,
            task,
        }
    }

    fn config_task(c: &CraftingConfig) -> CraftTask {
        c.task
    }

    fn set_config_task(c: &mut CraftingConfig, task: CraftTask) {
        c.task = task;
    }

    fn max_steps(c: &CraftingConfig) -> u32 {
        c.max_steps
    }

    fn validate(c: &CraftingConfig) -> Result<(), String> {
        c.validate()
    }

    fn grid_size(c: &CraftingConfig) -> (usize, usize) {
        (c.width, c.height)
    }

    fn for_composing(c: &mut CraftingConfig) {
        c.dist_bonus = false;
    }

    fn new(c: &CraftingConfig, rng: &mut Rng) -> Self {
        Crafting::new(*c, rng)
    }

    fn config(&self) -> CraftingConfig {
        self.config
    }

    fn set_config(&mut self, c: CraftingConfig) {
        self.config = c;
    }

    fn reset(&mut self, rng: &mut Rng) {
        Crafting::reset(self, rng)
    }

    #[inline]
    fn step(&mut self, action: u8) -> StepResult {
        Crafting::step(self, action)
    }

    fn step_count(&self) -> u32 {
        self.step_count
    }

    fn skill_done(&self, skill: Skill) -> bool {
        Crafting::skill_done(self, skill)
    }

    fn write_obs(&self, out: &mut [u8]) {
        Crafting::write_obs(self, out)
    }

    fn agent(&self) -> (usize, usize, u8) {
        let (x, y) = self.xy(self.agent);
        (x, y, self.dir)
    }

    fn under_agent(&self) -> u8 {
        self.grid[self.agent as usize]
    }

    fn from_observation(
        c: &CraftingConfig,
        obs: &[u8],
        step_count: u32,
        under: u8,
    ) -> Result<Self, String> {
        let n = c.width * c.height;
        let mut grid = obs[..n].to_vec();
        let agent = grid
            .iter()
            .position(|&id| id == OBS_AGENT)
            .ok_or("no agent in the observation")?;
        if grid.iter().any(|&id| id == 0 || id > 9) {
            return Err("unknown crafting object id".into());
        }
        grid[agent] = under;
        let mut flags = 0u16;
        for i in 0..NUM_FLAGS {
            if obs[n + 1 + i] != 0 {
                flags |= 1 << i;
            }
        }
        Ok(Crafting::from_parts(
            *c,
            grid,
            agent as u16,
            obs[n] & 3,
            flags,
            step_count,
        ))
    }

    fn inventory(&self) -> Vec<&'static str> {
        Crafting::inventory(self)
    }

    fn map_header(&self) -> String {
        Crafting::map_header(self)
    }

    fn map_rows(&self) -> Vec<String> {
        Crafting::map_rows(self)
    }

    fn from_map(parts: &MapParts) -> Result<Self, MapError> {
        Crafting::from_map(parts)
    }

    fn glyph(&self, ch: char, _x: usize, _y: usize) -> Glyph {
        match ch {
            '#' => Glyph::Wall,
            'w' | 'g' | 'i' => Glyph::Item(CRAFT_RGB["wgi".find(ch).unwrap()]),
            'T' | 'W' | 'F' => Glyph::Block(CRAFT_RGB[3 + "TWF".find(ch).unwrap()]),
            _ => Glyph::Floor,
        }
    }

    fn inventory_colors(&self) -> Vec<Rgb> {
        let resources = (0..3u8)
            .filter(|&g| self.flags & skill_bit(g) != 0)
            .map(|g| CRAFT_RGB[g as usize]);
        resources
            .chain(
                (0..8u8)
                    .filter(|&p| self.flags & product_bit(p) != 0)
                    .map(|_| PRODUCT_RGB),
            )
            .collect()
    }

    fn under_agent_color(&self) -> Option<Rgb> {
        object_kind(self.grid[self.agent as usize]).map(|k| CRAFT_RGB[k as usize])
    }

    fn oracle_act(
        cache: &mut Self::Oracle,
        scratch: &mut OracleScratch,
        env: &Self,
        chain: &[Skill],
        rng: &mut Rng,
    ) -> Option<u8> {
        oracle::act(cache, scratch, env, chain, rng)
    }

    fn oracle_steps(cache: &Self::Oracle, env: &Self, chain: &[Skill]) -> u32 {
        oracle::steps(cache, env, chain)
    }
}
