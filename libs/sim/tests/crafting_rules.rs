//! Every Crafting rule of docs/environments.md, on the real simulator.

use sim::crafting::*;
use sim::*;

fn map(text: &str) -> Env {
    textmap::parse(text).unwrap_or_else(|e| panic!("{e}"))
}

fn crafting(env: &Env) -> &Crafting {
    match env {
        Env::Crafting(c) => c,
        _ => panic!("not crafting"),
    }
}

#[test]
fn random_layouts_respect_counts_ring_and_start_block() {
    for (task, ring) in [
        (CraftTask::Make(BED), true),
        (CraftTask::Skill(WOOD), true),
        (CraftTask::Make(BED), false),
    ] {
        let config = CraftingConfig {
            task,
            ring,
            ..Default::default()
        };
        let mut agent_cells = std::collections::BTreeSet::new();
        for seed in 0..300 {
            let env = Crafting::new(config, &mut Rng::new(seed));
            let mut counts = [0usize; 6];
            for (c, &id) in env.grid.iter().enumerate() {
                let (x, y) = (c % 8, c / 8);
                let border = x == 0 || y == 0 || x == 7 || y == 7;
                assert_eq!(id == sim::OBS_WALL, border);
                if let Some(k) = object_kind(id) {
                    counts[k as usize] += 1;
                    if ring {
                        assert!(
                            x < 2 || y < 2 || x > 5 || y > 5,
                            "object off the ring at ({x},{y})"
                        );
                    }
                }
            }
            assert_eq!(counts, OBJECT_COUNTS);
            assert_eq!(
                env.grid[env.agent as usize],
                sim::OBS_EMPTY,
                "the agent starts on a free cell"
            );
            agent_cells.insert(env.xy(env.agent));
        }
        if ring && task.is_composite() {
            let block: std::collections::BTreeSet<_> =
                [(3, 3), (4, 3), (3, 4), (4, 4)].into_iter().collect();
            assert_eq!(
                agent_cells, block,
                "composite tasks with ring start in the centre block"
            );
        } else {
            assert!(
                agent_cells.len() > 20,
                "elsewhere the agent starts anywhere: {agent_cells:?}"
            );
        }
    }
}

#[test]
fn objects_are_walked_over_and_collected_by_toggle() {
    let mut env = map("crafting task=wood\n######\n#>w..#\n#....#\n#...g#\n#...T#\n######\n");
    let r = env.step(ACTION_FORWARD);
    assert_eq!(env.agent(), (2, 1, 0), "objects do not block");
    assert!(!r.terminated);
    assert!(textmap::print(&env).contains("under=w"));
    env.step(ACTION_FORWARD);
    env.step(ACTION_LEFT);
    env.step(ACTION_LEFT);
    let r = env.step(ACTION_TOGGLE);
    assert_eq!(
        (r.reward, r.terminated, r.skill_success),
        (1.0, true, 1 << WOOD)
    );
    assert_eq!(
        crafting(&env).grid[8],
        sim::OBS_EMPTY,
        "a collected resource leaves the grid"
    );
    assert_eq!(crafting(&env).inventory(), vec!["wood"]);
    // Walls block.
    let mut env = map("crafting task=wood\n######\n#^...#\n#....#\n#..w.#\n#....#\n######\n");
    env.step(ACTION_FORWARD);
    assert_eq!(env.agent(), (1, 1, 3));
}

fn toggle_with(inventory: &str, tool: char) -> (Env, StepResult) {
    let text = format!(
        "crafting task=shears inventory={inventory}\n#####\n#>{tool}.#\n#...#\n#...#\n#####\n"
    );
    let mut env = map(&text);
    let r = env.step(ACTION_TOGGLE);
    (env, r)
}

#[test]
fn recipes_fire_in_order_within_the_tool() {
    let (env, r) = toggle_with("wood,iron", 'W');
    assert_eq!(
        crafting(&env).inventory(),
        vec!["iron", "shears", "stick", "wood"],
        "stick, then shears at once"
    );
    assert!(r.terminated);
    let (env, _) = toggle_with("wood,grass,iron,stick", 'T');
    assert_eq!(
        crafting(&env).inventory(),
        vec!["axe", "grass", "iron", "plank", "rope", "stick", "wood"]
    );
    let (env, _) = toggle_with("wood,grass", 'T');
    assert_eq!(
        crafting(&env).inventory(),
        vec!["grass", "plank", "rope", "wood"]
    );
    let (env, _) = toggle_with("plank,grass", 'W');
    assert_eq!(crafting(&env).inventory(), vec!["bed", "grass", "plank"]);
    let (env, _) = toggle_with("iron,wood,grass", 'F');
    assert_eq!(
        crafting(&env).inventory(),
        vec!["bridge", "cloth", "grass", "iron", "wood"]
    );
    let (env, _) = toggle_with("", 'F');
    assert!(
        crafting(&env).inventory().is_empty(),
        "nothing is consumed or made from nothing"
    );
    let (env, _) = toggle_with("stick,iron", 'W');
    assert!(crafting(&env).inventory().contains(&"shears"));
    let (env, _) = toggle_with("wood", 'T');
    assert!(
        !crafting(&env).inventory().contains(&"axe"),
        "axe needs stick and iron"
    );
}

#[test]
fn tool_flags_hold_only_on_the_step_of_use() {
    let (mut env, r) = toggle_with("", 'T');
    assert_eq!(r.skill_success, 1 << TOOLSHED);
    let mut obs = vec![0u8; env.obs_len()];
    env.write_obs(&mut obs);
    assert_eq!(obs[25 + 1 + TOOLSHED as usize], 1);
    env.step(ACTION_DONE);
    env.write_obs(&mut obs);
    assert_eq!(obs[25 + 1 + TOOLSHED as usize], 0);
}

#[test]
fn progress_rewards_use_the_step_counter_after_the_increment() {
    // bed: wood (progress), toolshed → plank (progress), grass (progress), workbench → bed.
    let mut env = map("crafting task=bed\n#######\n#.....#\n#.w...#\n#.>TW.#\n#..g..#\n#######\n");
    let mut rewards = Vec::new();
    for a in [
        ACTION_LEFT,
        ACTION_TOGGLE,
        ACTION_RIGHT,
        ACTION_TOGGLE,
        ACTION_FORWARD,
        ACTION_RIGHT,
        ACTION_TOGGLE,
        ACTION_LEFT,
        ACTION_TOGGLE,
    ] {
        let r = env.step(a);
        rewards.push(r.reward);
        if r.done() {
            assert!(r.terminated);
        }
    }
    let p = |t: f64| 0.1 * (-t / 20.0).exp();
    let expected = [
        0.0,
        p(2.0),
        0.0,
        p(4.0),
        0.0,
        0.0,
        p(7.0),
        0.0,
        (-(9.0 - 10.0) / 10.0f64).exp(),
    ];
    for (i, (got, want)) in rewards.iter().zip(expected).enumerate() {
        assert!(
            (got - want).abs() < 1e-12,
            "step {}: {got} vs {want} ({rewards:?})",
            i + 1
        );
    }
    assert!(crafting(&env).inventory().contains(&"bed"));
}

#[test]
fn skill_task_success_needs_a_newly_true_flag() {
    let mut env = map("crafting task=wood inventory=wood\n#####\n#>w.#\n#...#\n#...#\n#####\n");
    let r = env.step(ACTION_TOGGLE);
    assert_eq!((r.reward, r.terminated, r.skill_success), (0.0, false, 0));
}

#[test]
fn distance_bonus() {
    // Agent at (1,3) facing north; nearest wood at (1,1): d = 2 before, 1 after a step north.
    let text =
        "crafting task=wood dist_bonus=true\n######\n#w...#\n#....#\n#^..T#\n#...w#\n######\n";
    let mut env = map(text);
    let r = env.step(ACTION_FORWARD);
    assert!((r.reward - 0.025).abs() < 1e-12, "{r:?}");
    assert!(
        (r.skill_rewards[TOOLSHED as usize] - 0.0).abs() < 1e-12,
        "moving away from the toolshed earns nothing"
    );
    // Stepping onto the wood: the agent's own cell does not count, so the nearest wood is now
    // (4,4): d goes 1 → 6, no bonus (and no negative bonus).
    let r = env.step(ACTION_FORWARD);
    assert_eq!(r.reward, 0.0);
    // Collecting the last wood: d after the step is measured on the grid after the step.
    let mut env =
        map("crafting task=wood dist_bonus=true\n######\n#....#\n#....#\n#..>w#\n#....#\n######\n");
    let r = env.step(ACTION_TOGGLE);
    assert_eq!(
        r.reward, 1.0,
        "no wood left: d = 2W before and after, bonus 0, success 1"
    );
    // Without the option: no bonus.
    let mut env = map(&text.replace("dist_bonus=true", "dist_bonus=false"));
    assert_eq!(env.step(ACTION_FORWARD).reward, 0.0);
}

/// The three cases where measuring d_before against the previous step's targets would differ:
/// both distances use the grid after the step minus the cell the agent now stands on.
#[test]
fn distance_bonus_target_set_is_the_grid_after_the_step_minus_the_agents_cell() {
    // Onto a target: wood at (1,2) and (1,1), agent at (1,3) facing north. Stepping onto (1,2)
    // leaves (1,1) as the only target: d_before = 2, d_after = 1, one step's bonus.
    let mut env =
        map("crafting task=wood dist_bonus=true\n######\n#w...#\n#w...#\n#^...#\n#....#\n######\n");
    let r = env.step(ACTION_FORWARD);
    assert!(
        (r.reward - 0.025).abs() < 1e-12,
        "onto a tree towards the next one: {r:?}"
    );
    // Off a target: from (1,2), standing on wood, step back south to (1,3) (turn twice, forward).
    // The tree just left is a target again: d_before = 0, d_after = 1, no bonus.
    env.step(ACTION_LEFT);
    env.step(ACTION_LEFT);
    let r = env.step(ACTION_FORWARD);
    assert_eq!(r.reward, 0.0, "off a tree: {r:?}");

    // Off the only target: walk onto the only workbench, then off it. d_before is 0 (the
    // workbench just left), not 2W, so leaving pays nothing.
    let mut env = map(
        "crafting task=workbench dist_bonus=true\n######\n#....#\n#.>W.#\n#....#\n#....#\n######\n",
    );
    let r = env.step(ACTION_FORWARD);
    assert_eq!(
        r.reward, 0.0,
        "onto the only workbench: no target left, d = 2W both ways: {r:?}"
    );
    let r = env.step(ACTION_FORWARD);
    assert_eq!(r.reward, 0.0, "off the only workbench pays nothing: {r:?}");
    assert!(!r.terminated);

    // Collecting the last target: both distances are 2W on the grid after the step; only the
    // success reward is paid.
    let mut env = map(
        "crafting task=grass dist_bonus=true\n######\n#....#\n#.>g.#\n#....#\n#....#\n######\n",
    );
    let r = env.step(ACTION_TOGGLE);
    assert_eq!(
        (r.reward, r.terminated),
        (1.0, true),
        "collecting the last grass: {r:?}"
    );
}

#[test]
fn truncation_at_max_steps_vs_termination() {
    let mut env = map("crafting task=plank max_steps=2\n#####\n#>w.#\n#...#\n#..T#\n#####\n");
    let r1 = env.step(ACTION_TOGGLE);
    assert!(!r1.done());
    let r2 = env.step(ACTION_DONE);
    assert!(r2.truncated && !r2.terminated);
}

#[test]
fn observation_layout() {
    let env = map("crafting task=bed inventory=wood,plank\n########\n#w.....#\n#......#\n#..>...#\n#......#\n#......#\n#.....F#\n########\n");
    let mut obs = vec![0u8; env.obs_len()];
    env.write_obs(&mut obs);
    assert_eq!(obs.len(), 64 + 1 + 14 + 5);
    assert_eq!(obs[9], 4, "wood id 4");
    assert_eq!(obs[3 * 8 + 3], 3, "agent id 3");
    assert_eq!(obs[6 * 8 + 6], 9, "factory id 9");
    assert_eq!(obs[64], 0, "east");
    assert_eq!(obs[65], 1, "wood held");
    assert_eq!(obs[65 + 6], 1, "plank held");
    assert_eq!(
        &obs[79..83],
        &[1, 4, 2, 5],
        "sketch wood, toolshed, grass, workbench as id + 1"
    );
    assert_eq!(obs[83], 6, "task id of bed");
}
