//! Every Placement rule of docs/environments.md, on the real simulator.

use sim::oracle::SkillOracle;
use sim::placement::*;
use sim::*;

fn map(text: &str) -> Env {
    textmap::parse(text).unwrap_or_else(|e| panic!("{e}"))
}

fn placement(env: &Env) -> &Placement {
    match env {
        Env::Placement(p) => p,
        _ => panic!("not placement"),
    }
}

fn run(env: &mut Env, actions: &[u8]) -> Vec<StepResult> {
    actions.iter().map(|&a| env.step(a)).collect()
}

#[test]
fn standard_layout_and_agent_start() {
    let config = PlacementConfig::default();
    let mut seen = [0usize; 8];
    for seed in 0..600 {
        let env = Placement::new(config, &mut Rng::new(seed));
        let l = &env.layout;
        assert!(l.walls[l.cell(1, 1) as usize] && l.walls[l.cell(2, 1) as usize]);
        assert!(!l.walls[l.cell(1, 2) as usize] && !l.walls[l.cell(2, 2) as usize]);
        assert_eq!(env.state.balls, [l.cell(4, 1), l.cell(5, 1)]);
        let (x, y) = l.xy(env.state.agent);
        assert_eq!((y, env.state.dir), (2, 2), "agent on row 2 facing west");
        seen[x] += 1;
    }
    // x uniform in {3, …, W−3} = {3, 4, 5}
    assert_eq!(seen[0..3], [0, 0, 0]);
    assert_eq!(seen[6..8], [0, 0]);
    for &c in &seen[3..6] {
        assert!((150..250).contains(&c), "{seen:?}");
    }
}

#[test]
fn curriculum_puts_the_other_ball_in_the_zone_half_the_time() {
    for task_ball in [RED, BLUE] {
        let config = PlacementConfig {
            curriculum: true,
            task: PlacementTask::Ball(task_ball),
            ..Default::default()
        };
        let (mut in_zone, mut deep) = (0, 0);
        let n = 2000;
        for seed in 0..n {
            let env = Placement::new(config, &mut Rng::new(seed));
            let l = &env.layout;
            let home = [l.cell(4, 1), l.cell(5, 1)];
            assert_eq!(
                env.state.balls[task_ball], home[task_ball],
                "the task ball stays at home"
            );
            let other = env.state.balls[1 - task_ball];
            if other != home[1 - task_ball] {
                assert!(
                    other == l.cell(1, 2) || other == l.cell(2, 2),
                    "the other ball goes to (1,2) or (2,2)"
                );
                in_zone += 1;
                deep += (other == l.cell(1, 2)) as i32;
            }
        }
        assert!((850..1150).contains(&in_zone), "{in_zone} of {n}");
        assert!(
            (in_zone / 2 - 100..in_zone / 2 + 100).contains(&deep),
            "x uniform in {{1, 2}}: {deep} of {in_zone}"
        );
    }
    let bad = PlacementConfig {
        curriculum: true,
        task: PlacementTask::Both,
        ..Default::default()
    };
    assert!(bad.validate().is_err());
}

#[test]
fn pick_up_carry_drop_and_balls_block() {
    // Agent at (4,2) facing north, under the red ball.
    let mut env = map("placement task=red\n########\n###.rb.#\n#...^..#\n########\n");
    run(&mut env, &[ACTION_FORWARD]);
    assert_eq!(env.agent(), (4, 2, 3), "a ball blocks movement");
    run(&mut env, &[ACTION_PICKUP]);
    assert_eq!(placement(&env).state.carrying(), Some(RED));
    run(&mut env, &[ACTION_RIGHT, ACTION_FORWARD]);
    assert_eq!(env.agent(), (5, 2, 0));
    run(&mut env, &[ACTION_LEFT, ACTION_PICKUP]);
    assert_eq!(
        placement(&env).state.balls[BLUE],
        placement(&env).layout.cell(5, 1),
        "one ball at a time"
    );
    run(&mut env, &[ACTION_LEFT, ACTION_FORWARD, ACTION_FORWARD]);
    assert_eq!(env.agent(), (3, 2, 2));
    let r = env.step(ACTION_DROP);
    assert_eq!(
        (r.reward, r.terminated, r.skill_success),
        (1.0, true, 1 << RED),
        "red dropped at the entrance is in the goal"
    );
    assert_eq!(r.skill_rewards[..2], [1.0, 0.0]);
}

#[test]
fn sticky_balls_stay_in_the_zone() {
    // Red at the entrance (2,2), the agent east of it facing it.
    let text = "placement task=both sticky=STICKY\n########\n###..b.#\n#.r<...#\n########\n";
    for sticky in [true, false] {
        let mut env = map(&text.replace("STICKY", &sticky.to_string()));
        env.step(ACTION_PICKUP);
        assert_eq!(
            placement(&env).state.carrying().is_some(),
            !sticky,
            "sticky={sticky}"
        );
    }
}

#[test]
fn a_ball_at_the_entrance_blocks_the_deep_cell_for_ever() {
    // Red at the entrance (2,2): no sequence of actions puts blue in the goal. The exact oracle
    // searches every reachable state.
    let env = map("placement task=blue\n########\n###..b.#\n#.r.<..#\n########\n");
    let mut oracle = SkillOracle::new();
    assert_eq!(oracle.chain_cost(&env, &[Skill(BLUE as u8)]), None);
    // Red deep at (1,2): blue can still be placed at the entrance.
    let env = map("placement task=blue\n########\n###..b.#\n#r..<..#\n########\n");
    assert_eq!(
        oracle.chain_cost(&env, &[Skill(BLUE as u8)]),
        Some(9),
        "turn, step, turn, pick up; turn, step, turn, step, drop"
    );
}

#[test]
fn truncation_is_not_termination() {
    let mut env = map("placement task=both max_steps=3\n########\n###.rb.#\n#...<..#\n########\n");
    let rs = run(&mut env, &[ACTION_DONE, ACTION_DONE, ACTION_DONE]);
    assert!(!rs[1].truncated && rs[2].truncated && !rs[2].terminated);
    assert_eq!(env.step_count(), 3);
    // Both balls placed: terminated, reward once.
    let mut env = map("placement task=both\n########\n###....#\n#rb<...#\n########\n");
    let r = env.step(ACTION_DONE);
    assert!(
        r.terminated && !r.truncated && r.reward == 0.0,
        "already both in goal: terminated without new reward"
    );
}

#[test]
fn composite_reward_on_the_step_both_are_in_the_goal() {
    let mut env =
        map("placement task=both carrying=blue\n########\n###....#\n#r.<...#\n########\n");
    let r = env.step(ACTION_DROP);
    assert_eq!((r.reward, r.terminated), (1.0, true));
    assert_eq!(r.skill_success, 1 << BLUE);
}

#[test]
fn observation_layout() {
    let env = map("placement task=red carrying=blue\n########\n###.r..#\n#...<..#\n########\n");
    let mut obs = vec![0u8; env.obs_len()];
    env.write_obs(&mut obs);
    assert_eq!(obs.len(), 8 * 4 + 2);
    assert_eq!(&obs[8..16], &[2, 2, 2, 1, 4, 1, 1, 2]);
    assert_eq!(
        &obs[16..24],
        &[2, 6, 6, 1, 3, 1, 1, 2],
        "zone floor 6, agent 3"
    );
    assert_eq!(obs[32], 2, "direction west");
    assert_eq!(obs[33], 2, "carrying blue");
    assert_eq!(EnvConfig::new(env.task()).obs_len(), obs.len());
}
