//! Text maps: every generated layout and mid-episode state round-trips; errors name line and
//! column.

use sim::crafting::{CraftTask, Crafting, CraftingConfig};
use sim::placement::{Placement, PlacementConfig, PlacementTask};
use sim::*;

fn round_trip(env: &Env) {
    let text = textmap::print(env);
    let back = textmap::parse(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert_eq!(textmap::print(&back), text);
    let mut a = vec![0u8; env.obs_len()];
    let mut b = vec![0u8; back.obs_len()];
    env.write_obs(&mut a);
    back.write_obs(&mut b);
    assert_eq!(a, b, "{text}");
    assert_eq!(env.step_count(), back.step_count());
}

#[test]
fn generated_layouts_and_mid_episode_states_round_trip() {
    let mut configs = Vec::new();
    for task in ["red", "blue", "both"] {
        let t = PlacementTask::parse(task).unwrap();
        configs.push(EnvConfig::Placement(PlacementConfig {
            task: t,
            curriculum: task != "both",
            ..Default::default()
        }));
        configs.push(EnvConfig::Placement(PlacementConfig {
            task: t,
            width: 11,
            sticky: false,
            ..Default::default()
        }));
    }
    for name in ["wood", "factory", "plank", "bed", "shears"] {
        let t = CraftTask::parse(name).unwrap();
        configs.push(EnvConfig::Crafting(CraftingConfig {
            task: t,
            ..Default::default()
        }));
        configs.push(EnvConfig::Crafting(CraftingConfig {
            task: t,
            ring: false,
            dist_bonus: true,
            width: 10,
            height: 10,
            max_steps: 80,
        }));
    }
    let mut rng = Rng::new(5);
    for config in &configs {
        for seed in 0..40 {
            let mut env = Env::new(config, &mut Rng::new(seed));
            round_trip(&env);
            for _ in 0..30 {
                if env.step(rng.below(NUM_ACTIONS) as u8).done() {
                    break;
                }
                round_trip(&env);
            }
        }
    }
    let _ = (Placement::new, Crafting::new);
}

#[test]
fn generated_header_is_the_plain_options() {
    let env = Env::new(
        &EnvConfig::new(Task::parse(Domain::Crafting, "bed").unwrap()),
        &mut Rng::new(1),
    );
    assert_eq!(
        textmap::header(&env),
        "crafting task=bed max_steps=50 ring=true dist_bonus=false"
    );
    let env = Env::new(
        &EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap()),
        &mut Rng::new(1),
    );
    assert_eq!(
        textmap::header(&env),
        "placement task=both max_steps=50 sticky=true"
    );
}

#[test]
fn errors_name_line_and_column() {
    let cases = [
        (
            "crafting task=bed\n#####\n#>x.#\n#...#\n#####\n",
            3,
            3,
            "unknown crafting cell 'x'",
        ),
        (
            "crafting task=bed\n#####\n#>..#\n#..#\n#####\n",
            4,
            5,
            "row has 4 cells",
        ),
        (
            "crafting task=bed colour=red\n#####\n#>..#\n#...#\n#####\n",
            1,
            19,
            "unknown crafting option 'colour'",
        ),
        (
            "crafting task=nope\n#####\n#>..#\n#...#\n#####\n",
            1,
            10,
            "unknown crafting task 'nope'",
        ),
        (
            "kitchen task=bed\n#####\n",
            1,
            1,
            "unknown domain 'kitchen'",
        ),
        (
            "placement task=both\n########\n###.rb.#\n#.......\n########\n",
            4,
            8,
            "the border must be wall",
        ),
        (
            "placement task=both\n########\n###.rb.#\n#.<..>.#\n########\n",
            4,
            6,
            "a second agent",
        ),
        (
            "placement task=both\n########\n###.r..#\n#..<...#\n########\n",
            2,
            1,
            "no blue ball",
        ),
        (
            "placement task=both max_steps=x\n########\n###.rb.#\n#..<...#\n########\n",
            1,
            21,
            "expected a whole number",
        ),
        (
            "placement task=both\n########\n###.rw.#\n#..<...#\n########\n",
            3,
            6,
            "unknown placement cell 'w'",
        ),
        (
            "crafting task=bed\n#####\n#...#\n#...#\n#####\n",
            2,
            1,
            "no agent",
        ),
        (
            "crafting task=bed\n#####\n>...#\n#...#\n#####\n",
            3,
            1,
            "the agent stands on the border",
        ),
        (
            "placement task=both max_steps=10 step=10\n########\n###.rb.#\n#..<...#\n########\n",
            1,
            1,
            "past the episode's end",
        ),
    ];
    // Sides beyond 64 cells (a 300 × 4 Placement map grew the oracle to 8.5 GB; 2000 × 2000
    // wraps the u16 cell index).
    let wide = format!(
        "placement task=both\n{w}\n#>rb{d}#\n#{e}#\n{w}\n",
        w = "#".repeat(300),
        d = ".".repeat(295),
        e = ".".repeat(298)
    );
    let e = textmap::parse(&wide).unwrap_err();
    assert!(
        e.message.contains("at most 64×64") && e.message.contains("300×4"),
        "{e}"
    );
    for (text, line, column, what) in cases {
        let e = textmap::parse(text).expect_err(text);
        assert_eq!((e.line, e.column), (line, column), "{e} for\n{text}");
        assert!(e.message.contains(what), "{e}");
    }
}

#[test]
fn observations_rebuild_the_state() {
    for task in ["both", "red"] {
        let config = EnvConfig::new(Task::parse(Domain::Placement, task).unwrap());
        let mut env = Env::new(&config, &mut Rng::new(3));
        let mut rng = Rng::new(4);
        for _ in 0..40 {
            let mut obs = vec![0u8; env.obs_len()];
            env.write_obs(&mut obs);
            let back =
                Env::from_observation(&config, &obs, env.step_count(), env.under_agent()).unwrap();
            assert_eq!(back, env);
            if env.step(rng.below(NUM_ACTIONS) as u8).done() {
                break;
            }
        }
    }
    let config = EnvConfig::new(Task::parse(Domain::Crafting, "bed").unwrap());
    let mut env = Env::new(&config, &mut Rng::new(3));
    let mut rng = Rng::new(4);
    for _ in 0..50 {
        let mut obs = vec![0u8; env.obs_len()];
        env.write_obs(&mut obs);
        let back =
            Env::from_observation(&config, &obs, env.step_count(), env.under_agent()).unwrap();
        assert_eq!(textmap::print(&back), textmap::print(&env));
        if env.step(rng.below(NUM_ACTIONS) as u8).done() {
            break;
        }
    }
    assert!(Env::from_observation(&config, &[0u8; 3], 0, 1).is_err());
}
