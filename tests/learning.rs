//! End-to-end tests of learning on the bus: real processes (`sos run` with env, planner,
//! learned executor, replay server and learner), each in its own folder and iceoryx2 domain.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::Run;
use serde_json::Value;

/// A small, fast node set: skill pre-training on Placement with a narrow network, learning
/// from the first thousand transitions, checkpoints and snapshots every second or so.
fn fast() -> String {
    with_skill_pretraining(
        r#"
[run]
seed = 3
[planner]
kind = "sampler"
chains = ["red", "blue", "red>blue"]
[replay]
capacity = 100000
min_size = 1000
snapshot_every_s = 1.0
[learner]
enabled = true
hidden = 64
publish_every = 20
checkpoint_every = 100
"#,
    )
}

/// `rest` plus what every node set here shares: Placement skill tasks with the curriculum and the
/// learned executor.
fn with_skill_pretraining(rest: &str) -> String {
    format!(
        r#"
[env]
domain = "placement"
task = "skills"
envs = 16
curriculum = true
[executor]
backend = "learned"
{rest}"#
    )
}

fn learner(s: &Value) -> (u64, u64) {
    (
        s["learner"]["updates"].as_u64().unwrap_or(0),
        s["learner"]["env_steps"].as_u64().unwrap_or(0),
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

fn kill9(pid: u64) {
    assert!(Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap()
        .success());
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint() {
    let run = Run::start("learner", &fast());
    let s = run.wait_for(
        "250 updates and a checkpoint",
        Duration::from_secs(120),
        |s| learner(s).0 >= 250,
    );
    let ckpt_dir = run.dir.join("runs").join(&run.name).join("learner");
    assert!(
        !agent::learner::list_checkpoints(&ckpt_dir).is_empty(),
        "no checkpoint in {}",
        ckpt_dir.display()
    );
    let pid = Run::pid(&s, "learner");
    let before = learner(&run.snapshot().unwrap()).0;
    kill9(pid);
    // Past the dead learner's last count: only the restarted one can report that.
    let after = run.wait_for(
        "a restarted learner that trains on",
        Duration::from_secs(120),
        |a| {
            Run::pid(a, "learner") != pid
                && node_log(&run, "learner").contains("resumed from update")
                && learner(a).0 > before + 50
        },
    );
    let log = node_log(&run, "learner");
    let resumed: u64 = log
        .split("resumed from update ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("resume line");
    assert!(
        resumed >= 100,
        "resumed at update {resumed}: the checkpoints were not used\n{log}"
    );
    assert!(
        learner(&after).0 > resumed,
        "updates go on from the checkpoint: {after}"
    );
    assert_eq!(
        after["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|n| n["name"] == "learner")
            .unwrap()["restarts"],
        1
    );
    run.stop();
}

/// A disk that fills up. The first three checkpoints' metadata and the first replay snapshot
/// are links to /dev/full, where every write fails with ENOSPC, as on a full disk. Each writer
/// says which file, once; keeps its last good file and nothing half-written; tries again and
/// says when it writes again; and the run goes on meanwhile.
#[test]
fn a_full_disk_pauses_the_files_not_the_run() {
    let full = |path: std::path::PathBuf| {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::os::unix::fs::symlink("/dev/full", path).unwrap();
    };
    let run = Run::start_prepared("fulldisk", &fast(), |dir| {
        for updates in [100, 200, 300] {
            // (The tensors go through a temporary file of the safetensors crate's own.)
            full(
                dir.join("learner")
                    .join(format!("ckpt-{updates:010}.json.tmp")),
            );
        }
        full(dir.join("replay").join("skills.tmp"));
    });
    let said = |node: &str, what: &str| node_log(&run, node).contains(what);
    let s = run.wait_for(
        "the writers to fail and recover",
        Duration::from_secs(120),
        |s| {
            learner(s).0 >= 400
                && said("learner", "checkpoints written again")
                && said("replay", "replay snapshots written again")
        },
    );
    let log = node_log(&run, "learner");
    assert_eq!(
        log.matches("cannot write checkpoint").count(),
        1,
        "said once per run of failures:\n{log}"
    );
    assert!(
        log.contains("ckpt-0000000100.json.tmp") && log.contains("No space left on device"),
        "names the file and the cause:\n{log}"
    );
    assert!(
        node_log(&run, "replay").contains("skills.snapshot: No space left on device"),
        "{}",
        node_log(&run, "replay")
    );
    let dir = run.dir.join("runs").join(&run.name);
    assert!(
        !dir.join("learner")
            .join("ckpt-0000000100.safetensors")
            .exists(),
        "no tensors without their metadata"
    );
    let ckpts = agent::learner::list_checkpoints(&dir.join("learner"));
    assert!(
        !ckpts.is_empty()
            && ckpts
                .iter()
                .all(|c| !c.to_string_lossy().contains("0000000100")),
        "{ckpts:?}"
    );
    let (updates, episodes) = (learner(&s).0, s["episodes"].as_u64().unwrap());
    let after = run.wait_for("learning and acting on", Duration::from_secs(120), |a| {
        learner(a).0 > updates + 100 && a["episodes"].as_u64().unwrap() > episodes + 50
    });
    assert!(
        after["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|n| n["restarts"] == 0 && n["alive"] == true),
        "no node died: {after}\n{}",
        run.log()
    );
    let temporary = || {
        let mut found = Vec::new();
        let mut dirs = vec![dir.clone()];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).unwrap().flatten() {
                if e.path().is_dir() {
                    dirs.push(e.path());
                } else if e.path().to_string_lossy().ends_with(".tmp") {
                    found.push((e.path(), e.metadata().and_then(|m| m.modified()).ok()));
                }
            }
        }
        found
    };
    // A checkpoint or snapshot being written right now has its temporary file for a moment
    // (one CI run caught one); a half-written file left behind is still there a second later,
    // unchanged (a snapshot's next write reuses its name, with a newer time).
    let first = temporary();
    std::thread::sleep(Duration::from_secs(1));
    let left: Vec<_> = temporary()
        .into_iter()
        .filter(|p| first.contains(p))
        .collect();
    assert!(left.is_empty(), "half-written files left: {left:?}");
    run.stop();
}

/// A small deterministic stream of random bits for the malformed payloads.
struct Bits(u64);

impl Bits {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn byte(&mut self) -> u8 {
        self.next() as u8
    }

    /// Any f32 bit pattern: NaN, infinities and huge values among them.
    fn float(&mut self) -> f32 {
        f32::from_bits(self.next() as u32)
    }

    fn bytes<const N: usize>(&mut self) -> [u8; N] {
        std::array::from_fn(|_| self.byte())
    }
}

/// What a damaged or foreign sender would publish: random lengths, indices, values, ticks and
/// run ids on every service of a live run with a learner (observations, commands, actions,
/// transitions, replay statuses, weights, metrics and sample requests). Nothing panics and
/// nothing malformed is acted or trained on: every node stays up, the learner keeps learning,
/// and the monitor shows what each node dropped.
#[test]
fn malformed_payloads_on_every_service_are_dropped_and_counted() {
    use messages::*;
    let run = Run::start("malformed", &fast());
    run.wait_for("learning", Duration::from_secs(120), |s| {
        learner(s).0 >= 100
    });
    let bus = Bus::open(&run.name, "intruder").unwrap();
    let (obs, cmds, acts, trans) = (
        bus.obs_publisher(64).unwrap(),
        bus.command_publisher(64).unwrap(),
        bus.action_publisher(64).unwrap(),
        bus.transition_publisher(64).unwrap(),
    );
    let (status, weights, metrics, client) = (
        bus.replay_status_publisher().unwrap(),
        bus.weights_publisher(false, 4096).unwrap(),
        bus.metric_publisher().unwrap(),
        bus.sample_client().unwrap(),
    );
    let wake: Vec<_> = ["env", "planner", "executor", "replay"]
        .iter()
        .map(|n| bus.wake_notifier(n).unwrap())
        .collect();
    let mut r = Bits(0x9E37_79B9_7F4A_7C15);
    for _ in 0..400 {
        let run_id = if r.next() % 4 == 0 {
            r.next()
        } else {
            bus.run_id
        };
        let header = TickHeader {
            tick: r.next() % 4 * (r.next() >> 8),
            run_id,
            policy_version: r.next(),
            sender_pid: r.next() as u32,
            origin: 0,
        };
        let n = 1 + (r.next() % 64) as usize;
        let o: Vec<EnvObs> = (0..n)
            .map(|_| EnvObs {
                episode: r.next(),
                step: r.next() as u32,
                obs_len: r.next() as u16,
                skills_done: r.byte(),
                skill_success: r.byte(),
                terminated: r.byte(),
                truncated: r.byte(),
                first: r.byte(),
                under: r.byte(),
                task_skill: r.byte() | 0x10,
                task: r.byte(),
                _pad: [0; 2],
                reward: r.float(),
                skill_rewards: std::array::from_fn(|_| r.float()),
                obs: r.bytes(),
            })
            .collect();
        send(&obs, header, &o).unwrap();
        let c: Vec<EnvCommand> = (0..n)
            .map(|_| EnvCommand {
                episode: r.next(),
                chain: r.bytes(),
                chain_len: r.byte(),
                order: r.byte(),
                _pad: [0; 2],
            })
            .collect();
        send(&cmds, header, &c).unwrap();
        let a: Vec<EnvAction> = (0..n)
            .map(|_| EnvAction {
                episode: r.next(),
                action: r.byte(),
                order: r.byte(),
                chain_len: r.byte(),
                chain: r.bytes(),
                _pad: 0,
                policy_version: r.next() as u32,
            })
            .collect();
        send(&acts, header, &a).unwrap();
        let t: Vec<Transition> = (0..n)
            .map(|_| Transition {
                episode: r.next(),
                policy_version: r.next() as u32,
                step: r.next() as u32,
                action: r.byte(),
                chain: r.bytes(),
                chain_len: r.byte(),
                terminated: r.byte(),
                truncated: r.byte(),
                obs_len: r.next() as u16,
                table: r.byte() % 3,
                steps: r.byte(),
                reward: r.float(),
                skill_rewards: std::array::from_fn(|_| r.float()),
                s: r.bytes(),
                s_next: r.bytes(),
            })
            .collect();
        send(&trans, header, &t).unwrap();
        let st = ReplayStatus {
            inserts: r.next(),
            samples: r.next(),
            size: r.next(),
            unix_ms: r.next(),
            high_env_steps: r.next(),
            accepting: r.byte() | 2,
            _pad: [0; 7],
        };
        send(&status, header, &[st]).unwrap();
        let w: Vec<f32> = (0..(r.next() % 4096) as usize).map(|_| r.float()).collect();
        send(
            &weights,
            TickHeader {
                policy_version: u64::MAX,
                ..header
            },
            &w,
        )
        .unwrap();
        // Kinds and node ids no node sends.
        let m = Metric {
            kind: r.byte() % 8,
            node: 6 + r.byte() % 200,
            pid: r.next() as u32,
            tick: r.next(),
            counters: [r.next(); 4],
            values: [r.float(); 4],
            ..Default::default()
        };
        send(&metrics, header, &[m]).unwrap();
        let mut req = SampleRequest {
            run_id,
            seq: r.next(),
            batch: r.next() as u32,
            n_updates: r.next() as u32,
            beta: r.float(),
            table: r.byte() % 3,
            _pad: [0; 3],
            updates: [Default::default(); MAX_BATCH],
        };
        for u in req.updates.iter_mut() {
            *u = PriorityUpdate {
                key: r.next(),
                slot: r.next() as u32 % 128,
                td_abs: -r.float().abs(),
            };
        }
        let _pending = client.send_copy(req).unwrap();
        for w in &wake {
            let _ = w.notify();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    drop((
        obs, cmds, acts, trans, status, weights, metrics, client, wake, bus,
    ));
    let s = run.snapshot().unwrap();
    let (updates, episodes) = (learner(&s).0, s["episodes"].as_u64().unwrap());
    let after = run.wait_for(
        "the drops shown and the run going on",
        Duration::from_secs(120),
        |a| {
            let d = |n: &str, k: &str| a["dropped"][n][k].as_u64().unwrap_or(0);
            learner(a).0 > updates + 200
                && a["episodes"].as_u64().unwrap() > episodes + 100
                && d("env", "invalid") + d("env", "stale") > 0
                && d("planner", "invalid") > 0
                && d("executor", "invalid") > 0
                && d("replay", "invalid") > 0
                && d("replay", "foreign") > 0
                && d("metrics", "invalid") > 0
        },
    );
    assert!(
        after["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|n| n["restarts"] == 0 && n["alive"] == true),
        "every node stayed up: {after}\n{}",
        run.log()
    );
    assert!(
        after["learner"]["td_loss"]
            .as_f64()
            .is_some_and(f64::is_finite),
        "nothing non-finite was trained on: {after}"
    );
    run.stop();
}

#[test]
fn a_killed_replay_server_restores_its_snapshot() {
    let run = Run::start("replay", &fast());
    let s = run.wait_for(
        "3000 transitions in the replay",
        Duration::from_secs(120),
        |s| s["replay"]["size"].as_u64().unwrap_or(0) >= 3000,
    );
    let snap = run
        .dir
        .join("runs")
        .join(&run.name)
        .join("replay")
        .join("skills.snapshot");
    let saved = wait_for_snapshot(&snap);
    assert!(saved >= 1000, "the snapshot holds {saved} inserts");
    let pid = Run::pid(&s, "replay");
    kill9(pid);
    let after = run.wait_for("a restarted replay server", Duration::from_secs(60), |a| {
        Run::pid(a, "replay") != pid && node_log(&run, "replay").contains("restored")
    });
    let log = node_log(&run, "replay");
    let restored: u64 = log
        .split("restored ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("restore line");
    assert!(
        restored >= saved.min(100_000),
        "restored {restored} transitions, the snapshot read before the kill had {saved}\n{log}"
    );
    // And the node set goes on: new transitions arrive and the learner keeps learning.
    let (updates, _) = learner(&after);
    run.wait_for(
        "learning after the restart",
        Duration::from_secs(120),
        |a| learner(a).0 > updates + 50,
    );
    run.stop();
}

/// Reads the replay snapshot (retrying while it is being replaced) and returns its insert count.
fn wait_for_snapshot(path: &Path) -> u64 {
    for _ in 0..100 {
        if let Ok(bytes) = std::fs::read(path) {
            if let Ok(t) = agent::replay::Table::<messages::Transition>::restore(
                &bytes,
                messages::Transition::decode,
            ) {
                return t.inserts;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("no readable snapshot at {}", path.display());
}

#[test]
fn a_training_run_ends_by_itself_and_evaluates_both_arms() {
    let config = with_skill_pretraining(
        r#"
[run]
seed = 5
[planner]
kind = "sampler"
[replay]
capacity = 50000
min_size = 1000
[learner]
enabled = true
hidden = 64
budget_env_steps = 4000
checkpoint_every = 200
reward_form = "next_state"
[train]
arms = ["first_order", "sos"]
# Both arms at once, each its own node set (run RUN-ARM).
jobs = 2
eval_episodes = 40
check_every_env_steps = 1500
check_episodes = 10
"#,
    );
    let mut run = Run::spawn("train", &config);
    let status = run.wait_exit(Duration::from_secs(300));
    assert!(status.success(), "training run failed\n{}", run.log());
    let dir = run.dir.join("runs").join(&run.name);
    // The two arms' skill stages overlapped: both learners started before either stage ended.
    let log = run.log();
    let at = |what: String| {
        log.find(&what)
            .unwrap_or_else(|| panic!("no '{what}' in the launcher's log\n{log}"))
    };
    let first_done = at(format!(
        "{}-first_order: arm first_order, skills done",
        run.name
    ))
    .min(at(format!("{}-sos: arm sos, skills done", run.name)));
    for arm in ["first_order", "sos"] {
        assert!(
            at(format!("{}-{arm}: started learner", run.name)) < first_done,
            "arm {arm} started after the other ended\n{log}"
        );
        let part = format!("{}-{arm}", run.name);
        assert!(
            messages::domain_files(&part).is_empty(),
            "shared memory of {part} left behind"
        );
    }
    for arm in ["first_order", "sos"] {
        let finished: Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(arm).join("learner").join("finished.json")).unwrap(),
        )
        .unwrap();
        assert!(
            finished["env_steps"].as_u64().unwrap() >= 4000,
            "{arm}: {finished}"
        );
    }
    let o = run.sos(&["eval", "--run", &run.name, "--episodes", "20", "--json"]);
    assert!(
        o.status.success(),
        "eval: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let report: Value = serde_json::from_slice(&o.stdout).unwrap();
    for arm in ["first_order", "sos"] {
        let success = report[arm]["success"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&success), "{report}");
        assert!(report[arm]["return_mean"].is_number(), "{report}");
    }
    assert_eq!(
        report["sos"]["order"], 2,
        "the SOS arm composes at its own order: {report}"
    );
    // The composed checks during training (how many periodic ones fit depends on the
    // machine's speed; the final checkpoint's is always there).
    for (arm, order) in [("first_order", 1), ("sos", 2)] {
        let checks = report[arm]["checks"]
            .as_array()
            .unwrap_or_else(|| panic!("{arm}: no checks in {report}"));
        let steps: Vec<u64> = checks
            .iter()
            .map(|c| c["env_steps"].as_u64().unwrap())
            .collect();
        assert!(
            !steps.is_empty()
                && steps.windows(2).all(|w| w[0] < w[1])
                && steps[0] >= 1500
                && *steps.last().unwrap() >= 4000,
            "{arm}: checks at {steps:?}"
        );
        for c in checks {
            assert_eq!(
                (c["order"].as_u64(), c["episodes"].as_u64()),
                (Some(order), Some(10)),
                "{arm}: {c}"
            );
            assert!(
                (0.0..=1.0).contains(&c["success"].as_f64().unwrap()),
                "{arm}: {c}"
            );
        }
    }
    assert!(
        run.log().contains("composed check at"),
        "the checks are printed as they run\n{}",
        run.log()
    );
    assert!(report["env_steps"].as_u64().unwrap() >= 8000, "{report}");
    // The replay's final snapshot reads back: the SOS arm's skill transitions, each one env
    // step, as many as the learner's budget took.
    let bytes = std::fs::read(dir.join("sos").join("replay").join("skills.snapshot"))
        .expect("the replay's final snapshot");
    let table = agent::replay::Table::restore(&bytes, messages::Transition::decode).unwrap();
    assert!(
        table.len() >= 4000,
        "{} transitions in the snapshot",
        table.len()
    );
    for slot in 0..table.len() {
        let t = table.item(slot);
        assert_eq!(
            (t.steps, t.table),
            (1, messages::TABLE_SKILLS),
            "slot {slot}"
        );
    }
    assert!(
        messages::domain_files(&run.name).is_empty(),
        "shared memory left behind"
    );
}

/// Arms trained at once (`train.jobs = 2`) run as two runs under one launcher: `sos ps` of the
/// training run shows both node sets, `sos stop` of the training run stops both, each from its
/// checkpoints, and stopping one arm's run stops the other too; `sos run` again resumes both.
#[test]
fn arms_trained_at_once_stop_together_and_resume_together() {
    let config = with_skill_pretraining(
        r#"
[run]
seed = 6
[planner]
kind = "sampler"
[replay]
capacity = 50000
min_size = 500
[learner]
enabled = true
hidden = 64
budget_env_steps = 10000000
checkpoint_every = 50
[train]
arms = ["first_order", "sos"]
jobs = 2
check_every_env_steps = 0
"#,
    );
    let mut run = Run::spawn("jobs", &config);
    let parts = [
        format!("{}-first_order", run.name),
        format!("{}-sos", run.name),
    ];
    let arm_dir = run.dir.join("runs").join(&run.name);
    let both_learning = |run: &Run, least: u64| {
        for part in &parts {
            let deadline = std::time::Instant::now() + Duration::from_secs(120);
            loop {
                let o = run.sos(&["monitor", "--run", part, "--once", "--json"]);
                let s: Option<Value> = o
                    .status
                    .success()
                    .then(|| serde_json::from_slice(&o.stdout).unwrap());
                if s.as_ref().is_some_and(|s| learner(s).0 > least) {
                    break;
                }
                assert!(
                    std::time::Instant::now() < deadline,
                    "{part} did not pass {least} updates: {s:?}\n{}",
                    run.log()
                );
                std::thread::sleep(Duration::from_millis(300));
            }
        }
    };
    both_learning(&run, 100);
    let ps = run.sos(&["ps", "--run", &run.name]);
    let text = String::from_utf8_lossy(&ps.stdout);
    assert!(
        ps.status.success()
            && parts.iter().all(|p| text.contains(&format!("run {p}")))
            && text.matches("learner").count() >= 2,
        "ps:\n{text}"
    );
    // The training run's monitor, named or found alone, shows both arms' runs.
    for args in [
        &["monitor", "--run", &run.name, "--once", "--json"][..],
        &["monitor", "--once", "--json"],
    ] {
        let o = run.sos(args);
        let text = String::from_utf8_lossy(&o.stdout);
        let snaps: Vec<Value> = text
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        let arms: Vec<&str> = snaps.iter().filter_map(|s| s["arm"].as_str()).collect();
        assert!(
            o.status.success()
                && arms == ["first_order", "sos"]
                && snaps.iter().all(|s| learner(s).0 > 0),
            "{args:?}: {text}{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let o = run.sos(&["stop", "--run", &run.name]);
    assert!(
        o.status.success(),
        "stop: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        run.wait_exit(Duration::from_secs(30)).success(),
        "{}",
        run.log()
    );
    for (part, arm) in parts.iter().zip(["first_order", "sos"]) {
        assert!(
            messages::domain_files(part).is_empty(),
            "shared memory of {part} left behind"
        );
        assert!(
            !agent::learner::list_checkpoints(&arm_dir.join(arm).join("learner")).is_empty(),
            "arm {arm} stopped with no checkpoint"
        );
    }
    run.relaunch();
    // Each arm's new learner says it resumed (a monitor may still read the stopped run's files
    // until the new one writes its own, so its figures alone do not tell the new learner apart).
    for arm in ["first_order", "sos"] {
        let path = run
            .dir
            .join("runs")
            .join(format!("{}-{arm}", run.name))
            .join("logs")
            .join("learner.log");
        let deadline = std::time::Instant::now() + Duration::from_secs(120);
        loop {
            let log = std::fs::read_to_string(&path).unwrap_or_default();
            if log.contains("resumed from update") {
                break;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "arm {arm}'s learner did not resume from its checkpoint\n{log}\n{}",
                run.log()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    both_learning(&run, 0);
    // One arm's run stopped: the other stops with it, and the launcher ends.
    let o = run.sos(&["stop", "--run", &parts[1]]);
    assert!(
        o.status.success(),
        "stop {}: {}",
        parts[1],
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        run.wait_exit(Duration::from_secs(30)).success(),
        "{}",
        run.log()
    );
    assert!(
        parts.iter().all(|p| messages::domain_files(p).is_empty()),
        "shared memory left behind"
    );
}

/// Every checkpoint damaged (tensors overwritten with 0xFF, i.e. NaN): the restarted learner
/// refuses each by its checksum and will not start over from update 0; after five failures in
/// a row the launcher stops the run with the learner's own error.
#[test]
fn a_learner_whose_checkpoints_are_all_damaged_stops_the_run_saying_why() {
    let mut run = Run::start("damaged", &fast());
    let s = run.wait_for(
        "250 updates and a checkpoint",
        Duration::from_secs(120),
        |s| learner(s).0 >= 250,
    );
    let ckpt_dir = run.dir.join("runs").join(&run.name).join("learner");
    damaged_stops_the_run(
        &mut run,
        Run::pid(&s, "learner"),
        "learner",
        "can be resumed",
        || {
            let metas = agent::learner::list_checkpoints(&ckpt_dir);
            assert!(!metas.is_empty());
            for meta in &metas {
                let tensors = meta.with_extension("safetensors");
                let mut bytes = std::fs::read(&tensors).unwrap();
                let n = bytes.len();
                bytes[n / 2..].fill(0xFF);
                std::fs::write(&tensors, bytes).unwrap();
            }
        },
    );
    assert!(
        node_log(&run, "learner").contains("checksum"),
        "{}",
        node_log(&run, "learner")
    );
}

/// Stops `node` (SIGSTOP, so it writes nothing more), runs `damage` on its files, kills it, and
/// checks that the launcher stops the run after its restarts fail, with `said` from its log.
fn damaged_stops_the_run(run: &mut Run, pid: u64, node: &str, said: &str, damage: impl FnOnce()) {
    assert!(Command::new("kill")
        .args(["-STOP", &pid.to_string()])
        .status()
        .unwrap()
        .success());
    damage();
    kill9(pid);
    let status = run.wait_exit(Duration::from_secs(60));
    assert!(!status.success());
    let log = run.log();
    assert!(
        log.contains(&format!("node {node} failed 5 times")) && log.contains(said),
        "{log}"
    );
    assert!(
        messages::domain_files(&run.name).is_empty(),
        "shared memory left"
    );
}

/// A damaged replay snapshot: the restarted replay server refuses it by its checksum each time,
/// and the launcher stops the run with that message instead of restarting it forever.
#[test]
fn a_damaged_replay_snapshot_stops_the_run_saying_why() {
    let mut run = Run::start("badsnap", &fast());
    let s = run.wait_for(
        "2000 transitions in the replay",
        Duration::from_secs(120),
        |s| s["replay"]["size"].as_u64().unwrap_or(0) >= 2000,
    );
    let snap = run
        .dir
        .join("runs")
        .join(&run.name)
        .join("replay")
        .join("skills.snapshot");
    wait_for_snapshot(&snap);
    damaged_stops_the_run(
        &mut run,
        Run::pid(&s, "replay"),
        "replay",
        "skills.snapshot",
        || {
            let mut bytes = std::fs::read(&snap).unwrap();
            let n = bytes.len();
            bytes[n / 2] ^= 0xFF;
            std::fs::write(&snap, bytes).unwrap();
        },
    );
}

/// Every file a run's learners wrote (checkpoints, finished marks), by path under the run folder,
/// with its bytes' hash.
fn learner_files(run: &Run) -> std::collections::BTreeMap<String, u64> {
    use std::hash::{Hash, Hasher};
    let root = run.dir.join("runs").join(&run.name);
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![root.clone()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.components().any(|c| {
                let c = c.as_os_str();
                c == "learner" || c == "high_learner"
            }) {
                let mut h = std::collections::hash_map::DefaultHasher::new();
                std::fs::read(&p).unwrap().hash(&mut h);
                let rel = p.strip_prefix(&root).unwrap().display().to_string();
                out.insert(rel, h.finish());
            }
        }
    }
    out
}

/// `eval.json` and the checks without what names the run or times it.
fn outcome(run: &Run) -> Value {
    let root = run.dir.join("runs").join(&run.name);
    let mut eval: Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("eval.json")).unwrap()).unwrap();
    eval.as_object_mut().unwrap().remove("run");
    fn untimed(v: &mut Value) {
        match v {
            Value::Object(m) => {
                m.remove("seconds");
                m.values_mut().for_each(untimed);
            }
            Value::Array(a) => a.iter_mut().for_each(untimed),
            _ => {}
        }
    }
    untimed(&mut eval);
    eval
}

/// Threads spinning on every core until the returned flag is set (then joined by `stop`).
struct BusyLoop {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl BusyLoop {
    fn start() -> BusyLoop {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let threads = (0..std::thread::available_parallelism().map_or(2, |n| n.get()))
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                })
            })
            .collect();
        BusyLoop { stop, threads }
    }

    fn stop(self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.threads.into_iter().for_each(|t| t.join().unwrap());
    }
}

/// The free-running mode beside a busy loop on every core: the quick Placement config's SOS arm
/// (its skill stage, 400k env steps, as `sos run configs/placement.toml` trains it) composes at
/// order 2. Its old failure, a run in four to six composing nothing, was the blue skill never
/// found while ε was wide (docs/findings.md).
#[test]
fn a_free_running_sos_arm_beside_a_busy_loop_composes() {
    let busy = BusyLoop::start();
    let mut run = Run::spawn_set(
        "freebusy",
        include_str!("../configs/placement.toml"),
        &[
            "run.deterministic=false",
            "train.arms=[\"sos\"]",
            "high.budget_env_steps=0",
            "train.eval_episodes=200",
            "train.check_every_env_steps=0",
        ],
    );
    let status = run.wait_exit(Duration::from_secs(900));
    busy.stop();
    assert!(status.success(), "training run failed\n{}", run.log());
    let eval = outcome(&run);
    let composed = eval["sos"]["by_order"]["2"]["success"].as_f64().unwrap();
    assert!(
        composed >= 0.95,
        "the SOS arm composed {composed} at order 2 beside a busy loop: {eval}"
    );
}

/// `run.deterministic`: two training runs of one seed, skills and high level, the second beside
/// a busy loop on every core, write the same checkpoints byte for byte and the same
/// `eval.json` (its checks included).
#[test]
fn deterministic_runs_of_one_seed_are_identical_under_load() {
    let config = with_skill_pretraining(
        r#"
[run]
seed = 7
deterministic = true
[planner]
kind = "sampler"
[replay]
capacity = 50000
min_size = 1000
[learner]
enabled = true
hidden = 64
publish_every = 20
budget_env_steps = 6000
checkpoint_every = 200
reward_form = "next_state"
[high]
budget_env_steps = 3000
min_size = 500
hidden = 32
publish_every = 10
checkpoint_every = 100
check_every_env_steps = 1000
check_episodes = 5
[train]
arms = ["sos"]
eval_episodes = 20
check_every_env_steps = 2000
check_episodes = 10
"#,
    );
    let train = |name: &str| {
        let mut run = Run::spawn(name, &config);
        let status = run.wait_exit(Duration::from_secs(300));
        assert!(status.success(), "{name} failed\n{}", run.log());
        run
    };
    let alone = train("deta");
    let busy = BusyLoop::start();
    let loaded = train("detb");
    busy.stop();
    let (a, b) = (learner_files(&alone), learner_files(&loaded));
    assert!(
        a.keys().any(|k| k.contains("high_learner")),
        "the high stage checkpointed: {a:?}"
    );
    assert_eq!(a, b, "the learners' files differ");
    let (ea, eb) = (outcome(&alone), outcome(&loaded));
    assert!(
        ea["sos"]["high_updates"].as_u64().unwrap_or(0) > 0,
        "the high level trained: {ea}"
    );
    assert_eq!(ea, eb, "eval.json differs");
}
