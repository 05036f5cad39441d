//! Placement as a [`DomainModel`]: its tasks, its `[env]` options, its observation read back,
//! its look and its oracle hook.

use super::*;
use crate::domain::{Dense, DomainModel, EnvOptions, Glyph, OracleScratch, Rgb};

const RED_RGB: Rgb = [230, 30, 30];
const BLUE_RGB: Rgb = [40, 80, 240];

const TASKS: [PlacementTask; 3] = [
    PlacementTask::Ball(RED),
    PlacementTask::Ball(BLUE),
    PlacementTask::Both,
];

impl DomainModel for Placement {
    type Task = PlacementTask;
    type Config = PlacementConfig;
    type Oracle = oracle::PlacementOracle;

    const NAME: &'static str = "placement";
    const SKILL_NAMES: &'static [&'static str] = &SKILL_NAMES;
    /// Direction, then what is carried (nothing, red, blue).
    const DENSE: &'static [Dense] = &[Dense::OneHot(4), Dense::OneHot(3)];

    const OPTIONS: &'static [&'static str] = &["sticky", "curriculum"];

    fn parse_task(name: &str) -> Option<PlacementTask> {
        PlacementTask::parse(name)
    }

    fn task_name(task: PlacementTask) -> &'static str {
        task.name()
    }

    fn is_composite(task: PlacementTask) -> bool {
        task.is_composite()
    }

    fn sketch(task: PlacementTask) -> &'static [Skill] {
        task.sketch()
    }

    fn tasks() -> Vec<PlacementTask> {
        TASKS.to_vec()
    }

    fn task_code(task: PlacementTask) -> u8 {
        match task {
            PlacementTask::Ball(b) => b as u8,
            PlacementTask::Both => 2,
        }
    }

    fn task_from_code(code: u8) -> Option<PlacementTask> {
        TASKS.get(code as usize).copied()
    }

    fn default_config(task: PlacementTask) -> PlacementConfig {
        PlacementConfig {
            task,
            ..Default::default()
        }
    }

    fn configure(task: PlacementTask, o: &EnvOptions) -> PlacementConfig {
        PlacementConfig {
            width: if o.size == 0 { 8 } else { o.size },
            max_steps: o.max_steps,
            sticky: o.sticky,
            curriculum: o.curriculum,
            task,
        }
    }

    fn config_task(c: &PlacementConfig) -> PlacementTask {
        c.task
    }

    fn set_config_task(c: &mut PlacementConfig, task: PlacementTask) {
        c.task = task;
    }

    fn max_steps(c: &PlacementConfig) -> u32 {
        c.max_steps
    }

    fn validate(c: &PlacementConfig) -> Result<(), String> {
        c.validate()
    }

    fn grid_size(c: &PlacementConfig) -> (usize, usize) {
        (c.width, HEIGHT)
    }

    fn for_composing(c: &mut PlacementConfig) {
        c.curriculum = false;
    }

    fn new(c: &PlacementConfig, rng: &mut Rng) -> Self {
        Placement::new(*c, rng)
    }

    fn config(&self) -> PlacementConfig {
        self.config
    }

    fn set_config(&mut self, c: PlacementConfig) {
        self.config = c;
    }

    fn reset(&mut self, rng: &mut Rng) {
        Placement::reset(self, rng)
    }

    #[inline]
    fn step(&mut self, action: u8) -> StepResult {
        Placement::step(self, action)
    }

    fn step_count(&self) -> u32 {
        self.step_count
    }

    fn skill_done(&self, skill: Skill) -> bool {
        Placement::skill_done(self, skill)
    }

    fn write_obs(&self, out: &mut [u8]) {
        Placement::write_obs(self, out)
    }

    fn agent(&self) -> (usize, usize, u8) {
        let (x, y) = self.layout.xy(self.state.agent);
        (x, y, self.state.dir)
    }

    fn from_observation(
        c: &PlacementConfig,
        obs: &[u8],
        step_count: u32,
        _under: u8,
    ) -> Result<Self, String> {
        let (w, h) = (c.width, HEIGHT);
        let n = w * h;
        let mut walls = vec![false; n];
        let mut state = PlacementState {
            agent: u16::MAX,
            dir: obs[n] & 3,
            balls: [CARRIED, CARRIED],
        };
        for (i, &id) in obs[..n].iter().enumerate() {
            match id {
                OBS_WALL => walls[i] = true,
                OBS_AGENT => state.agent = i as u16,
                OBS_RED => state.balls[RED] = i as u16,
                OBS_BLUE => state.balls[BLUE] = i as u16,
                OBS_EMPTY | OBS_ZONE => {}
                _ => return Err(format!("unknown placement object id {id} at cell {i}")),
            }
        }
        if state.agent == u16::MAX {
            return Err("no agent in the observation".into());
        }
        let carried = obs[n + 1];
        for b in [RED, BLUE] {
            if (state.balls[b] == CARRIED) != (carried == b as u8 + 1) {
                return Err(format!("ball {b} neither on the grid nor carried"));
            }
        }
        let layout = PlacementLayout {
            width: w,
            height: h,
            walls,
            sticky: c.sticky,
        };
        Ok(Placement {
            config: *c,
            layout,
            state,
            step_count,
        })
    }

    fn carrying(&self) -> Option<&'static str> {
        self.state.carrying().map(|b| SKILL_NAMES[b])
    }

    fn map_header(&self) -> String {
        Placement::map_header(self)
    }

    fn map_rows(&self) -> Vec<String> {
        Placement::map_rows(self)
    }

    fn from_map(parts: &MapParts) -> Result<Self, MapError> {
        Placement::from_map(parts)
    }

    fn glyph(&self, ch: char, _x: usize, _y: usize) -> Glyph {
        match ch {
            '#' => Glyph::Wall,
            'r' => Glyph::Disc(RED_RGB),
            'b' => Glyph::Disc(BLUE_RGB),
            _ => Glyph::Floor,
        }
    }

    fn is_zone(&self, x: usize, _y: usize) -> bool {
        x <= ZONE_MAX_X
    }

    fn inventory_colors(&self) -> Vec<Rgb> {
        self.state
            .carrying()
            .map(|b| if b == RED { RED_RGB } else { BLUE_RGB })
            .into_iter()
            .collect()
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
