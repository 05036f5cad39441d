// Evaluates a Crafting skills checkpoint (its network read from the checkpoint's metadata):
// each skill greedy alone on its skill task, and the sketch follower over the 8 composite
// tasks at every order the network takes.
//   target/release/examples/crafting_eval CHECKPOINT_DIR [EPISODES] [--eps=ε]
// (--eps: also each skill alone acting ε-greedy with this ε).
mod common;

use sim::oracle::Order;
use sim::{Domain, EnvConfig, Task};

fn main() {
    let a = common::args(
        "crafting_eval CHECKPOINT_DIR [EPISODES] [--eps=ε]",
        &["eps"],
        1,
    );
    let dir = std::path::Path::new(&a[1]);
    let episodes: usize = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(100);
    let (newest, p, meta) =
        agent::checkpoint::load_newest_as_saved(dir).unwrap_or_else(|e| panic!("{e}"));
    println!(
        "{} (update {}, {} env steps), view {}",
        newest.display(),
        meta.updates,
        meta.extra["env_steps"],
        p.spec.view.name()
    );
    let alone: Vec<String> = Domain::Crafting
        .skill_names()
        .iter()
        .map(|n| {
            format!(
                "{n} {:.2}",
                agent::eval::compose(
                    &p,
                    &EnvConfig::new(Task::parse(Domain::Crafting, n).unwrap()),
                    Order::N(1),
                    episodes,
                    16,
                    7
                )
                .unwrap()
                .success
            )
        })
        .collect();
    println!("alone: {}", alone.join(" "));
    if let Some(eps) = common::option("eps").map(|_| common::opt("eps", 0.0f64)) {
        let line: Vec<String> = Domain::Crafting
            .skill_names()
            .iter()
            .map(|n| format!("{n} {:.2}", alone_with_epsilon(&p, n, eps, episodes)))
            .collect();
        println!("alone, ε = {eps}: {}", line.join(" "));
    }
    for n in 1..=p.spec.max_order as u8 {
        let per: Vec<(String, agent::eval::Composed)> = Task::composite_tasks(Domain::Crafting)
            .into_iter()
            .map(|t| {
                (
                    t.name().to_string(),
                    agent::eval::compose(&p, &EnvConfig::new(t), Order::N(n), episodes, 16, 8)
                        .unwrap(),
                )
            })
            .collect();
        let mean =
            agent::eval::Composed::mean_over(&per.iter().map(|(_, c)| *c).collect::<Vec<_>>());
        let line: Vec<String> = per
            .iter()
            .map(|(t, c)| format!("{t} {:.2}", c.return_mean))
            .collect();
        println!(
            "order {n}: mean return {:.3} success {:.2} | {}",
            mean.return_mean,
            mean.success,
            line.join(" ")
        );
    }
}

/// Success of skill `name` alone over `episodes` episodes, acting ε-greedy (ε = 0: greedy).
fn alone_with_epsilon(p: &agent::Params, name: &str, epsilon: f64, episodes: usize) -> f64 {
    let config = EnvConfig::new(Task::parse(Domain::Crafting, name).unwrap());
    let mut rng = sim::Rng::new(7);
    let mut policy = agent::Policy::new(p.clone(), 0);
    let chain = agent::Chain::single(Domain::Crafting.skill(name).unwrap().0);
    let (mut obs, mut out, mut wins) = (vec![0u8; config.obs_len()], Vec::new(), 0);
    for _ in 0..episodes {
        let mut env = sim::Env::new(&config, &mut rng);
        loop {
            env.write_obs(&mut obs);
            policy
                .act(&[(&obs, chain)], epsilon, &mut rng, &mut out)
                .unwrap();
            let r = env.step(out[0]);
            if r.done() {
                wins += r.terminated as usize;
                break;
            }
        }
    }
    wins as f64 / episodes as f64
}
