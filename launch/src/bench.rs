//! `sos bench sim`: random-policy simulator throughput per core, and the wall time of Table 2.

use std::time::Instant;

use anyhow::Result;
use serde::Serialize;
use sim::{Domain, EnvConfig, Rng, StepResult, Task, VecEnv, NUM_ACTIONS};

use crate::cli::BenchSimArgs;

#[derive(Serialize)]
struct SimBench {
    placement_steps_per_s: f64,
    crafting_steps_per_s: f64,
    table2_seconds: Option<f64>,
    /// The authors' Python package on this machine (ENVIRONMENTS.md issue figures), for ratios.
    python_reference_steps_per_s: f64,
}

/// Steps a VecEnv of 16 environments with uniformly random actions for `seconds`, one thread,
/// including observation encoding and resets: the env node's inner loop.
fn steps_per_second(domain: Domain, seconds: f64) -> f64 {
    let config = EnvConfig::new(Task::composite_tasks(domain)[0]);
    let k = 16;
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
    let python = 3000.0;
    let report = SimBench { placement_steps_per_s: placement, crafting_steps_per_s: crafting, table2_seconds: table2, python_reference_steps_per_s: python };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!("random-policy steps per second, one thread (16 envs, observation encoding and resets included):");
    println!("  placement {:>12.0}  ({:.0}x the authors' Python package at its best 3k/s)", placement, placement / python);
    println!("  crafting  {:>12.0}  ({:.0}x)", crafting, crafting / python);
    if let Some(t) = table2 {
        println!(
            "Table 2 (both domains, orders 1-4 and inf, 10 000 episodes each): {t:.1} s on {} threads (the authors' oracle: 214 s for crafting order 1 alone)",
            crate::oracle_cmd::threads(None)
        );
    }
    Ok(())
}
