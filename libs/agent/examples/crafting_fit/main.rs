// Can the skills' network hold the look-ahead at all? A probe for `crafting_lookahead`'s
// finding that learned pairs value where g1 ends right but choose their g1 target little better
// than chance where the paths part. The same network as a Crafting checkpoint (its spec: view,
// widths, chain slots), freshly initialised, is fitted by regression (`Learner::regress`: the
// learner's own Adam, forward and backward, on the squared error), not by TD, to the exact
// optimal values of the 8 composite tasks' first pairs g1 → g2:
//   ψ*(s, a, g1 → g2) = γ^(1 + steps the chain still needs after a)
// (γ^(1 + steps of g2) when a finishes g1; 0 when the chain becomes impossible), and the single
// g1's likewise (the look-ahead measure runs it beside the pair), on states
// drawn along the exact oracle's single and pair paths and random walks from each task's start
// (POOL of them, 100k unless set, drawn before training: the exact values cost more than an
// update; BATCH states a batch, a pair row and a single row each). Every few thousand updates it runs
// `agent::eval::lookahead` over the fitted pairs, as `crafting_lookahead` does over a learned
// checkpoint: if the fit reaches the optimum where looking ahead pays, the network can hold the
// look-ahead and the TD signal is what falls short; if not, the encoder is.
//   cargo run --release -p sos-agent --example crafting_fit -- CHECKPOINT_DIR|new [UPDATES] [EVERY]
// (env: SEED, BATCH (32), LR (1e-4), LR_END (the step size at the last update, reached
// linearly; LR unless set), GAMMA (0.9), POOL (100000), LAYOUTS (300 a task at each report),
// PAIR_PATHS (0: the pool leaves out the oracle pair's paths), HIDDEN and EMBED (the
// checkpoint's widths unless set), CONTEXT (the context encoder's channels, the checkpoint's
// unless set), NEAREST (1: the context encoder reads per kind only the nearest objects), OBJECTS
// (the skills' network's object set encoder's units, `learner.objects`; the checkpoint's unless set;
// OBJECT_LAYERS its layers per object; POSITIONS=0 leaves out the per-position encodings; LOCAL=1
// lets it read the 3 × 3 cells around the agent, `learner.object_local`), STEPS
// (1: the targets are 1 − T/20 for ψ* = γ^T, linear in the steps T), NET (objects: the set
// encoder over the observation's objects of objects.rs instead, OBJ_HIDDEN wide, 128 unless set;
// OBJ_NEAREST=0 leaves out its features of the steps to each kind's nearest object, OBJ_LAYERS=1
// pools the objects' first layer directly), TD (1: one-step
// TD targets from a copy of the network instead of the exact values; TD_SYNC updates between copies)).
use agent::adam::AdamConfig;
use agent::eval::{lookahead, ChainValues, Skills};
use agent::fit::{draw_state, first_pairs, optimal_values};
use agent::spec::NUM_ACTIONS;
use agent::{Chain, Learner, LearnerConfig};
use sim::oracle::SkillOracle;
use sim::{Domain, EnvConfig, Rng, Task};

#[path = "../common/mod.rs"]
mod common;
mod objects;
use common::env;

/// Where an action leads from a pool state (TD=1): g1 finished there, with the exact value
/// V*(s', g2) of the next skill; the episode ended; or a state that goes on.
enum Successor {
    Finished(f32),
    Ended,
    Goes(Vec<u8>),
}

/// The copy of the network the TD targets are taken from.
enum Target {
    Plain(agent::Policy),
    Objects(objects::ObjectNet),
}

impl Target {
    /// The greedy value max_a ψ(s, a, c) of each row.
    fn values(&mut self, rows: &[(&[u8], Chain)]) -> Vec<f32> {
        match self {
            Target::Plain(p) => p.values(rows).unwrap(),
            Target::Objects(net) => net.q_values(rows).unwrap().chunks(NUM_ACTIONS).map(agent::net::max).collect(),
        }
    }
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let dir = std::path::Path::new(a.get(1).expect("usage: crafting_fit CHECKPOINT_DIR|new [UPDATES] [EVERY]"));
    let updates: usize = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(50_000);
    let every: usize = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(10_000);
    let (batch, lr, gamma, layouts) = (env("BATCH", 32usize), env("LR", 1e-4), env("GAMMA", 0.9), env("LAYOUTS", 300usize));
    // `new`: the quick config's skills network (configs/crafting.toml: the egocentric view with
    // the sector counts, two chain slots, hidden 256, embed 8), with no checkpoint to read.
    let mut spec = if dir.as_os_str() == "new" {
        let wood = EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap());
        agent::Spec::new(&wood, 2, 8, 256).unwrap().with_view(agent::View::EgocentricSectors)
    } else {
        agent::checkpoint::load_newest_as_saved(dir).unwrap_or_else(|e| panic!("{e}")).1.spec
    };
    (spec.hidden, spec.embed) = (env("HIDDEN", spec.hidden), env("EMBED", spec.embed));
    let spec = spec
        .with_context(env("CONTEXT", spec.context))
        .with_context_nearest(env("NEAREST", spec.context_nearest as u8) == 1)
        .with_objects(env("OBJECTS", spec.objects))
        .with_object_layers(env("OBJECT_LAYERS", spec.object_layers))
        .with_positions(env("POSITIONS", spec.positions as u8) == 1)
        .with_object_local(env("LOCAL", spec.object_local as u8) == 1);
    let seed = env("SEED", 1u64);
    let config = LearnerConfig { adam: AdamConfig { lr, ..Default::default() }, ..Default::default() };
    let mut learner = Learner::new(spec, config, seed).unwrap();
    // NET=objects: the set encoder of `objects.rs` (hidden OBJ_HIDDEN, 128 unless set; OBJ_NEAREST=0
    // without the steps to each kind's nearest object) in place of the skills' network, on the
    // same states and targets.
    let mut objects = (std::env::var("NET").as_deref() == Ok("objects"))
        .then(|| objects::ObjectNet::new(spec, env("OBJ_HIDDEN", 128usize), env("OBJ_NEAREST", 1) == 1, env("OBJ_LAYERS", 2usize), seed));
    if let Some(net) = &objects {
        println!("the network: the object set encoder, {} parameters (not the skills' network the next line names)", net.parameters());
    }
    let tasks = first_pairs();
    println!(
        "fitting ψ* of the first pairs of {} tasks on {}'s network, hidden {} embed {} context {}{} objects {}×{}{} ({} updates of {batch}, lr {lr} to {}, γ {gamma})",
        tasks.len(),
        dir.display(),
        spec.hidden,
        spec.embed,
        spec.context,
        if spec.context_nearest { " (nearest)" } else { "" },
        spec.objects,
        spec.object_layers,
        match (spec.positions, spec.object_local) {
            (true, false) => "",
            (true, true) => ", the cells around the agent",
            (false, false) => ", no per-position encodings",
            (false, true) => ", no per-position encodings, the cells around the agent",
        },
        updates,
        env("LR_END", lr)
    );
    let mut rng = Rng::new(seed + 1000);
    let (mut oracle, mut walker) = (SkillOracle::new(), SkillOracle::new());
    let mut obs = vec![0u8; tasks[0].0.obs_len()];
    let mut targets = Vec::with_capacity(2 * batch * spec.actions);
    let started = std::time::Instant::now();
    let (mut loss_sum, mut losses) = (0.0, 0usize);
    // The states and their exact values: POOL of them drawn first (the oracle's values cost more
    // than an update), each batch drawn from the pool.
    let pool_size = env("POOL", 100_000usize);
    // PAIR_PATHS=0: no states along the oracle pair's path, only its single's and random walks
    // (what a behaviour that never looks ahead would cover).
    let pair_paths = env("PAIR_PATHS", 1) == 1;
    // STEPS=1: fit 1 − T/20 instead of ψ* = γ^T (T: the steps the chain needs), a target linear in
    // the steps with the same greedy actions: whether the network's precision, not what it can
    // relate, holds the look-ahead back (two targets' values differ by γ^9·(1 − γ) ≈ 0.04, their
    // steps by 1, 0.05 here).
    let steps_targets = env("STEPS", 0) == 1;
    // TD=1: the targets are not the exact values but one-step TD targets from a copy of the network
    // being fitted, taken again every TD_SYNC updates (2000 unless set), on the same states:
    //   pair g1 → g2:  γ·V*(s', g2) where a finishes g1 (the hand-over, exact: the next skill's
    //                  values are what the learned pairs already rank right), 0 where the episode
    //                  ends, else γ·max_a' ψ_target(s', a', g1 → g2);
    //   single g1:     γ where a finishes g1, 0 where the episode ends, else γ·max_a' ψ_target(s', a', g1).
    // The fixed point is the exact values: does bootstrapping carry the look-ahead back through
    // the pair as far as the exact targets do, with this network?
    let td = env("TD", 0) == 1;
    let td_sync = env("TD_SYNC", 2000usize).max(1);
    let mut successors: Vec<[Successor; NUM_ACTIONS]> = Vec::new();
    let mut pool: Vec<(Vec<u8>, [Chain; 2], Vec<f32>)> = Vec::with_capacity(pool_size);
    while pool.len() < pool_size {
        let Some((t, e)) = draw_state(&tasks, pair_paths, spec.actions, &mut rng, &mut walker) else { continue };
        let (_, g1, g2) = &tasks[t];
        e.write_obs(&mut obs);
        let mut values = optimal_values(&e, *g1, Some(*g2), spec.actions, gamma, &mut oracle);
        values.extend(optimal_values(&e, *g1, None, spec.actions, gamma, &mut oracle));
        if steps_targets {
            // 1 − T/20 for ψ* = γ^T (T at most 20; an impossible chain is T = 20): linear in the
            // steps, and greedy on it is greedy on ψ*.
            for v in &mut values {
                let t = if *v > 0.0 { ((*v as f64).ln() / gamma.ln()).min(20.0) } else { 20.0 };
                *v = (1.0 - t / 20.0) as f32;
            }
        }
        if td {
            successors.push(std::array::from_fn(|a| {
                let mut next = e.clone();
                let r = next.step(a as u8);
                if r.skill_success & (1 << g1.0) != 0 {
                    Successor::Finished(oracle.chain_cost(&next, &[*g2]).map_or(0.0, |c| gamma.powi(c as i32) as f32))
                } else if r.done() {
                    Successor::Ended
                } else {
                    let mut o = vec![0u8; obs.len()];
                    next.write_obs(&mut o);
                    Successor::Goes(o)
                }
            }));
        }
        pool.push((obs.clone(), [Chain::new(&[g1.0, g2.0]).unwrap(), Chain::single(g1.0)], values));
        if pool.len() % 20_000 == 0 {
            println!("  {} states with their exact values ({:.0} s)", pool.len(), started.elapsed().as_secs_f64());
        }
    }
    let mut items: Vec<(&[u8], &[Chain])> = Vec::with_capacity(batch);
    let mut target_net: Option<Target> = None;
    // LR_END: the step size goes linearly from LR to LR_END over the updates (LR_END = LR: constant).
    let lr_end = env("LR_END", lr);
    for update in 1..=updates {
        learner.adam.config.lr = lr + (lr_end - lr) * (update - 1) as f64 / updates.max(1) as f64;
        items.clear();
        targets.clear();
        let mut drawn = Vec::with_capacity(batch);
        for _ in 0..batch {
            let i = rng.below(pool.len());
            let (obs, chains, values) = &pool[i];
            items.push((obs, chains));
            if !td {
                targets.extend_from_slice(values);
            }
            drawn.push(i);
        }
        if td {
            if (update - 1) % td_sync == 0 {
                target_net = Some(match &objects {
                    Some(net) => Target::Objects(net.snapshot()),
                    None => Target::Plain(agent::Policy::new(learner.online(), 0)),
                });
            }
            let target = target_net.as_mut().expect("taken at the first update");
            // Every successor that goes on, under both chains.
            let mut rows: Vec<(&[u8], Chain)> = Vec::new();
            for (&i, (_, chains)) in drawn.iter().zip(&items) {
                for succ in &successors[i] {
                    if let Successor::Goes(o) = succ {
                        rows.extend(chains.iter().map(|&c| (&o[..], c)));
                    }
                }
            }
            let v = target.values(&rows);
            let mut v = v.into_iter();
            for &i in &drawn {
                let mut pair = [0f32; NUM_ACTIONS];
                let mut single = [0f32; NUM_ACTIONS];
                for (a, succ) in successors[i].iter().enumerate() {
                    let g = gamma as f32;
                    (pair[a], single[a]) = match succ {
                        Successor::Finished(handover) => (g * handover, g),
                        Successor::Ended => (0.0, 0.0),
                        Successor::Goes(_) => (g * v.next().unwrap(), g * v.next().unwrap()),
                    };
                }
                targets.extend_from_slice(&pair);
                targets.extend_from_slice(&single);
            }
        }
        loss_sum += match objects.as_mut() {
            Some(net) => {
                let rows: Vec<(&[u8], Chain)> = items.iter().flat_map(|&(obs, chains)| chains.iter().map(move |&c| (obs, c))).collect();
                net.regress(&rows, &targets, learner.adam.config.lr)
            }
            None => learner.regress(&items, &targets).unwrap(),
        };
        losses += 1;
        if update % every == 0 || update == updates {
            let fitted = learner.online();
            let mut parted = Vec::new();
            let mut line = String::new();
            for (config, _, _) in &tasks {
                let l = match &objects {
                    Some(net) => agent::eval::lookahead_values(net, config, layouts, 11).unwrap(),
                    None => lookahead(Skills::Learned(&fitted), config, layouts, 11).unwrap(),
                };
                line += &format!(" {} {:.2}/{:.2}", config.task().name(), l.pair_optimal, l.parted_ranked);
                parted.push(l);
            }
            let m = agent::eval::Lookahead::mean_over(&parted);
            println!(
                "{update:>7} updates ({:.0} s): mse {:.5}; steps of g1 then g2: fitted single {:.2}, fitted pair {:.2} (oracle single {:.2}, optimum {:.2}; captured {:.2}); the fitted pair optimal {:.2}, ranks where the paths part {:.2}, at depth 1/2/4 {:.2}/{:.2}/{:.2}, g1 unfinished by the pair {}, by the single {} ({} layouts) |{line}",
                started.elapsed().as_secs_f64(),
                loss_sum / losses.max(1) as f64,
                m.single,
                m.pair,
                m.oracle_single,
                m.optimum,
                m.captured(),
                m.pair_optimal,
                m.parted_ranked,
                m.pair_ranked[0],
                m.pair_ranked[1],
                m.pair_ranked[2],
                m.pair_failed,
                m.single_failed,
                m.layouts
            );
            (loss_sum, losses) = (0.0, 0);
        }
    }
}
