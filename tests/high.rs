//! End-to-end tests of the high level: the dqn planner, its SMDP transitions through the replay
//! server's `high` table and the high-level learner, as real processes (`sos run`).

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{Run, ORACLE_TABLE1};
use serde_json::Value;

/// Table 1's experiment over the exact oracle skills on Placement (`common::ORACLE_TABLE1`).
/// Over first-order skills no choice of chains can place both balls; over second-order ones the
/// DQN must learn to start with red → blue (red alone or blue alone block the deep cell).
#[test]
fn a_high_level_dqn_over_oracle_skills_solves_placement_at_order_two_only() {
    solves_placement_at_order_two_only("table1", ORACLE_TABLE1);
}

/// Table 1's experiment on Crafting as the paper poses it, over the exact oracle skills, on the
/// four short composite tasks (plank, stick, cloth, rope): each arm's high level chooses among
/// every chain of its arm (first order the 6 skills, SOS the 6 skills and the sketches' 4 pairs),
/// nothing masked, guarded or completed, from the task reward alone. Over first-order skills
/// every task is solved too, only in more steps: the arms' oracle compositions differ by 0.08 to
/// 0.12 in return per task (1.135 against 1.235 over the four). The SOS high level must find the
/// pairs among its ten chains, and score above the first-order one, task by task.
#[test]
fn a_high_level_dqn_over_oracle_skills_on_crafting_gains_from_order_two() {
    let (_, report) = trained_and_evaluated("craftinghigh", CRAFTING_ORACLE_HIGH, 900);
    let (first, sos) = (&report["first_order"], &report["sos"]);
    let f = |a: &Value, k: &str| a[k].as_f64().unwrap_or_else(|| panic!("{k}: {a}"));
    for arm in [first, sos] {
        assert!(arm["high_env_steps"].as_u64().unwrap() >= 100_000, "{arm}");
        assert_eq!(arm["skills"], "oracle");
        assert!(
            f(arm, "hl_success") >= 0.9,
            "the high level completes the sketches: {arm}"
        );
    }
    // The exact compositions, the ceiling of each arm's high level.
    let (oracle_1, oracle_2) = (
        f(&sos["by_order"]["1"], "return_mean"),
        f(&sos["by_order"]["2"], "return_mean"),
    );
    assert!(
        oracle_2 >= oracle_1 + 0.07,
        "the order-2 oracle is ahead by 0.1: {oracle_1} and {oracle_2}"
    );
    let (hl_1, hl_2) = (f(first, "hl_return_mean"), f(sos, "hl_return_mean"));
    assert!(
        hl_2 >= 0.9 * oracle_2,
        "the SOS high level nears its oracle's composition: {hl_2} against {oracle_2}"
    );
    assert!(
        hl_2 >= hl_1 + 0.05,
        "order two above order one: SOS {hl_2}, first order {hl_1}"
    );
    let ahead = ["plank", "stick", "cloth", "rope"]
        .iter()
        .filter(|t| {
            f(&sos["per_task"][**t], "hl_return_mean")
                > f(&first["per_task"][**t], "hl_return_mean")
        })
        .count();
    assert!(
        ahead >= 3,
        "SOS ahead on {ahead} of the 4 tasks: {sos} against {first}"
    );
}

/// The high level over the exact oracle skills on four of Crafting's composite tasks, 100k env
/// steps an arm at an update every 2, with the quick config's kind of high-level network (the
/// object set encoder, the head shared by a first skill's chains), smaller. In one process
/// (`sos train-high`, the same settings) the arms reach 1.133 and 1.228.
const CRAFTING_ORACLE_HIGH: &str = r#"
[run]
seed = 1
[env]
domain = "crafting"
task = "composites"
envs = 16
[planner]
kind = "sampler"
[executor]
backend = "oracle"
rho = 0.5
[replay]
snapshot_every_s = 5.0
[high]
budget_env_steps = 100000
min_size = 2000
view = "egocentric_sectors"
objects = 32
object_layers = 2
positions = false
object_local = true
hidden = 64
head = "shared_first"
replay_frequency = 2
target_update = 2000
epsilon = 0.1
epsilon_start = 1.0
epsilon_decay_steps = 15000
checkpoint_every = 2000
check_every_env_steps = 50000
check_episodes = 20
[train]
arms = ["first_order", "sos"]
skills = "oracle"
eval_task = "plank,stick,cloth,rope"
eval_episodes = 200
"#;

/// A training run to its end (within `timeout_s`), then `sos eval --json` of it.
fn trained_and_evaluated(name: &str, config: &str, timeout_s: u64) -> (Run, Value) {
    let mut run = Run::spawn(name, config);
    let status = run.wait_exit(Duration::from_secs(timeout_s));
    assert!(status.success(), "{}", run.log());
    let o = run.sos(&["eval", "--run", &run.name, "--json"]);
    assert!(
        o.status.success(),
        "eval: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    (run, serde_json::from_slice(&o.stdout).unwrap())
}

fn solves_placement_at_order_two_only(name: &str, config: &str) {
    let (run, report) = trained_and_evaluated(name, config, 300);
    let (first, sos) = (&report["first_order"], &report["sos"]);
    for arm in [first, sos] {
        assert!(arm["high_env_steps"].as_u64().unwrap() >= 60_000, "{arm}");
        assert_eq!(arm["skills"], "oracle");
        assert!(
            !arm["high_checks"].as_array().unwrap().is_empty(),
            "the high-level checks: {arm}"
        );
    }
    let hl = |a: &Value| a["hl_success"].as_f64().unwrap();
    assert!(
        hl(first) <= 0.05,
        "first-order skills cannot place both balls: {first}"
    );
    assert!(
        hl(sos) >= 0.95,
        "the high level learns to run red → blue first: {sos}"
    );
    assert!(
        sos["per_task"]["both"]["hl_return_mean"].as_f64().unwrap() >= 0.95 * 0.9f64.powi(20),
        "{sos}"
    );
    // The SMDP transitions went through the replay server's high table (and its snapshot).
    let arm_dir = run.dir.join("runs").join(&run.name).join("sos");
    assert!(arm_dir.join("replay").join("high.snapshot").exists());
    assert!(arm_dir.join("high_learner").join("finished.json").exists());
}

/// Skill checkpoints (two, as two arms would leave) and one high-level checkpoint, untrained:
/// the swap itself is what is tested.
fn checkpoints(root: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let env = sim::EnvConfig::new(sim::Task::parse(sim::Domain::Placement, "both").unwrap());
    let skills = agent::Spec::new(&env, 2, 8, 32).unwrap();
    let high = agent::Spec::high(&env, 3, 8, 32).unwrap();
    let save = |spec: agent::Spec, seed: u64, dir: &Path, updates: u64| {
        let mut l = agent::Learner::new(spec, agent::LearnerConfig::default(), seed).unwrap();
        l.updates = updates;
        l.save_checkpoint(dir, serde_json::json!({ "env_steps": 0 }), 2)
            .unwrap();
        dir.to_path_buf()
    };
    (
        save(skills, 1, &root.join("a").join("learner"), 11),
        save(skills, 2, &root.join("b").join("learner"), 22),
        save(high, 3, &root.join("a").join("high_learner"), 33),
    )
}

fn node_log(run: &Run, node: &str) -> String {
    std::fs::read_to_string(
        run.dir
            .join("runs")
            .join(&run.name)
            .join("logs")
            .join(format!("{node}.log")),
    )
    .unwrap_or_default()
}

/// A node's log once `ok` holds of it, or after 60 s: a swapped-in node logs its checkpoint when
/// it has loaded it, and on a loaded machine the episodes a test waits for may pass before that.
fn log_when(run: &Run, node: &str, ok: impl Fn(&str) -> bool) -> String {
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let log = node_log(run, node);
        if ok(&log) || std::time::Instant::now() > deadline {
            return log;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn episodes(s: &Value) -> u64 {
    s["episodes"].as_u64().unwrap_or(0)
}

#[test]
fn the_skills_and_the_planner_swap_under_a_running_high_level_policy() {
    let folder = common::test_folder("high-ckpts");
    let root = folder.path().to_path_buf();
    let (a, b, high) = checkpoints(&root);
    let config = format!(
        r#"
[env]
domain = "placement"
task = "both"
envs = 16
[planner]
kind = "dqn"
chains = ["red", "blue", "red>blue"]
checkpoint = "{}"
[executor]
backend = "learned"
checkpoint = "{}"
skill_step_limit = 10
[learner]
hidden = 32
[high]
hidden = 32
epsilon = 0.0
"#,
        high.display(),
        a.display()
    );
    let run = Run::start("hlswap", &config);
    let before = run.snapshot().unwrap();
    assert!(
        node_log(&run, "planner").contains("(update 33)"),
        "{}",
        node_log(&run, "planner")
    );
    assert!(node_log(&run, "executor").contains("(update 11)"));
    let o = run.sos(&[
        "swap",
        "executor",
        "--run",
        &run.name,
        "--set",
        &format!("checkpoint={}", b.display()),
    ]);
    assert!(
        o.status.success(),
        "swap: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let swapped = run.snapshot().unwrap();
    let after = run.wait_for("episodes after the swap", Duration::from_secs(60), |s| {
        episodes(s) > episodes(&swapped) + 20
    });
    assert_ne!(
        Run::pid(&after, "executor"),
        Run::pid(&before, "executor"),
        "a new executor"
    );
    for n in ["env", "planner"] {
        assert_eq!(Run::pid(&after, n), Run::pid(&before, n), "{n} untouched");
    }
    let line = format!("acting from checkpoint {} (update 22)", b.display());
    let log = log_when(&run, "executor", |l| l.contains(&line));
    assert!(log.contains(&line), "{log}");
    // The planner: to the sketch follower and back to the high-level DQN, the env untouched.
    for kind in ["sketch", "dqn"] {
        let at = run.snapshot().unwrap();
        let o = run.sos(&[
            "swap",
            "planner",
            "--run",
            &run.name,
            "--set",
            &format!("kind={kind}"),
        ]);
        assert!(
            o.status.success(),
            "swap to {kind}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let s = run.wait_for(
            "episodes after the planner swap",
            Duration::from_secs(60),
            |s| episodes(s) > episodes(&at) + 20,
        );
        assert_eq!(Run::pid(&s, "env"), Run::pid(&before, "env"));
        assert_ne!(Run::pid(&s, "planner"), Run::pid(&at, "planner"));
    }
    let log = log_when(&run, "planner", |l| l.matches("(update 33)").count() >= 2);
    assert_eq!(
        log.matches("(update 33)").count(),
        2,
        "the dqn planner came back with its checkpoint:\n{log}"
    );
    run.stop();
}
