//! `sos bench learner`: double-DQN updates per second of the paper's network (a 10×10 grid,
//! per-cell embeddings of 8, 256 hidden units, dueling head) at batch 32 and 128, next to
//! PyTorch running the same update on one thread (bench/torch_learner.py, with --torch) and the
//! bound set by this CPU's single-core matrix-multiply speed; and the replay server's inserts
//! per second and the time of a prioritized batch of 256. Also the high-level network (the same
//! grid, no chain slots, 17 outputs: Crafting's SOS chain set) on SMDP batches, against the skills'
//! network in the same run.

use agent::RunSetup;
use std::time::Instant;

use agent::learner::Item;
use agent::replay::{ReplayConfig, Table};
use agent::{Chain, Learner, LearnerConfig, Spec};
use anyhow::Result;
use candle_core::{Device, Tensor};
use serde::Serialize;
use sim::{Domain, EnvConfig, Rng, Task};

use crate::cli::BenchLearnerArgs;

#[derive(Serialize)]
struct LearnerBench {
    candle_updates_per_s: std::collections::BTreeMap<String, f64>,
    /// The high-level network's updates per second (SMDP targets, no relabelling).
    high_updates_per_s: std::collections::BTreeMap<String, f64>,
    high_network: String,
    torch_updates_per_s: Option<std::collections::BTreeMap<String, f64>>,
    bound_updates_per_s: std::collections::BTreeMap<String, f64>,
    matmul_gflops: f64,
    replay_inserts_per_s: f64,
    replay_first_fill_inserts_per_s: f64,
    /// Creating the table of a million, its memory committed.
    replay_create_s: f64,
    replay_sample_256_us: f64,
    network: String,
    /// The quick Crafting config's SOS arm: updates per second and rows per update by
    /// relabelling mode ("collected", "sampled4", "all") and batch, on real observations.
    crafting_sos_updates_per_s:
        std::collections::BTreeMap<String, std::collections::BTreeMap<String, f64>>,
    crafting_sos_rows:
        std::collections::BTreeMap<String, std::collections::BTreeMap<String, usize>>,
    crafting_network: String,
    /// PyTorch running the same update as `crafting_sos_updates_per_s`'s `sampled4_quick` at
    /// batch 32 (bench/torch_objects.py, one thread, the same sizes), with --torch.
    torch_crafting_sos_updates_per_s: Option<f64>,
    /// The matrix products' bound on `sampled4_quick`'s updates per second by batch: the
    /// update's matrix-product FLOPs at this CPU's single-core rate on its largest product.
    crafting_sos_bound_updates_per_s: std::collections::BTreeMap<String, f64>,
}

/// The matrix-product FLOPs of one update of the object set encoder's network (no
/// per-position encodings) on `rows` rows of s, their s' and `rows_t` target rows, whose
/// items hold `objects_s` and `objects_n` objects: three forwards and the backward on s
/// (twice its forward). The dense inputs' products are sparse and left out.
fn objects_update_flops(
    spec: &Spec,
    rows_per_item: &[usize],
    objects_s: &[usize],
    objects_n: &[usize],
    handovers: usize,
) -> f64 {
    let (u, h, a) = (spec.objects, spec.hidden, spec.actions);
    let dx = agent::net::object_width(spec);
    let forward = |objects: &[usize], extra_rows: usize| {
        let rows: usize = rows_per_item.iter().sum::<usize>() + extra_rows;
        let pairs: usize = rows_per_item
            .iter()
            .zip(objects)
            .map(|(r, o)| r * o)
            .sum::<usize>()
            + extra_rows * objects.iter().max().copied().unwrap_or(0);
        let per_object: usize = objects.iter().sum::<usize>() * dx * u;
        let layers = if spec.object_layers == 2 {
            pairs * u * u
        } else {
            0
        };
        2.0 * (per_object + layers + rows * (2 * u * h + h * h + h * (1 + a))) as f64
    };
    3.0 * forward(objects_s, 0) + forward(objects_n, 0) + forward(objects_n, handovers)
}

/// The quick Crafting config's skill network on real transitions of random acting in the six
/// skill tasks, relabelled three ways.
fn crafting_sos(args: &BenchLearnerArgs, report: &mut LearnerBench) -> Result<()> {
    let mut env_config =
        EnvConfig::new(Task::parse(Domain::Crafting, "wood").map_err(anyhow::Error::msg)?);
    if let EnvConfig::Crafting(c) = &mut env_config {
        c.dist_bonus = true;
    }
    let spec = Spec::new(&env_config, 2, 8, 256)?.with_view(agent::View::EgocentricSectors);
    report.crafting_network = format!(
        "8×8 Crafting, egocentric_sectors: {} positions × embed {} + {} dense inputs → {} → {} → dueling 7, 17 chains",
        spec.cells,
        spec.embed,
        spec.extra(),
        spec.hidden,
        spec.hidden
    );
    let chains = Chain::skills_and_sketch_pairs(Domain::Crafting);
    let mut rng = Rng::new(5);
    let mut env = sim::Env::new(&env_config, &mut rng);
    let mut transitions = Vec::new();
    for i in 0..512 {
        let mut s = vec![0u8; env_config.obs_len()];
        env.write_obs(&mut s);
        let a = rng.below(7) as u8;
        let r = env.step(a);
        let mut s_next = vec![0u8; env_config.obs_len()];
        env.write_obs(&mut s_next);
        let mut rewards = [0f32; 6];
        for (x, &y) in rewards.iter_mut().zip(r.skill_rewards.iter()) {
            *x = y as f32;
        }
        transitions.push((s, s_next, a, rewards, chains[i % chains.len()]));
        if r.done() {
            env.reset(&mut rng);
        }
    }
    // `sampled4_objects64` and `…x2`: with the object set encoder of 64 units (`learner.objects`),
    // one and two layers per object (`learner.object_layers`); `…x2_alone`: the encoder of two
    // layers without the per-position encodings (`learner.positions = false`).
    // `sampled4_quick`: configs/crafting.toml's learner, read from the config itself: its network
    // (the encoder alone with the cells around the agent, without the composite task's inputs)
    // and its relabelling (each item's six singles, its own chain, the hand-overs of a finished
    // skill and others drawn up to 4).
    let quick = config::RunConfig::parse(
        include_str!("../../../configs/crafting.toml"),
        "configs/crafting.toml",
        &[],
    )
    .map_err(anyhow::Error::msg)?;
    let quick_spec = quick.skills_spec().map_err(anyhow::Error::msg)?;
    anyhow::ensure!(
        quick_spec.cells == spec.cells,
        "configs/crafting.toml's skills network sees {} positions, the bench's transitions {}",
        quick_spec.cells,
        spec.cells
    );
    let drawn = |relabel_sample| LearnerConfig {
        rho: 0.5,
        relabel_sample,
        ..Default::default()
    };
    // `sampled4_quick_2threads`: the same update with its two shards on two threads (the
    // learner's `learner.threads = 2`; the same numbers as on one).
    let modes = [
        ("collected", false, drawn(0), spec, 1),
        ("sampled4", true, drawn(4), spec, 1),
        ("all", true, drawn(0), spec, 1),
        (
            "sampled4_objects64",
            true,
            drawn(4),
            spec.with_objects(64),
            1,
        ),
        (
            "sampled4_objects64x2",
            true,
            drawn(4),
            spec.with_objects(64).with_object_layers(2),
            1,
        ),
        (
            "sampled4_objects64x2_alone",
            true,
            drawn(4),
            spec.with_objects(64)
                .with_object_layers(2)
                .with_positions(false),
            1,
        ),
        (
            "sampled4_quick",
            true,
            quick.learner_config(false),
            quick_spec,
            1,
        ),
        (
            "sampled4_quick_2threads",
            true,
            quick.learner_config(false),
            quick_spec,
            2,
        ),
    ];
    let wanted = |mode: &str| {
        args.modes.is_empty()
            || ["collected", "sampled4"].contains(&mode)
            || args.modes.split(',').any(|m| {
                let m = m.trim();
                m == mode || mode.strip_suffix("_2threads") == Some(m)
            })
    };
    for (mode, all, config, spec, threads) in modes.into_iter().filter(|m| wanted(m.0)) {
        for batch in [32usize, 128] {
            let mut learner = Learner::new(spec, config, 1)?;
            learner.set_threads(threads);
            let items: Vec<Item> = (0..batch)
                .map(|i| {
                    let (s, n, a, r, c) = &transitions[(i * 7) % transitions.len()];
                    Item {
                        s,
                        s_next: n,
                        action: *a,
                        skill_rewards: *r,
                        chain: *c,
                        weight: 1.0,
                        steps: 1,
                        reward: 0.0,
                        terminated: false,
                    }
                })
                .collect();
            let relabel: &[Chain] = if all { &chains } else { &[] };
            let per_item = learner.rows_per_item(&items, relabel);
            let first = learner.update(&items, relabel)?;
            let rows = first.rows;
            if mode == "sampled4_quick" {
                let objects = |s: &[u8]| {
                    s[..spec.grid_cells()]
                        .iter()
                        .filter(|&&o| agent::spec::SECTOR_IDS.contains(&(o as usize)))
                        .count()
                };
                let objects_s: Vec<usize> = items.iter().map(|it| objects(it.s)).collect();
                let objects_n: Vec<usize> = items.iter().map(|it| objects(it.s_next)).collect();
                let flops =
                    objects_update_flops(&spec, &per_item, &objects_s, &objects_n, first.handovers);
                report.crafting_sos_bound_updates_per_s.insert(
                    batch.to_string(),
                    objects_gflops(&spec, args.seconds)? * 1e9 / flops,
                );
                if args.torch && batch == 32 {
                    let list = |v: &[usize]| {
                        v.iter()
                            .map(|x| x.to_string())
                            .collect::<Vec<_>>()
                            .join(",")
                    };
                    let sizes = [
                        spec.extra(),
                        agent::net::object_width(&spec),
                        agent::net::LOCAL_WIDTH,
                        spec.objects,
                        spec.hidden,
                        spec.actions,
                        first.handovers,
                    ]
                    .map(|x| x.to_string());
                    let seconds = args.seconds.to_string();
                    let (per_item, objects_s, objects_n) =
                        (list(&per_item), list(&objects_s), list(&objects_n));
                    let v = crate::bench::python_baseline(
                        "torch_objects.py",
                        &[
                            "--extra",
                            &sizes[0],
                            "--width",
                            &sizes[1],
                            "--local",
                            &sizes[2],
                            "--units",
                            &sizes[3],
                            "--hidden",
                            &sizes[4],
                            "--actions",
                            &sizes[5],
                            "--handovers",
                            &sizes[6],
                            "--rows-per-item",
                            &per_item,
                            "--objects-s",
                            &objects_s,
                            "--objects-n",
                            &objects_n,
                            "--seconds",
                            &seconds,
                        ],
                    )?;
                    report.torch_crafting_sos_updates_per_s =
                        v["torch_crafting_sos_updates_per_s"].as_f64();
                }
            }
            let rate = updates_per_s(args.seconds, &mut learner, &items, relabel)?;
            report
                .crafting_sos_updates_per_s
                .entry(mode.to_string())
                .or_default()
                .insert(batch.to_string(), rate);
            report
                .crafting_sos_rows
                .entry(mode.to_string())
                .or_default()
                .insert(batch.to_string(), rows);
        }
    }
    Ok(())
}

/// Crafting's SOS arm chooses among 11 chains and the 6 skills.
const HIGH_CHAINS: usize = 17;

fn paper_env() -> Result<EnvConfig> {
    let mut config =
        EnvConfig::new(Task::parse(Domain::Crafting, "wood").map_err(anyhow::Error::msg)?);
    if let EnvConfig::Crafting(c) = &mut config {
        c.width = 10;
        c.height = 10;
    }
    Ok(config)
}

fn paper_spec() -> Result<Spec> {
    Ok(Spec::new(&paper_env()?, 2, 8, 256)?)
}

fn timed(seconds: f64, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..10 {
        f()?;
    }
    let (mut n, start) = (0u64, Instant::now());
    while start.elapsed().as_secs_f64() < seconds {
        f()?;
        n += 1;
    }
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

/// Updates per second of `learner` on one batch, relabelled for `chains`.
fn updates_per_s(
    seconds: f64,
    learner: &mut Learner,
    items: &[Item],
    chains: &[Chain],
) -> Result<f64> {
    timed(seconds, || {
        learner.update(items, chains)?;
        Ok(())
    })
}

/// Single-core f32 matrix-multiply speed, in GFLOP/s, on [m, k] · [k, n].
fn gemm_gflops((m, k, n): (usize, usize, usize), seconds: f64) -> Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu)?;
    let b = Tensor::randn(0f32, 1.0, (k, n), &Device::Cpu)?;
    let rate = timed(seconds, || {
        a.matmul(&b)?;
        Ok(())
    })?;
    Ok(rate * 2.0 * (m * k * n) as f64 / 1e9)
}

/// The paper's network's: on its first layer's shape (batch × input × hidden).
fn matmul_gflops(spec: &Spec, seconds: f64) -> Result<f64> {
    gemm_gflops((128, spec.input_width(), spec.hidden), seconds)
}

/// The object set encoder's network's: on its largest product, the hidden layer over a batch
/// of 32's rows ([320, hidden] · [hidden, hidden]).
fn objects_gflops(spec: &Spec, seconds: f64) -> Result<f64> {
    gemm_gflops((320, spec.hidden, spec.hidden), seconds)
}

/// FLOPs of one dense update (the flattened-embedding form): three forwards (online on s with
/// gradients, online on s', target on s') and a backward pass of twice a forward.
fn dense_update_flops(spec: &Spec, batch: usize) -> f64 {
    let forward = 2.0
        * (spec.input_width() * spec.hidden
            + spec.hidden * spec.hidden
            + spec.hidden * (sim::NUM_ACTIONS + 1)) as f64;
    5.0 * forward * batch as f64
}

pub fn run(args: &BenchLearnerArgs) -> Result<()> {
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let spec = paper_spec()?;
    let mut rng = Rng::new(3);
    let obs: Vec<Vec<u8>> = (0..256)
        .map(|_| {
            (0..spec.obs_len())
                .map(|i| {
                    if i < spec.cells {
                        rng.below(10) as u8
                    } else {
                        rng.below(2) as u8
                    }
                })
                .collect()
        })
        .collect();
    let high_spec = Spec::high(&paper_env()?, HIGH_CHAINS, spec.embed, spec.hidden)?;
    let mut report = LearnerBench {
        candle_updates_per_s: Default::default(),
        high_updates_per_s: Default::default(),
        high_network: format!(
            "{} cells × embed {} + {} dense inputs → {} → {} → dueling {}",
            high_spec.cells,
            high_spec.embed,
            high_spec.extra(),
            high_spec.hidden,
            high_spec.hidden,
            high_spec.actions
        ),
        torch_updates_per_s: None,
        bound_updates_per_s: Default::default(),
        matmul_gflops: matmul_gflops(&spec, args.seconds)?,
        replay_inserts_per_s: 0.0,
        replay_first_fill_inserts_per_s: 0.0,
        replay_create_s: 0.0,
        replay_sample_256_us: 0.0,
        network: format!(
            "{} cells × embed {} + {} dense inputs = {} → {} → {} → dueling {}",
            spec.cells,
            spec.embed,
            spec.extra(),
            spec.input_width(),
            spec.hidden,
            spec.hidden,
            sim::NUM_ACTIONS
        ),
        crafting_sos_updates_per_s: Default::default(),
        crafting_sos_rows: Default::default(),
        crafting_network: String::new(),
        torch_crafting_sos_updates_per_s: None,
        crafting_sos_bound_updates_per_s: Default::default(),
    };
    if !args.modes.is_empty() {
        crafting_sos(args, &mut report)?;
        if args.json {
            out!("{}", serde_json::to_string(&report)?);
        } else {
            print_crafting(&report);
        }
        return Ok(());
    }
    for batch in [32usize, 128] {
        let mut learner = Learner::new(spec, LearnerConfig::default(), 1)?;
        let items: Vec<Item> = (0..batch)
            .map(|i| {
                let mut r = [0f32; 6];
                r[0] = (i % 10 == 0) as u8 as f32;
                Item {
                    s: &obs[i % 256],
                    s_next: &obs[(i + 1) % 256],
                    action: (i % 7) as u8,
                    skill_rewards: r,
                    chain: Chain::new(&[0, (i % 2) as u8 + 1]).unwrap(),
                    weight: 1.0,
                    steps: 1,
                    reward: 0.0,
                    terminated: false,
                }
            })
            .collect();
        let rate = updates_per_s(args.seconds, &mut learner, &items, &[])?;
        report.candle_updates_per_s.insert(batch.to_string(), rate);
        report.bound_updates_per_s.insert(
            batch.to_string(),
            report.matmul_gflops * 1e9 / dense_update_flops(&spec, batch),
        );
        let config = LearnerConfig {
            smdp: true,
            ..Default::default()
        };
        let mut high = Learner::new(high_spec, config, 1)?;
        let items: Vec<Item> = (0..batch)
            .map(|i| {
                let (reward, steps) = ((i % 5 == 0) as u8 as f32, (i % 9 + 1) as u8);
                Item {
                    s: &obs[i % 256],
                    s_next: &obs[(i + 1) % 256],
                    action: (i % HIGH_CHAINS) as u8,
                    skill_rewards: [0.0; 6],
                    chain: Chain::single(0),
                    weight: 1.0,
                    steps,
                    reward,
                    terminated: i % 7 == 0,
                }
            })
            .collect();
        let rate = updates_per_s(args.seconds, &mut high, &items, &[])?;
        report.high_updates_per_s.insert(batch.to_string(), rate);
    }
    crafting_sos(args, &mut report)?;
    if args.torch {
        let (cells, embed, extra) = (
            spec.cells.to_string(),
            spec.embed.to_string(),
            spec.extra().to_string(),
        );
        let (hidden, seconds) = (spec.hidden.to_string(), args.seconds.to_string());
        let v = crate::bench::python_baseline(
            "torch_learner.py",
            &[
                "--cells",
                &cells,
                "--objects",
                "10",
                "--embed",
                &embed,
                "--extra",
                &extra,
                "--hidden",
                &hidden,
                "--batches",
                "32,128",
                "--seconds",
                &seconds,
            ],
        )?;
        report.torch_updates_per_s = serde_json::from_value(v["torch_updates_per_s"].clone()).ok();
    }
    // Replay: a table of a million real-sized transitions. Creating it commits its memory (the
    // first touch of fresh pages is slow in a VM); then the first fill, and the steady state (a
    // full table, FIFO eviction) where a server spends a long run.
    let n = 1_000_000;
    let start = Instant::now();
    let mut table: Table<messages::Transition> = Table::new(ReplayConfig {
        capacity: n,
        alpha: 0.5,
        eps: 1e-6,
    });
    report.replay_create_s = start.elapsed().as_secs_f64();
    let t = transition();
    let start = Instant::now();
    for _ in 0..n {
        table.insert(t);
    }
    report.replay_first_fill_inserts_per_s = n as f64 / start.elapsed().as_secs_f64();
    report.replay_inserts_per_s = timed(args.seconds, || {
        for _ in 0..1000 {
            table.insert(t);
        }
        Ok(())
    })? * 1000.0;
    for slot in 0..n {
        // Insert k went to slot k mod n; a slot holds the newest such insert.
        let (s, n64) = (slot as u64, n as u64);
        let key = s + n64 * ((table.inserts - 1 - s) / n64);
        assert!(
            table.update(slot, key, rng.unit_f64() * 2.0),
            "slot {slot} holds insert {key}"
        );
    }
    let mut out = Vec::new();
    let rate = timed(args.seconds, || {
        table.sample(256, 0.4, &mut rng, &mut out);
        Ok(())
    })?;
    report.replay_sample_256_us = 1e6 / rate;
    if args.json {
        out!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    out!("network: {}", report.network);
    out!("single-core matmul: {:.1} GFLOP/s", report.matmul_gflops);
    out!(
        "{:<7} {:>16} {:>16} {:>12} {:>12} {:>12}",
        "batch",
        "candle upd/s",
        "torch upd/s",
        "bound upd/s",
        "× torch",
        "of bound"
    );
    for b in ["32", "128"] {
        let c = report.candle_updates_per_s[b];
        let bound = report.bound_updates_per_s[b];
        let torch = report
            .torch_updates_per_s
            .as_ref()
            .and_then(|t| t.get(b).copied());
        let ratio = torch.map_or("-".to_string(), |t| format!("{:.2}×", c / t));
        let torch = torch.map_or("(--torch)".to_string(), |t| format!("{t:.0}"));
        out!(
            "{b:<7} {c:>16.0} {torch:>16} {bound:>12.0} {ratio:>12} {:>11.0}%",
            100.0 * c / bound
        );
    }
    out!("high-level network: {}", report.high_network);
    for b in ["32", "128"] {
        let (h, c) = (report.high_updates_per_s[b], report.candle_updates_per_s[b]);
        out!(
            "  batch {b}: {h:.0} updates/s ({:.2}× the skills' network at one chain per row)",
            h / c
        );
    }
    print_crafting(&report);
    out!(
        "replay (table of {n}, created with its memory committed in {:.2} s): {:.2} M inserts/s on the first fill, {:.2} M/s when full; prioritized batch of 256 in {:.1} µs",
        report.replay_create_s,
        report.replay_first_fill_inserts_per_s / 1e6,
        report.replay_inserts_per_s / 1e6,
        report.replay_sample_256_us
    );
    Ok(())
}

/// The Crafting SOS section's lines: updates/s by mode and batch, as ratios to `collected` and
/// (for the `sampled4_…` modes) to `sampled4` in the same command.
fn print_crafting(report: &LearnerBench) {
    out!("{}", report.crafting_network);
    for (mode, by_batch) in &report.crafting_sos_updates_per_s {
        let line: Vec<String> = by_batch
            .iter()
            .map(|(b, u)| {
                let rows = report.crafting_sos_rows[mode][b];
                let base = report.crafting_sos_updates_per_s["collected"][b];
                let sampled = if mode.starts_with("sampled4_") { format!(", {:.2}× sampled4's", u / report.crafting_sos_updates_per_s["sampled4"][b]) } else { String::new() };
                format!("batch {b}: {u:.0} updates/s ({rows} rows, {:.0} rows/s, {:.2}× collected's updates/s{sampled})", u * rows as f64, u / base)
            })
            .collect();
        out!("  {mode:<10} {}", line.join("; "));
    }
    let quick = report.crafting_sos_updates_per_s.get("sampled4_quick");
    for (b, bound) in &report.crafting_sos_bound_updates_per_s {
        let Some(&u) = quick.and_then(|q| q.get(b)) else {
            continue;
        };
        let two = report
            .crafting_sos_updates_per_s
            .get("sampled4_quick_2threads")
            .and_then(|q| q.get(b))
            .map_or(String::new(), |t| {
                format!("; on two threads {t:.0} ({:.2}× one)", t / u)
            });
        out!("  sampled4_quick batch {b}: {u:.0} updates/s on one thread, {:.0}% of the matrix products' single-core bound {bound:.0}{two}", 100.0 * u / bound);
    }
    if let (Some(t), Some(&u)) = (
        report.torch_crafting_sos_updates_per_s,
        quick.and_then(|q| q.get("32")),
    ) {
        out!("  sampled4_quick batch 32 against PyTorch (bench/torch_objects.py, one thread, the same sizes): {u:.0} against {t:.0} updates/s ({:.2}×)", u / t);
    }
}

fn transition() -> messages::Transition {
    messages::Transition {
        episode: 1,
        policy_version: 0,
        step: 1,
        action: 2,
        chain: [0; 4],
        chain_len: 1,
        terminated: 0,
        truncated: 0,
        obs_len: 120,
        table: messages::TABLE_SKILLS,
        steps: 1,
        reward: 0.0,
        skill_rewards: [0.0; 6],
        s: [1; 256],
        s_next: [1; 256],
    }
}
