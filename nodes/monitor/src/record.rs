//! The run's metrics file `metrics.jsonl`: one JSON object per metric record, written by the
//! launcher as records arrive and read back by a monitor that attaches late, so its window and
//! totals cover the whole run and not only what the bus still holds.

use messages::{Metric, METRIC_EPISODE, METRIC_LEARNER, METRIC_NODE, METRIC_REPLAY, NODE_NAMES};
use serde_json::{json, Value};

/// One metric record as a JSON line; `unix_ms` is when it arrived (the rate of env steps is
/// computed from arrival times).
pub fn to_json(m: &Metric, unix_ms: u64) -> String {
    let node = NODE_NAMES.get(m.node as usize).copied().unwrap_or("?");
    let v = match m.kind {
        METRIC_EPISODE => json!({
            "kind": "episode", "episode": m.episode, "order": m.order, "task_skill": m.counters[0], "success": m.success != 0,
            "return": m.ret, "steps": m.steps, "tick": m.tick, "pid": m.pid, "start_unix_ms": m.start_unix_ms, "end_unix_ms": m.end_unix_ms,
        }),
        METRIC_LEARNER => json!({
            "kind": "learner", "node": node, "unix_ms": unix_ms, "pid": m.pid, "updates": m.counters[0], "env_steps": m.counters[1], "policy_version": m.counters[2],
            "handovers": m.counters[3], "td_loss": m.values[0], "mean_q": m.values[1], "updates_per_s": m.values[2], "sample_age": m.values[3],
        }),
        METRIC_REPLAY => json!({
            "kind": "replay", "unix_ms": unix_ms, "pid": m.pid, "inserts": m.counters[0], "samples": m.counters[1], "size": m.counters[2],
            "inserts_per_s": m.values[0], "samples_per_s": m.values[1], "actor_blocked": m.values[2], "high_size": m.values[3],
        }),
        _ => json!({
            "kind": "node", "unix_ms": unix_ms, "node": node, "pid": m.pid, "tick": m.tick,
            "counters": {"ticks": m.counters[0], "stale": m.counters[1], "invalid": m.counters[2], "foreign": m.counters[3]},
            "tick_p50_us": m.tick_p50_us, "tick_p99_us": m.tick_p99_us,
        }),
    };
    v.to_string()
}

/// A record of `to_json` back, with its arrival time (None for a line that is not one).
pub fn from_json(line: &str) -> Option<(Metric, u64)> {
    let v: Value = serde_json::from_str(line).ok()?;
    let u = |k: &str| v[k].as_u64().unwrap_or(0);
    let f = |k: &str| v[k].as_f64().unwrap_or(0.0) as f32;
    let pid = u("pid") as u32;
    let at = u("unix_ms");
    let m = match v["kind"].as_str()? {
        "episode" => Metric {
            kind: METRIC_EPISODE,
            order: u("order") as u8,
            success: v["success"].as_bool()? as u8,
            pid,
            steps: u("steps") as u32,
            ret: f("return"),
            episode: u("episode"),
            tick: u("tick"),
            start_unix_ms: u("start_unix_ms"),
            end_unix_ms: u("end_unix_ms"),
            counters: [u("task_skill"), 0, 0, 0],
            ..Default::default()
        },
        "learner" => Metric {
            kind: METRIC_LEARNER,
            // Records written before there were two learners name none: the skills' one.
            node: NODE_NAMES.iter().position(|n| Some(*n) == v["node"].as_str()).map_or(messages::NODE_LEARNER, |i| i as u8),
            pid,
            counters: [u("updates"), u("env_steps"), u("policy_version"), u("handovers")],
            values: [f("td_loss"), f("mean_q"), f("updates_per_s"), f("sample_age")],
            ..Default::default()
        },
        "replay" => Metric {
            kind: METRIC_REPLAY,
            node: messages::NODE_REPLAY,
            pid,
            counters: [u("inserts"), u("samples"), u("size"), 0],
            values: [f("inserts_per_s"), f("samples_per_s"), f("actor_blocked"), f("high_size")],
            ..Default::default()
        },
        "node" => {
            let c = &v["counters"];
            let cu = |k: &str| c[k].as_u64().unwrap_or(0);
            Metric {
                kind: METRIC_NODE,
                node: NODE_NAMES.iter().position(|n| Some(*n) == v["node"].as_str())? as u8,
                pid,
                tick: u("tick"),
                counters: [cu("ticks"), cu("stale"), cu("invalid"), cu("foreign")],
                tick_p50_us: u("tick_p50_us") as u32,
                tick_p99_us: u("tick_p99_us") as u32,
                ..Default::default()
            }
        }
        _ => return None,
    };
    Some((m, at))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_of_record_round_trips() {
        let records = [
            Metric {
                kind: METRIC_EPISODE,
                order: 2,
                success: 1,
                pid: 7,
                steps: 31,
                ret: 0.75,
                episode: 12,
                tick: 900,
                start_unix_ms: 5,
                end_unix_ms: 9,
                counters: [1, 0, 0, 0],
                ..Default::default()
            },
            Metric { kind: METRIC_LEARNER, node: messages::NODE_LEARNER, pid: 8, counters: [100, 4000, 11, 3], values: [0.5, 0.25, 300.0, 12.0], ..Default::default() },
            Metric { kind: METRIC_LEARNER, node: messages::NODE_HIGH_LEARNER, pid: 11, counters: [50, 900, 51, 0], values: [0.1, 0.5, 900.0, 3.0], ..Default::default() },
            Metric { kind: METRIC_REPLAY, node: messages::NODE_REPLAY, pid: 9, counters: [4000, 3200, 4000, 0], values: [50.0, 400.0, 0.125, 3.0], ..Default::default() },
            Metric { kind: METRIC_NODE, node: messages::NODE_EXECUTOR, pid: 10, tick: 77, counters: [70, 1, 2, 3], tick_p50_us: 40, tick_p99_us: 90, ..Default::default() },
        ];
        for m in records {
            let (back, at) = from_json(&to_json(&m, 1234)).expect("a record");
            assert_eq!(back, m);
            assert_eq!(at, if m.kind == METRIC_EPISODE { 0 } else { 1234 });
        }
        assert!(from_json("{\"kind\": \"episode\"").is_none(), "half a line is not a record");
    }
}
