//! `sos bench`: the simulators (`sos bench sim`: random-policy throughput per core, and the
//! wall time of Table 2), the bus (`sos bench bus`), the learner ([`learner`]) and the bridge
//! between host parts ([`bridge`]), each against its baseline in the same command.

pub mod bridge;
pub mod learner;

use std::time::Instant;

use anyhow::{Context, Result};
use serde::Serialize;
use sim::{Domain, EnvConfig, Rng, StepResult, Task, VecEnv, NUM_ACTIONS};

use crate::cli::{BenchBusArgs, BenchSimArgs};

#[derive(Serialize)]
struct SimBench {
    placement_steps_per_s: f64,
    crafting_steps_per_s: f64,
    table2_seconds: Option<f64>,
    /// Minigrid in Python (the library the authors' domains build on), random policy, one
    /// core, measured in the same command with `--python` (bench/minigrid_steps.py).
    minigrid_steps_per_s: Option<f64>,
}

/// Runs the Python baseline `bench/<script>` with `args` on one thread (it installs what it
/// needs into bench/.venv on first use) and returns the JSON object of its last output line.
pub(crate) fn python_baseline(script: &str, args: &[&str]) -> Result<serde_json::Value> {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../bench")
        .join(script);
    let out = std::process::Command::new("python3")
        .arg(&script)
        .args(args)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    anyhow::ensure!(
        out.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
            .lines()
            .last()
            .unwrap_or("")
    );
    serde_json::from_slice(
        out.stdout
            .split(|&b| b == b'\n')
            .rfind(|l| !l.is_empty())
            .unwrap_or(b"{}"),
    )
    .with_context(|| format!("reading {}'s output", script.display()))
}

/// Steps a VecEnv of 16 environments with uniformly random actions for `seconds`, one thread,
/// including observation encoding and resets: the env node's inner loop.
fn steps_per_second(domain: Domain, seconds: f64) -> f64 {
    in_process(domain, 16, seconds)
}

/// The env node's and a random executor's work in one process: step K environments, encode
/// the observations, draw K random actions.
fn in_process(domain: Domain, k: usize, seconds: f64) -> f64 {
    let config = EnvConfig::new(Task::composite_tasks(domain)[0]);
    let mut envs = VecEnv::new(&config, k, 1);
    let mut obs = vec![0u8; k * envs.obs_len()];
    let mut results = vec![StepResult::default(); k];
    let mut actions = vec![0u8; k];
    let mut rng = Rng::new(2);
    let mut steps = 0u64;
    let started = Instant::now();
    loop {
        for _ in 0..1000 {
            for a in actions.iter_mut() {
                *a = rng.below(NUM_ACTIONS) as u8;
            }
            envs.step(&actions, &mut results, &mut obs);
        }
        steps += 1000 * k as u64;
        let t = started.elapsed().as_secs_f64();
        if t >= seconds {
            std::hint::black_box(&obs);
            return steps as f64 / t;
        }
    }
}

pub fn sim(a: &BenchSimArgs) -> Result<()> {
    if !(a.seconds > 0.0 && a.seconds.is_finite()) {
        anyhow::bail!("--seconds must be a positive number, got {}", a.seconds);
    }
    let placement = steps_per_second(Domain::Placement, a.seconds);
    let crafting = steps_per_second(Domain::Crafting, a.seconds);
    let table2 = if a.no_table2 {
        None
    } else {
        let started = Instant::now();
        let rows = crate::oracle_cmd::table2(0, crate::oracle_cmd::threads(None));
        std::hint::black_box(&rows);
        Some(started.elapsed().as_secs_f64())
    };
    let python = if a.python {
        let v = python_baseline("minigrid_steps.py", &["--seconds", &a.seconds.to_string()])?;
        Some(
            v["minigrid_steps_per_s"]
                .as_f64()
                .context("bench/minigrid_steps.py printed no minigrid_steps_per_s")?,
        )
    } else {
        None
    };
    let report = SimBench {
        placement_steps_per_s: placement,
        crafting_steps_per_s: crafting,
        table2_seconds: table2,
        minigrid_steps_per_s: python,
    };
    if a.json {
        out!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    out!("random-policy steps per second, one thread (16 envs, observation encoding and resets included):");
    let ratio = |x: f64| {
        python.map_or(String::new(), |p| {
            format!("  ({:.0}x Minigrid in Python)", x / p)
        })
    };
    out!("  placement {:>12.0}{}", placement, ratio(placement));
    out!("  crafting  {:>12.0}{}", crafting, ratio(crafting));
    if let Some(p) = python {
        out!("  Minigrid, Python, MiniGrid-Empty-8x8-v0: {p:.0} (bench/minigrid_steps.py)");
    }
    if let Some(t) = table2 {
        out!(
            "Table 2 (both domains, orders 1-4 and inf, 10 000 episodes each): {t:.1} s on {} threads (the authors' oracle: 214 s for crafting order 1 alone)",
            crate::oracle_cmd::threads(None)
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct BusBench {
    in_process_steps_per_s: std::collections::BTreeMap<String, f64>,
    bus_steps_per_s: std::collections::BTreeMap<String, f64>,
    tick_p50_us: std::collections::BTreeMap<String, u32>,
    tick_p99_us: std::collections::BTreeMap<String, u32>,
}

/// Starts a real node set (Placement composite task, random executor) for each K, reads the
/// env node's step counter and tick percentiles from the run's snapshot, and stops it.
pub fn bus(a: &BenchBusArgs) -> Result<()> {
    let ks: Vec<usize> = a
        .envs
        .split(',')
        .map(|t| t.trim().parse())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--envs takes whole numbers like 1,16,64"))?;
    if let Some(k) = ks.iter().find(|&&k| !(1..=messages::MAX_ENVS).contains(&k)) {
        anyhow::bail!(
            "--envs: {k} environments; each count must be in 1..={}",
            messages::MAX_ENVS
        );
    }
    if !(a.seconds > 0.0 && a.seconds.is_finite()) {
        anyhow::bail!("--seconds must be a positive number, got {}", a.seconds);
    }
    let mut report = BusBench {
        in_process_steps_per_s: Default::default(),
        bus_steps_per_s: Default::default(),
        tick_p50_us: Default::default(),
        tick_p99_us: Default::default(),
    };
    let exe = std::env::current_exe()?;
    for &k in &ks {
        let inproc = in_process(Domain::Placement, k, a.seconds.min(2.0));
        let dir = std::env::temp_dir().join(format!("sos-bench-bus-{}-{k}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        std::fs::write(dir.join("bench.toml"), format!("[env]\ndomain = \"placement\"\ntask = \"both\"\nenvs = {k}\n[executor]\nbackend = \"random\"\n"))?;
        let name = format!("bench{}k{k}", std::process::id());
        let mut launcher = std::process::Command::new(&exe)
            .args(["run", "bench.toml", "--name", &name])
            .current_dir(&dir)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()?;
        let status = dir.join("runs").join(&name).join("status.json");
        let read = || -> Option<serde_json::Value> {
            serde_json::from_str(&std::fs::read_to_string(&status).ok()?).ok()
        };
        let steps = |v: &serde_json::Value| v["env_steps"].as_u64().unwrap_or(0);
        let warm = Instant::now();
        let mut first = None;
        while warm.elapsed().as_secs_f64() < 30.0 {
            if let Some(v) =
                read().filter(|v| steps(v) > 0 && v["tick_p50_us"].as_u64().unwrap_or(0) > 0)
            {
                first = Some((Instant::now(), steps(&v)));
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let result = first.map(|(t0, s0)| {
            std::thread::sleep(std::time::Duration::from_secs_f64(a.seconds));
            let v = read().unwrap_or_default();
            let rate = (steps(&v).saturating_sub(s0)) as f64 / t0.elapsed().as_secs_f64();
            (
                rate,
                v["tick_p50_us"].as_u64().unwrap_or(0) as u32,
                v["tick_p99_us"].as_u64().unwrap_or(0) as u32,
            )
        });
        let _ = std::process::Command::new(&exe)
            .args(["stop", "--run", &name])
            .current_dir(&dir)
            .output();
        let _ = launcher.wait();
        let _ = std::fs::remove_dir_all(&dir);
        let (rate, p50, p99) = result.ok_or_else(|| {
            anyhow::anyhow!("the node set for K = {k} produced no steps within 30 s")
        })?;
        report.in_process_steps_per_s.insert(k.to_string(), inproc);
        report.bus_steps_per_s.insert(k.to_string(), rate);
        report.tick_p50_us.insert(k.to_string(), p50);
        report.tick_p99_us.insert(k.to_string(), p99);
        if !a.json {
            out!("K = {k:>2}: bus {rate:>10.0} env steps/s, in one process {inproc:>12.0} (bus/in-process {:.4}); tick p50 {p50} µs, p99 {p99} µs", rate / inproc);
        }
    }
    if a.json {
        out!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
