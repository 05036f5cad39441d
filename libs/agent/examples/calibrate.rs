#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

// In-process calibration loop (no bus): trains skills on Placement and composes them, to
// measure sample efficiency of the learning settings quickly.
// cargo run --release -p sos-agent --example calibrate -- fo|sos STEPS [relabel_all] [next_state]
// (env: SEED, LR, FREQ, START, HIDDEN). One episode of a checkpoint: examples/trace.rs.

use agent::learner::Item;
use agent::replay::{ReplayConfig, Table};
use agent::{relabel::RewardForm, Chain, Learner, LearnerConfig, Policy, Spec};
use sim::oracle::Order;
use sim::{Domain, Env, EnvConfig, Rng, Task};

#[derive(Clone)]
struct Stored {
    s: Vec<u8>,
    s_next: Vec<u8>,
    action: u8,
    rewards: [f32; 6],
    chain: Chain,
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arm = args.get(1).map(String::as_str).unwrap_or("sos");
    let budget: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300_000);
    let relabel_all = args.iter().any(|a| a == "relabel_all");
    let form = if args.iter().any(|a| a == "next_state") { RewardForm::NextState } else { RewardForm::Paper };
    let seed: u64 = std::env::var("SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(1);
    let lr: f64 = std::env::var("LR").ok().and_then(|s| s.parse().ok()).unwrap_or(1e-4);
    let freq: u64 = std::env::var("FREQ").ok().and_then(|s| s.parse().ok()).unwrap_or(4);
    let learn_start: u64 = std::env::var("START").ok().and_then(|s| s.parse().ok()).unwrap_or(20_000);
    let d = Domain::Placement;
    let red = Task::parse(d, "red").unwrap();
    let blue = Task::parse(d, "blue").unwrap();
    let mut cfg = EnvConfig::new(red);
    if let EnvConfig::Placement(c) = &mut cfg {
        c.curriculum = true;
    }
    let both = EnvConfig::new(Task::parse(d, "both").unwrap());
    let chains: Vec<Chain> = match arm {
        "fo" => vec![Chain::single(0), Chain::single(1)],
        _ => vec![Chain::single(0), Chain::single(1), Chain::new(&[0, 1]).unwrap()],
    };
    let hidden: usize = std::env::var("HIDDEN").ok().and_then(|s| s.parse().ok()).unwrap_or(256);
    let spec = Spec::new(&cfg, 2, 8, hidden).unwrap();
    let mut lc = LearnerConfig { target_update: 4000 / freq, form, ..Default::default() };
    lc.adam.lr = lr;
    let mut learner = Learner::new(spec, lc, seed).unwrap();
    let mut table: Table<Stored> = Table::new(ReplayConfig { capacity: 1_000_000, alpha: 0.5, eps: 1e-6 });
    let k = 16;
    let mut rng = Rng::new(seed);
    let mut envs: Vec<Env> = (0..k).map(|_| Env::new(&cfg, &mut rng)).collect();
    let mut ep_chain = vec![Chain::single(0); k];
    let pick = |env: &mut Env, rng: &mut Rng, chains: &[Chain]| -> Chain {
        let t = if rng.chance(0.5) { red } else { blue };
        env.set_task(t).unwrap();
        env.reset(rng);
        let g = t.sketch()[0].0;
        let ok: Vec<Chain> = chains.iter().copied().filter(|c| c.first() == g && c.skills()[1..].iter().all(|&h| !env.skill_done(sim::Skill(h)))).collect();
        if ok.is_empty() { Chain::single(g) } else { rng.choose(&ok) }
    };
    for i in 0..k {
        ep_chain[i] = pick(&mut envs[i], &mut rng, &chains);
    }
    let mut policy = Policy::new(learner.online(), 0);
    let mut obs = vec![vec![0u8; cfg.obs_len()]; k];
    let mut actions = Vec::new();
    let mut sampled = Vec::new();
    let (mut steps, mut next_eval) = (0u64, 0u64);
    let t0 = std::time::Instant::now();
    let (mut loss_acc, mut nloss) = (0.0, 0);
    while steps < budget {
        for i in 0..k {
            envs[i].write_obs(&mut obs[i]);
        }
        let batch: Vec<(&[u8], Chain)> = (0..k).map(|i| (obs[i].as_slice(), ep_chain[i])).collect();
        policy.act(&batch, if steps < learn_start { 1.0 } else { 0.1 }, &mut rng, &mut actions).unwrap();
        for i in 0..k {
            let r = envs[i].step(actions[i]);
            let mut next = vec![0u8; cfg.obs_len()];
            envs[i].write_obs(&mut next);
            let mut rewards = [0f32; 6];
            for g in 0..6 {
                rewards[g] = r.skill_rewards[g] as f32;
            }
            table.insert(Stored { s: obs[i].clone(), s_next: next, action: actions[i], rewards, chain: ep_chain[i] });
            steps += 1;
            if steps >= learn_start && steps % freq == 0 {
                table.sample(32, 0.4, &mut rng, &mut sampled);
                let items: Vec<Item> = sampled.iter().map(|s| {
                    let t = table.item(s.slot);
                    Item { s: &t.s, s_next: &t.s_next, action: t.action, skill_rewards: t.rewards, chain: t.chain, weight: s.weight, steps: 1 }
                }).collect();
                let st = learner.update(&items, if relabel_all { &chains } else { &[] }).unwrap();
                loss_acc += st.loss;
                nloss += 1;
                let upd: Vec<(usize, u64, f32)> = sampled.iter().zip(&st.td_abs).map(|(s, &td)| (s.slot, s.key, td)).collect();
                for (slot, key, td) in upd {
                    table.update(slot, key, td as f64);
                }
                if learner.updates % 100 == 0 {
                    policy = Policy::new(learner.online(), learner.updates);
                }
            }
            if r.done() {
                ep_chain[i] = pick(&mut envs[i], &mut rng, &chains);
            }
        }
        if steps >= next_eval {
            next_eval += 25_000;
            let p = learner.online();
            let o1 = agent::eval::compose(&p, &both, Order::N(1), 100, 16, 99).unwrap();
            let o2 = agent::eval::compose(&p, &both, Order::N(2), 100, 16, 99).unwrap();
            let mut rc = cfg;
            rc.set_task(red).unwrap();
            let sr = skill_success(&p, &rc);
            rc.set_task(blue).unwrap();
            let sb = skill_success(&p, &rc);
            println!("{:>8} steps {:>6.0}s upd {:>7} loss {:.4} | red {:.2} blue {:.2} | order1 {:.2} order2 {:.2}", steps, t0.elapsed().as_secs_f64(), learner.updates, loss_acc / nloss.max(1) as f64, sr, sb, o1.success, o2.success);
            loss_acc = 0.0;
            nloss = 0;

        }
    }
}

/// A skill task's sketch is the skill itself: composing it measures the skill alone.
fn skill_success(p: &agent::Params, cfg: &EnvConfig) -> f64 {
    agent::eval::compose(p, cfg, Order::N(1), 100, 16, 7).unwrap().success
}

