//! The method's claim, as a test: on Placement, skills learned with the SOS relabelling compose
//! into the composite task, and first-order skills, learned as well, do not (paper Table 1: 1
//! and 0). The quick config's settings and network, in one deterministic process
//! (`inprocess::skills`), both arms on their own thread: ~1.5 min on two cores.
//!
//! With seed 1 the SOS arm composes at 1.00 from 200k env steps on (and seed 2 too), so the
//! 300k budget leaves room for the small differences in float rounding between CPUs (the hot
//! loops pick AVX-512 or AVX2 at run time).

use agent::Chain;
use inprocess::skills::{train, LocalConfig};
use sim::oracle::Order;
use sim::{Domain, EnvConfig, Task};

fn task_env(base: &EnvConfig, name: &str) -> EnvConfig {
    let mut e = *base;
    e.set_task(Task::parse(Domain::Placement, name).unwrap())
        .unwrap();
    e
}

#[test]
fn skills_learned_with_sos_compose_and_first_order_skills_do_not() {
    let budget = 300_000;
    let fo = LocalConfig::placement(vec![Chain::single(0), Chain::single(1)], 1, budget).unwrap();
    let sos = LocalConfig::placement(
        vec![
            Chain::single(0),
            Chain::single(1),
            Chain::new(&[0, 1]).unwrap(),
        ],
        1,
        budget,
    )
    .unwrap();
    let (fo_net, sos_net) = std::thread::scope(|s| {
        let a = s.spawn(|| train(&fo, |_, _| {}).unwrap().online());
        let b = s.spawn(|| train(&sos, |_, _| {}).unwrap().online());
        (a.join().unwrap(), b.join().unwrap())
    });
    let both = EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap());
    let composed = |p: &agent::Params, order: u8| {
        agent::eval::compose(p, &both, Order::N(order), 200, 16, 5)
            .unwrap()
            .success
    };
    // A skill task's sketch is the skill itself: composing it measures the skill alone.
    let alone = |p: &agent::Params, name: &str| {
        agent::eval::compose(p, &task_env(&fo.env, name), Order::N(1), 200, 16, 6)
            .unwrap()
            .success
    };
    let (fo_red, fo_blue, fo_both) = (
        alone(&fo_net, "red"),
        alone(&fo_net, "blue"),
        composed(&fo_net, 1),
    );
    let sos_both = composed(&sos_net, 2);
    eprintln!("first order: red {fo_red:.2}, blue {fo_blue:.2}, composed {fo_both:.2}; SOS composed at order 2: {sos_both:.2}");
    assert!(fo_red >= 0.6 && fo_blue >= 0.6, "the first-order skills must be learned for the comparison to mean anything: red {fo_red}, blue {fo_blue}");
    assert!(fo_both <= 0.1, "first-order skills composed: {fo_both}");
    assert!(sos_both >= 0.9, "second-order skills composed: {sos_both}");
}

/// The Crafting skill stage of the test below: Placement's quick learner settings on "get wood"
/// and "get grass" with the distance bonus, ρ = 0.5, the egocentric view; no checks.
const CRAFTING_SKILLS: &str = r#"
[run]
seed = 1
[env]
domain = "crafting"
task = "wood,grass"
envs = 16
dist_bonus = true
[planner]
kind = "sampler"
[executor]
backend = "learned"
epsilon = 0.1
epsilon_start = 1.0
epsilon_decay_steps = 100000
rho = 0.5
[replay]
capacity = 500000
min_size = 20000
[learner]
enabled = true
relabel = "all"
reward_form = "next_state"
view = "egocentric"
budget_env_steps = 120000
[train]
check_every_env_steps = 1000000000
"#;

/// Crafting's skills, learned across random layouts: "get wood" and "get grass" with the
/// distance bonus and ring placement, ρ = 0.5, one network with the egocentric view (the quick
/// config's lever; the paper's per-cell grid network is still at 0.05–0.09 for wood alone at
/// 200k env steps). Seed 1 reaches 0.95 and 0.94 at 75k env steps and 0.99 and 1.00 at 100k; the
/// test trains 120k (about a minute a core) and asks each skill, greedy and alone on its skill
/// task over 200 random layouts, for 0.9 (random acting: about 0.2 for wood).
#[test]
fn crafting_skills_learn_across_random_layouts_with_the_egocentric_view() {
    let chains = vec![Chain::single(0), Chain::single(1)];
    let run = config::RunConfig::parse(CRAFTING_SKILLS, "crafting skills", &[]).unwrap();
    let c = LocalConfig::new(run, chains).unwrap();
    let net = train(&c, |_, _| {}).unwrap().online();
    let alone = |name: &str| {
        agent::eval::compose(
            &net,
            &EnvConfig::new(Task::parse(Domain::Crafting, name).unwrap()),
            Order::N(1),
            200,
            16,
            6,
        )
        .unwrap()
        .success
    };
    let (wood, grass) = (alone("wood"), alone("grass"));
    eprintln!("crafting, egocentric view, 120k env steps: wood {wood:.2}, grass {grass:.2}");
    assert!(
        wood >= 0.9 && grass >= 0.9,
        "get wood {wood}, get grass {grass} (each ≥ 0.9)"
    );
}
