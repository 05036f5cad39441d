//! The end-to-end harness: a `sos run` in its own folder and iceoryx2 domain, watched through
//! `sos monitor --once --json`, stopped and checked for leftovers.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Table 1's experiment over the exact oracle skills on Placement: each arm's high-level DQN
/// trains 60k env steps on `both` (about ten seconds an arm), then `sos eval` runs it greedy.
pub const ORACLE_TABLE1: &str = r#"
[run]
seed = 1
[env]
domain = "placement"
task = "both"
envs = 16
[planner]
kind = "sampler"
[executor]
backend = "oracle"
[replay]
snapshot_every_s = 5.0
[high]
budget_env_steps = 60000
min_size = 2000
hidden = 64
replay_frequency = 1
target_update = 2000
epsilon = 0.1
epsilon_start = 1.0
epsilon_decay_steps = 20000
checkpoint_every = 2000
check_every_env_steps = 20000
check_episodes = 50
[train]
arms = ["first_order", "sos"]
skills = "oracle"
first_order_chains = ["red", "blue"]
sos_chains = ["red", "blue", "red>blue"]
eval_task = "both"
eval_episodes = 200
"#;

pub fn sos_bin() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_BIN_EXE_sos"));
    for n in config::NODES {
        let node = p.with_file_name(config::node_program(n).0);
        assert!(
            node.exists(),
            "{} missing: build the node binaries first (cargo build --release --workspace --bins)",
            node.display()
        );
    }
    p
}

pub struct Run {
    pub name: String,
    pub dir: PathBuf,
    pub launcher: Child,
    /// The test's folder: removed when the Run goes, a test that panics included (None: a
    /// host part in a folder the test holds).
    _folder: Option<tempfile::TempDir>,
}

/// A run's service files in shared memory: one `.dynamic` segment per service, alive as long as
/// the service is. The per-connection and per-port segments beside them come and go with the
/// ports (a monitor attaching, a node restarting), so they say nothing about a run's survival.
pub fn service_files(run: &str) -> Vec<std::path::PathBuf> {
    let files: Vec<_> = messages::domain_files(run)
        .into_iter()
        .filter(|f| f.extension().is_some_and(|e| e == "dynamic"))
        .collect();
    assert!(
        !files.is_empty(),
        "run {run} has no service in shared memory"
    );
    files
}

/// A fresh folder for a test, removed when the returned guard goes (also on a panic).
pub fn test_folder(test: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("sos-e2e-{test}-"))
        .tempdir()
        .expect("a temporary folder")
}

impl Run {
    /// Starts `sos run` and waits for the first finished episodes.
    pub fn start(test: &str, config: &str) -> Run {
        let run = Run::spawn(test, config);
        run.wait_for("the first episodes", Duration::from_secs(60), |s| {
            s["episodes"].as_u64().unwrap_or(0) > 0
        });
        run
    }

    /// Starts `sos run` in a fresh folder.
    pub fn spawn(test: &str, config: &str) -> Run {
        Run::spawn_in(test_folder(test), test, config)
    }

    /// Starts `sos run` in `folder`, keeping what is in it.
    fn spawn_in(folder: tempfile::TempDir, test: &str, config: &str) -> Run {
        let log = std::fs::File::create(folder.path().join("launcher.log")).unwrap();
        Run::spawn_with(folder, test, config, Stdio::null(), Stdio::from(log))
    }

    /// Starts `sos run` in a fresh folder with its stdout and stderr one pipe, as `2>&1 | head`
    /// gives it: the test reads the pipe and may close it.
    pub fn spawn_piped(test: &str, config: &str) -> (Run, std::fs::File) {
        let (reader, writer) = nix::unistd::pipe().unwrap();
        let run = Run::spawn_with(
            test_folder(test),
            test,
            config,
            Stdio::from(writer.try_clone().unwrap()),
            Stdio::from(writer),
        );
        (run, std::fs::File::from(reader))
    }

    /// Starts `sos run` in a fresh folder with each of `set` as `--set`.
    pub fn spawn_set(test: &str, config: &str, set: &[&str]) -> Run {
        let folder = test_folder(test);
        let log = std::fs::File::create(folder.path().join("launcher.log")).unwrap();
        Run::spawn_args(folder, test, config, set, Stdio::null(), Stdio::from(log))
    }

    fn spawn_with(
        folder: tempfile::TempDir,
        test: &str,
        config: &str,
        stdout: Stdio,
        stderr: Stdio,
    ) -> Run {
        Run::spawn_args(folder, test, config, &[], stdout, stderr)
    }

    fn spawn_args(
        folder: tempfile::TempDir,
        test: &str,
        config: &str,
        set: &[&str],
        stdout: Stdio,
        stderr: Stdio,
    ) -> Run {
        let name = format!("t{}-{test}", std::process::id());
        let dir = folder.path().to_path_buf();
        std::fs::write(dir.join("run.toml"), config).unwrap();
        let launcher = Command::new(sos_bin())
            .args(["run", "run.toml", "--name", &name])
            .args(set.iter().flat_map(|s| ["--set", s]))
            .current_dir(&dir)
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(stderr)
            .spawn()
            .unwrap();
        Run {
            name,
            dir,
            launcher,
            _folder: Some(folder),
        }
    }

    /// Starts host `host`'s part of run `run` (`sos run run.toml --name RUN --host HOST`, each
    /// of `set` as `--set`) in `dir`, which holds `run.toml`: the Run is the part `RUN@HOST`.
    pub fn spawn_part(dir: &Path, run: &str, host: &str, set: &[&str]) -> Run {
        let launcher = Command::new(sos_bin())
            .args(["run", "run.toml", "--name", run, "--host", host])
            .args(set.iter().flat_map(|s| ["--set", s]))
            .current_dir(dir)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join(format!("launcher-{host}.log"))).unwrap())
            .spawn()
            .unwrap();
        Run {
            name: messages::part_name(run, host),
            dir: dir.to_path_buf(),
            launcher,
            _folder: None,
        }
    }

    /// Starts `sos run` in a fresh folder after `prepare` has had the run's folder
    /// (`runs/<name>`, created empty), and waits for the first episodes.
    pub fn start_prepared(test: &str, config: &str, prepare: impl FnOnce(&Path)) -> Run {
        let folder = test_folder(test);
        let run_dir = folder
            .path()
            .join("runs")
            .join(format!("t{}-{test}", std::process::id()));
        std::fs::create_dir_all(&run_dir).unwrap();
        prepare(&run_dir);
        let run = Run::spawn_in(folder, test, config);
        run.wait_for("the first episodes", Duration::from_secs(60), |s| {
            s["episodes"].as_u64().unwrap_or(0) > 0
        });
        run
    }

    /// Starts `sos run` of the same run again, in the same folder (after its launcher died).
    pub fn relaunch(&mut self) {
        self.launcher = Command::new(sos_bin())
            .args(["run", "run.toml", "--name", &self.name])
            .current_dir(&self.dir)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(
                std::fs::OpenOptions::new()
                    .append(true)
                    .open(self.dir.join("launcher.log"))
                    .unwrap(),
            )
            .spawn()
            .unwrap();
    }

    /// Waits for the launcher to end by itself.
    pub fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(status) = self.launcher.try_wait().unwrap() {
                return status;
            }
            if start.elapsed() > timeout {
                panic!("the run did not end within {timeout:?}\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    pub fn sos(&self, args: &[&str]) -> Output {
        Command::new(sos_bin())
            .args(args)
            .current_dir(&self.dir)
            .output()
            .unwrap()
    }

    pub fn snapshot(&self) -> Option<Value> {
        let o = self.sos(&["monitor", "--run", &self.name, "--once", "--json"]);
        o.status
            .success()
            .then(|| serde_json::from_slice(&o.stdout).unwrap())
    }

    pub fn wait_for(&self, what: &str, timeout: Duration, ok: impl Fn(&Value) -> bool) -> Value {
        let start = Instant::now();
        loop {
            if let Some(s) = self.snapshot() {
                if ok(&s) {
                    return s;
                }
                if start.elapsed() > timeout {
                    panic!(
                        "timed out waiting for {what}; last snapshot {s}\n{}",
                        self.log()
                    );
                }
            } else if start.elapsed() > timeout {
                panic!("timed out waiting for {what}: no snapshot\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    pub fn log(&self) -> String {
        let file = match messages::split_part(&self.name).1 {
            Some(host) => format!("launcher-{host}.log"),
            None => "launcher.log".into(),
        };
        std::fs::read_to_string(self.dir.join(file)).unwrap_or_default()
    }

    /// The newest record of `node` (`kind` "node") in the run's metrics file.
    pub fn last_node_record(&self, node: &str) -> Option<Value> {
        let text =
            std::fs::read_to_string(self.dir.join("runs").join(&self.name).join("metrics.jsonl"))
                .ok()?;
        text.lines()
            .rev()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .find(|v| v["kind"] == "node" && v["node"] == node)
    }

    pub fn pid(s: &Value, node: &str) -> u64 {
        s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|n| n["name"] == node)
            .unwrap()["pid"]
            .as_u64()
            .unwrap()
    }

    /// `sos stop`, then checks that nothing is left: no launcher, no node, no shared memory.
    pub fn stop(mut self) {
        self.stop_here();
    }

    /// As [`Run::stop`], keeping the Run (and its folder) for a look at what the run left.
    pub fn stop_here(&mut self) {
        let s = self.snapshot().expect("running");
        let pids: Vec<u64> = s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n["pid"].as_u64().unwrap())
            .collect();
        let o = self.sos(&["stop", "--run", &self.name]);
        assert!(
            o.status.success(),
            "stop: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let status = self.launcher.wait().unwrap();
        assert!(status.success(), "launcher exit {status}\n{}", self.log());
        for pid in pids {
            assert!(
                !Path::new(&format!("/proc/{pid}")).exists(),
                "node pid {pid} still running"
            );
        }
        assert!(
            messages::domain_files(&self.name).is_empty(),
            "shared memory left: {:?}",
            messages::domain_files(&self.name)
        );
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        if let Ok(None) = self.launcher.try_wait() {
            let _ = Command::new(sos_bin())
                .args(["stop", "--run", &self.name])
                .current_dir(&self.dir)
                .output();
            let _ = self.launcher.kill();
            let _ = self.launcher.wait();
        }
    }
}
