//! The run configuration (`configs/*.toml`): one file describes a node set. Strict: an unknown
//! key is an error naming the key and the file; every field has a default in code.
//!
//! ```toml
//! [run]
//! seed = 0
//! [env]
//! domain = "placement"
//! task = "both"
//! envs = 16
//! [planner]
//! kind = "sketch"
//! order = 1
//! [executor]
//! backend = "oracle"
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};
use sim::crafting::CraftingConfig;
use sim::placement::PlacementConfig;
use sim::{Domain, EnvConfig, Task};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Base seed; each node derives its own streams from it.
    pub seed: u64,
    /// Seconds a node gets to exit after SIGTERM before SIGKILL.
    pub grace_s: f64,
    /// Stop the run after this many env steps in all (0: run until stopped).
    pub max_env_steps: u64,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection { seed: 0, grace_s: 3.0, max_env_steps: 0 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvSection {
    /// placement or crafting
    pub domain: String,
    /// The task every environment runs (a skill task for pre-training, a composite task).
    pub task: String,
    /// K: environments stepped in lockstep per tick (1–64).
    pub envs: usize,
    /// Grid width (Crafting: width and height); 0 = the domain's default (8).
    pub size: usize,
    pub max_steps: u32,
    /// Placement: balls in the zone cannot be picked up again.
    pub sticky: bool,
    /// Placement skill tasks: the other ball starts in the zone with probability 1/2.
    pub curriculum: bool,
    /// Crafting: objects only next to the wall.
    pub ring: bool,
    /// Crafting: the distance bonus on skill rewards.
    pub dist_bonus: bool,
    pub restart: RestartPolicy,
}

impl Default for EnvSection {
    fn default() -> Self {
        EnvSection {
            domain: "placement".into(),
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
    pub fn env_config(&self) -> Result<EnvConfig, String> {
        let domain = Domain::parse(&self.domain).ok_or_else(|| format!("env.domain: unknown domain '{}' (placement or crafting)", self.domain))?;
        let task = Task::parse(domain, &self.task).map_err(|e| format!("env.task: {e}"))?;
        let config = match task {
            Task::Placement(t) => EnvConfig::Placement(PlacementConfig {
                width: if self.size == 0 { 8 } else { self.size },
                max_steps: self.max_steps,
                sticky: self.sticky,
                curriculum: self.curriculum,
                task: t,
            }),
            Task::Crafting(t) => {
                let size = if self.size == 0 { 8 } else { self.size };
                EnvConfig::Crafting(CraftingConfig { width: size, height: size, max_steps: self.max_steps, ring: self.ring, dist_bonus: self.dist_bonus, task: t })
            }
        };
        config.validate().map_err(|e| format!("env: {e}"))?;
        if config.obs_len() > MAX_OBS_LEN {
            return Err(format!("env: observations of {} bytes exceed the bus limit of {MAX_OBS_LEN}", config.obs_len()));
        }
        if !(1..=MAX_ENVS).contains(&self.envs) {
            return Err(format!("env.envs must be in 1..={MAX_ENVS}, got {}", self.envs));
        }
        Ok(config)
    }
}

/// Limits shared with the message layouts.
pub const MAX_ENVS: usize = 64;
pub const MAX_OBS_LEN: usize = 256;
pub const MAX_ORDER: usize = 4;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerSection {
    /// sketch: follow the task's sketch; oracle: the sketch as the exact oracle runs it (shears
    /// as wood, iron, workbench); sampler: one random skill of the domain per episode.
    pub kind: String,
    /// n: how many sketch entries each chain holds (0 = the whole remaining sketch, ∞ order).
    pub order: u8,
    pub restart: RestartPolicy,
}

impl Default for PlannerSection {
    fn default() -> Self {
        PlannerSection { kind: "sketch".into(), order: 1, restart: RestartPolicy::Always }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExecutorSection {
    /// oracle: the exact n-th order skill for the chain; random: uniform actions.
    pub backend: String,
    /// A skill ends when its reward exceeds ρ.
    pub rho: f64,
    /// …or after this many steps.
    pub skill_step_limit: u32,
    pub restart: RestartPolicy,
}

impl Default for ExecutorSection {
    fn default() -> Self {
        ExecutorSection { backend: "oracle".into(), rho: 0.0, skill_step_limit: 50, restart: RestartPolicy::Always }
    }
}

/// The whole file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub planner: PlannerSection,
    pub executor: ExecutorSection,
}

/// The node kinds a run starts, in start order.
pub const NODES: [&str; 3] = ["env", "planner", "executor"];

impl RunConfig {
    /// Reads, applies `overrides` (`section.key=value`), parses strictly and validates.
    pub fn load(path: &Path, overrides: &[(String, String)]) -> Result<RunConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
        Self::parse(&text, &path.display().to_string(), overrides)
    }

    pub fn parse(text: &str, path: &str, overrides: &[(String, String)]) -> Result<RunConfig, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid { path: path.to_string(), message };
        let mut table: toml::Table = toml::from_str(text).map_err(|e| invalid(one_line(&e.to_string())))?;
        for (key, value) in overrides {
            set_key(&mut table, key, value).map_err(invalid)?;
        }
        let config: RunConfig = RunConfig::deserialize(table).map_err(|e| invalid(one_line(&e.to_string())))?;
        config.validate().map_err(invalid)?;
        Ok(config)
    }

    pub fn validate(&self) -> Result<(), String> {
        let env = self.env.env_config()?;
        match self.planner.kind.as_str() {
            "sketch" | "oracle" | "sampler" => {}
            k => return Err(format!("planner.kind: unknown planner '{k}' (sketch, oracle, sampler)")),
        }
        if self.planner.order as usize > MAX_ORDER {
            return Err(format!("planner.order must be 0 (the whole sketch) or 1..={MAX_ORDER}, got {}", self.planner.order));
        }
        if self.planner.kind != "sampler" && !env.task().is_composite() && self.planner.order > 1 {
            return Err("planner.order above 1 needs a composite env.task".into());
        }
        match self.executor.backend.as_str() {
            "oracle" | "random" => {}
            b => return Err(format!("executor.backend: unknown backend '{b}' (oracle, random)")),
        }
        if self.executor.skill_step_limit == 0 {
            return Err("executor.skill_step_limit must be positive".into());
        }
        if self.run.grace_s.is_nan() || self.run.grace_s <= 0.0 {
            return Err("run.grace_s must be positive".into());
        }
        Ok(())
    }

    pub fn restart_policy(&self, node: &str) -> RestartPolicy {
        match node {
            "env" => self.env.restart,
            "planner" => self.planner.restart,
            _ => self.executor.restart,
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }
}

fn one_line(s: &str) -> String {
    s.lines().map(str::trim).filter(|l| !l.is_empty() && *l != "|").collect::<Vec<_>>().join(" ")
}

/// Sets `section.key` (or `key` at the top) to `value`, read as a TOML value where it parses
/// (numbers, booleans) and as a string otherwise.
pub fn set_key(table: &mut toml::Table, key: &str, value: &str) -> Result<(), String> {
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().filter(|k| !k.is_empty()).ok_or_else(|| format!("bad key '{key}'"))?;
    let mut t = table;
    for p in parts {
        t = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()))
            .as_table_mut()
            .ok_or_else(|| format!("'{p}' in '{key}' is not a section"))?;
    }
    t.insert(last.to_string(), parsed);
    Ok(())
}

/// Parses `key=value` words (the `--set` flags).
pub fn parse_overrides(words: &[String], section: Option<&str>) -> Result<Vec<(String, String)>, String> {
    words
        .iter()
        .map(|w| {
            let (k, v) = w.split_once('=').ok_or_else(|| format!("--set expects key=value, got '{w}'"))?;
            let k = match section {
                Some(s) if !k.contains('.') => format!("{s}.{k}"),
                _ => k.to_string(),
            };
            Ok((k, v.to_string()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_name_the_key_and_file() {
        let e = RunConfig::parse("[planner]\nordr = 2\n", "configs/x.toml", &[]).unwrap_err().to_string();
        assert!(e.starts_with("configs/x.toml: ") && e.contains("ordr"), "{e}");
        let e = RunConfig::parse("[plannr]\n", "x.toml", &[]).unwrap_err().to_string();
        assert!(e.contains("plannr"), "{e}");
        assert!(!e.contains('\n'));
    }

    #[test]
    fn overrides_and_validation() {
        let c = RunConfig::parse("[planner]\norder = 1\n", "x", &[("planner.order".into(), "2".into())]).unwrap();
        assert_eq!(c.planner.order, 2);
        let e = RunConfig::parse("", "x", &[("planner.kind".into(), "psychic".into())]).unwrap_err().to_string();
        assert!(e.contains("planner.kind"), "{e}");
        let e = RunConfig::parse("[env]\nenvs = 65\n", "x", &[]).unwrap_err().to_string();
        assert!(e.contains("env.envs"), "{e}");
        assert_eq!(parse_overrides(&["order=2".into()], Some("planner")).unwrap(), vec![("planner.order".to_string(), "2".to_string())]);
        let round = RunConfig::parse(&RunConfig::default().to_toml(), "x", &[]).unwrap();
        assert_eq!(round, RunConfig::default());
    }
}

/// The whole `main` of a node binary: `sos-<name> --run RUN --config FILE` loads the config
/// strictly and calls `run`; any error prints as one line and exits non-zero.
pub fn node_main<E: std::fmt::Display>(name: &str, run: impl FnOnce(&str, &RunConfig) -> Result<(), E>) -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).cloned();
    let (Some(run_name), Some(path)) = (value("--run"), value("--config")) else {
        eprintln!("usage: sos-{name} --run RUN --config FILE (started by `sos run`)");
        return std::process::ExitCode::from(2);
    };
    let result = match RunConfig::load(Path::new(&path), &[]) {
        Ok(config) => run(&run_name, &config).map_err(|e| format!("{e:#}")),
        Err(e) => Err(e.to_string()),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sos-{name}: error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
