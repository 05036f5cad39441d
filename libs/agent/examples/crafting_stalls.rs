// Where a Crafting checkpoint's sketch follower stalls on the composite tasks: the whole sketch,
// not only its first pair (that is `crafting_failures`). Each task runs as `sos eval` runs its
// sketch follower: the greedy skills at chain order ORDER over the next sketch entries, every
// chain cut to its longest beginning among the chains the SOS arm trains (the sketches'
// consecutive pairs and the six skills). Per task: the
// return (the sum of its rewards, as `sos eval` counts it), success, and for the episodes that
// end unfinished, the chain in force at the end, how many steps it had run, and whether it met
// an observation again (a cycle: greedy skills then repeat themselves). The first stall of each chain is shown:
// the map where that chain started, ψ there, and the actions it took.
//   target/release/examples/crafting_stalls CHECKPOINT_DIR [EPISODES] [--seed=N] [--order=N] [--blind]
// (--seed: of the layouts, 11 unless set; --order: 2 unless set;
// --blind: the skills see the composite task's sketch slots and task id as a skill task shows
// them, empty, which is all they ever saw in training.)
mod common;

use std::collections::{BTreeMap, HashSet};

use agent::{Chain, Policy};
use sim::oracle::{Order, SketchFollower};
use sim::{Domain, Env, EnvConfig, Rng, Skill, Task, ACTION_NAMES};

/// The stalls of one chain on one task.
#[derive(Default)]
struct Stalls {
    count: usize,
    with_cycle: usize,
    steps: usize,
    shown: bool,
}

fn main() {
    let a = common::args(
        "crafting_stalls CHECKPOINT_DIR [EPISODES] [--seed=N] [--order=N] [--blind]",
        &["seed", "order", "blind"],
        1,
    );
    let (p, episodes) = common::checkpoint_and_episodes(&a, 300);
    let mut policy = Policy::new(p.clone(), 0);
    let seed = common::opt("seed", 11u64);
    let order = Order::N(common::opt("order", 2u8).min(p.spec.max_order as u8));
    let blind = common::opt("blind", 0) == 1;
    let names = Domain::Crafting.skill_names();
    let tasks: Vec<Task> = Task::composite_tasks(Domain::Crafting);
    let trained = Chain::skills_and_sketch_pairs(Domain::Crafting);
    let label = |c: Chain| {
        c.skills[..c.len as usize]
            .iter()
            .map(|&g| names[g as usize])
            .collect::<Vec<_>>()
            .join("→")
    };
    let mut obs = Vec::new();
    let mut out = Vec::new();
    let mut sketch = Vec::<Skill>::new();
    let (mut all_success, mut all_return) = (0usize, 0.0f64);
    for &task in &tasks {
        let config = EnvConfig::new(task);
        obs.resize(config.obs_len(), 0);
        let mut rng = Rng::new(seed);
        let mut act_rng = Rng::derived(seed, 0xAC7);
        let mut stalls: BTreeMap<String, Stalls> = BTreeMap::new();
        let (mut success, mut steps_done, mut return_sum) = (0usize, 0usize, 0.0f64);
        for _ in 0..episodes {
            let mut env = Env::new(&config, &mut rng);
            let mut follower = SketchFollower::new(task.sketch(), order);
            let mut current: Option<Chain> = None;
            // The chain in force: where it started, the actions it took, the observations it met.
            let (mut start, mut taken, mut seen) =
                (env.clone(), Vec::<u8>::new(), HashSet::<Vec<u8>>::new());
            let (mut cycled, mut steps, mut ret) = (false, 0usize, 0.0f64);
            let finished = loop {
                env.write_obs(&mut obs);
                if blind {
                    Domain::Crafting.clear_task_bytes(&mut obs);
                }
                follower.chain(&env, &mut sketch);
                let skills: Vec<u8> = sketch.iter().map(|g| g.0).collect();
                let c = Chain::longest_trained(&skills, &trained)
                    .unwrap_or_else(|| Chain::single(task.sketch().last().map_or(0, |g| g.0)));
                if current != Some(c) {
                    current = Some(c);
                    (start, cycled) = (env.clone(), false);
                    taken.clear();
                    seen.clear();
                }
                cycled |= !seen.insert(obs.clone());
                policy
                    .act(&[(&obs, c)], 0.0, &mut act_rng, &mut out)
                    .expect("a forward");
                taken.push(out[0]);
                let r = env.step(out[0]);
                steps += 1;
                ret += r.reward;
                follower.observe(&r);
                if r.done() {
                    break r.terminated;
                }
            };
            return_sum += ret;
            if finished {
                success += 1;
                steps_done += steps;
                continue;
            }
            let c = current.expect("a chain ran");
            let s = stalls.entry(label(c)).or_default();
            s.count += 1;
            s.with_cycle += cycled as usize;
            s.steps += taken.len();
            if !s.shown {
                s.shown = true;
                start.write_obs(&mut obs);
                let q = policy_q(&p, &obs, c);
                let acts: Vec<&str> = taken
                    .iter()
                    .take(40)
                    .map(|&a| ACTION_NAMES[a as usize])
                    .collect();
                println!(
                    "  {}: first stall in {}, {} steps, {}: {}",
                    task.name(),
                    label(c),
                    taken.len(),
                    if cycled {
                        "met an observation again"
                    } else {
                        "no observation met twice"
                    },
                    acts.join(" ")
                );
                println!(
                    "  ψ where it started: {}",
                    q.iter()
                        .enumerate()
                        .map(|(a, v)| format!("{} {v:.3}", ACTION_NAMES[a]))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
                for row in sim::textmap::rows(&start) {
                    println!("    {row}");
                }
                println!("    {}", sim::textmap::header(&start));
            }
        }
        all_success += success;
        let sketch_label = task
            .sketch()
            .iter()
            .map(|g| names[g.0 as usize])
            .collect::<Vec<_>>()
            .join(", ");
        println!(
            "{:<7} [{sketch_label}]: return {:.3}, success {success} of {episodes}, {:.1} steps where it succeeded",
            task.name(),
            return_sum / episodes as f64,
            steps_done as f64 / success.max(1) as f64
        );
        all_return += return_sum / episodes as f64;
        for (chain, s) in &stalls {
            println!(
                "    stalled in {chain:<20} {:>4} times, {:>4} of them meeting an observation again, {:.1} steps in that chain",
                s.count,
                s.with_cycle,
                s.steps as f64 / s.count as f64
            );
        }
    }
    println!(
        "all tasks: return {:.3}, success {all_success} of {}",
        all_return / tasks.len() as f64,
        episodes * tasks.len()
    );
}

/// ψ(s, ·, chain) of every action.
fn policy_q(p: &agent::Params, obs: &[u8], chain: Chain) -> Vec<f32> {
    let mut rows = agent::net::Rows::default();
    rows.push(&p.spec, obs, &chain);
    agent::net::q_rows(p, &rows).expect("a forward").values
}
