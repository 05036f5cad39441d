//! End-to-end tests of the node set: real processes (`sos run` and its env, planner and
//! executor nodes), each test in its own folder and iceoryx2 domain, so they run in parallel.

mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{sos_bin, Run};
use serde_json::Value;

const SWAP_DEMO: &str = include_str!("../configs/swap-demo.toml");

#[test]
fn swapping_the_planner_to_order_two_solves_placement() {
    let run = Run::start("swap", SWAP_DEMO);
    let before = run.wait_for("50 first-order episodes", Duration::from_secs(60), |s| {
        s["window"]["episodes"].as_u64() == Some(50)
    });
    assert!(
        before["window"]["success_rate"].as_f64().unwrap() <= 0.05,
        "first order: {before}"
    );
    assert_eq!(before["by_order"]["1"]["episodes"], 50);
    let o = run.sos(&["swap", "planner", "--run", &run.name, "--set", "order=2"]);
    assert!(
        o.status.success(),
        "swap: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let swapped_at = before["last_change_ms"].as_u64().unwrap();
    let after = run.wait_for("50 second-order episodes", Duration::from_secs(60), |s| {
        s["last_change_ms"].as_u64() > Some(swapped_at)
            && s["window"]["episodes"].as_u64() == Some(50)
    });
    assert_eq!(
        after["window"]["success_rate"], 1.0,
        "second order: {after}"
    );
    assert_eq!(after["by_order"]["2"]["episodes"], 50, "{after}");
    assert_ne!(
        Run::pid(&after, "planner"),
        Run::pid(&before, "planner"),
        "a new planner process"
    );
    for n in ["env", "executor"] {
        assert_eq!(Run::pid(&after, n), Run::pid(&before, n), "{n} untouched");
    }
    run.stop();
}

#[test]
fn killed_nodes_restart_and_episodes_keep_completing() {
    let run = Run::start("kill", SWAP_DEMO);
    for node in ["planner", "executor"] {
        let s = run.snapshot().unwrap();
        let (pid, episodes) = (Run::pid(&s, node), s["episodes"].as_u64().unwrap());
        Command::new("kill")
            .args(["-9", &pid.to_string()])
            .status()
            .unwrap();
        let after = restarted_and_going_on(&run, node, episodes);
        assert_ne!(Run::pid(&after, node), pid);
    }
    assert!(
        run.log().contains("restarted as pid"),
        "the launcher says so:\n{}",
        run.log()
    );
    run.stop();
}

/// Waits until `node` has been restarted, is alive, and 100 more episodes than `episodes` ended.
fn restarted_and_going_on(run: &Run, node: &str, episodes: u64) -> Value {
    run.wait_for(
        "the restart and more episodes",
        Duration::from_secs(60),
        |s| {
            let n = s["nodes"]
                .as_array()
                .unwrap()
                .iter()
                .find(|n| n["name"] == node)
                .unwrap()
                .clone();
            n["restarts"].as_u64() >= Some(1)
                && n["alive"] == true
                && s["episodes"].as_u64().unwrap() > episodes + 100
        },
    )
}

#[test]
fn a_sigterm_followed_at_once_by_sigcont_still_stops_the_run() {
    // GNU timeout sends exactly this; iceoryx2 alone keeps only the last signal it saw.
    let mut run = Run::start("sigcont", SWAP_DEMO);
    let s = run.snapshot().unwrap();
    let pids: Vec<u64> = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["pid"].as_u64().unwrap())
        .collect();
    let launcher = run.launcher.id().to_string();
    Command::new("sh")
        .args([
            "-c",
            &format!("kill -TERM {launcher}; kill -CONT {launcher}"),
        ])
        .status()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(status) = run.launcher.try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the launcher ignored SIGTERM + SIGCONT\n{}",
            run.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "launcher exit {status}\n{}", run.log());
    for pid in pids {
        assert!(
            !std::path::Path::new(&format!("/proc/{pid}")).exists(),
            "node pid {pid} still running"
        );
    }
    assert!(
        messages::domain_files(&run.name).is_empty(),
        "shared memory left"
    );
}

#[test]
fn monitor_attaches_and_detaches_without_touching_the_run() {
    let run = Run::start("monitor", SWAP_DEMO);
    let a = run.snapshot().unwrap();
    let mut live = Command::new(sos_bin())
        .args(["monitor", "--run", &run.name])
        .current_dir(&run.dir)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    // The live view's first screen: read until it shows the window (the pipe ends with the kill).
    let mut stdout = std::io::BufReader::new(live.stdout.take().unwrap());
    let mut seen = String::new();
    while !seen.contains("window") {
        assert!(
            std::io::BufRead::read_line(&mut stdout, &mut seen).unwrap() > 0,
            "the live view ended without a window: {seen}"
        );
    }
    live.kill().unwrap();
    live.wait().unwrap();
    let b = run.wait_for("more episodes", Duration::from_secs(30), |s| {
        s["episodes"].as_u64() > a["episodes"].as_u64()
    });
    for n in ["env", "planner", "executor"] {
        assert_eq!(Run::pid(&a, n), Run::pid(&b, n));
    }
    // The monitor node itself, attached late, counts the whole run once: what came before it
    // attached (from the run's metrics file) and what came after (from the bus).
    let launcher_status = || -> Value {
        serde_json::from_str(
            &std::fs::read_to_string(run.dir.join("runs").join(&run.name).join("status.json"))
                .unwrap(),
        )
        .unwrap()
    };
    let launcher_before = launcher_status();
    let o = Command::new(sos_bin().with_file_name("sos-monitor"))
        .args(["--run", &run.name, "--once", "--json"])
        .current_dir(&run.dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "sos-monitor: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let m: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        m["episodes"].as_u64() >= launcher_before["episodes"].as_u64(),
        "nothing before the attach is lost: {m}"
    );
    assert_eq!(m["episode_records_missed"], 0, "{m}");
    let start = Instant::now();
    let later = loop {
        let s = launcher_status();
        if s["tick"].as_u64() > m["tick"].as_u64().map(|t| t + 100) {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "the run did not go 100 ticks past the monitor's: {s}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        later["episodes"].as_u64() >= m["episodes"].as_u64(),
        "the monitor counted no episode twice: {m} / launcher later {later}"
    );
    let ps = run.sos(&["ps", "--run", &run.name, "--json"]);
    let nodes: Value = serde_json::from_slice(&ps.stdout).unwrap();
    assert_eq!(nodes.as_array().unwrap().len(), 3);
    assert_eq!(nodes[0]["alive"], true);
    run.stop();
}

/// At order 2, where every episode succeeds: actions of an old tick (valid moves, which would
/// wreck the episodes if taken) and out-of-range actions of the current tick are dropped and
/// counted, and every episode still succeeds.
#[test]
fn stale_and_out_of_range_actions_are_dropped_and_counted() {
    let run = Run::start("intruder", &SWAP_DEMO.replace("order = 1", "order = 2"));
    let before = run.wait_for("50 second-order episodes", Duration::from_secs(60), |s| {
        s["window"]["episodes"] == 50
    });
    assert_eq!(
        before["window"]["success_rate"], 1.0,
        "order 2 solves Placement: {before}"
    );
    let bus = messages::Bus::open(&run.name, "intruder").unwrap();
    let obs = bus.obs_subscriber().unwrap();
    let actions = bus.action_publisher(16).unwrap();
    let wake = bus.wake_notifier("env").unwrap();
    let (start, from_ms) = (Instant::now(), messages::unix_ms());
    let mut sent = 0;
    while start.elapsed() < Duration::from_secs(5) && sent < 400 {
        let mut newest = None;
        while let Some(s) = obs.receive().unwrap() {
            newest = Some((
                s.user_header().tick,
                s.payload().iter().map(|o| o.episode).collect::<Vec<_>>(),
            ));
        }
        if let Some((tick, episodes)) = newest {
            let bad: Vec<messages::EnvAction> = episodes
                .iter()
                .map(|&e| messages::EnvAction {
                    episode: e,
                    action: 200,
                    ..Default::default()
                })
                .collect();
            messages::send(&actions, bus.header(tick, 0), &bad).unwrap();
            // Turning left, for the right episodes, one tick late.
            let late: Vec<messages::EnvAction> = episodes
                .iter()
                .map(|&e| messages::EnvAction {
                    episode: e,
                    action: 1,
                    ..Default::default()
                })
                .collect();
            messages::send(&actions, bus.header(tick.saturating_sub(1), 0), &late).unwrap();
            let _ = wake.notify();
            sent += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let to_ms = messages::unix_ms();
    drop((obs, actions, wake, bus));
    let s = run.wait_for("the env's counters", Duration::from_secs(30), |s| {
        let d = &s["dropped"]["env"];
        d["stale"].as_u64().unwrap_or(0) > 0 && d["invalid"].as_u64().unwrap_or(0) > 0
    });
    // Nothing of it was acted on: every episode that ran while it came succeeded (the run's
    // metrics file has each one), and no node crashed.
    let metrics =
        std::fs::read_to_string(run.dir.join("runs").join(&run.name).join("metrics.jsonl"))
            .unwrap();
    let during: Vec<Value> = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|r| {
            r["kind"] == "episode"
                && r["start_unix_ms"].as_u64() >= Some(from_ms)
                && r["end_unix_ms"].as_u64() <= Some(to_ms)
        })
        .collect();
    assert!(
        during.len() >= 100,
        "{} episodes ran under the intruder",
        during.len()
    );
    let failed = during.iter().filter(|r| r["success"] != true).count();
    assert_eq!(
        failed,
        0,
        "{failed} of {} episodes failed under the intruder",
        during.len()
    );
    assert!(
        s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|n| n["restarts"] == 0 && n["alive"] == true),
        "{s}"
    );
    run.stop();
}

#[test]
fn a_config_with_an_unknown_key_starts_nothing_and_names_the_key() {
    let folder = common::test_folder("badkey");
    let dir = folder.path();
    std::fs::write(
        dir.join("bad.toml"),
        "[planner]\nkind = \"sketch\"\nordr = 2\n",
    )
    .unwrap();
    let o = Command::new(sos_bin())
        .args(["run", "bad.toml", "--name", "badkey"])
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("ordr") && err.contains("bad.toml"), "{err}");
    assert!(!dir.join("runs").exists(), "no run folder, no node started");
}

#[test]
fn naming_a_run_or_node_that_does_not_exist_says_so() {
    let folder = common::test_folder("names");
    let dir = folder.path();
    for args in [
        vec!["swap", "planner", "--run", "nosuchrun", "--set", "order=2"],
        vec!["monitor", "--run", "nosuchrun", "--once", "--json"],
        vec!["stop", "--run", "nosuchrun"],
        vec!["ps", "--run", "nosuchrun"],
    ] {
        let o = Command::new(sos_bin())
            .args(&args)
            .current_dir(dir)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains("nosuchrun"), "{args:?}: {err}");
    }
}

#[test]
fn swapping_a_node_that_does_not_exist_says_so() {
    let run = Run::start("badnode", SWAP_DEMO);
    let o = run.sos(&["swap", "learner", "--run", &run.name, "--set", "order=2"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no node named 'learner'") && err.trim_end().lines().count() == 1,
        "{err}"
    );
    let o = run.sos(&[
        "swap",
        "planner",
        "--run",
        &run.name,
        "--set",
        "kind=psychic",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("planner.kind"));
    // [env] is the whole set's: `swap env` says how to change it instead of asking for [env].
    let o = run.sos(&["swap", "env", "--run", &run.name, "--set", "envs=32"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("to change [env], stop the run")
            && !err.contains("change only [env]"),
        "{err}"
    );
    // A checkpoint the node could not start from: refused, and the old executor keeps running.
    let before = Run::pid(&run.snapshot().unwrap(), "executor");
    let o = run.sos(&[
        "swap",
        "executor",
        "--run",
        &run.name,
        "--set",
        "backend=learned",
        "--set",
        "checkpoint=/nonexistent",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("executor.checkpoint: /nonexistent: No such file")
            && err.contains("keeps running"),
        "{err}"
    );
    assert_eq!(
        err.matches("/nonexistent").count(),
        1,
        "the cause once: {err}"
    );
    assert_eq!(Run::pid(&run.snapshot().unwrap(), "executor"), before);
    // A swapped restart policy holds for the new process: killed, it stays down.
    let o = run.sos(&[
        "swap",
        "executor",
        "--run",
        &run.name,
        "--set",
        "restart=never",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let pid = Run::pid(&run.snapshot().unwrap(), "executor");
    assert_ne!(pid, before);
    assert!(Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap()
        .success());
    run.wait_for(
        "the launcher leaving the executor down",
        Duration::from_secs(30),
        |_| run.log().contains("not restarted (policy Never)"),
    );
    let s = run.snapshot().unwrap();
    assert!(
        s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n["name"] == "executor" && n["alive"] == false),
        "{s}"
    );
    run.stop();
}

/// Two `sos run --name d` started together: the run folder's lock lets one launcher run and
/// the other exits non-zero saying the run is already running (both used to run on one bus).
#[test]
fn two_launchers_of_one_run_started_together_leave_one_running() {
    let mut first = Run::spawn("twice", SWAP_DEMO);
    let mut second = Command::new(sos_bin())
        .args(["run", "run.toml", "--name", &first.name])
        .current_dir(&first.dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(first.dir.join("second.log")).unwrap())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let (lost, won_first) = loop {
        if let Some(status) = second.try_wait().unwrap() {
            break (status, true);
        }
        if let Some(status) = first.launcher.try_wait().unwrap() {
            break (status, false);
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "both launchers still running"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(!lost.success());
    let log = if won_first {
        std::fs::read_to_string(first.dir.join("second.log")).unwrap()
    } else {
        first.log()
    };
    assert!(log.contains("already running"), "{log}");
    let s = first.wait_for("episodes", Duration::from_secs(60), |s| {
        s["episodes"].as_u64().unwrap_or(0) > 0
    });
    assert_eq!(s["nodes"].as_array().unwrap().len(), 3, "one node set: {s}");
    if won_first {
        first.stop();
    } else {
        let o = first.sos(&["stop", "--run", &first.name]);
        assert!(o.status.success());
        assert!(second.wait().unwrap().success());
    }
}

/// A run of the same name started from another folder: its shared memory would be the first
/// run's (a domain is named by the run's name alone). Its launcher used to remove the first
/// run's files as stale, then fail on the broken bus (`PublishSubscribeOpenError(
/// HangsInCreation)`). It now exits non-zero naming the first run's folder, and the first run
/// goes on; once that stops, its name's lock file is gone.
#[test]
fn a_run_of_the_same_name_from_another_folder_is_refused() {
    let first = Run::start("samename", SWAP_DEMO);
    let files = common::service_files(&first.name);
    let other = common::test_folder("samename-other");
    std::fs::write(other.path().join("run.toml"), SWAP_DEMO).unwrap();
    let log = other.path().join("launcher.log");
    let mut second = Command::new(sos_bin())
        .args(["run", "run.toml", "--name", &first.name])
        .current_dir(other.path())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(status) = second.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(30) {
            let _ = Command::new(sos_bin())
                .args(["stop", "--run", &first.name])
                .current_dir(other.path())
                .output();
            let _ = second.kill();
            panic!(
                "the second launcher is still running: {}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let err = std::fs::read_to_string(&log).unwrap();
    let folder = first
        .dir
        .join("runs")
        .join(&first.name)
        .canonicalize()
        .unwrap();
    assert!(
        !status.success()
            && err.contains("already running on this machine from")
            && err.contains(&folder.display().to_string()),
        "{err}"
    );
    assert!(
        !other
            .path()
            .join("runs")
            .join(&first.name)
            .join("state.json")
            .exists(),
        "the second launcher wrote a run state"
    );
    assert!(
        files.iter().all(|f| f.exists()),
        "the first run's shared memory is gone"
    );
    let s = first.snapshot().unwrap();
    let episodes = s["episodes"].as_u64().unwrap();
    first.wait_for("more episodes", Duration::from_secs(30), |s| {
        s["episodes"].as_u64().unwrap_or(0) > episodes
    });
    let name = first.name.clone();
    first.stop();
    assert!(
        !messages::launcher_lock_path(&name).exists(),
        "the name's lock file is left"
    );
}

/// Stopping a run whose name begins another live run's name (`d` and `d_a`) leaves the other
/// run's shared memory alone: it keeps going and survives a node restart.
#[test]
fn stopping_a_run_leaves_a_run_whose_name_it_prefixes_alone() {
    let long = Run::start("pfx_a", SWAP_DEMO);
    let short = Run::start("pfx", SWAP_DEMO);
    assert!(long.name.starts_with(&short.name));
    let files = common::service_files(&long.name);
    short.stop();
    assert!(
        files.iter().all(|f| f.exists()),
        "the other run's files are gone"
    );
    let s = long.snapshot().unwrap();
    let (pid, episodes) = (Run::pid(&s, "executor"), s["episodes"].as_u64().unwrap());
    Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    restarted_and_going_on(&long, "executor", episodes);
    long.stop();
}

/// A node that stops making progress but stays alive (SIGSTOP): its heartbeat goes silent, the
/// launcher kills it after `run.hang_s` and restarts it, and episodes go on.
#[test]
fn a_hung_node_is_noticed_killed_and_restarted() {
    let config = SWAP_DEMO.replacen("[run]\n", "[run]\nhang_s = 8.0\n", 1);
    assert!(config.contains("hang_s"));
    let run = Run::start("hung", &config);
    let s = run.snapshot().unwrap();
    let (pid, episodes) = (Run::pid(&s, "executor"), s["episodes"].as_u64().unwrap());
    assert!(Command::new("kill")
        .args(["-STOP", &pid.to_string()])
        .status()
        .unwrap()
        .success());
    // The monitor shows it silent (no heartbeat for over 3 s) and the env stepping nothing. Both
    // are awaited: on a loaded machine the env's last records before the stop can reach the
    // monitor late, and its rate falls to 0 once the env's tick has stood still for 1.5 s.
    let silent = |s: &Value| {
        s["nodes"].as_array().unwrap().iter().any(|n| {
            n["name"] == "executor" && n["pid"] == pid && n["silent_s"].as_f64() > Some(3.0)
        })
    };
    run.wait_for(
        "the executor shown silent and the env stepping nothing",
        Duration::from_secs(8),
        |s| silent(s) && s["env_steps_per_s"] == 0.0,
    );
    let after = restarted_and_going_on(&run, "executor", episodes);
    assert_ne!(Run::pid(&after, "executor"), pid);
    assert!(run.log().contains("killing it as hung"), "{}", run.log());
    run.stop();
}

/// The launcher killed with `kill -9`: its nodes exit by themselves, and `sos run` of the same
/// run starts cleanly, removing the shared memory the dead launcher left; its stop leaves none.
#[test]
fn a_run_whose_launcher_was_killed_starts_again_cleanly() {
    let mut run = Run::start("relaunch", SWAP_DEMO);
    let s = run.snapshot().unwrap();
    let pids: Vec<u64> = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["pid"].as_u64().unwrap())
        .collect();
    run.launcher.kill().unwrap();
    run.launcher.wait().unwrap();
    let start = Instant::now();
    while pids
        .iter()
        .any(|p| std::path::Path::new(&format!("/proc/{p}")).exists())
    {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "nodes outlived their launcher"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    run.relaunch();
    let after = run.wait_for(
        "a new node set with episodes",
        Duration::from_secs(60),
        |s| {
            s["nodes"]
                .as_array()
                .unwrap()
                .iter()
                .all(|n| !pids.contains(&n["pid"].as_u64().unwrap()))
                && s["episodes"].as_u64().unwrap_or(0) > 0
        },
    );
    assert_eq!(after["nodes"].as_array().unwrap().len(), 3);
    assert!(
        run.log()
            .contains("shared-memory files left by launcher pid"),
        "{}",
        run.log()
    );
    run.stop();
}

/// The metrics file is rotated at `run.metrics_rotate_mb`: the older records move to
/// metrics.1.jsonl, and a monitor attaching afterwards still shows the run.
#[test]
fn the_metrics_file_is_rotated_and_the_monitor_still_attaches() {
    let config = SWAP_DEMO.replacen("[run]\n", "[run]\nmetrics_rotate_mb = 1\n", 1);
    let run = Run::start("rotate", &config);
    let folder = run.dir.join("runs").join(&run.name);
    let start = Instant::now();
    while !folder.join("metrics.1.jsonl").exists() {
        assert!(start.elapsed() < Duration::from_secs(60), "no rotation");
        std::thread::sleep(Duration::from_millis(100));
    }
    let s = run.wait_for(
        "a snapshot after the rotation",
        Duration::from_secs(30),
        |s| s["window"]["episodes"] == 50,
    );
    assert!(s["episodes"].as_u64().unwrap() >= 50, "{s}");
    // Each monitor attaching after the rotation reads both files: the env's steps and ticks,
    // and no episode records taken for missing.
    for _ in 0..5 {
        let s = run.snapshot().unwrap();
        assert!(
            s["env_steps"].as_u64() > Some(0) && s["tick"].as_u64() > Some(0),
            "{s}"
        );
        assert_eq!(s["episode_records_missed"], 0, "{s}");
        std::thread::sleep(Duration::from_millis(300));
    }
    assert!(
        std::fs::metadata(folder.join("metrics.jsonl"))
            .unwrap()
            .len()
            <= 2 << 20
    );
    run.stop();
}

/// A run's folder, its files and its shared memory are its owner's alone.
#[test]
fn a_runs_files_and_shared_memory_are_the_owners_alone() {
    use std::os::unix::fs::PermissionsExt;
    let run = Run::start("private", SWAP_DEMO);
    let folder = run.dir.join("runs").join(&run.name);
    let start = Instant::now();
    loop {
        let mut open: Vec<(String, u32)> = Vec::new();
        let mut dirs = vec![folder.clone()];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).unwrap().flatten() {
                let mode = e.metadata().unwrap().permissions().mode();
                if mode & 0o077 != 0 {
                    open.push((e.path().display().to_string(), mode & 0o777));
                }
                if e.path().is_dir() {
                    dirs.push(e.path());
                }
            }
        }
        for f in messages::domain_files(&run.name) {
            let mode = std::fs::metadata(&f)
                .map(|m| m.permissions().mode())
                .unwrap_or(0);
            if mode & 0o077 != 0 {
                open.push((f.display().to_string(), mode & 0o777));
            }
        }
        if open.is_empty() {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "readable by others: {open:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(
        std::fs::metadata(&folder).unwrap().permissions().mode() & 0o777,
        0o700
    );
    run.stop();
}

/// The metrics stream takes a bounded number of readers: the launcher and seven monitors. An
/// eighth monitor is told so in one line, and the others and the run carry on.
#[test]
fn one_monitor_too_many_is_told_so() {
    let run = Run::start("monitors", SWAP_DEMO);
    let mut monitors: Vec<std::process::Child> = (0..7)
        .map(|_| {
            Command::new(sos_bin())
                .args(["monitor", "--run", &run.name])
                .current_dir(&run.dir)
                .stdout(Stdio::piped())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    // Each prints its first view once it has subscribed.
    for m in &mut monitors {
        let mut first = String::new();
        std::io::BufRead::read_line(
            &mut std::io::BufReader::new(m.stdout.as_mut().unwrap()),
            &mut first,
        )
        .unwrap();
        assert!(first.starts_with("run "), "{first}");
    }
    let o = run.sos(&["monitor", "--run", &run.name, "--once"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("readers already")
            && err.trim_end().lines().count() == 1,
        "{err}"
    );
    for m in &mut monitors {
        let _ = m.kill();
        let _ = m.wait();
    }
    run.wait_for(
        "a monitor again after the others left",
        Duration::from_secs(30),
        |s| s["episodes"].as_u64() > Some(0),
    );
    run.stop();
}

/// The run's node pids, as its monitor shows them.
fn node_pids(s: &Value) -> Vec<u64> {
    s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["pid"].as_u64().unwrap())
        .collect()
}

/// A run whose output goes to a pipe that closes (`sos run … 2>&1 | head -1`, a killed `tee`): the
/// launcher drops what it can no longer print, goes on writing its own log in the run's
/// folder, and the run keeps going until `sos stop`, which ends it cleanly.
#[test]
fn a_closed_output_pipe_does_not_end_the_run() {
    let (run, output) = Run::spawn_piped("pipe", SWAP_DEMO);
    let mut output = std::io::BufReader::new(output);
    let mut first = String::new();
    std::io::BufRead::read_line(&mut output, &mut first).unwrap();
    assert!(first.starts_with("[sos]"), "{first}");
    drop(output);
    let s = run.wait_for(
        "episodes after the pipe closed",
        Duration::from_secs(60),
        |s| s["episodes"].as_u64() > Some(0),
    );
    // The launcher prints on a swap: with nobody reading, the swap is still served.
    let o = run.sos(&["swap", "planner", "--run", &run.name, "--set", "order=2"]);
    assert!(
        o.status.success(),
        "swap: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let after = run.wait_for(
        "more episodes after the swap",
        Duration::from_secs(60),
        |a| a["episodes"].as_u64() > Some(s["episodes"].as_u64().unwrap() + 100),
    );
    assert_eq!(
        Run::pid(&after, "env"),
        Run::pid(&s, "env"),
        "the env kept running: {after}"
    );
    let log = std::fs::read_to_string(
        run.dir
            .join("runs")
            .join(&run.name)
            .join("logs")
            .join("launcher.log"),
    )
    .unwrap();
    assert!(
        log.contains(&format!("swapped planner (pid {}", Run::pid(&s, "planner"))),
        "the launcher's own log goes on: {log}"
    );
    // Commands whose reader left before they wrote (`sos ps | head -0`) end quietly: `sos ps`
    // with 141 as a tool killed by SIGPIPE, the monitor by detaching; no panic, no error line.
    for (args, code) in [
        (["ps", "--run", &run.name], 141),
        (["monitor", "--run", &run.name], 0),
    ] {
        let (reader, writer) = nix::unistd::pipe().unwrap();
        drop(reader);
        let o = Command::new(sos_bin())
            .args(args)
            .current_dir(&run.dir)
            .stdout(Stdio::from(writer))
            .stderr(Stdio::piped())
            .output()
            .unwrap();
        assert_eq!(
            o.status.code(),
            Some(code),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            o.stderr.is_empty(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    run.stop();
}

/// A stale `state.json` (its launcher dead) that names another live run's env as its node:
/// the new launcher cannot prove that process is its run's own, and leaves it alone.
#[test]
fn a_stale_pid_that_is_another_runs_node_is_never_signalled() {
    let victim = Run::start("victim", SWAP_DEMO);
    let env_pid = Run::pid(&victim.snapshot().unwrap(), "env");
    let dead = dead_pid();
    let run = Run::start_prepared("stale", SWAP_DEMO, |dir| {
        let state = serde_json::json!({
            "run": format!("t{}-stale", std::process::id()), "launcher_pid": dead, "last_change_ms": 0,
            "nodes": [{"name": "env", "pid": env_pid, "alive": true, "restarts": 0}],
        });
        std::fs::write(dir.join("state.json"), state.to_string()).unwrap();
    });
    let v = victim.wait_for(
        "the victim's episodes after the other run started",
        Duration::from_secs(30),
        |s| s["episodes"].as_u64() > Some(100),
    );
    assert_eq!(
        Run::pid(&v, "env"),
        env_pid,
        "the other run's env untouched: {v}"
    );
    assert!(std::path::Path::new(&format!("/proc/{env_pid}")).exists());
    assert!(
        !victim.log().contains("node env exited"),
        "{}",
        victim.log()
    );
    run.stop();
    victim.stop();
}

/// A pid that no process has now.
fn dead_pid() -> u32 {
    let mut child = Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

/// A stopped run's `state.json` names a launcher pid that another process has since taken:
/// the run folder's lock, not the pid, says whether a launcher lives, so the run starts and
/// `sos stop` stops it.
#[test]
fn a_reused_launcher_pid_neither_blocks_the_run_nor_its_stop() {
    let run = Run::start_prepared("reused", SWAP_DEMO, |dir| {
        let state = serde_json::json!({"run": format!("t{}-reused", std::process::id()), "launcher_pid": std::process::id(), "last_change_ms": 0, "nodes": []});
        std::fs::write(dir.join("state.json"), state.to_string()).unwrap();
    });
    let ps = run.sos(&["ps", "--run", &run.name]);
    assert!(
        ps.status.success(),
        "{}",
        String::from_utf8_lossy(&ps.stderr)
    );
    run.stop();
}

/// `sos stop` of a launcher stopped with SIGSTOP: it is continued and stops its run in order.
#[test]
fn stopping_a_sigstopped_launcher_stops_its_run() {
    let run = Run::start("sigstop", SWAP_DEMO);
    Command::new("kill")
        .args(["-STOP", &run.launcher.id().to_string()])
        .status()
        .unwrap();
    run.stop();
}

/// A swap asked for just before a stop: the swap is told the run stopped rather than waiting
/// out its timeout, and the stop ends the run.
#[test]
fn a_swap_just_before_a_stop_is_told_the_run_stopped() {
    let run = Run::start("swapstop", SWAP_DEMO);
    let swap = Command::new(sos_bin())
        .args(["swap", "planner", "--run", &run.name, "--set", "order=2"])
        .current_dir(&run.dir)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    run.stop();
    let o = swap.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() || err.contains("stopped before its launcher answered"),
        "{err}"
    );
    assert!(
        !err.contains("within"),
        "the swap waited out its timeout: {err}"
    );
}

/// SIGHUP (the terminal closed) stops the run as SIGTERM does: nodes, shared memory, the
/// name's lock file.
#[test]
fn a_sighup_stops_the_run_and_leaves_nothing_behind() {
    let mut run = Run::start("sighup", SWAP_DEMO);
    let pids = node_pids(&run.snapshot().unwrap());
    Command::new("kill")
        .args(["-HUP", &run.launcher.id().to_string()])
        .status()
        .unwrap();
    let status = run.wait_exit(Duration::from_secs(30));
    assert!(status.success(), "{status}\n{}", run.log());
    for pid in pids {
        assert!(
            !std::path::Path::new(&format!("/proc/{pid}")).exists(),
            "node pid {pid} still running"
        );
    }
    assert!(
        messages::domain_files(&run.name).is_empty(),
        "shared memory left: {:?}",
        messages::domain_files(&run.name)
    );
    assert!(
        !messages::launcher_lock_path(&run.name).exists(),
        "the name's lock file left"
    );
}

/// A launcher that runs out of file descriptors while it starts the nodes ends with an error
/// and leaves no shared memory or lock file behind.
#[test]
fn running_out_of_file_descriptors_leaves_nothing_behind() {
    let folder = common::test_folder("nofile");
    let name = format!("t{}-nofile", std::process::id());
    std::fs::write(folder.path().join("run.toml"), SWAP_DEMO).unwrap();
    let command = format!(
        "ulimit -n 16 && exec '{}' run run.toml --name {name}",
        sos_bin().display()
    );
    let o = Command::new("sh")
        .args(["-c", &command])
        .current_dir(folder.path())
        .output()
        .unwrap();
    assert!(
        !o.status.success(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        messages::domain_files(&name).is_empty(),
        "shared memory left: {:?}",
        messages::domain_files(&name)
    );
    assert!(
        !messages::launcher_lock_path(&name).exists(),
        "the name's lock file left"
    );
}

/// `sos ps` lists every live run; once a run has ended, `sos ps`, `sos monitor --once` and
/// `sos logs` show it from its files.
#[test]
fn every_live_run_is_listed_and_an_ended_run_is_shown_from_its_files() {
    let mut run = Run::start("inspect", SWAP_DEMO);
    let other = format!("{}-b", run.name);
    let mut second = Command::new(sos_bin())
        .args(["run", "run.toml", "--name", &other])
        .current_dir(&run.dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let listed = |names: &[&str]| {
        let o = run.sos(&["ps"]);
        let text = String::from_utf8_lossy(&o.stdout).into_owned();
        o.status.success()
            && names
                .iter()
                .all(|n| text.contains(&format!("run {n} (launcher pid")))
    };
    let start = Instant::now();
    while !listed(&[&run.name, &other]) {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "sos ps: {}",
            String::from_utf8_lossy(&run.sos(&["ps"]).stdout)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(run.sos(&["stop", "--run", &other]).status.success());
    second.wait().unwrap();
    let name = run.name.clone();
    let dir = run.dir.clone();
    let sos = |args: &[&str]| {
        Command::new(sos_bin())
            .args(args)
            .current_dir(&dir)
            .output()
            .unwrap()
    };
    // Two heartbeats of the env: its steps and its rate.
    let before = run.wait_for("the env's rate", Duration::from_secs(30), |s| {
        s["env_steps"].as_u64() > Some(0) && s["env_steps_per_s"].as_f64() > Some(0.0)
    });
    run.stop_here();
    let ps = sos(&["ps", "--run", &name]);
    let text = String::from_utf8_lossy(&ps.stdout);
    assert!(
        ps.status.success()
            && text.contains("not running (ended")
            && text.contains("env ")
            && text.contains("ended"),
        "{text}"
    );
    let bare = String::from_utf8_lossy(&sos(&["ps"]).stdout).into_owned();
    assert!(
        bare.contains("no run is running; ended runs in runs/:") && bare.contains(&name),
        "{bare}"
    );
    let m = sos(&["monitor", "--run", &name, "--once", "--json"]);
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    let s: Value = serde_json::from_slice(&m.stdout).unwrap();
    assert_eq!(s["running"], false, "{s}");
    assert!(
        s["episodes"].as_u64() >= before["episodes"].as_u64() && s["env_steps"].as_u64() > Some(0),
        "{s}"
    );
    let log = String::from_utf8_lossy(&sos(&["logs", &name]).stdout).into_owned();
    assert!(
        log.contains("started env") && log.contains("stopped env"),
        "{log}"
    );
    let last = String::from_utf8_lossy(&sos(&["logs", &name, "-n", "1"]).stdout).into_owned();
    assert!(last.lines().count() == 1 && log.ends_with(&last), "{last}");
    let env = sos(&["logs", &name, "env"]);
    assert!(
        env.status.success(),
        "{}",
        String::from_utf8_lossy(&env.stderr)
    );
    let bad = sos(&["logs", &name, "exector"]);
    assert!(
        !bad.status.success()
            && String::from_utf8_lossy(&bad.stderr).contains("did you mean `executor`?"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    // Following an ended run's log prints it and returns.
    assert!(sos(&["logs", &name, "-f"]).status.success());
    // Its metrics exported, read back: the same points as CSV and as a TensorBoard event file.
    for format in ["csv", "tensorboard"] {
        let o = sos(&["export", "--run", &name, "--format", format]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let export = dir.join("runs").join(&name).join("export");
    let csv = std::fs::read_to_string(export.join("scalars.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let returns: Vec<&Vec<&str>> = rows
        .iter()
        .filter(|r| r[2] == "charts/episodic_return")
        .collect();
    assert!(
        returns.len() as u64 >= before["episodes"].as_u64().unwrap()
            && rows.iter().any(|r| r[2] == "charts/SPS"),
        "{csv}"
    );
    let steps: Vec<u64> = returns.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(
        steps.windows(2).all(|w| w[0] <= w[1]) && steps[0] > 0,
        "global_step grows: {steps:?}"
    );
    let events = std::fs::read_dir(&export)
        .unwrap()
        .flatten()
        .find(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("events.out.tfevents.")
        })
        .expect("an event file");
    let points = report::tfevents::read_scalars(&std::fs::read(events.path()).unwrap()).unwrap();
    assert_eq!(points.len(), rows.len());
    for (p, r) in points.iter().zip(&rows) {
        assert_eq!((p.step.to_string().as_str(), p.tag.as_str()), (r[0], r[2]));
        let v: f64 = r[3].parse().unwrap();
        assert!(
            (p.value as f64 - v).abs() <= 1e-6 * v.abs().max(1.0),
            "an f32 of the same value: {p:?} {r:?}"
        );
    }
}
