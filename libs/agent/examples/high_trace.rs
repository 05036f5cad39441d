// Prints the chains a high-level checkpoint chooses in composite Crafting episodes over the
// exact oracle skills (or, with --skills=DIR, the learned skills of that checkpoint folder), with
// the Q of each action at each choice. ACTIONS is the high level's chain list
// (wood,wood>toolshed,...), in the order of its actions.
//   target/release/examples/high_trace HIGH_DIR TASK ACTIONS [EPISODES] [--skills=ARM_DIR/learner]
mod common;

use agent::eval::chain_ends;
use agent::{Chain, HighActions, Policy};
use sim::oracle::SkillOracle;
use sim::{Domain, Env, EnvConfig, Rng, Task};

fn main() {
    let a = common::args(
        "high_trace HIGH_DIR TASK ACTIONS [EPISODES] [--skills=DIR]",
        &["skills"],
        3,
    );
    let dir = std::path::Path::new(&a[1]);
    let task = Task::parse(Domain::Crafting, &a[2]).unwrap();
    let actions = HighActions::new(
        a[3].split(',')
            .map(|c| Chain::parse(Domain::Crafting, c).unwrap())
            .collect(),
    );
    let labels: Vec<String> = actions
        .chains
        .iter()
        .map(|c| c.label(Domain::Crafting))
        .collect();
    let episodes: usize = a.get(4).and_then(|s| s.parse().ok()).unwrap_or(3);
    let (_, high, _) =
        agent::checkpoint::load_newest_as_saved(dir).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        high.spec.actions,
        actions.len(),
        "the checkpoint's action count"
    );
    let config = EnvConfig::new(task);
    let mut rng = Rng::new(11);
    let mut policy = Policy::new(high.clone(), 0);
    let mut oracle = SkillOracle::new();
    // The learned skills: greedy, from the newest checkpoint of --skills.
    let mut skills = common::option("skills").map(|d| {
        let (_, skills, _) = agent::checkpoint::load_newest_as_saved(std::path::Path::new(&d))
            .unwrap_or_else(|e| panic!("skills: {e}"));
        Policy::new(skills, 0)
    });
    let mut low = Vec::new();
    let mut obs = vec![0u8; config.obs_len()];
    let mut out = Vec::new();
    for e in 0..episodes {
        let mut env = Env::new(&config, &mut rng);
        let (mut ret, mut current, mut n) = (0.0, None::<Chain>, 0u32);
        println!("episode {e}: {}", sim::textmap::print(&env));
        loop {
            env.write_obs(&mut obs);
            if current.is_none() {
                let mut rows = agent::net::Rows::default();
                rows.push(&high.spec, &obs, &Chain::single(0));
                let q = agent::net::q_rows(&high, &rows).unwrap();
                policy
                    .act(&[(&obs, Chain::single(0))], 0.0, &mut rng, &mut out)
                    .unwrap();
                let mut ranked: Vec<(f32, String)> = q
                    .row(0)
                    .iter()
                    .zip(&labels)
                    .map(|(&v, c)| (v, c.clone()))
                    .collect();
                ranked.sort_by(|x, y| y.0.total_cmp(&x.0));
                let top: Vec<String> = ranked
                    .iter()
                    .take(4)
                    .map(|(v, c)| format!("{c} {v:.3}"))
                    .collect();
                let flags = match &env {
                    Env::Crafting(c) => c.flags,
                    _ => 0,
                };
                let chain = actions.chain(out[0] as usize);
                println!(
                    "  step {:>2} flags {flags:014b}: chooses {} | top {}",
                    env.step_count(),
                    chain.label(Domain::Crafting),
                    top.join(", ")
                );
                current = Some(chain);
                n = 0;
            }
            let chain = current.unwrap();
            env.write_obs(&mut obs);
            let action = match skills.as_mut() {
                Some(p) => {
                    p.act(&[(&obs, chain)], 0.0, &mut rng, &mut low).unwrap();
                    low[0]
                }
                None => oracle
                    .act(&env, &chain.to_skills(), &mut rng)
                    .unwrap_or(sim::ACTION_DONE),
            };
            let r = env.step(action);
            ret += r.reward;
            n += 1;
            if chain_ends(
                r.skill_rewards[chain.first() as usize],
                r.done(),
                n,
                0.5,
                50,
            ) {
                current = None;
            }
            if r.done() {
                println!(
                    "  end at step {}: return {ret:.3}, terminated {}",
                    env.step_count(),
                    r.terminated
                );
                break;
            }
        }
    }
}
