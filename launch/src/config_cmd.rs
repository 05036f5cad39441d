//! `sos config diff A B`: every key whose value differs between two run configs, as the runs
//! read them (the defaults, the domain's and those of `[train]` filled in), so a config's
//! departures from another (the quick Crafting config's from the paper's) are read off one list
//! rather than from the two files' comments.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use config::RunConfig;

use crate::cli::ConfigDiffArgs;

pub fn diff(a: &ConfigDiffArgs) -> Result<()> {
    let overrides = config::parse_overrides(&a.set, None).map_err(anyhow::Error::msg)?;
    let read = |p: &std::path::Path| -> Result<BTreeMap<String, String>> {
        let c = RunConfig::load(p, &overrides)?;
        let v = serde_json::to_value(&c).with_context(|| format!("reading {}", p.display()))?;
        let mut keys = BTreeMap::new();
        flatten("", &v, &mut keys);
        Ok(keys)
    };
    let (left, right) = (read(&a.a)?, read(&a.b)?);
    let rows = differing(&left, &right);
    if rows.is_empty() {
        out!(
            "{} and {} set every key alike",
            a.a.display(),
            a.b.display()
        );
        return Ok(());
    }
    let width = rows.iter().map(|r| r.0.len()).max().unwrap_or(0);
    out!(
        "{} keys differ ({} → {}):",
        rows.len(),
        a.a.display(),
        a.b.display()
    );
    for (key, l, r) in rows {
        out!("  {key:<width$}  {l} → {r}");
    }
    Ok(())
}

/// The keys whose values differ, in key order, with each side's value ("-" for a key one side
/// lacks: an empty table or list holds none).
fn differing(
    left: &BTreeMap<String, String>,
    right: &BTreeMap<String, String>,
) -> Vec<(String, String, String)> {
    let mut keys: Vec<&String> = left.keys().chain(right.keys()).collect();
    keys.sort();
    keys.dedup();
    let side = |m: &BTreeMap<String, String>, k: &String| m.get(k).cloned().unwrap_or("-".into());
    keys.into_iter()
        .filter(|k| left.get(*k) != right.get(*k))
        .map(|k| (k.clone(), side(left, k), side(right, k)))
        .collect()
}

/// `section.key` → the value as TOML would write it; tables nest with dots, lists stay whole.
fn flatten(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, x, out);
            }
        }
        serde_json::Value::Null => {}
        x => {
            out.insert(prefix.to_string(), x.to_string());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_diff_lists_the_keys_that_differ_and_only_those() {
        let parse = |text: &str| {
            let c = RunConfig::parse(text, "x", &[]).unwrap();
            let mut m = BTreeMap::new();
            flatten("", &serde_json::to_value(&c).unwrap(), &mut m);
            m
        };
        let a = parse("[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[high]\nobjects = 0\n");
        let b = parse("[env]\ndomain = \"crafting\"\ntask = \"composites\"\n[high]\nview = \"egocentric\"\nobjects = 16\nhead = \"shared_first\"\n");
        let rows = differing(&a, &b);
        assert_eq!(
            rows,
            [
                (
                    "high.head".to_string(),
                    "\"dueling\"".to_string(),
                    "\"shared_first\"".to_string()
                ),
                (
                    "high.objects".to_string(),
                    "0".to_string(),
                    "16".to_string()
                ),
                (
                    "high.view".to_string(),
                    "\"grid\"".to_string(),
                    "\"egocentric\"".to_string()
                ),
            ]
        );
        assert!(differing(&a, &a).is_empty());
    }
}
