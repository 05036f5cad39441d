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
use sim::Task;

mod experiment;
mod keys;
mod lockstep;
mod ranges;
pub mod reference;
mod sections;
mod settings;

pub use experiment::*;
pub use keys::{known_keys, nearest};
pub use lockstep::{Follower, Lockstep};
pub use sections::*;
pub use settings::*;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// (The io error is in the message, not a `source`: a cause chain would print it twice.)
    #[error("cannot read {path}: {error}")]
    Read { path: String, error: std::io::Error },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

/// An ε schedule: linear from `start` to `end` over the first `over` steps, then `end` (0
/// steps: `end` throughout).
pub fn anneal(start: f64, end: f64, over: u64, steps: u64) -> f64 {
    if over == 0 || steps >= over {
        return end;
    }
    start + (end - start) * (steps as f64 / over as f64)
}

/// The DQN settings a learner node runs with, from `[learner]` or `[high]` (the network's
/// shape comes from `agent::RunSetup`'s `skills_spec` and `high_spec`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dqn {
    pub batch: usize,
    pub lr: f64,
    pub gamma: f64,
    pub grad_clip: f64,
    pub replay_frequency: u64,
    pub target_update: u64,
    pub beta: f64,
    pub publish_every: u64,
    pub checkpoint_every: u64,
    pub budget_env_steps: u64,
}

/// The shortest `run.hang_s` other than 0: three heartbeats.
pub const MIN_HANG_S: f64 = 3.0;

/// The object set encoder's settings of section `s` (`learner` or `high`) hold together.
fn encoder_settings(
    s: &str,
    view: View,
    objects: usize,
    object_local: bool,
    positions: bool,
) -> Result<(), String> {
    if objects > 0 && view == View::Grid {
        return Err(format!("{s}.objects needs an egocentric view: set {s}.view to \"egocentric\" or \"egocentric_sectors\""));
    }
    if object_local && objects == 0 {
        return Err(format!(
            "{s}.object_local is the object set encoder's input: set {s}.objects to its units"
        ));
    }
    if !positions && objects == 0 {
        return Err(format!("{s}.positions = false leaves the object set encoder alone to read the view: it needs {s}.objects > 0"));
    }
    Ok(())
}

/// The whole file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub run: RunSection,
    pub env: EnvSection,
    pub planner: PlannerSection,
    pub executor: ExecutorSection,
    pub replay: ReplaySection,
    pub learner: LearnerSection,
    pub high: HighSection,
    pub train: TrainSection,
    /// A run split over hosts: each host's nodes by host name (`sos run CONFIG --host NAME`
    /// starts one host's part). Empty: every node runs here.
    #[serde(skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub hosts: std::collections::BTreeMap<String, HostSection>,
    pub bridge: BridgeSection,
}

/// The node kinds a run can start, in start order (the bridge first: it stops last).
pub const NODES: [Node; 7] = [
    Node::Bridge,
    Node::Env,
    Node::Planner,
    Node::Executor,
    Node::Replay,
    Node::Learner,
    Node::HighLearner,
];

/// The program a node runs and its role arguments: the high-level learner is the learner
/// binary in its high role.
pub fn node_program(node: Node) -> (&'static str, &'static [&'static str]) {
    match node {
        Node::Env => ("sos-env", &[]),
        Node::Planner => ("sos-planner", &[]),
        Node::Executor => ("sos-executor", &[]),
        Node::Replay => ("sos-replay", &[]),
        Node::Learner => ("sos-learner", &[]),
        Node::HighLearner => ("sos-learner", &["--role", "high"]),
        Node::Bridge => ("sos-bridge", &[]),
    }
}

impl RunConfig {
    /// How long a node polls before it sleeps (see `RunSection::spin_us`).
    pub fn spin(&self) -> std::time::Duration {
        let default = if self.learner.enabled { 0 } else { 50 };
        std::time::Duration::from_micros(self.run.spin_us.unwrap_or(default))
    }

    /// Reads, applies `overrides` (`section.key=value`), parses strictly and validates.
    pub fn load(path: &Path, overrides: &[(String, String)]) -> Result<RunConfig, ConfigError> {
        let text = read_text(path)?;
        Self::parse(&text, &path.display().to_string(), overrides)
    }

    pub fn parse(
        text: &str,
        path: &str,
        overrides: &[(String, String)],
    ) -> Result<RunConfig, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            path: path.to_string(),
            message,
        };
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| invalid(one_line(&e.to_string())))?;
        if table.contains_key("experiment") || table.contains_key("domain") {
            return Err(invalid(format!("this is an experiment config ([experiment], [[domain]]), not a run config: run it with `sos experiment {path}`")));
        }
        keys::drop_retired(&mut table).map_err(invalid)?;
        if let Some(message) = keys::unknown_key(&table) {
            return Err(invalid(message));
        }
        for (key, value) in overrides {
            // An override's own mistakes are its own, not the file's.
            let blame = |message: String| ConfigError::Invalid {
                path: format!("--set {key}={value}"),
                message,
            };
            let mut alone = toml::Table::new();
            set_key(&mut alone, key, value).map_err(blame)?;
            keys::drop_retired(&mut alone).map_err(blame)?;
            if alone
                .values()
                .all(|v| v.as_table().is_some_and(|t| t.is_empty()))
            {
                // A retired key at its neutral value: nothing to set.
                continue;
            }
            if let Some(message) = keys::unknown_key(&alone) {
                return Err(blame(message));
            }
            set_key(&mut table, key, value).map_err(invalid)?;
        }
        let config: RunConfig =
            RunConfig::deserialize(table).map_err(|e| invalid(one_line(&e.to_string())))?;
        config.validate().map_err(invalid)?;
        Ok(config)
    }

    // `!(x > 0.0)` on purpose: NaN must fail every check.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn validate(&self) -> Result<(), String> {
        ranges::check(self)?;
        let env = self.env.env_config()?;
        if self.planner.order as usize > MAX_ORDER {
            return Err(format!(
                "planner.order must be 0 (the whole sketch) or 1..={MAX_ORDER}, got {}",
                self.planner.order
            ));
        }
        if self.planner.kind == PlannerKind::Dqn && self.executor.skill_step_limit > 255 {
            return Err(format!("executor.skill_step_limit {} over 255: a high-level transition counts its steps in a byte", self.executor.skill_step_limit));
        }
        if self.run.deterministic && !self.hosts.is_empty() {
            return Err("run.deterministic runs on one host: a run split over [hosts] has links whose timing it cannot hold in lockstep".into());
        }
        if self.high.enabled && self.planner.kind != PlannerKind::Dqn {
            return Err("high.enabled needs planner.kind \"dqn\" (the high-level learner trains the dqn planner)".into());
        }
        if self.planner.kind == PlannerKind::Dqn {
            let n = self
                .chain_set(&self.planner.chains)
                .map_err(|e| format!("planner.chains: {e}"))?
                .len();
            if n > MAX_HIGH_CHAINS {
                return Err(format!("planner.chains: the dqn planner takes at most {MAX_HIGH_CHAINS} chains, got {n}"));
            }
        }
        if self.planner.kind != PlannerKind::Sampler
            && !env.task().is_composite()
            && self.planner.order > 1
        {
            return Err("planner.order above 1 needs a composite env.task".into());
        }
        if self.env.skill_tasks() && self.planner.kind != PlannerKind::Sampler {
            return Err("env.task 'skills' needs planner.kind 'sampler'".into());
        }
        self.chain_set(&self.planner.chains)
            .map_err(|e| format!("planner.chains: {e}"))?;
        if self.train.arms.as_ref().is_some_and(Vec::is_empty) {
            return Err("train.arms is empty: name at least one arm (first_order, sos, third_order), or leave the key out for a plain node set".into());
        }
        for &arm in self.train.arms() {
            let chains = self.train.chains(arm);
            let mut c = self.clone();
            c.learner.max_order = c.learner.max_order.max(arm.min_order());
            c.chain_set(chains)
                .map_err(|e| format!("train.{arm}_chains: {e}"))?;
        }
        if !self.train.arms().is_empty()
            && self.train.skills == SkillSource::Learned
            && self.learner.budget_env_steps == 0
        {
            return Err("learner.budget_env_steps must be positive in a training config (train.arms): each arm's skill stage ends at it".into());
        }
        if self.train.check_every_env_steps > 0 && self.train.check_episodes == 0 {
            return Err(
                "train.check_episodes must be positive when train.check_every_env_steps is".into(),
            );
        }
        if self.train.keep_checked
            && self.train.check_every_env_steps == 0
            && self.high.check_every_env_steps == 0
        {
            return Err("train.keep_checked keeps the checkpoints the checks compose, but train.check_every_env_steps and high.check_every_env_steps are both 0".into());
        }
        if !self.train.eval_task.is_empty() {
            for name in self.train.eval_task.split(',').map(str::trim) {
                let t = Task::parse(self.env.domain()?, name)
                    .map_err(|e| format!("train.eval_task: {e}"))?;
                if !t.is_composite() {
                    return Err(format!("train.eval_task: '{name}' is not a composite task"));
                }
            }
        }
        let l = &self.learner;
        if l.relabel.draws() && l.relabel_sample == 0 {
            return Err("learner.relabel_sample must be at least 1".into());
        }
        if l.relabel_handovers && !l.relabel.draws() {
            return Err("learner.relabel_handovers needs learner.relabel = \"sampled\" or \"singles\" (the others relabel every chain or none)".into());
        }
        let h = &self.high;
        encoder_settings("learner", l.view, l.objects, l.object_local, l.positions)?;
        encoder_settings("high", h.view, h.objects, h.object_local, h.positions)?;
        if self.run.hang_s > 0.0 && self.run.hang_s < MIN_HANG_S {
            return Err(format!(
                "run.hang_s must be 0 (never) or at least {MIN_HANG_S} s: nodes report once a second, so a shorter wait takes a live node for hung; got {}",
                self.run.hang_s
            ));
        }
        self.validate_hosts()
    }

    /// Parses a chain set ("red>blue" …); empty means every single skill of the domain.
    pub fn chain_set(&self, chains: &[String]) -> Result<Vec<Vec<u8>>, String> {
        let domain = self.env.domain()?;
        if chains.is_empty() {
            return Ok((0..domain.num_skills() as u8).map(|g| vec![g]).collect());
        }
        chains
            .iter()
            .map(|text| {
                let mut out: Vec<u8> = Vec::new();
                for name in text.split('>') {
                    let g = domain.skill(name.trim()).ok_or_else(|| {
                        format!(
                            "unknown {domain} skill '{}' in '{text}' (known: {})",
                            name.trim(),
                            domain.skill_names().join(", ")
                        )
                    })?;
                    if out.last() != Some(&g.0) {
                        out.push(g.0);
                    }
                }
                if out.len() > self.learner.max_order {
                    return Err(format!(
                        "chain '{text}' is longer than learner.max_order = {}",
                        self.learner.max_order
                    ));
                }
                Ok(out)
            })
            .collect()
    }

    /// The env-step budget of the stage this config trains: the skills' learner's, or the high
    /// level's when only it learns (a training run's high-level stage); 0 when neither ends by
    /// itself.
    pub fn stage_budget(&self) -> u64 {
        match (self.learner.enabled, self.high.enabled) {
            (true, _) => self.learner.budget_env_steps,
            (false, true) => self.high.budget_env_steps,
            (false, false) => 0,
        }
    }

    /// Where the learner and the replay keep their files.
    pub fn state_dir(&self, run: &str) -> std::path::PathBuf {
        if self.run.state_dir.is_empty() {
            std::path::PathBuf::from("runs").join(run)
        } else {
            std::path::PathBuf::from(&self.run.state_dir)
        }
    }

    /// The nodes this config starts: on a host part (`run.host`), that host's and its bridge.
    pub fn nodes(&self) -> Vec<Node> {
        let learning = self.learning();
        let here = self.hosts.get(&self.run.host);
        NODES
            .iter()
            .copied()
            .filter(|n| match *n {
                Node::Replay => learning,
                Node::Learner => self.learner.enabled,
                Node::HighLearner => self.high.enabled,
                Node::Bridge => here.is_some(),
                _ => true,
            })
            .filter(|n| here.is_none_or(|h| *n == Node::Bridge || h.nodes.contains(n)))
            .collect()
    }

    /// The endpoint `host`'s bridge connects to (an actor host), or listens on (the learner host).
    pub fn bridge_endpoint(&self, host: &str) -> &str {
        match self.hosts.get(host) {
            Some(h) if !h.connect.is_empty() => &h.connect,
            _ => &self.bridge.endpoint,
        }
    }

    /// The host whose part runs the replay server (and the learners): None on one host.
    pub fn learner_host(&self) -> Option<&str> {
        self.hosts
            .iter()
            .find(|(_, h)| h.nodes.contains(&Node::Replay))
            .map(|(name, _)| name.as_str())
    }

    /// The host parts' checks: names, every node on exactly one host, the replay with the
    /// learners, an explicit endpoint.
    fn validate_hosts(&self) -> Result<(), String> {
        if self.hosts.is_empty() {
            return if self.run.host.is_empty() {
                Ok(())
            } else {
                Err(format!(
                    "run.host '{}' needs a [hosts] section naming it",
                    self.run.host
                ))
            };
        }
        for (name, host) in &self.hosts {
            messages::check_host_name(name).map_err(|e| format!("hosts.{name}: {e}"))?;
            if host.nodes.contains(&Node::Bridge) {
                return Err(format!(
                    "hosts.{name}.nodes: the bridge is started on every host; leave it out"
                ));
            }
        }
        if !self.run.host.is_empty() && !self.hosts.contains_key(&self.run.host) {
            return Err(format!(
                "run.host '{}' is not one of [hosts]: {}",
                self.run.host,
                self.hosts.keys().cloned().collect::<Vec<_>>().join(", ")
            ));
        }
        let all = RunConfig {
            hosts: Default::default(),
            run: RunSection {
                host: String::new(),
                ..self.run.clone()
            },
            ..self.clone()
        }
        .nodes();
        for n in &all {
            let on: Vec<&str> = self
                .hosts
                .iter()
                .filter(|(_, h)| h.nodes.contains(n))
                .map(|(k, _)| k.as_str())
                .collect();
            if on.len() != 1 {
                return Err(format!(
                    "hosts: node {n} must run on exactly one host, found on {}",
                    if on.is_empty() {
                        "none".into()
                    } else {
                        on.join(" and ")
                    }
                ));
            }
        }
        for (name, host) in &self.hosts {
            if let Some(n) = host.nodes.iter().find(|n| !all.contains(n)) {
                return Err(format!(
                    "hosts.{name}.nodes: {n} does not run in this config"
                ));
            }
        }
        if !self.learning() {
            return Err("hosts: a run split over hosts carries transitions to a learner; enable learner or high".into());
        }
        let learner_host = self.learner_host().unwrap_or_default();
        for n in [Node::Learner, Node::HighLearner] {
            if all.contains(&n) && !self.hosts[learner_host].nodes.contains(&n) {
                return Err(format!("hosts: {n} must run on the replay's host '{learner_host}' (it asks the replay for batches, which never cross hosts)"));
            }
        }
        let explicit = |key: &str, e: &str| {
            let ok = e.split_once('/').is_some_and(|(proto, addr)| {
                !proto.is_empty()
                    && addr.rsplit_once(':').is_some_and(|(h, p)| {
                        !h.is_empty() && p.parse::<u16>().is_ok_and(|p| p > 0)
                    })
            });
            if ok {
                Ok(())
            } else {
                Err(format!("{key} '{e}' must be an explicit Zenoh endpoint PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447"))
            }
        };
        explicit("bridge.endpoint", &self.bridge.endpoint)?;
        for (name, host) in &self.hosts {
            if host.connect.is_empty() {
                continue;
            }
            if name == learner_host {
                return Err(format!("hosts.{name}.connect: the learner host listens on bridge.endpoint; connect is an actor host's way to it"));
            }
            explicit(&format!("hosts.{name}.connect"), &host.connect)?;
        }
        Ok(())
    }

    /// The settings every host part of a run split over hosts must share, flattened to
    /// `section.key = value`: all that shapes what crosses the link and what is learned from it.
    /// Left out are what each host may set for itself: where its files are, its checkpoints to
    /// act from, its timings, restart policies and link buffers, and which part it is.
    pub fn shared_settings(&self) -> std::collections::BTreeMap<String, String> {
        const OWN: [&str; 9] = [
            "run.host",
            "run.state_dir",
            "run.grace_s",
            "run.spin_us",
            "run.hang_s",
            "run.metrics_rotate_mb",
            "executor.checkpoint",
            "planner.checkpoint",
            "bridge",
        ];
        let mut out = std::collections::BTreeMap::new();
        let Ok(table) = toml::Table::try_from(self) else {
            return out;
        };
        for (section, value) in table {
            let Some(fields) = value.as_table() else {
                continue;
            };
            for (name, value) in fields {
                let key = format!("{section}.{name}");
                if OWN.contains(&key.as_str())
                    || OWN.contains(&section.as_str())
                    || name == "restart"
                {
                    continue;
                }
                match value.as_table() {
                    // `[hosts.NAME]`: which nodes it runs, not how it reaches the others.
                    Some(host) => {
                        out.insert(
                            format!("{key}.nodes"),
                            host.get("nodes").map(|v| v.to_string()).unwrap_or_default(),
                        );
                    }
                    None => {
                        out.insert(key, value.to_string());
                    }
                }
            }
        }
        out
    }

    /// Whether a learner of either level runs (and so the replay server).
    pub fn learning(&self) -> bool {
        self.learner.enabled || self.high.enabled
    }

    /// The DQN settings of the skills' learner, or with `high` of the high level's.
    pub fn dqn(&self, high: bool) -> Dqn {
        if high {
            let h = &self.high;
            Dqn {
                batch: h.batch,
                lr: h.lr,
                gamma: h.gamma,
                grad_clip: h.grad_clip,
                replay_frequency: h.replay_frequency,
                target_update: h.target_update,
                beta: h.beta,
                publish_every: h.publish_every,
                checkpoint_every: h.checkpoint_every,
                budget_env_steps: h.budget_env_steps,
            }
        } else {
            let l = &self.learner;
            Dqn {
                batch: l.batch,
                lr: l.lr,
                gamma: l.gamma,
                grad_clip: l.grad_clip,
                replay_frequency: l.replay_frequency,
                target_update: l.target_update,
                beta: l.beta,
                publish_every: l.publish_every,
                checkpoint_every: l.checkpoint_every,
                budget_env_steps: l.budget_env_steps,
            }
        }
    }

    pub fn restart_policy(&self, node: Node) -> RestartPolicy {
        match node {
            Node::Env => self.env.restart,
            Node::Planner => self.planner.restart,
            Node::Executor => self.executor.restart,
            Node::Replay => self.replay.restart,
            Node::Learner => self.learner.restart,
            Node::HighLearner => self.high.restart,
            Node::Bridge => self.bridge.restart,
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a RunConfig always serialises")
    }
}

/// Largest config file read: a config is a few KiB, so more is not one.
const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// A config file's text: a regular file of at most [`MAX_CONFIG_BYTES`] (a device or a pipe
/// named by mistake would be read without end).
pub(crate) fn read_text(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read;
    let read = |error| ConfigError::Read {
        path: path.display().to_string(),
        error,
    };
    let invalid = |message: String| ConfigError::Invalid {
        path: path.display().to_string(),
        message,
    };
    let meta = std::fs::metadata(path).map_err(read)?;
    if !meta.is_file() {
        return Err(invalid(
            "not a regular file: a config is a TOML file".into(),
        ));
    }
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .map_err(read)?
        .take(MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(read)?;
    if bytes.len() as u64 > MAX_CONFIG_BYTES {
        return Err(invalid(format!(
            "over {} KiB: a config is a TOML file of a few KiB",
            MAX_CONFIG_BYTES >> 10
        )));
    }
    String::from_utf8(bytes).map_err(|e| {
        invalid(format!(
            "not UTF-8 text (byte {})",
            e.utf8_error().valid_up_to()
        ))
    })
}

fn one_line(s: &str) -> String {
    s.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && *l != "|")
        .collect::<Vec<_>>()
        .join(" ")
}

/// Sets `section.key` (or `key` at the top) to `value`, read as a TOML value where it parses
/// (numbers, booleans) and as a string otherwise.
pub fn set_key(table: &mut toml::Table, key: &str, value: &str) -> Result<(), String> {
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts
        .pop()
        .filter(|k| !k.is_empty())
        .ok_or_else(|| format!("bad key '{key}'"))?;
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
pub fn parse_overrides(
    words: &[String],
    section: Option<&str>,
) -> Result<Vec<(String, String)>, String> {
    words
        .iter()
        .map(|w| {
            let (k, v) = w
                .split_once('=')
                .ok_or_else(|| format!("--set expects key=value, got '{w}'"))?;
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
    fn host_parts_share_what_shapes_the_learning_and_keep_their_own_timings() {
        let split =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/split-placement.toml");
        let set = |pairs: &[(&str, &str)]| {
            pairs
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect::<Vec<_>>()
        };
        let learner = RunConfig::load(&split, &set(&[("run.host", "\"learner\"")])).unwrap();
        let hosts: Vec<String> = learner.hosts.keys().cloned().collect();
        let actor_host = hosts
            .iter()
            .find(|h| learner.learner_host() != Some(h.as_str()))
            .unwrap();
        let actor = RunConfig::load(
            &split,
            &set(&[
                ("run.host", &format!("\"{actor_host}\"")),
                ("run.spin_us", "10"),
                ("bridge.spool", "16"),
            ]),
        )
        .unwrap();
        assert_eq!(
            learner.shared_settings(),
            actor.shared_settings(),
            "the part and the timings are a host's own"
        );
        let crafting = RunConfig::load(
            &split,
            &set(&[
                ("env.domain", "\"crafting\""),
                ("planner.chains", "[\"wood\", \"grass\"]"),
                ("env.curriculum", "false"),
                ("learner.lr", "0.001"),
            ]),
        )
        .unwrap();
        let (a, b) = (learner.shared_settings(), crafting.shared_settings());
        let differ: Vec<&String> = a.keys().filter(|k| a.get(*k) != b.get(*k)).collect();
        for key in [
            "env.domain",
            "planner.chains",
            "env.curriculum",
            "learner.lr",
        ] {
            assert!(
                differ.iter().any(|k| *k == key),
                "{key} not among {differ:?}"
            );
        }
    }

    #[test]
    fn a_bad_override_is_blamed_on_itself_and_a_config_of_the_wrong_kind_names_its_command() {
        let set = [("learner.bacth".to_string(), "3".to_string())];
        let e = RunConfig::parse("[learner]\nbatch = 4\n", "configs/x.toml", &set)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "--set learner.bacth=3: unknown key `learner.bacth`; did you mean `learner.batch`?"
        );
        let e = RunConfig::parse(
            "[experiment]\nseeds = 2\n[[domain]]\nconfig = \"a.toml\"\n",
            "e.toml",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("experiment config") && e.contains("`sos experiment e.toml`"),
            "{e}"
        );
        let e =
            ExperimentConfig::parse("[run]\nseed = 1\n[env]\ndomain = \"placement\"\n", "r.toml")
                .unwrap_err()
                .to_string();
        assert!(
            e.contains("run config") && e.contains("`sos run r.toml`"),
            "{e}"
        );
    }

    #[test]
    fn a_device_or_a_huge_file_is_not_read_as_a_config() {
        let e = RunConfig::load(Path::new("/dev/zero"), &[])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("/dev/zero: not a regular file"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.toml");
        std::fs::write(&big, vec![b'#'; (MAX_CONFIG_BYTES + 10) as usize]).unwrap();
        let e = RunConfig::load(&big, &[]).unwrap_err().to_string();
        assert!(e.contains("over 1024 KiB"), "{e}");
        let e = ExperimentConfig::load(Path::new("/dev/zero"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a regular file"), "{e}");
    }

    #[test]
    fn unknown_keys_name_the_key_and_file() {
        let e = RunConfig::parse("[planner]\nordr = 2\n", "configs/x.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("configs/x.toml: ") && e.contains("ordr"),
            "{e}"
        );
        let e = RunConfig::parse("[plannr]\n", "x.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("plannr"), "{e}");
        assert!(!e.contains('\n'));
    }

    /// The progress line's budget is the training stage's own: the skills' 800k, then the
    /// high level's 300k once only it learns.
    #[test]
    fn a_stage_counts_against_its_own_budget() {
        let text = "[learner]\nenabled = true\nbudget_env_steps = 800000\n[high]\nbudget_env_steps = 300000\n";
        let mut c = RunConfig::parse(text, "x", &[]).unwrap();
        assert_eq!(c.stage_budget(), 800_000);
        (c.learner.enabled, c.high.enabled) = (false, true);
        assert_eq!(c.stage_budget(), 300_000);
        c.high.enabled = false;
        assert_eq!(c.stage_budget(), 0);
    }

    #[test]
    fn every_shipped_config_loads() {
        let mut dirs = vec![std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs")];
        let mut seen = 0;
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap().flatten() {
                let path = entry.path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.extension().is_some_and(|x| x == "toml")
                    && dir.ends_with("experiments")
                {
                    // An experiment: its own format, and every domain's run config loads.
                    let e = ExperimentConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
                    e.domains(&path).unwrap_or_else(|e| panic!("{e}"));
                    seen += 1;
                } else if path.extension().is_some_and(|x| x == "toml") {
                    RunConfig::load(&path, &[]).unwrap_or_else(|e| panic!("{e}"));
                    seen += 1;
                }
            }
        }
        assert!(seen >= 4, "found {seen} configs");
    }

    #[test]
    fn overrides_and_validation() {
        let c = RunConfig::parse(
            "[planner]\norder = 1\n",
            "x",
            &[("planner.order".into(), "2".into())],
        )
        .unwrap();
        assert_eq!(c.planner.order, 2);
        let e = RunConfig::parse("", "x", &[("planner.kind".into(), "psychic".into())])
            .unwrap_err()
            .to_string();
        assert!(e.contains("planner.kind"), "{e}");
        let e = RunConfig::parse("[env]\nenvs = 65\n", "x", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("env.envs"), "{e}");
        assert_eq!(
            parse_overrides(&["order=2".into()], Some("planner")).unwrap(),
            vec![("planner.order".to_string(), "2".to_string())]
        );
        for (bad, key) in [
            (
                "objects = 300\nview = \"egocentric_sectors\"",
                "learner.objects",
            ),
            ("objects = 64", "learner.objects needs an egocentric view"),
            (
                "objects = 64\nview = \"egocentric_sectors\"\nobject_layers = 3",
                "learner.object_layers",
            ),
            ("positions = false", "learner.positions"),
            ("object_local = true", "learner.object_local"),
        ] {
            let e = RunConfig::parse(&format!("[learner]\n{bad}\n"), "x", &[])
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{bad}: {e}");
        }
        RunConfig::parse("[learner]\nview = \"egocentric_sectors\"\nobjects = 64\nobject_layers = 2\npositions = false\nobject_local = true\n", "x", &[]).unwrap();
        let e = RunConfig::parse("[learner]\nbeta = 7\n", "x", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("learner.beta"), "{e}");
        let e = RunConfig::parse("[replay]\nsnapshot_every_s = -5\n", "x", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("replay.snapshot_every_s"), "{e}");
        let e = RunConfig::parse("[replay]\nsuccess_share = 1.0\n", "x", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("replay.success_share"), "{e}");
        let e = RunConfig::parse("[learner]\nview = \"fisheye\"\n", "x", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("view") && e.contains("fisheye") && e.contains("egocentric"),
            "{e}"
        );
        let e = RunConfig::parse(
            "[learner]\nrelabel = \"sampled\"\nrelabel_sample = 0\n",
            "x",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("learner.relabel_sample"), "{e}");
        let e = RunConfig::parse("[learner]\nrelabel_handovers = true\n", "x", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("learner.relabel_handovers"), "{e}");
        assert!(RunConfig::parse(
            "[learner]\nrelabel = \"singles\"\nrelabel_handovers = true\n",
            "x",
            &[]
        )
        .is_ok());
        assert!(
            RunConfig::parse("[train]\nkeep_checked = true\ncheck_every_env_steps = 0\n[high]\ncheck_every_env_steps = 1000\n", "x", &[]).is_ok(),
            "the high stage's checks are on"
        );
        let e = RunConfig::parse(
            "[train]\nkeep_checked = true\ncheck_every_env_steps = 0\n",
            "x",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("train.keep_checked"), "{e}");
        let e = RunConfig::parse(
            "[env]\ndomain = \"crafting\"\ntask = \"plank,wood\"\n",
            "x",
            &[],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("mixes"), "{e}");
        let c = RunConfig::parse(
            "[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[planner]\nkind = \"sketch\"\n",
            "x",
            &[],
        )
        .unwrap();
        assert_eq!(c.env.tasks().unwrap().len(), 8);
        let round = RunConfig::parse(&RunConfig::default().to_toml(), "x", &[]).unwrap();
        assert_eq!(round, RunConfig::default());
    }

    /// Every setting with a fixed set of values is an enum: a wrong value names its key and the
    /// values it takes; `arms = []` is not a plain node set in disguise.
    #[test]
    fn typed_settings_name_the_key_and_the_choices() {
        for (key, bad, choice) in [
            ("planner.kind", "psychic", "sampler"),
            ("executor.backend", "magic", "learned"),
            ("learner.relabel", "some", "singles"),
            ("learner.reward_form", "mine", "next_state"),
            ("train.skills", "borrowed", "oracle"),
            ("train.sos_pairs", "few", "sketch"),
            ("env.domain", "kitchen", "crafting"),
            ("env.restart", "sometimes", "on-failure"),
        ] {
            let e = RunConfig::parse("", "x.toml", &[(key.into(), bad.into())])
                .unwrap_err()
                .to_string();
            let field = key.split('.').nth(1).unwrap();
            assert!(
                e.contains(field) && e.contains(bad) && e.contains(choice),
                "{key}: {e}"
            );
        }
        let e = RunConfig::parse("[train]\narms = [\"second\"]\n", "x.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("arms") && e.contains("second") && e.contains("third_order"),
            "{e}"
        );
        let e = RunConfig::parse("[train]\narms = []\n", "x.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("train.arms is empty"), "{e}");
        let e = RunConfig::parse("[train]\narms = [\"sos\"]\njobs = 0\n", "x.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(e.contains("train.jobs"), "{e}");
        let e = RunConfig::parse("[train]\narms = [\"sos\"]\n", "x.toml", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("learner.budget_env_steps must be positive in a training config"),
            "{e}"
        );
        let c = RunConfig::parse(
            "[train]\narms = [\"sos\", \"first_order\"]\n[learner]\nbudget_env_steps = 1000\n",
            "x.toml",
            &[],
        )
        .unwrap();
        assert_eq!(c.train.arms(), [Arm::Sos, Arm::FirstOrder]);
        assert_eq!(RunConfig::parse(&c.to_toml(), "x", &[]).unwrap(), c);
        assert_eq!(Node::HighLearner.section(), "high");
        // `name()` is the name clap and serde take (both derive it from the variant).
        fn named_as_clap<T: clap::ValueEnum + Serialize + PartialEq + std::fmt::Debug + Copy>(
            name: fn(T) -> &'static str,
        ) {
            for &v in T::value_variants() {
                assert_eq!(T::from_str(name(v), false), Ok(v), "{}", name(v));
                assert_eq!(toml::Value::try_from(v).unwrap().as_str(), Some(name(v)));
            }
        }
        named_as_clap(PlannerKind::name);
        named_as_clap(Backend::name);
        named_as_clap(Relabel::name);
        named_as_clap(Arm::name);
        named_as_clap(SkillSource::name);
        named_as_clap(SosPairs::name);
        named_as_clap(Node::name);
        assert!(NODES
            .iter()
            .all(|n| <Node as clap::ValueEnum>::value_variants().contains(n)));
    }

    /// The headline Crafting config poses the paper's problem to its high level: the arm's
    /// chains as its actions (the sketches' for SOS), every one open at every choice, no shaping
    /// of the pairs beyond Eq. 1.
    #[test]
    fn the_crafting_headline_gives_its_high_level_every_chain_of_its_arm() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/crafting.toml");
        let c = RunConfig::load(std::path::Path::new(path), &[]).unwrap();
        assert!(!c.learner.pending_bonus, "Eq. 1's reward for the pairs");
        assert!(
            c.planner.chains.is_empty() && c.train.chains(Arm::Sos).is_empty(),
            "the arms' chains are the sketches'"
        );
    }

    /// The keys of the aids that once gave the high level task knowledge read only at their
    /// neutral values.
    #[test]
    fn the_task_knowledge_keys_read_only_at_their_neutral_values() {
        let text = "[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[planner]\nkind = \"dqn\"\nchains = [\"wood\", \"wood>toolshed\", \"iron\"]\n[learner]\nmax_order = 2\n";
        let c = RunConfig::parse(text, "x", &[]).unwrap();
        for key in [
            "high.actions",
            "high.offer",
            "high.target_mask",
            "high.block_unchanged",
            "executor.loop_guard",
        ] {
            let e = RunConfig::parse(text, "x", &[(key.into(), "true".into())])
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains("no longer"), "{key}: {e}");
        }
        let old = format!("{text}[high]\nblock_unchanged = false\nactions = \"chains\"\n");
        assert_eq!(
            RunConfig::parse(&old, "x", &[("executor.loop_guard".into(), "off".into())]).unwrap(),
            c,
            "a config written before reads the same"
        );
    }
}
