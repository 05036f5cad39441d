//! The domains, registered: each line names a variant and the type implementing
//! [`DomainModel`]. Adding a domain is a module with that impl and one line here.

use crate::domain::{DomainModel, EnvOptions, Glyph, OracleScratch, Rgb};
use crate::{Rng, Skill, StepResult};

/// Generates, from `Variant => Model` lines: `Domain` (the names), `Task`, `EnvConfig` and `Env`
/// (one variant each, holding the model's type) and `OracleCaches`, with every method
/// dispatched to the model.
macro_rules! domains {
    ($($name:ident => $model:ty),+ $(,)?) => {
        /// Which domain a layout, task or config belongs to.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        #[serde(rename_all = "lowercase")]
        pub enum Domain {
            $($name),+
        }

        impl Domain {
            /// Every registered domain.
            pub const ALL: &'static [Domain] = &[$(Domain::$name),+];

            pub fn name(self) -> &'static str {
                match self {
                    $(Domain::$name => <$model as DomainModel>::NAME),+
                }
            }

            pub fn skill_names(self) -> &'static [&'static str] {
                match self {
                    $(Domain::$name => <$model as DomainModel>::SKILL_NAMES),+
                }
            }

            /// The options the domain takes besides size and max_steps (`EnvOptions` fields).
            pub fn options(self) -> &'static [&'static str] {
                match self {
                    $(Domain::$name => <$model as DomainModel>::OPTIONS),+
                }
            }

            /// The observation bytes after the grid, as the network reads them.
            pub fn dense(self) -> &'static [crate::domain::Dense] {
                match self {
                    $(Domain::$name => <$model as DomainModel>::DENSE),+
                }
            }

            /// Sets the composite task's bytes of an observation (the [`Dense::Task`] ones:
            /// sketch slots, task id) to 0, as a skill task shows them.
            ///
            /// [`Dense::Task`]: crate::domain::Dense::Task
            pub fn clear_task_bytes(self, obs: &mut [u8]) {
                let dense = self.dense();
                let start = obs.len() - dense.len();
                for (b, d) in obs[start..].iter_mut().zip(dense) {
                    if matches!(d, crate::domain::Dense::Task(_)) {
                        *b = 0;
                    }
                }
            }
        }

        /// A task of any domain.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum Task {
            $($name(<$model as DomainModel>::Task)),+
        }

        impl Task {
            pub fn name(self) -> &'static str {
                match self {
                    $(Task::$name(t) => <$model as DomainModel>::task_name(t)),+
                }
            }

            pub fn domain(self) -> Domain {
                match self {
                    $(Task::$name(_) => Domain::$name),+
                }
            }

            pub fn is_composite(self) -> bool {
                match self {
                    $(Task::$name(t) => <$model as DomainModel>::is_composite(t)),+
                }
            }

            /// The skills that solve the task, in order (a skill task's sketch is the skill itself).
            pub fn sketch(self) -> &'static [Skill] {
                match self {
                    $(Task::$name(t) => <$model as DomainModel>::sketch(t)),+
                }
            }

            /// The sketch the composite oracle follows: the task's, except where the authors'
            /// oracle runs another (Crafting's shears: wood, iron, workbench).
            pub fn oracle_sketch(self) -> &'static [Skill] {
                match self {
                    $(Task::$name(t) => <$model as DomainModel>::oracle_sketch(t)),+
                }
            }

            /// Every task of a domain, skill tasks first: the index of a task here is its
            /// [`Task::code`].
            pub fn all(domain: Domain) -> Vec<Task> {
                match domain {
                    $(Domain::$name => <$model as DomainModel>::tasks().into_iter().map(Task::$name).collect()),+
                }
            }

            /// A one-byte name of the task within its domain (what an observation on the bus
            /// carries): its index in [`Task::all`].
            pub fn code(self) -> u8 {
                match self {
                    $(Task::$name(t) => <$model as DomainModel>::task_code(t)),+
                }
            }

            /// The task of a [`Task::code`], if the domain has one.
            pub fn from_code(domain: Domain, code: u8) -> Option<Task> {
                match domain {
                    $(Domain::$name => <$model as DomainModel>::task_from_code(code).map(Task::$name)),+
                }
            }

            fn parse_in(domain: Domain, name: &str) -> Option<Task> {
                match domain {
                    $(Domain::$name => <$model as DomainModel>::parse_task(name).map(Task::$name)),+
                }
            }
        }

        /// Everything needed to build an environment of any domain.
        #[derive(Clone, Copy, Debug, PartialEq)]
        pub enum EnvConfig {
            $($name(<$model as DomainModel>::Config)),+
        }

        impl EnvConfig {
            /// The default configuration of a domain with this task.
            pub fn new(task: Task) -> EnvConfig {
                match task {
                    $(Task::$name(t) => EnvConfig::$name(<$model as DomainModel>::default_config(t))),+
                }
            }

            /// The configuration of the task's domain from `[env]`-style options.
            pub fn configure(task: Task, options: &EnvOptions) -> EnvConfig {
                match task {
                    $(Task::$name(t) => EnvConfig::$name(<$model as DomainModel>::configure(t, options))),+
                }
            }

            pub fn domain(&self) -> Domain {
                match self {
                    $(EnvConfig::$name(_) => Domain::$name),+
                }
            }

            pub fn task(&self) -> Task {
                match self {
                    $(EnvConfig::$name(c) => Task::$name(<$model as DomainModel>::config_task(c))),+
                }
            }

            pub fn set_task(&mut self, task: Task) -> Result<(), String> {
                match (self, task) {
                    $((EnvConfig::$name(c), Task::$name(t)) => <$model as DomainModel>::set_config_task(c, t),)+
                    #[allow(unreachable_patterns)]
                    (me, t) => return Err(format!("task {} is not a {} task", t.name(), me.domain())),
                }
                Ok(())
            }

            pub fn max_steps(&self) -> u32 {
                match self {
                    $(EnvConfig::$name(c) => <$model as DomainModel>::max_steps(c)),+
                }
            }

            pub fn validate(&self) -> Result<(), String> {
                match self {
                    $(EnvConfig::$name(c) => <$model as DomainModel>::validate(c)),+
                }
            }

            /// The length of the observation buffer of an environment with this configuration.
            pub fn obs_len(&self) -> usize {
                match self {
                    $(EnvConfig::$name(c) => <$model as DomainModel>::obs_len(c)),+
                }
            }

            /// The grid's width and height.
            pub fn grid_size(&self) -> (usize, usize) {
                match self {
                    $(EnvConfig::$name(c) => <$model as DomainModel>::grid_size(c)),+
                }
            }

            /// Without the options only skill pre-training uses (curriculum, distance bonus, …).
            pub fn for_composing(&mut self) {
                match self {
                    $(EnvConfig::$name(c) => <$model as DomainModel>::for_composing(c)),+
                }
            }
        }

        /// One environment of any domain.
        #[derive(Clone, Debug, PartialEq)]
        pub enum Env {
            $($name($model)),+
        }

        impl Env {
            /// A new environment with a freshly sampled layout. The config must be valid.
            pub fn new(config: &EnvConfig, rng: &mut Rng) -> Env {
                match config {
                    $(EnvConfig::$name(c) => Env::$name(<$model as DomainModel>::new(c, rng))),+
                }
            }

            pub fn domain(&self) -> Domain {
                match self {
                    $(Env::$name(_) => Domain::$name),+
                }
            }

            pub fn config(&self) -> EnvConfig {
                match self {
                    $(Env::$name(e) => EnvConfig::$name(e.config())),+
                }
            }

            fn set_config(&mut self, config: EnvConfig) {
                match (self, config) {
                    $((Env::$name(e), EnvConfig::$name(c)) => e.set_config(c),)+
                    #[allow(unreachable_patterns)]
                    _ => unreachable!("set_task keeps the domain"),
                }
            }

            pub fn reset(&mut self, rng: &mut Rng) {
                match self {
                    $(Env::$name(e) => e.reset(rng)),+
                }
            }

            /// One step. Actions outside 0..7 act as `done` (callers validate what arrives).
            #[inline]
            pub fn step(&mut self, action: u8) -> StepResult {
                match self {
                    $(Env::$name(e) => e.step(action)),+
                }
            }

            pub fn step_count(&self) -> u32 {
                match self {
                    $(Env::$name(e) => e.step_count()),+
                }
            }

            /// Whether the skill's goal already holds / its item is already held.
            pub fn skill_done(&self, skill: Skill) -> bool {
                match self {
                    $(Env::$name(e) => e.skill_done(skill)),+
                }
            }

            /// Writes the observation into `out[..obs_len()]`.
            pub fn write_obs(&self, out: &mut [u8]) {
                match self {
                    $(Env::$name(e) => e.write_obs(out)),+
                }
            }

            /// Agent cell as (x, y) and direction.
            pub fn agent(&self) -> (usize, usize, u8) {
                match self {
                    $(Env::$name(e) => e.agent()),+
                }
            }

            /// The object id under the agent (1 = empty).
            pub fn under_agent(&self) -> u8 {
                match self {
                    $(Env::$name(e) => e.under_agent()),+
                }
            }

            /// Rebuilds the full state from an observation (`write_obs`), the step counter and
            /// the object under the agent, with the options of `config`. Errors name what does
            /// not fit.
            pub fn from_observation(config: &EnvConfig, obs: &[u8], step_count: u32, under: u8) -> Result<Env, String> {
                if obs.len() != config.obs_len() {
                    return Err(format!("observation of {} bytes, expected {}", obs.len(), config.obs_len()));
                }
                match config {
                    $(EnvConfig::$name(c) => Ok(Env::$name(<$model as DomainModel>::from_observation(c, obs, step_count, under)?))),+
                }
            }

            /// What the agent carries in its hands, by name.
            pub fn carrying(&self) -> Option<&'static str> {
                match self {
                    $(Env::$name(e) => DomainModel::carrying(e)),+
                }
            }

            /// What the agent holds in its inventory, by name, sorted.
            pub fn inventory(&self) -> Vec<&'static str> {
                match self {
                    $(Env::$name(e) => DomainModel::inventory(e)),+
                }
            }

            pub(crate) fn map_header(&self) -> String {
                match self {
                    $(Env::$name(e) => e.map_header()),+
                }
            }

            pub(crate) fn map_rows(&self) -> Vec<String> {
                match self {
                    $(Env::$name(e) => e.map_rows()),+
                }
            }

            pub(crate) fn from_map(domain: Domain, parts: &crate::textmap::MapParts) -> Result<Env, crate::textmap::MapError> {
                match domain {
                    $(Domain::$name => Ok(Env::$name(<$model as DomainModel>::from_map(parts)?))),+
                }
            }

            pub(crate) fn glyph(&self, ch: char, x: usize, y: usize) -> Glyph {
                match self {
                    $(Env::$name(e) => e.glyph(ch, x, y)),+
                }
            }

            pub(crate) fn is_zone(&self, x: usize, y: usize) -> bool {
                match self {
                    $(Env::$name(e) => e.is_zone(x, y)),+
                }
            }

            pub(crate) fn inventory_colors(&self) -> Vec<Rgb> {
                match self {
                    $(Env::$name(e) => e.inventory_colors()),+
                }
            }

            pub(crate) fn under_agent_color(&self) -> Option<Rgb> {
                match self {
                    $(Env::$name(e) => e.under_agent_color()),+
                }
            }
        }

        /// What the exact oracle keeps per domain between plans.
        #[derive(Default)]
        #[allow(non_snake_case)]
        pub(crate) struct OracleCaches {
            $($name: <$model as DomainModel>::Oracle),+
        }

        impl OracleCaches {
            pub(crate) fn act(&mut self, scratch: &mut OracleScratch, env: &Env, chain: &[Skill], rng: &mut Rng) -> Option<u8> {
                match env {
                    $(Env::$name(e) => <$model as DomainModel>::oracle_act(&mut self.$name, scratch, e, chain, rng)),+
                }
            }

            pub(crate) fn steps(&self, env: &Env, chain: &[Skill]) -> u32 {
                match env {
                    $(Env::$name(e) => <$model as DomainModel>::oracle_steps(&self.$name, e, chain)),+
                }
            }
        }
    };
}

domains! {
    Placement => crate::placement::Placement,
    Crafting => crate::crafting::Crafting,
}

impl Domain {
    pub fn parse(s: &str) -> Option<Domain> {
        Domain::ALL.iter().copied().find(|d| d.name() == s)
    }

    /// The registered domains' names, for messages.
    pub fn names() -> String {
        Domain::ALL
            .iter()
            .map(|d| d.name())
            .collect::<Vec<_>>()
            .join(", ")
    }

    pub fn num_skills(self) -> usize {
        self.skill_names().len()
    }

    /// The skill with this name in this domain.
    pub fn skill(self, name: &str) -> Option<Skill> {
        self.skill_names()
            .iter()
            .position(|n| *n == name)
            .map(|i| Skill(i as u8))
    }
}

impl std::fmt::Display for Domain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Task {
    pub fn parse(domain: Domain, name: &str) -> Result<Task, String> {
        Task::parse_in(domain, name).ok_or_else(|| {
            let known: Vec<&str> = Task::all(domain).iter().map(|t| t.name()).collect();
            format!(
                "unknown {domain} task '{name}' (known: {})",
                known.join(", ")
            )
        })
    }

    /// All composite tasks of a domain.
    pub fn composite_tasks(domain: Domain) -> Vec<Task> {
        Task::all(domain)
            .into_iter()
            .filter(|t| t.is_composite())
            .collect()
    }
}

impl Env {
    /// Changes the task (takes effect from the next `reset`: Placement's curriculum places the
    /// *other* ball by it).
    pub fn set_task(&mut self, task: Task) -> Result<(), String> {
        let mut config = self.config();
        config.set_task(task)?;
        config.validate()?;
        self.set_config(config);
        Ok(())
    }

    pub fn task(&self) -> Task {
        self.config().task()
    }

    pub fn obs_len(&self) -> usize {
        self.config().obs_len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_domain_is_named_as_serde_and_its_model_name_it() {
        for &d in Domain::ALL {
            assert_eq!(Domain::parse(d.name()), Some(d));
            let json = serde_json::to_string(&d).unwrap();
            assert_eq!(
                json,
                format!("\"{}\"", d.name()),
                "the registered variant, lower-cased, is the model's NAME"
            );
            for &t in &Task::all(d) {
                assert_eq!(
                    EnvConfig::configure(t, &EnvOptions::default()),
                    EnvConfig::new(t),
                    "the default options are {d}'s defaults"
                );
            }
            let config = EnvConfig::new(Task::all(d)[0]);
            let (w, h) = config.grid_size();
            let dense: usize = d.dense().len();
            assert_eq!(
                config.obs_len(),
                w * h + dense,
                "{d}: the grid, then one byte per dense entry"
            );
        }
    }
}
