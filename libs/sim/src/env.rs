//! One type over both domains, and the vectorised form that steps K environments in lockstep
//! without allocating (what the env node runs).

use crate::core::*;
use crate::crafting::{CraftTask, Crafting, CraftingConfig};
use crate::placement::{Placement, PlacementConfig, PlacementTask};
use crate::rng::Rng;

/// A task of either domain.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Task {
    Placement(PlacementTask),
    Crafting(CraftTask),
}

impl Task {
    pub fn parse(domain: Domain, name: &str) -> Result<Task, String> {
        let task = match domain {
            Domain::Placement => PlacementTask::parse(name).map(Task::Placement),
            Domain::Crafting => CraftTask::parse(name).map(Task::Crafting),
        };
        task.ok_or_else(|| {
            let known = match domain {
                Domain::Placement => "red, blue, both".to_string(),
                Domain::Crafting => {
                    let mut v: Vec<&str> = crate::crafting::SKILL_NAMES.to_vec();
                    v.extend(crate::crafting::PRODUCT_NAMES);
                    v.join(", ")
                }
            };
            format!("unknown {domain} task '{name}' (known: {known})")
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Task::Placement(t) => t.name(),
            Task::Crafting(t) => t.name(),
        }
    }

    pub fn domain(self) -> Domain {
        match self {
            Task::Placement(_) => Domain::Placement,
            Task::Crafting(_) => Domain::Crafting,
        }
    }

    pub fn is_composite(self) -> bool {
        match self {
            Task::Placement(t) => t.is_composite(),
            Task::Crafting(t) => t.is_composite(),
        }
    }

    /// The skills that solve the task, in order (a skill task's sketch is the skill itself).
    pub fn sketch(self) -> &'static [Skill] {
        match self {
            Task::Placement(t) => t.sketch(),
            Task::Crafting(t) => t.sketch(),
        }
    }

    /// Every task of a domain, skill tasks first: the index of a task here is its [`Task::code`].
    pub fn all(domain: Domain) -> Vec<Task> {
        match domain {
            Domain::Placement => vec![
                Task::Placement(PlacementTask::Ball(crate::placement::RED)),
                Task::Placement(PlacementTask::Ball(crate::placement::BLUE)),
                Task::Placement(PlacementTask::Both),
            ],
            Domain::Crafting => (0..crate::crafting::SKILL_NAMES.len() as u8).map(CraftTask::Skill).chain(CraftTask::all_composite()).map(Task::Crafting).collect(),
        }
    }

    /// A one-byte name of the task within its domain (what an observation on the bus carries):
    /// its index in [`Task::all`], computed without building the list (the env node writes it
    /// into every observation).
    pub fn code(self) -> u8 {
        let skills = crate::crafting::SKILL_NAMES.len() as u8;
        match self {
            Task::Placement(PlacementTask::Ball(b)) => b as u8,
            Task::Placement(PlacementTask::Both) => 2,
            Task::Crafting(CraftTask::Skill(i)) => i,
            Task::Crafting(CraftTask::Make(p)) => skills + p,
        }
    }

    /// The task of a [`Task::code`], if the domain has one.
    pub fn from_code(domain: Domain, code: u8) -> Option<Task> {
        let skills = crate::crafting::SKILL_NAMES.len() as u8;
        match domain {
            Domain::Placement => match code {
                0 | 1 => Some(Task::Placement(PlacementTask::Ball(code as usize))),
                2 => Some(Task::Placement(PlacementTask::Both)),
                _ => None,
            },
            Domain::Crafting if code < skills => Some(Task::Crafting(CraftTask::Skill(code))),
            Domain::Crafting => CraftTask::all_composite().nth((code - skills) as usize).map(Task::Crafting),
        }
    }

    /// All composite tasks of a domain.
    pub fn composite_tasks(domain: Domain) -> Vec<Task> {
        match domain {
            Domain::Placement => vec![Task::Placement(PlacementTask::Both)],
            Domain::Crafting => CraftTask::all_composite().map(Task::Crafting).collect(),
        }
    }
}

/// Everything needed to build an environment of either domain.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EnvConfig {
    Placement(PlacementConfig),
    Crafting(CraftingConfig),
}

impl EnvConfig {
    /// The default configuration of a domain with this task.
    pub fn new(task: Task) -> EnvConfig {
        match task {
            Task::Placement(t) => EnvConfig::Placement(PlacementConfig { task: t, ..Default::default() }),
            Task::Crafting(t) => EnvConfig::Crafting(CraftingConfig { task: t, ..Default::default() }),
        }
    }

    pub fn domain(&self) -> Domain {
        match self {
            EnvConfig::Placement(_) => Domain::Placement,
            EnvConfig::Crafting(_) => Domain::Crafting,
        }
    }

    pub fn task(&self) -> Task {
        match self {
            EnvConfig::Placement(c) => Task::Placement(c.task),
            EnvConfig::Crafting(c) => Task::Crafting(c.task),
        }
    }

    pub fn set_task(&mut self, task: Task) -> Result<(), String> {
        match (self, task) {
            (EnvConfig::Placement(c), Task::Placement(t)) => c.task = t,
            (EnvConfig::Crafting(c), Task::Crafting(t)) => c.task = t,
            (me, t) => return Err(format!("task {} is not a {} task", t.name(), me.domain())),
        }
        Ok(())
    }

    pub fn max_steps(&self) -> u32 {
        match self {
            EnvConfig::Placement(c) => c.max_steps,
            EnvConfig::Crafting(c) => c.max_steps,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        match self {
            EnvConfig::Placement(c) => c.validate(),
            EnvConfig::Crafting(c) => c.validate(),
        }
    }

    /// The length of the observation buffer of an environment with this configuration.
    pub fn obs_len(&self) -> usize {
        match self {
            EnvConfig::Placement(c) => c.width * crate::placement::HEIGHT + 2,
            EnvConfig::Crafting(c) => c.width * c.height + 1 + crate::crafting::NUM_FLAGS + 5,
        }
    }
}

/// One environment of either domain.
#[derive(Clone, Debug, PartialEq)]
pub enum Env {
    Placement(Placement),
    Crafting(Crafting),
}

impl Env {
    /// A new environment with a freshly sampled layout. The config must be valid.
    pub fn new(config: &EnvConfig, rng: &mut Rng) -> Env {
        match config {
            EnvConfig::Placement(c) => Env::Placement(Placement::new(*c, rng)),
            EnvConfig::Crafting(c) => Env::Crafting(Crafting::new(*c, rng)),
        }
    }

    /// Changes the task (takes effect from the next `reset`: Placement's curriculum places the
    /// *other* ball by it).
    pub fn set_task(&mut self, task: Task) -> Result<(), String> {
        let mut config = self.config();
        config.set_task(task)?;
        config.validate()?;
        match (self, config) {
            (Env::Placement(e), EnvConfig::Placement(c)) => e.config = c,
            (Env::Crafting(e), EnvConfig::Crafting(c)) => e.config = c,
            _ => unreachable!("set_task keeps the domain"),
        }
        Ok(())
    }

    pub fn reset(&mut self, rng: &mut Rng) {
        match self {
            Env::Placement(e) => e.reset(rng),
            Env::Crafting(e) => e.reset(rng),
        }
    }

    /// One step. Actions outside 0..7 act as `done` (callers validate what arrives).
    #[inline]
    pub fn step(&mut self, action: u8) -> StepResult {
        match self {
            Env::Placement(e) => e.step(action),
            Env::Crafting(e) => e.step(action),
        }
    }

    pub fn domain(&self) -> Domain {
        match self {
            Env::Placement(_) => Domain::Placement,
            Env::Crafting(_) => Domain::Crafting,
        }
    }

    pub fn config(&self) -> EnvConfig {
        match self {
            Env::Placement(e) => EnvConfig::Placement(e.config),
            Env::Crafting(e) => EnvConfig::Crafting(e.config),
        }
    }

    pub fn task(&self) -> Task {
        self.config().task()
    }

    pub fn step_count(&self) -> u32 {
        match self {
            Env::Placement(e) => e.step_count,
            Env::Crafting(e) => e.step_count,
        }
    }

    /// Whether the skill's goal already holds / its item is already held.
    pub fn skill_done(&self, skill: Skill) -> bool {
        match self {
            Env::Placement(e) => e.skill_done(skill),
            Env::Crafting(e) => e.skill_done(skill),
        }
    }

    pub fn obs_len(&self) -> usize {
        match self {
            Env::Placement(e) => e.obs_len(),
            Env::Crafting(e) => e.obs_len(),
        }
    }

    /// Writes the observation into `out[..obs_len()]`.
    pub fn write_obs(&self, out: &mut [u8]) {
        match self {
            Env::Placement(e) => e.write_obs(out),
            Env::Crafting(e) => e.write_obs(out),
        }
    }

    /// Agent cell as (x, y) and direction.
    pub fn agent(&self) -> (usize, usize, u8) {
        match self {
            Env::Placement(e) => {
                let (x, y) = e.layout.xy(e.state.agent);
                (x, y, e.state.dir)
            }
            Env::Crafting(e) => {
                let (x, y) = e.xy(e.agent);
                (x, y, e.dir)
            }
        }
    }
}

/// K environments stepped in lockstep. A finished episode is reset at once and its observation
/// is the new episode's first; the step's `StepResult` still reports how the old one ended.
pub struct VecEnv {
    pub envs: Vec<Env>,
    rngs: Vec<Rng>,
    /// Episode counter per environment (starts at 0, +1 on every reset).
    pub episode: Vec<u64>,
    obs_len: usize,
}

impl VecEnv {
    pub fn new(config: &EnvConfig, k: usize, seed: u64) -> VecEnv {
        let mut rngs: Vec<Rng> = (0..k as u64).map(|i| Rng::derived(seed, i)).collect();
        let envs = rngs.iter_mut().map(|r| Env::new(config, r)).collect();
        VecEnv { envs, rngs, episode: vec![0; k], obs_len: config.obs_len() }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn obs_len(&self) -> usize {
        self.obs_len
    }

    /// Writes all K observations, back to back, into `obs` (`len() * obs_len()` bytes).
    pub fn write_obs(&self, obs: &mut [u8]) {
        for (env, out) in self.envs.iter().zip(obs.chunks_exact_mut(self.obs_len)) {
            env.write_obs(out);
        }
    }

    /// Steps every environment with its action, resets finished ones, and writes the results
    /// and the next observations. No allocation.
    pub fn step(&mut self, actions: &[u8], results: &mut [StepResult], obs: &mut [u8]) {
        let it = self.envs.iter_mut().zip(self.rngs.iter_mut()).zip(self.episode.iter_mut());
        for ((((env, rng), episode), (&a, r)), out) in it.zip(actions.iter().zip(results.iter_mut())).zip(obs.chunks_exact_mut(self.obs_len)) {
            *r = env.step(a);
            if r.done() {
                env.reset(rng);
                *episode += 1;
            }
            env.write_obs(out);
        }
    }
}

/// Whether skill-task training may run `chain` for an episode: it starts with the episode's
/// skill (`first`; None: any), and none of its later skills is done yet (`done`, a
/// [`Env::skills_done_mask`]). The sampler planner's rule, and `agent::local`'s.
pub fn chain_fits(chain: &[u8], first: Option<u8>, done: u8) -> bool {
    chain.first().is_some_and(|&g| first.is_none_or(|f| f == g)) && chain[1..].iter().all(|&h| done & (1 << h) == 0)
}

impl Env {
    /// Bit g set when skill g's goal already holds (Placement: the ball is in the zone;
    /// Crafting: the resource is held).
    pub fn skills_done_mask(&self) -> u8 {
        (0..self.domain().num_skills() as u8).filter(|&g| self.skill_done(Skill(g))).fold(0, |m, g| m | (1 << g))
    }

    /// The object id under the agent (Crafting; 1 = empty, and always 1 for Placement).
    pub fn under_agent(&self) -> u8 {
        match self {
            Env::Placement(_) => OBS_EMPTY,
            Env::Crafting(e) => e.grid[e.agent as usize],
        }
    }

    /// Rebuilds the full state from an observation (`write_obs`), the step counter and the
    /// object under the agent, with the options of `config`. Errors name what does not fit.
    pub fn from_observation(config: &EnvConfig, obs: &[u8], step_count: u32, under: u8) -> Result<Env, String> {
        if obs.len() != config.obs_len() {
            return Err(format!("observation of {} bytes, expected {}", obs.len(), config.obs_len()));
        }
        match config {
            EnvConfig::Placement(c) => {
                use crate::placement::*;
                let (w, h) = (c.width, HEIGHT);
                let n = w * h;
                let mut walls = vec![false; n];
                let mut state = PlacementState { agent: u16::MAX, dir: obs[n] & 3, balls: [CARRIED, CARRIED] };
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
                let layout = PlacementLayout { width: w, height: h, walls, sticky: c.sticky };
                Ok(Env::Placement(Placement { config: *c, layout, state, step_count }))
            }
            EnvConfig::Crafting(c) => {
                use crate::crafting::*;
                let n = c.width * c.height;
                let mut grid = obs[..n].to_vec();
                let agent = grid.iter().position(|&id| id == OBS_AGENT).ok_or("no agent in the observation")?;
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
                Ok(Env::Crafting(Crafting::from_parts(*c, grid, agent as u16, obs[n] & 3, flags, step_count)))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_has_a_code_that_names_it_back() {
        for domain in [Domain::Placement, Domain::Crafting] {
            let all = Task::all(domain);
            assert!(Task::composite_tasks(domain).iter().all(|t| all.contains(t)));
            for (i, &t) in all.iter().enumerate() {
                assert_eq!(t.code() as usize, i, "{}: its index in Task::all", t.name());
                assert_eq!(Task::from_code(domain, t.code()), Some(t), "{}", t.name());
            }
            assert_eq!(Task::from_code(domain, all.len() as u8), None);
            assert_eq!(Task::from_code(domain, 200), None);
        }
    }
}
