//! End-to-end: the `sos` binary's env, oracle and bench commands, as scripts use them.

use std::process::{Command, Output};

fn sos(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sos"))
        .args(args)
        .output()
        .expect("run sos")
}

fn stdout(o: &Output) -> String {
    assert!(
        o.status.success(),
        "sos failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout.clone()).unwrap()
}

/// A fresh folder, removed when the guard goes (a test that panics included).
fn temp_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("sos-cli-{name}-"))
        .tempdir()
        .unwrap()
}

#[test]
fn sample_then_replay_as_json() {
    let folder = temp_dir("replay");
    let dir = folder.path();
    let map = stdout(&sos(&[
        "env", "sample", "--domain", "crafting", "--task", "plank", "--seed", "4",
    ]));
    assert!(
        map.starts_with("crafting task=plank max_steps=50 ring=true dist_bonus=false\n"),
        "{map}"
    );
    let path = dir.join("plank.map");
    std::fs::write(&path, &map).unwrap();
    // The oracle's own solution (second order), replayed through the CLI, must make the plank.
    let env = sim::textmap::parse(&map).unwrap();
    let mut e = env.clone();
    let mut oracle = sim::oracle::SkillOracle::new();
    let mut rng = sim::Rng::new(0);
    let mut follower =
        sim::oracle::SketchFollower::new(env.task().sketch(), sim::oracle::Order::N(2));
    let mut actions = Vec::new();
    let mut chain = Vec::new();
    loop {
        follower.chain(&e, &mut chain);
        let a = oracle.act(&e, &chain, &mut rng).unwrap();
        actions.push(a.to_string());
        let r = e.step(a);
        follower.observe(&r);
        if r.done() {
            break;
        }
    }
    let out = stdout(&sos(&[
        "env",
        "replay",
        "--map",
        path.to_str().unwrap(),
        "--actions",
        &actions.join(","),
        "--json",
    ]));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), actions.len());
    let last = lines.last().unwrap();
    assert_eq!(last["terminated"], true);
    assert_eq!(last["truncated"], false);
    assert_eq!(last["inventory"], serde_json::json!(["plank", "wood"]));
    let t = last["step"].as_f64().unwrap();
    let want = (-(t - 10.0) / 10.0).exp();
    assert!(
        (last["reward"].as_f64().unwrap() - want).abs() < 1e-12,
        "plank at step {t} earns exp(-(t-10)/10): {last}"
    );
    assert_eq!(last["carrying"], serde_json::Value::Null);
    assert_eq!(last["map"].as_str().unwrap().lines().count(), 8);
    assert_eq!(lines[0]["step"], 1);
}

#[test]
fn replay_stops_at_truncation_and_reports_carrying() {
    let folder = temp_dir("trunc");
    let dir = folder.path();
    let path = dir.join("p.map");
    std::fs::write(
        &path,
        "placement task=both max_steps=3\n########\n###.rb.#\n#...^..#\n########\n",
    )
    .unwrap();
    let out = stdout(&sos(&[
        "env",
        "replay",
        "--map",
        path.to_str().unwrap(),
        "--actions",
        "3,6,6,6,6",
        "--json",
    ]));
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3, "stops after the truncating step");
    assert_eq!(lines[0]["carrying"], "red");
    assert_eq!(lines[0]["agent"], serde_json::json!([4, 2, 3]));
    assert_eq!(lines[2]["truncated"], true);
    assert_eq!(lines[2]["terminated"], false);
    assert_eq!(lines[2]["map"], "########\n###..b.#\n#...^..#\n########");
}

#[test]
fn bad_input_is_one_line_and_non_zero() {
    let folder = temp_dir("bad");
    let dir = folder.path();
    let bad_map = dir.join("bad.map");
    std::fs::write(&bad_map, "crafting task=bed\n#####\n#>x.#\n#...#\n#####\n").unwrap();
    let good_map = dir.join("good.map");
    std::fs::write(&good_map, "crafting task=bed\n#####\n#>..#\n#...#\n#####\n").unwrap();
    // Within the 64-cell sides, but 38 × 38 free cells: the exact oracle's state space would
    // be 1.2e10 states.
    let big_map = dir.join("big.map");
    let mut rows = vec!["#".repeat(40)];
    rows.push(format!("#>rb{}#", ".".repeat(35)));
    rows.extend((0..37).map(|_| format!("#{}#", ".".repeat(38))));
    rows.push("#".repeat(40));
    std::fs::write(
        &big_map,
        format!("placement task=both\n{}\n", rows.join("\n")),
    )
    .unwrap();
    let placement = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/placement.toml");
    let experiment = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/experiments/table1.toml"
    );
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["oracle", "--map", big_map.to_str().unwrap()], "would search 12060432400 states"),
        (vec!["env", "sample", "--domain", "kitchen", "--task", "bed"], "unknown domain 'kitchen'"),
        (vec!["env", "sample", "--domain", "crafting", "--task", "cake"], "unknown crafting task 'cake'"),
        (vec!["env", "replay", "--map", bad_map.to_str().unwrap(), "--actions", "1"], "line 3, column 3"),
        (vec!["env", "replay", "--map", good_map.to_str().unwrap(), "--actions", "1,7"], "actions are whole numbers 0–6"),
        (vec!["env", "replay", "--map", good_map.to_str().unwrap(), "--actions", "-1"], "actions are whole numbers 0–6"),
        (vec!["env", "render", "--map", "/nonexistent/x.map"], "cannot read map"),
        (vec!["oracle", "--domain", "kitchen"], "unknown domain"),
        (vec!["oracle", "--domain", "crafting", "--orders", "0"], "order must be"),
        (vec!["run", "/nonexistent/x.toml"], "cannot read /nonexistent/x.toml"),
        (vec!["run", placement, "--set", "learner.bogus=1"], "bogus"),
        (vec!["run", placement, "--set", "learner.object_local=true"], "learner.object_local is the object set encoder's input"),
        (vec!["run", placement, "--set", "seed"], "--set expects key=value, got 'seed'"),
        (vec!["run", placement, "--set", "learner.bacth=1"], "--set learner.bacth=1: unknown key `learner.bacth`; did you mean `learner.batch`?"),
        (vec!["run", experiment], "this is an experiment config ([experiment], [[domain]]), not a run config: run it with `sos experiment"),
        (vec!["experiment", placement], "this is a run config ([env]), not an experiment config: start it with `sos run"),
        (vec!["oracle", "--domain", "crafting", "--orders", "1,7"], "--orders 7: crafting's longest sketch has"),
        (vec!["oracle", "--domain", "crafting", "--orders", "1,2,1"], "--orders names order 1 twice"),
        (vec!["logs", "nosuchrun"], "no run named 'nosuchrun'"),
    ];
    for (args, what) in cases {
        let o = sos(&args);
        assert!(!o.status.success(), "{args:?} succeeded");
        let err = String::from_utf8(o.stderr).unwrap();
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(what), "{args:?}: {err}");
        assert!(
            !err.contains("panicked") && !err.contains("backtrace"),
            "{err}"
        );
        // Its cause once: an io error is not printed again as the cause of its own message.
        assert!(err.matches("(os error").count() <= 1, "{args:?}: {err}");
    }
    // A usage error keeps clap's message whole: the error, the usage or the possible values and
    // a tip, and the `--help` hint.
    for (args, what) in [
        (
            vec!["env", "sample", "--domain", "placement"],
            "Usage: sos env sample",
        ),
        (
            vec!["swap", "exec", "--run", "x"],
            "a similar value exists: 'executor'",
        ),
    ] {
        let o = sos(&args);
        let err = String::from_utf8(o.stderr).unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(what) && err.contains("--help") && err.lines().count() > 2,
            "{args:?}: {err}"
        );
    }
    // A stdout that cannot be written: one error line, not a panic.
    let o = Command::new(env!("CARGO_BIN_EXE_sos"))
        .args(["env", "sample", "--domain", "placement", "--task", "both"])
        .stdout(
            std::fs::OpenOptions::new()
                .write(true)
                .open("/dev/full")
                .unwrap(),
        )
        .output()
        .unwrap();
    let err = String::from_utf8(o.stderr).unwrap();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("No space left")
            && err.trim_end().lines().count() == 1
            && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn oracle_json_on_placement_and_on_one_map() {
    let out = stdout(&sos(&[
        "oracle",
        "--domain",
        "placement",
        "--episodes",
        "200",
        "--orders",
        "1,2,inf",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["domain"], "placement");
    assert_eq!(v["episodes"], 200);
    let orders = v["orders"].as_array().unwrap();
    assert_eq!(
        orders
            .iter()
            .map(|o| o["order"].as_str().unwrap())
            .collect::<Vec<_>>(),
        ["1", "2", "inf"]
    );
    assert_eq!(orders[0]["success"], 0.0);
    assert_eq!(orders[1]["success"], 1.0);
    assert_eq!(orders[1]["per_task"]["both"]["success"], 1.0);
    assert!(orders[1]["return_se"].is_number() && orders[1]["steps_mean"].is_number());

    let folder = temp_dir("oracle-map");
    let dir = folder.path();
    let path = dir.join("stick.map");
    // Wood left (far from the workbench) and right (next to it): first order takes either,
    // second order always the right one, so it is faster on average.
    std::fs::write(
        &path,
        "crafting task=stick\n#######\n#w...w#\n#....W#\n#.....#\n#..^..#\n#.....#\n#######\n",
    )
    .unwrap();
    let out = stdout(&sos(&[
        "oracle",
        "--map",
        path.to_str().unwrap(),
        "--episodes",
        "300",
        "--orders",
        "1,2",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let (first, second) = (
        v["orders"][0]["steps_mean"].as_f64().unwrap(),
        v["orders"][1]["steps_mean"].as_f64().unwrap(),
    );
    assert!(
        second < first,
        "second order {second} steps vs first {first}"
    );
    assert!(
        v["orders"][1]["return_mean"].as_f64().unwrap()
            > v["orders"][0]["return_mean"].as_f64().unwrap()
    );
}

#[test]
fn table2_json_has_both_domains() {
    let out = stdout(&sos(&["oracle", "--table2", "--json"]));
    let rows: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["domain"], "placement");
    assert_eq!(rows[1]["domain"], "crafting");
    for r in &rows {
        assert_eq!(r["episodes"], 10_000);
        assert_eq!(r["orders"].as_array().unwrap().len(), 5);
    }
    assert_eq!(rows[0]["orders"][0]["return_mean"], 0.0);
    assert_eq!(rows[0]["orders"][1]["return_mean"], 1.0);
    let crafting: Vec<f64> = rows[1]["orders"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["return_mean"].as_f64().unwrap())
        .collect();
    assert!(
        (crafting[0] - 0.911).abs() < 0.02 && (crafting[1] - 0.986).abs() < 0.02,
        "{crafting:?}"
    );
    assert_eq!(
        rows[1]["orders"][0]["per_task"].as_object().unwrap().len(),
        8
    );
}

#[test]
fn render_writes_a_png() {
    let folder = temp_dir("png");
    let dir = folder.path();
    let map = dir.join("m.map");
    std::fs::write(
        &map,
        stdout(&sos(&[
            "env",
            "sample",
            "--domain",
            "placement",
            "--task",
            "both",
        ])),
    )
    .unwrap();
    let png = dir.join("m.png");
    stdout(&sos(&[
        "env",
        "render",
        "--map",
        map.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
    ]));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let text = stdout(&sos(&["env", "render", "--map", map.to_str().unwrap()]));
    assert!(
        text.starts_with("placement task=both"),
        "plain text when not a terminal"
    );
}

#[test]
fn bench_sim_json() {
    let out = stdout(&sos(&[
        "bench",
        "sim",
        "--seconds",
        "0.2",
        "--no-table2",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(v["placement_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["crafting_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(v["table2_seconds"].is_null());
    assert!(
        v["minigrid_steps_per_s"].is_null(),
        "no Python baseline without --python"
    );
}

/// `sos train-high` over the exact oracle's skills: a short deterministic run prints its
/// evaluation per task and writes its checks; a run whose skills are missing, or an arm the
/// config does not train, is refused by name.
#[test]
fn high_local_trains_a_high_level_in_one_process() {
    let folder = temp_dir("train-high");
    let out = folder.path().join("checks.jsonl");
    let config = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/fixtures/crafting-oracle-high.toml"
    );
    let args = [
        "train-high",
        config,
        "--arm",
        "sos",
        "--set",
        "high.budget_env_steps=3000",
        "--set",
        "high.check_episodes=2",
        "--episodes",
        "4",
        "--out",
        out.to_str().unwrap(),
    ];
    let text = stdout(&sos(&args));
    assert!(
        text.contains("greedy, 4 episodes a task")
            && text.contains("  bed ")
            && text.contains("  mean "),
        "{text}"
    );
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        lines
            .iter()
            .map(|l| l["kind"].as_str().unwrap())
            .collect::<Vec<_>>(),
        ["check", "eval"],
        "{lines:?}"
    );
    assert_eq!(lines[1]["per_task"].as_object().unwrap().len(), 8);
    assert_eq!(text, stdout(&sos(&args)), "a second run repeats the first");
    let learned = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/crafting.toml");
    for (args, what) in [
        (
            vec![
                "train-high",
                learned,
                "--arm",
                "sos",
                "--skills",
                "no-such-run",
            ],
            "the skills of run 'no-such-run'",
        ),
        (
            vec![
                "train-high",
                learned,
                "--arm",
                "sos",
                "--skills",
                "no-such-run",
                "--checked",
                "600000",
            ],
            "no checked skills in ",
        ),
        (
            vec!["train-high", config, "--arm", "sos", "--checked", "600000"],
            "--checked composes a run's checked skills, but train.skills is \"oracle\"",
        ),
        (
            vec!["train-high", config, "--arm", "third_order"],
            "arm third_order is not among train.arms",
        ),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_sos"))
            .args(&args)
            .current_dir(folder.path())
            .output()
            .unwrap();
        let err = String::from_utf8(o.stderr).unwrap();
        assert!(
            !o.status.success() && err.contains(what) && err.trim_end().lines().count() == 1,
            "{args:?}: {err}"
        );
    }
}
