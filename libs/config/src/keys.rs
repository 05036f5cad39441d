//! The keys a run config takes, read off the config types, so that an unknown key is named with
//! the nearest known one ("did you mean") wherever it comes from: the file or a `--set`.

use crate::RunConfig;

/// Fields of a `[hosts.NAME]` section.
const HOST_FIELDS: [&str; 2] = ["nodes", "connect"];

/// Every `section.key` of a run config (the `[hosts.NAME]` sections aside).
pub fn known_keys() -> Vec<String> {
    let mut c = RunConfig::default();
    // Fields left out of the serialised config while unset.
    c.run.spin_us = Some(0);
    c.run.host = "x".into();
    c.train.arms = Some(Vec::new());
    let table = toml::Table::try_from(&c).expect("a RunConfig always serialises");
    let mut keys = Vec::new();
    for (section, value) in &table {
        if let Some(fields) = value.as_table() {
            keys.extend(fields.keys().map(|k| format!("{section}.{k}")));
        }
    }
    keys.push("hosts".into());
    keys
}

/// Keys a run config took once and takes no longer: each with the value under which it meant
/// what the code does now, and what became of it. The task knowledge the high level was once
/// given went with them (docs/findings.md, "Task knowledge for the high level").
const RETIRED: [(&str, Neutral, &str); 5] = [
    (
        "high.actions",
        Neutral::Str("chains"),
        "the high level chooses among its chains; \"sketch_next\" is gone",
    ),
    (
        "high.offer",
        Neutral::Str("all"),
        "every chain is open at every choice",
    ),
    (
        "high.target_mask",
        Neutral::Bool(false),
        "the learner's target takes every action",
    ),
    (
        "high.block_unchanged",
        Neutral::Bool(false),
        "a chain that changed nothing may be chosen again",
    ),
    (
        "executor.loop_guard",
        Neutral::Str("off"),
        "the skills act greedily, unguarded",
    ),
];

#[derive(Clone, Copy)]
enum Neutral {
    Str(&'static str),
    Bool(bool),
}

impl Neutral {
    fn holds(self, v: &toml::Value) -> bool {
        match self {
            Neutral::Str(s) => v.as_str() == Some(s),
            Neutral::Bool(b) => v.as_bool() == Some(b),
        }
    }

    fn show(self) -> String {
        match self {
            Neutral::Str(s) => format!("\"{s}\""),
            Neutral::Bool(b) => b.to_string(),
        }
    }
}

/// Whether `section.key` is a retired key: None if not; Some(Ok) when `value` is its neutral
/// value (a config written before, e.g. a run folder's, reads as without it); Some(Err) naming
/// it otherwise.
pub fn retired(key: &str, value: &toml::Value) -> Option<Result<(), String>> {
    let &(_, neutral, now) = RETIRED.iter().find(|(k, _, _)| *k == key)?;
    Some(if neutral.holds(value) {
        Ok(())
    } else {
        Err(format!(
            "`{key}` = {value} is no longer a setting: {now} (only {} reads, as a no-op)",
            neutral.show()
        ))
    })
}

/// Takes the retired keys out of `table` ([`retired`]); the first one set otherwise than its
/// neutral value is an error naming it.
pub fn drop_retired(table: &mut toml::Table) -> Result<(), String> {
    for (key, _, _) in RETIRED {
        let (section, field) = key.split_once('.').expect("section.key");
        let Some(fields) = table.get_mut(section).and_then(|v| v.as_table_mut()) else {
            continue;
        };
        if let Some(value) = fields.get(field) {
            retired(key, value).expect("a retired key")?;
            fields.remove(field);
        }
    }
    Ok(())
}

/// The edit distance between two words (insertions, deletions, substitutions, and swaps of
/// neighbours, each 1).
fn distance(a: &str, b: &str) -> usize {
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    let mut d = vec![vec![0usize; b.len() + 1]; a.len() + 1];
    for (i, row) in d.iter_mut().enumerate() {
        row[0] = i;
    }
    for (j, cell) in d[0].iter_mut().enumerate() {
        *cell = j;
    }
    for i in 1..=a.len() {
        for j in 1..=b.len() {
            let cost = usize::from(a[i - 1] != b[j - 1]);
            d[i][j] = (d[i - 1][j] + 1)
                .min(d[i][j - 1] + 1)
                .min(d[i - 1][j - 1] + cost);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                d[i][j] = d[i][j].min(d[i - 2][j - 2] + 1);
            }
        }
    }
    d[a.len()][b.len()]
}

/// The candidate nearest to `word`, when it is near enough to be what was meant.
pub fn nearest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let (best, d) = candidates
        .into_iter()
        .map(|c| (c, distance(word, c)))
        .min_by_key(|&(_, d)| d)?;
    (d <= (word.chars().count() / 3).max(2)).then_some(best)
}

/// ", did you mean `x`?" or nothing.
fn suggestion(word: &str, candidates: &[&str]) -> String {
    nearest(word, candidates.iter().copied())
        .map(|n| format!("; did you mean `{n}`?"))
        .unwrap_or_default()
}

/// The first key of `table` that a run config does not take, as a sentence naming it, the
/// nearest known key and, when nothing is near, the keys its section takes.
pub fn unknown_key(table: &toml::Table) -> Option<String> {
    let known = known_keys();
    let sections: Vec<&str> = {
        let mut s: Vec<&str> = known
            .iter()
            .map(|k| k.split('.').next().unwrap_or(k))
            .collect();
        s.dedup();
        s
    };
    for (section, value) in table {
        if !sections.contains(&section.as_str()) {
            return Some(format!(
                "unknown section [{section}]{} (sections: {})",
                suggestion(section, &sections),
                sections.join(", ")
            ));
        }
        let Some(fields) = value.as_table() else {
            continue;
        };
        if section == "hosts" {
            for (host, fields) in fields {
                for field in fields.as_table().into_iter().flat_map(|t| t.keys()) {
                    if !HOST_FIELDS.contains(&field.as_str()) {
                        return Some(format!(
                            "unknown key `hosts.{host}.{field}`{} (a host takes: {})",
                            suggestion(field, &HOST_FIELDS),
                            HOST_FIELDS.join(", ")
                        ));
                    }
                }
            }
            continue;
        }
        let in_section: Vec<&str> = known
            .iter()
            .filter_map(|k| k.strip_prefix(section.as_str())?.strip_prefix('.'))
            .collect();
        for field in fields.keys() {
            if !in_section.contains(&field.as_str()) {
                let hint = match nearest(field, in_section.iter().copied()) {
                    Some(n) => format!("; did you mean `{section}.{n}`?"),
                    None => {
                        // A key of another section, or nothing near: say where it is, or list the section's.
                        let elsewhere: Vec<String> = known
                            .iter()
                            .filter(|k| k.rsplit('.').next() == Some(field.as_str()))
                            .map(|k| format!("`{k}`"))
                            .collect();
                        if elsewhere.is_empty() {
                            format!(" ([{section}] takes: {})", in_section.join(", "))
                        } else {
                            format!("; another section takes it: {}", elsewhere.join(", "))
                        }
                    }
                };
                return Some(format!("unknown key `{section}.{field}`{hint}"));
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A retired key at its neutral value reads as absent (a run folder's config written
    /// before); at any other value it is refused, naming the key and what became of it.
    #[test]
    fn a_retired_key_reads_at_its_neutral_value_only() {
        let mut t: toml::Table =
            toml::from_str("[high]\nblock_unchanged = false\noffer = \"all\"\nbatch = 32\n")
                .unwrap();
        drop_retired(&mut t).unwrap();
        assert_eq!(t["high"].as_table().unwrap().len(), 1, "{t:?}");
        let mut t: toml::Table = toml::from_str("[high]\nblock_unchanged = true\n").unwrap();
        let e = drop_retired(&mut t).unwrap_err();
        assert!(
            e.contains("high.block_unchanged") && e.contains("may be chosen again"),
            "{e}"
        );
        assert_eq!(retired("high.batch", &toml::Value::Integer(32)), None);
    }

    #[test]
    fn an_unknown_key_is_named_with_the_nearest_known_one() {
        let t = |text: &str| unknown_key(&toml::from_str(text).unwrap());
        assert_eq!(
            t("[learner]\nbacth = 3\n").unwrap(),
            "unknown key `learner.bacth`; did you mean `learner.batch`?"
        );
        assert_eq!(
            t("[planner]\nordr = 2\n").unwrap(),
            "unknown key `planner.ordr`; did you mean `planner.order`?"
        );
        assert!(t("[lerner]\nbatch = 3\n")
            .unwrap()
            .starts_with("unknown section [lerner]; did you mean `learner`?"));
        assert_eq!(
            t("[env]\nbudget_env_steps = 3\n").unwrap(),
            "unknown key `env.budget_env_steps`; another section takes it: `high.budget_env_steps`, `learner.budget_env_steps`"
        );
        assert!(
            t("[replay]\nzzzzzzzz = 1\n")
                .unwrap()
                .contains("[replay] takes: ")
                && t("[replay]\nzzzzzzzz = 1\n").unwrap().contains("capacity")
        );
        assert!(t("[hosts.a]\nnodez = []\n")
            .unwrap()
            .contains("did you mean `nodes`?"));
        assert_eq!(
            t("[run]\nspin_us = 3\nhost = \"a\"\n[train]\narms = []\n[hosts.a]\nnodes = []\n"),
            None
        );
        assert_eq!(nearest("xyz", ["batch", "order"]), None);
    }
}
