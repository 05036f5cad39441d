// In-process training of Crafting skills (no bus; `agent::local` with the crafting skill stage's
// settings): every check prints each skill's greedy success alone on its skill task, and the
// composed success on a composite task, to measure what learns across random layouts.
//   cargo run --release -p sos-agent --example crafting -- grid|egocentric STEPS [fo|sos]
// (env: SEED, TASKS (comma list of skill tasks, default all six), BATCH, FREQ, LR, HIDDEN,
// CONTEXT (channels of the context encoder, default 0: none),
// CHECK (env steps between checks), COMPOSITE (default plank), RELABEL_ALL (1: every chain, 0:
// the collected one), SAMPLE (chains per transition, own included; 0: all), SINGLES (1: every
// single skill among them besides), HANDOVERS (1: a transition that finished a skill takes
// every pair starting with it among the drawn chains), BONUS (1: a pair's first skill keeps its distance bonus
// before it succeeds), TASK_INPUTS (1: the
// network sees the composite task's sketch and id, 0: not), PRIORITY_LAG (1: priorities applied a batch late, as on the bus),
// SINGLE_SHARE (the share of episodes that run their skill alone; default: every chain that
// fits alike), SUCCESS_SHARE (the share of each batch drawn uniformly from transitions where a
// skill succeeded; default 0)).

use agent::local::{train, LocalConfig};
use agent::{Chain, View};
use sim::oracle::Order;
use sim::{Domain, EnvConfig, Task};

mod common;
use common::env;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let view = View::parse(args.get(1).map(String::as_str).unwrap_or("egocentric")).unwrap();
    let budget: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300_000);
    let sos = args.get(3).map(String::as_str) == Some("sos");
    let names: Vec<String> = env("TASKS", Domain::Crafting.skill_names().join(",")).split(',').map(str::to_string).collect();
    let skills: Vec<u8> = names.iter().map(|n| Domain::Crafting.skill(n).expect("a crafting skill").0).collect();
    let mut chains: Vec<Chain> = skills.iter().map(|&g| Chain::single(g)).collect();
    if sos {
        // The consecutive pairs of the 8 sketches, in order of first appearance (the SOS arm's 11).
        chains.extend(Chain::skills_and_sketch_pairs(Domain::Crafting).into_iter().filter(|c| c.len == 2));
    }
    let composite: String = env("COMPOSITE", "plank".to_string());
    let mut c = LocalConfig::crafting(chains, &composite, env("SEED", 1), budget).unwrap();
    c.tasks = names.iter().map(|n| Task::parse(Domain::Crafting, n).unwrap()).collect();
    c.view = view;
    c.batch = env("BATCH", c.batch);
    c.replay_frequency = env("FREQ", c.replay_frequency);
    c.lr = env("LR", c.lr);
    c.hidden = env("HIDDEN", c.hidden);
    c.context = env("CONTEXT", 0);
    c.objects = env("OBJECTS", 0);
    c.object_layers = env("OBJECT_LAYERS", 1);
    c.positions = env("POSITIONS", 1) == 1;
    c.object_local = env("LOCAL", 0) == 1;
    c.check_every = env("CHECK", 50_000);
    c.relabel_sample = env("SAMPLE", 0);
    c.relabel_singles = env("SINGLES", 0) == 1;
    c.relabel_handovers = env("HANDOVERS", 0) == 1;
    c.pending_bonus = env("BONUS", 0) == 1;
    c.relabel_all = env("RELABEL_ALL", 1) == 1;
    c.task_inputs = env("TASK_INPUTS", 1) == 1;
    c.priority_lag = env("PRIORITY_LAG", 0) == 1;
    c.single_share = env("SINGLE_SHARE", -1.0);
    c.success_share = env("SUCCESS_SHARE", 0.0);
    let composites: Vec<EnvConfig> = Task::composite_tasks(Domain::Crafting).into_iter().map(EnvConfig::new).collect();
    c.check_order = if sos { 2 } else { 1 };
    let t0 = std::time::Instant::now();
    let alone: Vec<(String, EnvConfig)> = names.iter().map(|n| (n.clone(), EnvConfig::new(Task::parse(Domain::Crafting, n).unwrap()))).collect();
    train(&c, |check, p| {
        let line: Vec<String> = alone.iter().map(|(n, e)| format!("{n} {:.2}", agent::eval::compose(p, e, Order::N(1), 100, 16, 7).unwrap().success)).collect();
        let mean8 = |n: u8| composites.iter().map(|e| agent::eval::compose(p, e, Order::N(n), 50, 16, 8).unwrap().return_mean).sum::<f64>() / 8.0;
        let orders = if sos { format!("order 1 {:.3} order 2 {:.3}", mean8(1), mean8(2)) } else { format!("order 1 {:.3}", mean8(1)) };
        // The pairs' look-ahead over the 8 tasks' first pairs (`agent::eval::lookahead`): steps
        // of g1 then g2, learned single and pair, and the share of the oracle's gain captured.
        let ahead = if sos {
            let l: Vec<agent::eval::Lookahead> = composites.iter().map(|e| agent::eval::lookahead(agent::eval::Skills::Learned(p), e, 100, 11).unwrap()).collect();
            let m = agent::eval::Lookahead::mean_over(&l);
            format!(
                " | look-ahead: single {:.2} pair {:.2} steps (oracle {:.2} / {:.2}), captured {:.2}, pair failed {}/{}",
                m.single,
                m.pair,
                m.oracle_single,
                m.optimum,
                m.captured(),
                m.pair_failed,
                100 * l.len()
            )
        } else {
            String::new()
        };
        println!(
            "{:>8} steps {:>6.0}s upd {:>7} | {} | {composite} {:.2} | 8 tasks, sketch follower return: {orders}{ahead}",
            check.env_steps,
            t0.elapsed().as_secs_f64(),
            check.updates,
            line.join(" "),
            check.composed.success
        );
    })
    .unwrap();
}
