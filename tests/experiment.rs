//! End-to-end test of `sos experiment`: a tiny Table 1 experiment (Placement over the exact
//! oracle skills, two seeds, the high level only) killed with kill -9 mid-way and started
//! again, as real processes.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Each arm's high-level DQN trains 30k env steps on `both` over the oracle skills (the high
/// level's Table 1 config, shorter).
fn placement() -> String {
    let c = common::ORACLE_TABLE1
        .replace("budget_env_steps = 60000", "budget_env_steps = 30000")
        .replace(
            "check_every_env_steps = 20000",
            "check_every_env_steps = 10000",
        );
    assert!(c.contains("budget_env_steps = 30000") && c.contains("check_every_env_steps = 10000"));
    c
}

const EXPERIMENT: &str =
    "[experiment]\nseeds = 2\njobs = 1\n[[domain]]\nconfig = \"placement.toml\"\n";

/// The experiment command and its runs, stopped when the test ends (a failing one included).
struct Experiment {
    dir: std::path::PathBuf,
    name: String,
    child: Option<Child>,
}

impl Experiment {
    fn start(&mut self, log: &str) {
        let out = std::fs::File::create(self.dir.join(log)).unwrap();
        let child = Command::new(common::sos_bin())
            .args(["experiment", "exp.toml", "--name", &self.name])
            .current_dir(&self.dir)
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap();
        self.child = Some(child);
    }

    fn wait(&mut self, timeout: Duration, log: &str) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.child.as_mut().unwrap().try_wait().unwrap() {
                self.child = None;
                return s;
            }
            assert!(
                start.elapsed() < timeout,
                "the experiment did not end in {timeout:?}: {}",
                self.read(log)
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn read(&self, file: &str) -> String {
        std::fs::read_to_string(self.dir.join(file)).unwrap_or_default()
    }

    fn run(&self, seed: u64) -> String {
        // One entry: NAME-sSEED.
        format!("{}-s{seed}", self.name)
    }
}

impl Drop for Experiment {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        for seed in [1, 2] {
            let _ = Command::new(common::sos_bin())
                .args(["stop", "--run", &self.run(seed)])
                .current_dir(&self.dir)
                .output();
        }
    }
}

fn launcher_pid(dir: &Path, run: &str) -> Option<i32> {
    let text = std::fs::read_to_string(dir.join("runs").join(run).join("state.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&text).ok()?["launcher_pid"]
        .as_i64()
        .map(|p| p as i32)
}

fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| {
        !s.rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z')
    })
}

#[test]
fn a_killed_experiment_resumes_and_ends_with_every_row_once() {
    let folder = common::test_folder("experiment");
    let dir = folder.path().to_path_buf();
    std::fs::write(dir.join("placement.toml"), placement()).unwrap();
    std::fs::write(dir.join("exp.toml"), EXPERIMENT).unwrap();
    let mut exp = Experiment {
        dir: dir.clone(),
        name: format!("t{}x", std::process::id()),
        child: None,
    };
    exp.start("first.log");
    // Kill the command with -9 once the first run's first arm has high-level checkpoints.
    let high = dir
        .join("runs")
        .join(exp.run(1))
        .join("first_order")
        .join("high_learner");
    let start = Instant::now();
    while agent::learner::list_checkpoints(&high).is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no checkpoint in {}: {}",
            high.display(),
            exp.read("first.log")
        );
        assert!(
            exp.child.as_mut().unwrap().try_wait().unwrap().is_none(),
            "the experiment ended early: {}",
            exp.read("first.log")
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let launcher = launcher_pid(&dir, &exp.run(1)).expect("the run's launcher is listed");
    let mut child = exp.child.take().unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
    // The run it started stops with it, from its checkpoints.
    let start = Instant::now();
    while alive(launcher) {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the run's launcher (pid {launcher}) outlived its experiment"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        !dir.join("experiments")
            .join(&exp.name)
            .join("results.csv")
            .exists(),
        "no results before the runs end"
    );

    exp.start("second.log");
    let status = exp.wait(Duration::from_secs(400), "second.log");
    assert!(status.success(), "{}", exp.read("second.log"));
    let high_log = std::fs::read_to_string(
        dir.join("runs")
            .join(exp.run(1))
            .join("logs")
            .join("high_learner.log"),
    )
    .unwrap();
    assert!(
        high_log.contains("resumed from update"),
        "the killed arm resumed from its checkpoint: {high_log}"
    );

    let csv = exp.read(&format!("experiments/{}/results.csv", exp.name));
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .unwrap_or_else(|| panic!("no column {name}: {csv}"))
    };
    let mut keys: Vec<(&str, &str, &str)> = rows
        .iter()
        .map(|r| (r[col("domain")], r[col("seed")], r[col("arm")]))
        .collect();
    keys.sort();
    keys.dedup();
    assert_eq!(
        (rows.len(), keys.len()),
        (4, 4),
        "2 seeds × 2 arms, each once: {csv}"
    );
    for r in &rows {
        let hl: f64 = r[col("hl_return")].parse().unwrap();
        assert!(
            r[col("env_steps")].parse::<u64>().unwrap() >= 30_000,
            "{csv}"
        );
        match r[col("arm")] {
            "first_order" => assert!(
                hl <= 0.05,
                "first-order skills cannot place both balls: {csv}"
            ),
            _ => assert!(hl >= 0.95, "second-order skills can: {csv}"),
        }
    }
    let table = exp.read(&format!("experiments/{}/table1.md", exp.name));
    assert!(
        table.contains("| DQN 2nd-order | 1.00 ± 0.00 (2) | 1 ± 0 |"),
        "{table}"
    );
    assert!(
        table.contains("| DQN 2nd-order | 1.00 [1.00, 1.00] (2×1) |"),
        "the IQM block: {table}"
    );
    let fig3 = std::fs::read(dir.join("experiments").join(&exp.name).join("fig3.png")).unwrap();
    assert!(fig3.starts_with(b"\x89PNG"), "fig3.png is a PNG");

    // A third start trains nothing and writes the same rows.
    exp.start("third.log");
    assert!(
        exp.wait(Duration::from_secs(120), "third.log").success(),
        "{}",
        exp.read("third.log")
    );
    assert!(
        exp.read("third.log").contains("0 to train"),
        "{}",
        exp.read("third.log")
    );
    assert_eq!(
        exp.read(&format!("experiments/{}/results.csv", exp.name)),
        csv
    );

    // A run whose eval.json was damaged is evaluated again, and its rows come back.
    let eval = dir.join("runs").join(exp.run(1)).join("eval.json");
    std::fs::OpenOptions::new()
        .write(true)
        .open(&eval)
        .unwrap()
        .set_len(100)
        .unwrap();
    exp.start("damaged.log");
    assert!(
        exp.wait(Duration::from_secs(180), "damaged.log").success(),
        "{}",
        exp.read("damaged.log")
    );
    assert!(
        exp.read("damaged.log").contains("1 to train"),
        "{}",
        exp.read("damaged.log")
    );
    serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&eval).unwrap())
        .expect("eval.json written again");
    let again = exp.read(&format!("experiments/{}/results.csv", exp.name));
    assert_eq!(again.lines().count(), csv.lines().count(), "{again}");

    // A changed experiment does not mix its runs with the old ones.
    std::fs::write(
        dir.join("placement.toml"),
        placement().replace("eval_episodes = 200", "eval_episodes = 100"),
    )
    .unwrap();
    exp.start("fourth.log");
    assert!(!exp.wait(Duration::from_secs(60), "fourth.log").success());
    let said = exp.read("fourth.log");
    assert!(
        said.contains(&exp.run(1)) && said.contains("another config") && said.contains("--name"),
        "{said}"
    );
}
