//! End-to-end tests of a run split over hosts: two host parts of one run on this machine, each
//! with its own iceoryx2 domain, joined by their bridges over Zenoh on 127.0.0.1 (an explicit
//! endpoint; no scouting). The actor host runs env, planner and learned executor; the learner
//! host runs replay and learner.

mod common;

use std::io::ErrorKind;
use std::net::{Shutdown, TcpListener, TcpStream};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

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

/// A TCP relay on 127.0.0.1 standing for the network between an actor host and the learner
/// host: `cut` breaks every connection through it and refuses new ones until `restore`.
struct Relay {
    port: u16,
    cut: Arc<AtomicBool>,
    open: Arc<Mutex<Vec<TcpStream>>>,
}

impl Relay {
    fn start(to: u16) -> Relay {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let (cut, open) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(Mutex::new(Vec::new())),
        );
        let (c, o) = (cut.clone(), open.clone());
        std::thread::spawn(move || {
            for a in listener.incoming() {
                let Ok(a) = a else { continue };
                if c.load(Ordering::SeqCst) {
                    let _ = a.shutdown(Shutdown::Both);
                    continue;
                }
                let Ok(b) = TcpStream::connect(("127.0.0.1", to)) else {
                    continue;
                };
                o.lock()
                    .unwrap()
                    .extend([a.try_clone().unwrap(), b.try_clone().unwrap()]);
                let (a2, b2) = (a.try_clone().unwrap(), b.try_clone().unwrap());
                std::thread::spawn(move || pipe(a, b));
                std::thread::spawn(move || pipe(b2, a2));
            }
        });
        Relay { port, cut, open }
    }

    fn cut(&self) {
        self.cut.store(true, Ordering::SeqCst);
        for s in self.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }

    fn restore(&self) {
        self.cut.store(false, Ordering::SeqCst);
    }
}

fn pipe(mut from: TcpStream, mut to: TcpStream) {
    if let Err(e) = std::io::copy(&mut from, &mut to) {
        assert!(
            matches!(
                e.kind(),
                ErrorKind::NotConnected | ErrorKind::ConnectionReset | ErrorKind::BrokenPipe
            ),
            "relay: {e}"
        );
    }
    let _ = to.shutdown(Shutdown::Both);
}

/// The actor host's bridge as its part's monitor hears it.
fn own_bridge(s: &Value) -> Value {
    let pid = Run::pid(s, "bridge");
    bridge(s, pid).unwrap_or_else(|| panic!("no heartbeat of the bridge {pid}: {s}"))
}

/// Stops the actor part, then the learner part: the executor's last word and its last
/// transitions still cross. Every tick the executor sent arrived at the replay or is counted
/// missing; returns (sent, received, missed).
fn stop_and_account(actors: Run, learner: Run) -> (u64, u64, u64) {
    actors.stop();
    std::thread::sleep(Duration::from_secs(3));
    let executor = learner
        .last_node_record("executor")
        .expect("the executor's records crossed");
    let replay = learner.last_node_record("replay").expect("replay records");
    let (sent, received, missed) = (
        counter(&executor, "ticks"),
        counter(&replay, "received_ticks"),
        counter(&replay, "missed_ticks"),
    );
    eprintln!("executor ticks {sent}, replay received {received}, missed {missed}");
    assert_eq!(received + missed, sent, "every tick the executor sent arrived or is counted missing: executor {executor}, replay {replay}");
    learner.stop();
    (sent, received, missed)
}

/// A port free on 127.0.0.1 now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn counter(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("no {key} in {v}"))
}

fn bridge(s: &Value, pid: u64) -> Option<Value> {
    s["bridges"]
        .as_array()?
        .iter()
        .find(|b| b["pid"].as_u64() == Some(pid))
        .cloned()
}

/// Skills train across the link and every transition the actors sent reaches the replay; a
/// bridge killed with -9 is restarted, training goes on, and what its death lost is reported
/// exactly: the executor's ticks are the replay's received ticks plus its missed ones.
#[test]
fn skills_train_across_two_hosts_and_every_transition_is_accounted_for() {
    let folder = test_folder("split");
    let dir = folder.path();
    std::fs::write(
        dir.join("run.toml"),
        SPLIT.replace("PORT", &free_port().to_string()),
    )
    .unwrap();
    let name = format!("t{}-split", std::process::id());
    let learner = Run::spawn_part(dir, &name, "learner", &[]);
    let actors = Run::spawn_part(dir, &name, "actors", &[]);
    // The learner host hears the actor host's nodes through the link, and trains.
    let s = learner.wait_for(
        "updates from transitions across the link",
        Duration::from_secs(120),
        |s| {
            s["learner"]["updates"].as_u64() > Some(200)
                && s["replay"]["inserts"].as_u64() > Some(10_000)
        },
    );
    let remote: Vec<&str> = s["remote_nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n["name"].as_str())
        .collect();
    for n in ["env", "planner", "executor", "bridge"] {
        assert!(
            remote.contains(&n),
            "the learner host hears the actor host's {n}: {s}"
        );
    }
    let locals: Vec<&str> = s["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n["name"].as_str())
        .collect();
    assert_eq!(locals, ["bridge", "replay", "learner"], "{s}");
    // The actor host's own count comes from its env's heartbeats, a second apart: awaited, not
    // read once (on a loaded machine it trails the replay's inserts by more than a second).
    let a = actors.wait_for("the actor host's env steps", Duration::from_secs(20), |s| {
        s["env_steps"].as_u64() > Some(10_000)
    });
    let actor_nodes: Vec<&str> = a["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n["name"].as_str())
        .collect();
    assert_eq!(actor_nodes, ["bridge", "env", "planner", "executor"], "{a}");
    // And the actor host hears the learner host's nodes and its training figures.
    let a = actors.wait_for(
        "the learner host's nodes on the actor host",
        Duration::from_secs(10),
        |s| {
            let remote: Vec<&str> = s["remote_nodes"]
                .as_array()
                .unwrap()
                .iter()
                .filter_map(|n| n["name"].as_str())
                .collect();
            ["replay", "learner", "bridge"]
                .iter()
                .all(|n| remote.contains(n))
                && s["learner"]["updates"].as_u64() > Some(0)
        },
    );
    assert_eq!(
        a["bridges"].as_array().unwrap().len(),
        2,
        "both ends of the link: {a}"
    );
    let replay = learner.last_node_record("replay").expect("replay records");
    assert_eq!(
        counter(&replay, "missed_ticks"),
        0,
        "nothing lost across a healthy link: {replay}"
    );

    // kill -9 the actor host's bridge: restarted, and the transitions flow again.
    let old = Run::pid(&a, "bridge");
    let inserts = counter(&s["replay"], "inserts");
    Command::new("kill")
        .args(["-9", &old.to_string()])
        .status()
        .unwrap();
    let a = actors.wait_for("the bridge's restart", Duration::from_secs(30), |s| {
        let b = s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|n| n["name"] == "bridge")
            .unwrap()
            .clone();
        b["restarts"].as_u64() >= Some(1) && b["alive"] == true
    });
    assert_ne!(Run::pid(&a, "bridge"), old);
    let s = learner.wait_for(
        "transitions after the restart",
        Duration::from_secs(60),
        |s| s["replay"]["inserts"].as_u64() > Some(inserts + 10_000),
    );
    let new_bridge = Run::pid(&a, "bridge");
    let link = learner.wait_for("the new bridge's link", Duration::from_secs(10), |s| {
        bridge(s, new_bridge).is_some_and(|b| b["link_up"] == true)
    });
    assert!(bridge(&link, new_bridge).is_some(), "{s}");

    let (_, received, _) = stop_and_account(actors, learner);
    assert!(received > 1000, "received {received}");
}

/// The link breaks for 8 s or more and comes back. With `on_link_loss = "continue"` the actors' episodes
/// go on into the bridge's spool; no node restarts; both sides count the outage; once the link is
/// back the spool drains in order, training goes on, and every tick the executor sent reaches
/// the replay or is counted missing.
#[test]
fn a_link_that_breaks_and_comes_back_loses_nothing_and_restarts_nothing() {
    let folder = test_folder("splitcut");
    let dir = folder.path();
    let port = free_port();
    let relay = Relay::start(port);
    let config = SPLIT
        .replace("PORT", &port.to_string())
        .replace(
            "[hosts.actors]\n",
            &format!(
                "[hosts.actors]\nconnect = \"tcp/127.0.0.1:{}\"\n",
                relay.port
            ),
        )
        .replace("[bridge]\n", "[bridge]\non_link_loss = \"continue\"\n");
    std::fs::write(dir.join("run.toml"), config).unwrap();
    let name = format!("t{}-cut", std::process::id());
    let learner = Run::spawn_part(dir, &name, "learner", &[]);
    let actors = Run::spawn_part(dir, &name, "actors", &[]);
    learner.wait_for(
        "transitions across the relay",
        Duration::from_secs(120),
        |s| s["replay"]["inserts"].as_u64() > Some(10_000),
    );

    // The env's steps when the link breaks: the spool takes what follows from then on, before
    // and after the actor host's bridge reports the link down (a full spool holds the actors,
    // and at full speed it fills within seconds).
    let steps0 = counter(&actors.snapshot().unwrap(), "env_steps");
    relay.cut();
    actors.wait_for(
        "the actor host to see the link down",
        Duration::from_secs(20),
        |s| own_bridge(s)["link_up"] == false,
    );
    let t0 = Instant::now();
    // The episodes go on into the spool while the link is down.
    let during = actors.wait_for("episodes during the outage", Duration::from_secs(20), |s| {
        counter(s, "env_steps") > steps0 + 5_000 && own_bridge(s)["spooled"].as_u64() > Some(0)
    });
    assert!(
        own_bridge(&during)["link_up"] == false,
        "still cut: {during}"
    );
    // `sos ps` on the actor host says so: the link down and the frames held. It reads the
    // launcher's status file, written once a second or so, which can still hold the last
    // heartbeat from before the cut when the monitor already hears the new one: asked again
    // until it says so, for at most 10 s.
    let asked = Instant::now();
    loop {
        let ps = actors.sos(&["ps", "--run", &actors.name]);
        let ps = String::from_utf8_lossy(&ps.stdout).into_owned();
        if ps.contains(": DOWN,") && ps.contains("frames until the link is back") {
            break;
        }
        assert!(
            asked.elapsed() < Duration::from_secs(10),
            "sos ps during the outage, 10 s after the monitor saw the link down:\n{ps}"
        );
        std::thread::sleep(Duration::from_millis(250));
    }
    // What was on its way when the link broke reaches the replay (on a loaded machine the
    // learner host's side may still be working through it): the inserts settle, unchanged
    // over 2 s, and then nothing more arrives for the rest of the outage, at least 3 s.
    let inserts = || counter(&learner.snapshot().unwrap()["replay"], "inserts");
    let (mut inserts0, mut since, settling) = (inserts(), Instant::now(), Instant::now());
    while since.elapsed() < Duration::from_secs(2) {
        assert!(
            settling.elapsed() < Duration::from_secs(15),
            "the replay's inserts never settled after the cut"
        );
        std::thread::sleep(Duration::from_millis(250));
        let now = inserts();
        if now != inserts0 {
            (inserts0, since) = (now, Instant::now());
        }
    }
    let settled = Instant::now();
    while t0.elapsed() < Duration::from_secs(8) || settled.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(200));
    }
    let inserts1 = inserts();
    assert_eq!(inserts1, inserts0, "nothing crosses a cut link");

    relay.restore();
    learner.wait_for(
        "inserts after the link is back",
        Duration::from_secs(60),
        |s| s["replay"]["inserts"].as_u64() > Some(inserts1 + 20_000),
    );
    let a = actors.wait_for("the spool drained", Duration::from_secs(30), |s| {
        own_bridge(s)["link_up"] == true && own_bridge(s)["spooled"] == 0
    });
    assert!(
        own_bridge(&a)["outages"].as_u64() >= Some(1),
        "the actor host counts the outage: {a}"
    );
    let back = learner.wait_for(
        "the learner host to see the link up again",
        Duration::from_secs(20),
        |s| own_bridge(s)["link_up"] == true,
    );
    assert!(
        own_bridge(&back)["outages"].as_u64() >= Some(1),
        "the learner host counts the outage: {back}"
    );
    for part in [&back, &a] {
        for n in part["nodes"].as_array().unwrap() {
            assert_eq!(n["restarts"], 0, "no node restarted: {part}");
        }
    }
    let learner_bridge = own_bridge(&back);
    assert_eq!(learner_bridge["duplicates"], 0, "{learner_bridge}");

    let (sent, received, missed) = stop_and_account(actors, learner);
    assert_eq!(
        (received, missed),
        (sent, 0),
        "the link's break lost nothing"
    );
}

/// Host parts of different configs do not join: the actor part's bridge asks the learner
/// part's for its settings, refuses with the keys that differ named, and its launcher stops the
/// part with that reason instead of restarting the bridge; nothing reached the replay.
#[test]
fn host_parts_of_different_configs_refuse_to_join_naming_the_keys() {
    let folder = test_folder("splitdiffer");
    let dir = folder.path();
    std::fs::write(
        dir.join("run.toml"),
        SPLIT.replace("PORT", &free_port().to_string()),
    )
    .unwrap();
    let name = format!("t{}-differ", std::process::id());
    let learner = Run::spawn_part(dir, &name, "learner", &[]);
    let mut actors = Run::spawn_part(
        dir,
        &name,
        "actors",
        &[
            "env.domain=crafting",
            "planner.chains=[\"wood\", \"grass\"]",
            "env.curriculum=false",
        ],
    );
    let status = actors.wait_exit(Duration::from_secs(90));
    let log = actors.log();
    assert!(!status.success(), "{log}");
    for says in [
        "node bridge refused to run as configured",
        "env.domain: \"crafting\" here, \"placement\" on 'learner'",
        "planner.chains",
        "env.curriculum",
    ] {
        assert!(log.contains(says), "expected '{says}' in:\n{log}");
    }
    assert!(
        !log.contains("restarted as pid"),
        "a refusal is not restarted:\n{log}"
    );
    assert!(
        messages::domain_files(&actors.name).is_empty(),
        "shared memory left: {:?}",
        messages::domain_files(&actors.name)
    );
    let s = learner.snapshot().expect("the learner part runs on");
    assert_eq!(
        s["replay"]["inserts"].as_u64().unwrap_or(0),
        0,
        "nothing crossed: {s}"
    );
    let bridge_log = std::fs::read_to_string(
        dir.join("runs")
            .join(&learner.name)
            .join("logs")
            .join("bridge.log"),
    )
    .unwrap();
    assert!(
        bridge_log.contains("host 'actors' asked to join with a different config"),
        "{bridge_log}"
    );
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
        (
            "[hosts.actors]\nnodes = [\"env\", \"planner\", \"executor\"]\nconnect = \"localhost\"\n[hosts.learner]\nnodes = [\"replay\", \"learner\"]\n",
            "hosts.actors.connect 'localhost' must be an explicit Zenoh endpoint",
        ),
        (
            "[hosts.actors]\nnodes = [\"env\", \"planner\", \"executor\"]\n[hosts.learner]\nnodes = [\"replay\", \"learner\"]\nconnect = \"tcp/127.0.0.1:9\"\n",
            "hosts.learner.connect: the learner host listens on bridge.endpoint",
        ),
    ];
    let base = SPLIT.split("[bridge]").next().unwrap();
    for (hosts, says) in cases {
        std::fs::write(dir.join("run.toml"), format!("{base}{hosts}")).unwrap();
        let o = Command::new(common::sos_bin())
            .args(["run", "run.toml", "--name", "bad", "--host", "actors"])
            .current_dir(dir)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(says),
            "{hosts}: expected '{says}', got: {err}"
        );
    }
    std::fs::write(dir.join("run.toml"), SPLIT.replace("PORT", "7447")).unwrap();
    let o = Command::new(common::sos_bin())
        .args(["run", "run.toml", "--name", "bad", "--host", "elsewhere"])
        .current_dir(dir)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("run.host 'elsewhere' is not one of [hosts]: actors, learner"),
        "{err}"
    );
    assert!(
        !dir.join("runs").exists()
            || std::fs::read_dir(dir.join("runs"))
                .unwrap()
                .next()
                .is_none(),
        "nothing started"
    );
}
