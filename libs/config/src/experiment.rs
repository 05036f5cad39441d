//! The experiment configuration (`configs/experiments/*.toml`): which run configs make the
//! experiment, over which seeds. `sos experiment` trains every (domain, seed) as an ordinary
//! training run of the domain's config with `run.seed` set, and gathers Table 1 and the figures.
//!
//! ```toml
//! [experiment]
//! seeds = 3          # seeds first_seed, first_seed + 1, …
//! first_seed = 1
//! jobs = 2           # runs at once (`--jobs` overrides)
//!
//! [[domain]]
//! config = "../placement.toml"     # relative to this file
//! set = ["train.eval_episodes=500"] # section.key=value overrides, as `--set` takes
//!
//! [[domain]]
//! config = "../crafting.toml"
//!
//! [[domain]]                         # a second Placement entry, compared side by side
//! name = "placement-paper"
//! config = "../paper/placement.toml"
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{parse_overrides, ConfigError, RunConfig};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentSection {
    /// How many seeds each domain runs.
    pub seeds: u32,
    /// The first seed (`run.seed` of a domain's first run).
    pub first_seed: u64,
    /// How many runs train at once.
    pub jobs: usize,
}

impl Default for ExperimentSection {
    fn default() -> Self {
        ExperimentSection {
            seeds: 3,
            first_seed: 1,
            jobs: 1,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DomainEntry {
    /// The entry's name in run names and the table (default: its domain's name). Two entries
    /// of one domain (two configs compared side by side) need names of their own.
    #[serde(default)]
    pub name: Option<String>,
    /// The domain's run config, relative to the experiment file.
    pub config: PathBuf,
    /// Overrides of the run config, `section.key=value`.
    #[serde(default)]
    pub set: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    #[serde(default)]
    pub experiment: ExperimentSection,
    #[serde(default)]
    pub domain: Vec<DomainEntry>,
}

/// One entry of an experiment, its run config loaded (without a seed).
#[derive(Clone, Debug)]
pub struct ExperimentDomain {
    /// The entry's name (its domain's by default).
    pub name: String,
    pub domain: sim::Domain,
    pub config_path: PathBuf,
    pub overrides: Vec<(String, String)>,
}

impl ExperimentDomain {
    /// The run config of this domain's run with `seed`.
    pub fn run_config(&self, seed: u64) -> Result<RunConfig, ConfigError> {
        seeded(&self.config_path, &self.overrides, seed)
    }
}

/// The run config at `path` with `overrides` and `run.seed` set to `seed`.
fn seeded(
    path: &Path,
    overrides: &[(String, String)],
    seed: u64,
) -> Result<RunConfig, ConfigError> {
    let mut overrides = overrides.to_vec();
    overrides.push(("run.seed".into(), seed.to_string()));
    RunConfig::load(path, &overrides)
}

impl ExperimentConfig {
    pub fn load(path: &Path) -> Result<ExperimentConfig, ConfigError> {
        let text = crate::read_text(path)?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, path: &str) -> Result<ExperimentConfig, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            path: path.to_string(),
            message,
        };
        let table: toml::Table =
            toml::from_str(text).map_err(|e| invalid(crate::one_line(&e.to_string())))?;
        let run_sections = crate::known_keys()
            .iter()
            .filter_map(|k| k.split('.').next().map(str::to_string))
            .collect::<std::collections::BTreeSet<_>>();
        if let Some(s) = table.keys().find(|k| run_sections.contains(*k)) {
            return Err(invalid(format!("this is a run config ([{s}]), not an experiment config: start it with `sos run {path}`")));
        }
        let config: ExperimentConfig = ExperimentConfig::deserialize(table)
            .map_err(|e| invalid(crate::one_line(&e.to_string())))?;
        let e = &config.experiment;
        if e.seeds == 0 {
            return Err(invalid("experiment.seeds must be at least 1".into()));
        }
        if e.jobs == 0 {
            return Err(invalid("experiment.jobs must be at least 1".into()));
        }
        if config.domain.is_empty() {
            return Err(invalid(
                "an experiment needs at least one [[domain]] with a run config".into(),
            ));
        }
        Ok(config)
    }

    /// The seeds each domain runs (`count` overrides `experiment.seeds`).
    pub fn seeds(&self, count: Option<u32>) -> Vec<u64> {
        let n = count.unwrap_or(self.experiment.seeds) as u64;
        (self.experiment.first_seed..self.experiment.first_seed + n).collect()
    }

    /// Every domain's run config, checked (loaded with its overrides and a seed), its path taken
    /// relative to the experiment file `path`. Errors name the domain entry and the bad key.
    pub fn domains(&self, path: &Path) -> Result<Vec<ExperimentDomain>, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            path: path.display().to_string(),
            message,
        };
        let base = path.parent().unwrap_or(Path::new("."));
        let mut out: Vec<ExperimentDomain> = Vec::new();
        for (i, d) in self.domain.iter().enumerate() {
            let config_path = base.join(&d.config);
            let overrides = parse_overrides(&d.set, None)
                .map_err(|e| invalid(format!("domain[{i}].set: {e}")))?;
            let config = seeded(&config_path, &overrides, self.experiment.first_seed)?;
            if config.train.arms().is_empty() {
                return Err(invalid(format!(
                    "domain[{i}]: {} has no training arms ([train] arms)",
                    d.config.display()
                )));
            }
            let domain = config
                .env
                .domain()
                .map_err(|e| invalid(format!("domain[{i}]: {e}")))?;
            let name = d.name.clone().unwrap_or_else(|| domain.name().to_string());
            if messages::check_run_name(&name).is_err() {
                return Err(invalid(format!(
                    "domain[{i}].name '{name}': letters, digits, '-' and '_' only, 40 at most"
                )));
            }
            if out.iter().any(|o| o.name == name) {
                return Err(invalid(format!("domain[{i}]: '{name}' is in the experiment twice (give each entry of one domain its own name)")));
            }
            out.push(ExperimentDomain {
                name,
                domain,
                config_path,
                overrides,
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_experiment_names_its_bad_key_and_loads_its_domains() {
        let e = ExperimentConfig::parse(
            "[experiment]\nseed = 3\n[[domain]]\nconfig = \"x.toml\"\n",
            "e.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("e.toml: ") && e.contains("seed"), "{e}");
        let e = ExperimentConfig::parse("[experiment]\nseeds = 2\n", "e.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("[[domain]]"), "{e}");
        let e = ExperimentConfig::parse(
            "[experiment]\nseeds = 0\n[[domain]]\nconfig = \"x.toml\"\n",
            "e.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("experiment.seeds"), "{e}");
        let shipped =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/experiments/table1.toml");
        let config = ExperimentConfig::load(&shipped).unwrap();
        assert_eq!(config.seeds(None), [1, 2, 3]);
        assert_eq!(config.seeds(Some(8)).len(), 8);
        let domains = config.domains(&shipped).unwrap();
        assert_eq!(
            domains.iter().map(|d| d.name.as_str()).collect::<Vec<_>>(),
            ["placement", "crafting"]
        );
        assert_eq!(domains[1].run_config(7).unwrap().run.seed, 7);
        let bad = ExperimentConfig::parse(
            "[[domain]]\nconfig = \"placement.toml\"\nset = [\"learner.bacth=3\"]\n",
            "e.toml",
        )
        .unwrap();
        let e = bad
            .domains(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/e.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bacth"), "{e}");
        let twice =
            "[[domain]]\nconfig = \"placement.toml\"\n[[domain]]\nconfig = \"placement.toml\"\n";
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/e.toml");
        let e = ExperimentConfig::parse(twice, "e.toml")
            .unwrap()
            .domains(&base)
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice") && e.contains("own name"), "{e}");
        let named = twice.replacen(
            "[[domain]]\nconfig",
            "[[domain]]\nname = \"placement-b\"\nconfig",
            1,
        );
        let both = ExperimentConfig::parse(&named, "e.toml")
            .unwrap()
            .domains(&base)
            .unwrap();
        assert_eq!(
            both.iter()
                .map(|d| (d.name.as_str(), d.domain))
                .collect::<Vec<_>>(),
            [
                ("placement-b", sim::Domain::Placement),
                ("placement", sim::Domain::Placement)
            ]
        );
    }
}
