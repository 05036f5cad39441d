// Where a Crafting checkpoint's pairs leave their first skill unfinished. From the start of each
// composite task the pair g1 → g2 of its sketch runs greedily, as `crafting_lookahead` runs it,
// until g1 succeeds or the episode ends. A failure is a cycle when the agent comes back to an
// observation it had already seen (its cell, direction, the grid and the held items: a greedy
// policy then repeats itself until the episode ends); the cycle's length is the steps between
// the two visits. Per task: failures, cycles and their lengths, and the first failure's map
// where its cycle began, with the pair's ψ there and the actions it repeats.
//   target/release/examples/crafting_failures CHECKPOINT_DIR [EPISODES] [--seed=N]
// (--seed: of the layouts, 11 unless set).
mod common;

use std::collections::HashMap;

use agent::{Chain, Policy};
use sim::{Domain, Env, EnvConfig, Rng, Task, ACTION_NAMES};

fn main() {
    let a = common::args(
        "crafting_failures CHECKPOINT_DIR [EPISODES] [--seed=N]",
        &["seed"],
        1,
    );
    let (p, episodes) = common::checkpoint_and_episodes(&a, 300);
    let mut policy = Policy::new(p.clone(), 0);
    let seed = common::opt("seed", 11u64);
    let (mut total, mut total_cycles) = (0usize, 0usize);
    for task in Task::composite_tasks(Domain::Crafting) {
        let config = EnvConfig::new(task);
        let (g1, g2) = (task.sketch()[0].0, task.sketch()[1].0);
        let chain = Chain::new(&[g1, g2]).expect("two skills make a chain");
        let mut rng = Rng::new(seed);
        let mut obs = vec![0u8; config.obs_len()];
        let (mut failures, mut lengths, mut shown) = (0usize, Vec::new(), false);
        let (mut g1_steps, mut finished) = (0usize, 0usize);
        let mut out = Vec::new();
        for _ in 0..episodes {
            let mut env = Env::new(&config, &mut rng);
            let mut seen: HashMap<Vec<u8>, usize> = HashMap::new();
            let mut trail: Vec<(Env, u8)> = Vec::new();
            let mut cycle = None;
            let failed = loop {
                env.write_obs(&mut obs);
                if cycle.is_none() {
                    if let Some(&first) = seen.get(&obs) {
                        cycle = Some((first, trail.len() - first));
                    } else {
                        seen.insert(obs.clone(), trail.len());
                    }
                }
                policy
                    .act(&[(&obs, chain)], 0.0, &mut rng, &mut out)
                    .expect("a forward");
                trail.push((env.clone(), out[0]));
                let r = env.step(out[0]);
                if r.skill_success & (1 << g1) != 0 {
                    (g1_steps, finished) = (g1_steps + trail.len(), finished + 1);
                    break false;
                }
                if r.done() {
                    break true;
                }
            };
            if !failed {
                continue;
            }
            failures += 1;
            if let Some((start, len)) = cycle {
                lengths.push(len);
                if !shown {
                    shown = true;
                    let (at, _) = &trail[start];
                    at.write_obs(&mut obs);
                    let q = policy_q(&p, &obs, chain);
                    let actions: Vec<&str> = trail[start..start + len]
                        .iter()
                        .map(|(_, a)| ACTION_NAMES[*a as usize])
                        .collect();
                    println!(
                        "  {}: first failure, a cycle of {len} steps from step {start}: {}",
                        task.name(),
                        actions.join(", ")
                    );
                    println!(
                        "  ψ there: {}",
                        q.iter()
                            .enumerate()
                            .map(|(a, v)| format!("{} {v:.3}", ACTION_NAMES[a]))
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                    for row in sim::textmap::rows(at) {
                        println!("    {row}");
                    }
                    println!("    {}", sim::textmap::header(at));
                }
            }
        }
        lengths.sort_unstable();
        let median = lengths.get(lengths.len() / 2).copied().unwrap_or(0);
        println!(
            "{:<7} pair {}→{}: g1 unfinished in {failures} of {episodes} layouts, {} of them in a cycle (lengths {}–{}, median {median}); g1 took {:.2} steps where it finished",
            task.name(),
            Domain::Crafting.skill_names()[g1 as usize],
            Domain::Crafting.skill_names()[g2 as usize],
            lengths.len(),
            lengths.first().copied().unwrap_or(0),
            lengths.last().copied().unwrap_or(0),
            g1_steps as f64 / finished.max(1) as f64
        );
        total += failures;
        total_cycles += lengths.len();
    }
    println!("all tasks: g1 unfinished in {total} layouts, {total_cycles} of them in a cycle");
}

/// ψ(s, ·, chain) of every action.
fn policy_q(p: &agent::Params, obs: &[u8], chain: Chain) -> Vec<f32> {
    let mut rows = agent::net::Rows::default();
    rows.push(&p.spec, obs, &chain);
    agent::net::q_rows(p, &rows).expect("a forward").values
}
