//! The exact oracles: their chain costs against a brute-force search of the real simulator, and
//! the composite results of the paper's Table 2.

use std::collections::{HashMap, VecDeque};

use sim::crafting::*;
use sim::oracle::*;
use sim::*;

/// Fewest steps that complete `chain` in order from `env`, by breadth-first search over whole
/// cloned environments (every action, every object that disappears): no abstraction at all.
fn brute_force_cost(env: &Env, chain: &[Skill]) -> Option<u32> {
    let key = |e: &Env| match e {
        Env::Crafting(c) => (
            c.grid.clone(),
            c.agent,
            c.dir,
            (c.flags & !TOOL_BITS) as u32,
        ),
        Env::Placement(p) => (
            vec![],
            p.state.agent,
            p.state.dir,
            p.state.balls[0] as u32 | ((p.state.balls[1] as u32) << 16),
        ),
    };
    let mut seen = HashMap::new();
    let mut queue = VecDeque::new();
    let mut start = env.clone();
    // Step counters must not truncate the search.
    match &mut start {
        Env::Crafting(c) => c.config.max_steps = u32::MAX,
        Env::Placement(p) => p.config.max_steps = u32::MAX,
    }
    seen.insert((key(&start), 0usize), 0u32);
    queue.push_back((start, 0usize, 0u32));
    while let Some((e, stage, d)) = queue.pop_front() {
        for a in 0..NUM_ACTIONS as u8 {
            let mut next = e.clone();
            let r = next.step(a);
            let mut k = stage;
            if r.skill_success & chain[k].bit() != 0 {
                k += 1;
                if k == chain.len() {
                    return Some(d + 1);
                }
            }
            if d < 40 && seen.insert((key(&next), k), d + 1).is_none() {
                queue.push_back((next, k, d + 1));
            }
        }
    }
    None
}

#[test]
fn crafting_chain_costs_match_a_brute_force_search() {
    let chains: [&[u8]; 5] = [
        &[WOOD],
        &[WOOD, TOOLSHED],
        &[IRON, WOOD, FACTORY],
        &[GRASS, WORKBENCH],
        &[WOOD, IRON, WORKBENCH],
    ];
    let mut oracle = SkillOracle::new();
    for seed in 0..12 {
        let config = CraftingConfig {
            width: 7,
            height: 7,
            task: CraftTask::Make(SHEARS),
            ..Default::default()
        };
        let env = Env::Crafting(Crafting::new(config, &mut Rng::new(seed)));
        for chain in chains {
            let chain: Vec<Skill> = chain.iter().map(|&g| Skill(g)).collect();
            assert_eq!(
                oracle.chain_cost(&env, &chain),
                brute_force_cost(&env, &chain),
                "seed {seed} chain {chain:?}\n{env}"
            );
        }
    }
}

#[test]
fn placement_chain_costs_match_a_brute_force_search() {
    let mut oracle = SkillOracle::new();
    for seed in 0..6 {
        for task in [
            PlacementTask::Both,
            PlacementTask::Ball(0),
            PlacementTask::Ball(1),
        ] {
            let curriculum = task != PlacementTask::Both;
            let config = sim::placement::PlacementConfig {
                task,
                curriculum,
                ..Default::default()
            };
            let env = Env::Placement(sim::placement::Placement::new(config, &mut Rng::new(seed)));
            for chain in [
                &[Skill(0)][..],
                &[Skill(1)],
                &[Skill(0), Skill(1)],
                &[Skill(1), Skill(0)],
            ] {
                assert_eq!(
                    oracle.chain_cost(&env, chain),
                    brute_force_cost(&env, chain),
                    "seed {seed} chain {chain:?}\n{env}"
                );
            }
        }
    }
}
use sim::placement::PlacementTask;

#[test]
fn first_order_ties_are_broken_at_random() {
    // Two woods at the same distance: the first-order wood skill takes either, by the seed;
    // with the toolshed next to the right one, wood → toolshed always takes the right one.
    let plain = textmap::parse(
        "crafting task=plank\n#######\n#w...w#\n#.....#\n#.....#\n#..^..#\n#.....#\n#######\n",
    )
    .unwrap();
    let shed = textmap::parse(
        "crafting task=plank\n#######\n#w...w#\n#....T#\n#.....#\n#..^..#\n#.....#\n#######\n",
    )
    .unwrap();
    let mut oracle = SkillOracle::new();
    let mut left_taken = |env: &Env, chain: &[Skill], seed: u64| {
        let mut e = env.clone();
        let mut rng = Rng::new(seed);
        loop {
            let a = oracle.act(&e, chain, &mut rng).unwrap();
            if e.step(a).skill_success & Skill(WOOD).bit() != 0 {
                let Env::Crafting(c) = &e else { unreachable!() };
                return c.grid[8] == sim::OBS_EMPTY;
            }
        }
    };
    let left = (0..400)
        .filter(|&s| left_taken(&plain, &[Skill(WOOD)], s))
        .count();
    assert!(
        (120..280).contains(&left),
        "first order took the left wood {left} times of 400"
    );
    let left = (0..100)
        .filter(|&s| left_taken(&shed, &[Skill(WOOD), Skill(TOOLSHED)], s))
        .count();
    assert_eq!(
        left, 0,
        "second order never takes the wood far from the toolshed"
    );
    let left = (0..400)
        .filter(|&s| left_taken(&shed, &[Skill(WOOD)], s))
        .count();
    assert!(
        left > 100,
        "first order ignores the toolshed: {left} of 400"
    );
}

fn table(domain: Domain, episodes: u64) -> Vec<OrderResult> {
    let tasks = Task::composite_tasks(domain);
    let source = EvalSource::Random {
        config: EnvConfig::new(tasks[0]),
        tasks,
    };
    evaluate(
        &source,
        &[
            Order::N(1),
            Order::N(2),
            Order::N(3),
            Order::N(4),
            Order::Inf,
        ],
        episodes,
        1,
        2,
    )
}

#[test]
fn placement_first_order_never_solves_the_composite_task_second_order_always() {
    let res = table(Domain::Placement, 300);
    assert_eq!(res[0].all.success_rate(), 0.0);
    for r in &res[1..] {
        assert_eq!(r.all.success_rate(), 1.0, "{:?}", r.order);
        assert_eq!(r.all.return_mean(), 1.0);
    }
}

#[test]
fn crafting_table2_matches_the_authors_oracle() {
    // The authors' oracle on their package, 10 000 episodes: 0.911 ± 0.003 (first order) and
    // 0.986 ± 0.003 (second order); ours must lie within 0.02 of both, third and
    // fourth order at least second order, and within 0.01 of ∞.
    let res = table(Domain::Crafting, 10_000);
    let m: Vec<f64> = res.iter().map(|r| r.all.return_mean()).collect();
    assert!((m[0] - 0.911).abs() < 0.02, "first order {m:?}");
    assert!((m[1] - 0.986).abs() < 0.02, "second order {m:?}");
    assert!(m[2] >= m[1] && m[3] >= m[1], "{m:?}");
    assert!(
        (m[2] - m[4]).abs() < 0.01 && (m[3] - m[4]).abs() < 0.01,
        "{m:?}"
    );
    assert!(m[0] < m[1] - 0.03, "first order composes worse: {m:?}");
    for r in &res {
        assert_eq!(
            r.all.success_rate(),
            1.0,
            "the oracle always finishes within 50 steps"
        );
        assert_eq!(r.per_task.len(), 8);
    }
}

#[test]
fn evaluation_does_not_depend_on_the_thread_count() {
    let tasks = Task::composite_tasks(Domain::Crafting);
    let source = EvalSource::Random {
        config: EnvConfig::new(tasks[0]),
        tasks,
    };
    let a = evaluate(&source, &[Order::N(1)], 200, 9, 1);
    let b = evaluate(&source, &[Order::N(1)], 200, 9, 3);
    assert_eq!(a[0].all.episodes, b[0].all.episodes);
    assert!((a[0].all.ret_sum - b[0].all.ret_sum).abs() < 1e-9);
}

#[test]
fn sketch_follower_hands_out_the_next_n_entries() {
    let env =
        textmap::parse("crafting task=bed inventory=wood\n#####\n#>..#\n#...#\n#...#\n#####\n")
            .unwrap();
    let mut f = SketchFollower::new(Task::Crafting(CraftTask::Make(BED)).sketch(), Order::N(2));
    let mut chain = Vec::new();
    f.chain(&env, &mut chain);
    assert_eq!(
        chain,
        vec![Skill(TOOLSHED), Skill(GRASS)],
        "wood is held, so it is skipped"
    );
    f.set_order(Order::Inf);
    f.chain(&env, &mut chain);
    assert_eq!(chain, vec![Skill(TOOLSHED), Skill(GRASS), Skill(WORKBENCH)]);
    f.observe(&StepResult {
        skill_success: Skill(TOOLSHED).bit(),
        ..Default::default()
    });
    f.set_order(Order::N(1));
    f.chain(&env, &mut chain);
    assert_eq!(chain, vec![Skill(GRASS)]);
    let mut norm = Vec::new();
    normalize_chain(&[Skill(1), Skill(1)], &mut norm);
    assert_eq!(norm, vec![Skill(1)], "g → g is the first-order skill g");
}
