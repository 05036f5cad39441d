//! The range of every numeric setting of a run config. [`check`] walks the config as it
//! serialises, so a numeric key with no range here is itself an error (and a test over the
//! defaults finds it before a user does); every float must also be finite.

use crate::RunConfig;

/// A bound of a range: a value reached (`In`) or only approached (`Out`).
#[derive(Clone, Copy, Debug)]
enum B {
    In(f64),
    Out(f64),
}
use B::{In, Out};

/// Integers up to here are exact in an f64; a count past it has no use.
const BIG: f64 = 9.0e15;

/// `(key, low, high)`; an array's every element is checked against its key's range.
const RANGES: &[(&str, B, B)] = &[
    ("run.seed", In(0.0), In(BIG)),
    // Seconds a node gets to exit: past ten minutes a stop looks hung.
    ("run.grace_s", Out(0.0), In(600.0)),
    ("run.max_env_steps", In(0.0), In(BIG)),
    // Polling longer than 0.1 s before sleeping stalls every node that waits on another.
    ("run.spin_us", In(0.0), In(100_000.0)),
    // 0 (never), or at least 3 heartbeats (checked in `validate`).
    ("run.hang_s", In(0.0), In(86_400.0)),
    ("run.metrics_rotate_mb", In(1.0), In(65_536.0)),
    ("env.envs", In(1.0), In(crate::MAX_ENVS as f64)),
    ("env.size", In(0.0), In(255.0)),
    ("env.max_steps", In(1.0), In(1_000_000.0)),
    ("planner.order", In(0.0), In(crate::MAX_ORDER as f64)),
    ("executor.epsilon", In(0.0), In(1.0)),
    ("executor.epsilon_start", In(0.0), In(1.0)),
    ("executor.epsilon_decay_steps", In(0.0), In(BIG)),
    ("executor.rho", In(-1e6), In(1e6)),
    ("executor.skill_step_limit", In(1.0), In(1_000_000.0)),
    ("replay.capacity", In(1.0), In(BIG)),
    ("replay.alpha", In(0.0), In(10.0)),
    // Added to |δ| before α: 0 or less leaves a transition that was fit exactly unsampled forever.
    ("replay.eps", Out(0.0), In(1.0)),
    ("replay.min_size", In(0.0), In(BIG)),
    ("replay.tolerance_inserts", In(1.0), In(BIG)),
    ("replay.snapshot_every_s", In(0.0), In(1e7)),
    ("replay.success_share", In(0.0), Out(1.0)),
    ("learner.batch", In(1.0), In(256.0)),
    ("learner.lr", Out(0.0), In(1.0)),
    ("learner.gamma", In(0.0), Out(1.0)),
    ("learner.grad_clip", Out(0.0), In(1e6)),
    ("learner.replay_frequency", In(1.0), In(1e6)),
    ("learner.target_update", In(1.0), In(BIG)),
    ("learner.beta", In(0.0), In(1.0)),
    ("learner.relabel_sample", In(0.0), In(64.0)),
    ("learner.max_order", In(1.0), In(crate::MAX_ORDER as f64)),
    ("learner.embed", In(1.0), In(1024.0)),
    ("learner.hidden", In(1.0), In(8192.0)),
    ("learner.objects", In(0.0), In(256.0)),
    ("learner.object_layers", In(1.0), In(2.0)),
    ("learner.threads", In(1.0), In(2.0)),
    ("learner.publish_every", In(1.0), In(BIG)),
    ("learner.checkpoint_every", In(1.0), In(BIG)),
    ("learner.budget_env_steps", In(0.0), In(BIG)),
    ("high.budget_env_steps", In(0.0), In(BIG)),
    ("high.batch", In(1.0), In(256.0)),
    ("high.lr", Out(0.0), In(1.0)),
    ("high.gamma", In(0.0), Out(1.0)),
    ("high.grad_clip", Out(0.0), In(1e6)),
    ("high.replay_frequency", In(1.0), In(1e6)),
    ("high.target_update", In(1.0), In(BIG)),
    ("high.beta", In(0.0), In(1.0)),
    ("high.embed", In(1.0), In(1024.0)),
    ("high.hidden", In(1.0), In(8192.0)),
    ("high.publish_every", In(1.0), In(BIG)),
    ("high.checkpoint_every", In(1.0), In(BIG)),
    ("high.capacity", In(1.0), In(BIG)),
    ("high.min_size", In(0.0), In(BIG)),
    ("high.epsilon", In(0.0), In(1.0)),
    ("high.epsilon_start", In(0.0), In(1.0)),
    ("high.epsilon_decay_steps", In(0.0), In(BIG)),
    ("high.check_every_env_steps", In(0.0), In(BIG)),
    ("high.check_episodes", In(1.0), In(1e6)),
    // A high-level transition counts a chain's steps in a byte.
    ("high.skill_step_limit", In(0.0), In(255.0)),
    ("high.objects", In(0.0), In(256.0)),
    ("high.object_layers", In(1.0), In(2.0)),
    ("train.eval_episodes", In(1.0), In(1e7)),
    ("train.check_every_env_steps", In(0.0), In(BIG)),
    ("train.check_episodes", In(0.0), In(1e6)),
    ("train.jobs", In(1.0), In(16.0)),
    ("bridge.queue", In(1.0), In(1_048_576.0)),
    ("bridge.cache", In(1.0), In(16_777_216.0)),
    ("bridge.spool", In(1.0), In(16_777_216.0)),
];

fn show(b: B) -> String {
    let v = match b {
        In(v) | Out(v) => v,
    };
    if v == BIG {
        "∞".into()
    } else {
        format!("{v}")
    }
}

fn within(v: f64, lo: B, hi: B) -> bool {
    let above = match lo {
        In(l) => v >= l,
        Out(l) => v > l,
    };
    let below = match hi {
        In(h) => v <= h,
        Out(h) => v < h,
    };
    above && below
}

/// The range of `key` as a sentence's end: "in (0, 1]".
fn range_text(lo: B, hi: B) -> String {
    let open = if matches!(lo, In(_)) { "[" } else { "(" };
    let close = if matches!(hi, In(_)) && show(hi) != "∞" {
        "]"
    } else {
        ")"
    };
    format!("{open}{}, {}{close}", show(lo), show(hi))
}

/// Every numeric setting in its range and every float finite, naming the first key that is not.
pub fn check(config: &RunConfig) -> Result<(), String> {
    let table =
        toml::Table::try_from(config).map_err(|e| format!("the config does not serialise: {e}"))?;
    for (section, value) in &table {
        // `[hosts.NAME]` hold names and endpoints only.
        let (Some(fields), false) = (value.as_table(), section == "hosts") else {
            continue;
        };
        for (name, value) in fields {
            let key = format!("{section}.{name}");
            let values: Vec<&toml::Value> = match value {
                toml::Value::Array(items) => items.iter().collect(),
                v => vec![v],
            };
            for v in values {
                let x = match v {
                    toml::Value::Integer(i) => *i as f64,
                    toml::Value::Float(f) => *f,
                    _ => continue,
                };
                let Some(&(_, lo, hi)) = RANGES.iter().find(|(k, _, _)| *k == key) else {
                    return Err(format!("{key} has no range to check it against (a setting the config checks do not know yet)"));
                };
                if !x.is_finite() || !within(x, lo, hi) {
                    return Err(format!(
                        "{key} must be in {}, got {}",
                        range_text(lo, hi),
                        if v.is_float() {
                            format!("{x}")
                        } else {
                            v.to_string()
                        }
                    ));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every numeric key of a config with every optional key set has its range, and the
    /// defaults are in range.
    #[test]
    fn every_numeric_setting_has_a_range_and_the_defaults_are_in_it() {
        let mut config = RunConfig::default();
        config.run.spin_us = Some(50);
        check(&config).unwrap();
        let table = toml::Table::try_from(&config).unwrap();
        let numeric: Vec<String> = table
            .iter()
            .filter_map(|(s, v)| Some((s, v.as_table()?)))
            .flat_map(|(s, t)| {
                t.iter()
                    .filter(|(_, v)| {
                        v.is_integer()
                            || v.is_float()
                            || v.as_array()
                                .is_some_and(|a| a.iter().any(|x| x.is_integer() || x.is_float()))
                    })
                    .map(move |(k, _)| format!("{s}.{k}"))
            })
            .collect();
        assert!(numeric.len() > 60, "{numeric:?}");
        for key in &numeric {
            assert!(
                RANGES.iter().any(|(k, _, _)| k == key),
                "{key} has no range"
            );
        }
        for (k, _, _) in RANGES {
            assert!(
                numeric.contains(&k.to_string()),
                "the range of {k} names no setting"
            );
        }
    }

    #[test]
    fn each_numeric_edge_is_refused_naming_its_key() {
        let cases = [
            ("run.grace_s=inf", "run.grace_s"),
            ("run.grace_s=1e300", "run.grace_s"),
            ("learner.lr=inf", "learner.lr"),
            ("replay.eps=nan", "replay.eps"),
            ("replay.eps=-1", "replay.eps"),
            ("replay.eps=0", "replay.eps"),
            ("run.spin_us=1000000000000", "run.spin_us"),
            ("high.gamma=1", "high.gamma"),
            ("executor.rho=-inf", "executor.rho"),
            ("env.max_steps=0", "env.max_steps"),
        ];
        for (set, key) in cases {
            let (k, v) = set.split_once('=').unwrap();
            let e = RunConfig::parse("", "x.toml", &[(k.into(), v.into())])
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("{key} must be in")), "{set}: {e}");
        }
        let e = RunConfig::parse("", "x.toml", &[("replay.eps".into(), "-1".into())])
            .unwrap_err()
            .to_string();
        assert!(e.contains("(0, 1]") && e.contains("got -1"), "{e}");
        RunConfig::parse(
            "",
            "x.toml",
            &[
                ("replay.eps".into(), "1e-9".into()),
                ("run.grace_s".into(), "600".into()),
            ],
        )
        .unwrap();
    }
}
