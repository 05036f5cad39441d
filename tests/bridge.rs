//! End-to-end tests of a run split over hosts: two host parts of one run on this machine, each
//! with its own iceoryx2 domain, joined by their bridges over Zenoh on 127.0.0.1 (an explicit
//! endpoint; no scouting). The actor host runs env, planner and learned executor; the learner
//! host runs replay and learner.

mod common;

use std::process::Command;
use std::time::Duration;

use common::{test_folder, Run};
use serde_json::Value;

/// A Placement skill stage split over two hosts, `PORT` the learner host's Zenoh port.
const SPLIT: &str = r#"
[run]
seed = 3
[env]
domain = "placement"
task = "skills"
envs = 16
curriculum = true
[planner]
kind = "sampler"
chains = ["red", "blue"]
[executor]
backend = "learned"
epsilon = 0.1
epsilon_start = 1.0
epsilon_decay_steps = 20000
[replay]
min_size = 2000
[learner]
enabled = true
hidden = 64
budget_env_steps = 100000000
[bridge]
endpoint = "tcp/127.0.0.1:PORT"
[hosts.learner]
nodes = ["replay", "learner"]
[hosts.actors]
nodes = ["env", "planner", "executor"]
"#;

/// A port free on 127.0.0.1 now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn counter(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("no {key} in {v}"))
}

fn bridge(s: &Value, pid: u64) -> Option<Value> {
    s["bridges"].as_array()?.iter().find(|b| b["pid"].as_u64() == Some(pid)).cloned()
}

/// Skills train across the link and every transition the actors sent reaches the replay; a
/// bridge killed with -9 is restarted, training goes on, and what its death lost is reported
/// exactly: the executor's ticks are the replay's received ticks plus its missed ones.
#[test]
fn skills_train_across_two_hosts_and_every_transition_is_accounted_for() {
    let folder = test_folder("split");
    let dir = folder.path();
    std::fs::write(dir.join("run.toml"), SPLIT.replace("PORT", &free_port().to_string())).unwrap();
    let name = format!("t{}-split", std::process::id());
    let learner = Run::spawn_part(dir, &name, "learner");
    let actors = Run::spawn_part(dir, &name, "actors");
    // The learner host hears the actor host's nodes through the link, and trains.
    let s = learner.wait_for("updates from transitions across the link", Duration::from_secs(120), |s| {
        s["learner"]["updates"].as_u64() > Some(200) && s["replay"]["inserts"].as_u64() > Some(10_000)
    });
    let remote: Vec<&str> = s["remote_nodes"].as_array().unwrap().iter().filter_map(|n| n["name"].as_str()).collect();
    for n in ["env", "planner", "executor", "bridge"] {
        assert!(remote.contains(&n), "the learner host hears the actor host's {n}: {s}");
    }
    let locals: Vec<&str> = s["nodes"].as_array().unwrap().iter().filter_map(|n| n["name"].as_str()).collect();
    assert_eq!(locals, ["bridge", "replay", "learner"], "{s}");
    let a = actors.snapshot().expect("the actor part runs");
    let actor_nodes: Vec<&str> = a["nodes"].as_array().unwrap().iter().filter_map(|n| n["name"].as_str()).collect();
    assert_eq!(actor_nodes, ["bridge", "env", "planner", "executor"], "{a}");
    assert!(a["env_steps"].as_u64() > Some(10_000), "{a}");
    let replay = learner.last_node_record("replay").expect("replay records");
    assert_eq!(counter(&replay, "missed_ticks"), 0, "nothing lost across a healthy link: {replay}");

    // kill -9 the actor host's bridge: restarted, and the transitions flow again.
    let old = Run::pid(&a, "bridge");
    let inserts = counter(&s["replay"], "inserts");
    Command::new("kill").args(["-9", &old.to_string()]).status().unwrap();
    let a = actors.wait_for("the bridge's restart", Duration::from_secs(30), |s| {
        let b = s["nodes"].as_array().unwrap().iter().find(|n| n["name"] == "bridge").unwrap().clone();
        b["restarts"].as_u64() >= Some(1) && b["alive"] == true
    });
    assert_ne!(Run::pid(&a, "bridge"), old);
    let s = learner.wait_for("transitions after the restart", Duration::from_secs(60), |s| s["replay"]["inserts"].as_u64() > Some(inserts + 10_000));
    let new_bridge = Run::pid(&a, "bridge");
    let link = learner.wait_for("the new bridge's link", Duration::from_secs(10), |s| bridge(s, new_bridge).is_some_and(|b| b["link_up"] == true));
    assert!(bridge(&link, new_bridge).is_some(), "{s}");

    // Stop the actors: the executor's last word and its last transitions still cross.
    actors.stop();
    std::thread::sleep(Duration::from_secs(3));
    let executor = learner.last_node_record("executor").expect("the executor's records crossed");
    let replay = learner.last_node_record("replay").expect("replay records");
    let (sent, received, missed) = (counter(&executor, "ticks"), counter(&replay, "received_ticks"), counter(&replay, "missed_ticks"));
    eprintln!("executor ticks {sent}, replay received {received}, missed {missed}");
    assert!(received > 1000, "{replay}");
    assert_eq!(received + missed, sent, "every tick the executor sent arrived or is counted missing: executor {executor}, replay {replay}");
    learner.stop();
}

/// A host part's config names what is wrong before any node starts.
#[test]
fn a_bad_split_config_names_the_problem() {
    let folder = test_folder("splitbad");
    let dir = folder.path();
    let cases = [
        ("[hosts.actors]\nnodes = [\"env\", \"planner\", \"executor\", \"learner\"]\n[hosts.learner]\nnodes = [\"replay\"]\n", "learner must run on the replay's host 'learner'"),
        ("[hosts.actors]\nnodes = [\"env\", \"planner\"]\n[hosts.learner]\nnodes = [\"replay\", \"learner\"]\n", "node executor must run on exactly one host, found on none"),
        (
            "[hosts.actors]\nnodes = [\"env\", \"planner\", \"executor\", \"replay\"]\n[hosts.learner]\nnodes = [\"replay\", \"learner\"]\n",
            "node replay must run on exactly one host, found on actors and learner",
        ),
        (
            "[bridge]\nendpoint = \"127.0.0.1\"\n[hosts.actors]\nnodes = [\"env\", \"planner\", \"executor\"]\n[hosts.learner]\nnodes = [\"replay\", \"learner\"]\n",
            "bridge.endpoint '127.0.0.1' must be an explicit Zenoh endpoint",
        ),
    ];
    let base = SPLIT.split("[bridge]").next().unwrap();
    for (hosts, says) in cases {
        std::fs::write(dir.join("run.toml"), format!("{base}{hosts}")).unwrap();
        let o = Command::new(common::sos_bin()).args(["run", "run.toml", "--name", "bad", "--host", "actors"]).current_dir(dir).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(says), "{hosts}: expected '{says}', got: {err}");
    }
    std::fs::write(dir.join("run.toml"), SPLIT.replace("PORT", "7447")).unwrap();
    let o = Command::new(common::sos_bin()).args(["run", "run.toml", "--name", "bad", "--host", "elsewhere"]).current_dir(dir).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("run.host 'elsewhere' is not one of [hosts]: actors, learner"), "{err}");
    assert!(!dir.join("runs").exists() || std::fs::read_dir(dir.join("runs")).unwrap().next().is_none(), "nothing started");
}
