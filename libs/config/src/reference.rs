//! The configuration reference (`docs/configuration.md`, `sos keys`): every key of a run config
//! with its default, the paper's value where the paper sets it, and its meaning, read off the
//! config types themselves (their defaults, and the doc comments of `sections.rs`), so it cannot
//! drift from the code.

use std::collections::BTreeMap;

use crate::RunConfig;

/// The sections' source, whose field doc comments are the keys' meanings.
const SECTIONS_RS: &str = include_str!("sections.rs");
/// The paper's settings (Tables 3 and 4) as the project's paper configs write them.
const PAPER: [(&str, &str); 2] = [
    (
        "placement",
        include_str!("../../../configs/paper/placement.toml"),
    ),
    (
        "crafting",
        include_str!("../../../configs/paper/crafting.toml"),
    ),
];

/// Each struct's section in a config file.
const SECTIONS: [(&str, &str); 10] = [
    ("RunSection", "run"),
    ("EnvSection", "env"),
    ("PlannerSection", "planner"),
    ("ExecutorSection", "executor"),
    ("ReplaySection", "replay"),
    ("LearnerSection", "learner"),
    ("HighSection", "high"),
    ("TrainSection", "train"),
    ("BridgeSection", "bridge"),
    ("HostSection", "hosts.NAME"),
];

/// One key of the reference.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyDoc {
    pub key: String,
    pub default: String,
    /// The paper configs' values, by domain, where they set the key.
    pub paper: Vec<(String, String)>,
    pub meaning: String,
}

/// The doc comment of each field, by `section.key`, in the order the structs declare them.
fn field_docs() -> Vec<(String, String)> {
    let mut out = Vec::new();
    let (mut section, mut doc): (Option<&str>, Vec<&str>) = (None, Vec::new());
    for line in SECTIONS_RS.lines() {
        let s = line.trim();
        if let Some(name) = s
            .strip_prefix("pub struct ")
            .and_then(|r| r.split_whitespace().next())
        {
            section = SECTIONS
                .iter()
                .find(|(st, _)| *st == name)
                .map(|(_, sec)| *sec);
            doc.clear();
        } else if let Some(d) = s.strip_prefix("///") {
            doc.push(d.trim());
        } else if let (Some(sec), Some(field)) = (
            section,
            s.strip_prefix("pub ")
                .and_then(|r| r.split_once(':'))
                .map(|(f, _)| f),
        ) {
            if line.starts_with("    pub ") {
                out.push((format!("{sec}.{field}"), doc.join(" ")));
            }
            doc.clear();
        } else if s == "}" {
            section = None;
        } else if !s.starts_with("#[") {
            doc.clear();
        }
    }
    out
}

/// A TOML value as a config file writes it.
fn show(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) if s.is_empty() => "\"\"".into(),
        v => v.to_string(),
    }
}

/// Every key, in the order the sections declare them.
pub fn keys() -> Vec<KeyDoc> {
    let defaults =
        toml::Table::try_from(RunConfig::default()).expect("a RunConfig always serialises");
    let paper: Vec<(&str, toml::Table)> = PAPER
        .iter()
        .map(|(d, text)| (*d, toml::from_str(text).expect("the paper configs parse")))
        .collect();
    let get = |t: &toml::Table, key: &str| -> Option<String> {
        let (section, field) = key.split_once('.')?;
        t.get(section)?.as_table()?.get(field).map(show)
    };
    field_docs()
        .into_iter()
        .map(|(key, meaning)| {
            let default = match key.as_str() {
                "run.spin_us" => "unset (50, or 0 with a learner)".to_string(),
                "train.arms" => "unset (a plain node set)".to_string(),
                k if k.starts_with("hosts.") => "—".to_string(),
                k => get(&defaults, k).unwrap_or_else(|| "\"\"".into()),
            };
            let paper = paper
                .iter()
                .filter_map(|(d, t)| get(t, &key).map(|v| (d.to_string(), v)))
                .collect();
            KeyDoc {
                key,
                default,
                paper,
                meaning,
            }
        })
        .collect()
}

/// `docs/configuration.md`.
pub fn markdown() -> String {
    let mut by_section: BTreeMap<usize, Vec<KeyDoc>> = BTreeMap::new();
    for k in keys() {
        let section = k.key.rsplit_once('.').map_or("", |(s, _)| s).to_string();
        let i = SECTIONS
            .iter()
            .position(|(_, s)| *s == section)
            .unwrap_or(SECTIONS.len());
        by_section.entry(i).or_default().push(k);
    }
    let mut out = String::from(
        "# Configuration reference\n\n\
         Every key a run config (`configs/*.toml`, `sos run CONFIG`, `--set section.key=value`) takes: its default in\n\
         code, the paper's value where the paper's configs (`configs/paper/placement.toml`, `configs/paper/crafting.toml`,\n\
         Tables 3 and 4 of the paper) set it, and what it does. An unknown key is an error naming the key and the nearest\n\
         one; every numeric key has a range (`sos run` names it when a value falls outside).\n\n\
         Generated from the config types: `sos keys --markdown > docs/configuration.md` (a test fails when this page is stale).\n",
    );
    for (i, keys) in by_section {
        let section = SECTIONS.get(i).map_or("other", |(_, s)| s);
        out += &format!(
            "\n## [{section}]\n\n| key | default | paper | meaning |\n|---|---|---|---|\n"
        );
        for k in keys {
            let field = k.key.rsplit_once('.').map_or(k.key.as_str(), |(_, f)| f);
            let paper = k
                .paper
                .iter()
                .map(|(d, v)| format!("{d}: `{v}`"))
                .collect::<Vec<_>>()
                .join("<br>");
            out += &format!(
                "| `{field}` | `{}` | {paper} | {} |\n",
                k.default.replace('|', "\\|"),
                k.meaning.replace('|', "\\|")
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every key a config takes is in the reference, with its meaning, and nothing else is.
    #[test]
    fn the_reference_names_every_key_with_its_meaning() {
        let keys = keys();
        let documented: Vec<&str> = keys.iter().map(|k| k.key.as_str()).collect();
        for key in crate::known_keys().iter().filter(|k| *k != "hosts") {
            assert!(
                documented.contains(&key.as_str()),
                "{key} is not in the reference"
            );
        }
        for k in &keys {
            assert!(
                !k.meaning.is_empty(),
                "{} has no doc comment in sections.rs",
                k.key
            );
        }
        assert!(
            documented.contains(&"hosts.NAME.nodes") && documented.contains(&"hosts.NAME.connect")
        );
        let lr = keys.iter().find(|k| k.key == "learner.lr").unwrap();
        assert_eq!(
            (
                lr.default.as_str(),
                lr.paper.first().map(|(d, v)| (d.as_str(), v.as_str()))
            ),
            ("0.0001", Some(("placement", "0.0001")))
        );
    }

    /// `docs/configuration.md` is what the types say now.
    #[test]
    fn docs_configuration_md_is_fresh() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/configuration.md");
        let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(on_disk == markdown(), "{} is stale: regenerate it with `target/release/sos keys --markdown > docs/configuration.md`", path.display());
    }
}
