// In-process training (no bus; `agent::local`, the quick config's settings): trains skills on
// Placement and composes them every 25 000 env steps, to measure the sample efficiency of the
// learning settings quickly and repeatably.
//   cargo run --release -p sos-agent --example calibrate -- fo|sos STEPS [relabel_all] [next_state]
// (env: SEED, LR, FREQ (env steps per update), START (learn start), HIDDEN, EPS_START (ε after
// the learn start, annealed to 0.1), EPS_DECAY (over this many steps)).
// One episode of a checkpoint: examples/trace.rs.

use agent::local::{train, LocalConfig};
use agent::{relabel::RewardForm, Chain};
use sim::oracle::Order;
use sim::{Domain, EnvConfig, Task};

mod common;
use common::env;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arm = args.get(1).map(String::as_str).unwrap_or("sos");
    let budget: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300_000);
    let chains = match arm {
        "fo" => vec![Chain::single(0), Chain::single(1)],
        _ => vec![Chain::single(0), Chain::single(1), Chain::new(&[0, 1]).unwrap()],
    };
    let mut c = LocalConfig::placement(chains, env("SEED", 1), budget).unwrap();
    c.relabel_all = args.iter().any(|a| a == "relabel_all");
    c.form = if args.iter().any(|a| a == "next_state") { RewardForm::NextState } else { RewardForm::Paper };
    c.lr = env("LR", c.lr);
    c.replay_frequency = env("FREQ", c.replay_frequency);
    c.learn_start = env("START", c.learn_start);
    c.hidden = env("HIDDEN", c.hidden);
    c.epsilon_start = env("EPS_START", c.epsilon_start);
    c.epsilon_decay_steps = env("EPS_DECAY", c.epsilon_decay_steps);
    let t0 = std::time::Instant::now();
    let skill = |name: &str| {
        let mut e = c.env;
        e.set_task(Task::parse(Domain::Placement, name).unwrap()).unwrap();
        e
    };
    let (red, blue, both) = (skill("red"), skill("blue"), EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap()));
    let order = c.check_order;
    train(&c, |check, p| {
        // A skill task's sketch is the skill itself: composing it measures the skill alone.
        let alone = |e: &EnvConfig| agent::eval::compose(p, e, Order::N(1), 100, 16, 7).unwrap().success;
        let o1 = agent::eval::compose(p, &both, Order::N(1), 100, 16, 99).unwrap().success;
        println!(
            "{:>8} steps {:>6.0}s upd {:>7} | red {:.2} blue {:.2} | order1 {:.2} order{order} {:.2}",
            check.env_steps,
            t0.elapsed().as_secs_f64(),
            check.updates,
            alone(&red),
            alone(&blue),
            o1,
            check.composed.success
        );
    })
    .unwrap();
}
