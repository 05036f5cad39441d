// Prints one composite Placement episode of a checkpoint's greedy policy at order N.
// cargo run --release -p sos-agent --example trace -- CHECKPOINT_DIR ORDER [SEED]
use agent::{Chain, Policy, Spec};
use sim::oracle::Order;
use sim::{Domain, Env, EnvConfig, Rng, Task};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let both = EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap());
    let spec = Spec::new(&both, 2, 8, 256).unwrap();
    let p = agent::learner::load_policy(std::path::Path::new(&a[1]), &spec).unwrap();
    let order: u8 = a[2].parse().unwrap();
    let mut rng = Rng::new(a.get(3).and_then(|s| s.parse().ok()).unwrap_or(5));
    let mut env = Env::new(&both, &mut rng);
    let mut f = sim::oracle::SketchFollower::new(env.task().sketch(), Order::N(order));
    let mut policy = Policy::new(p.clone(), 0);
    let mut obs = vec![0u8; both.obs_len()];
    let (mut chain, mut acts) = (Vec::new(), Vec::new());
    for _ in 0..30 {
        env.write_obs(&mut obs);
        f.chain(&env, &mut chain);
        let c = Chain::new(&chain.iter().map(|g| g.0).collect::<Vec<_>>()).unwrap();
        let mut rows = agent::net::Rows::default();
        rows.push(&p.spec, &obs, &c);
        let q = agent::net::q_rows(&p, &rows).unwrap();
        policy.act(&[(&obs, c)], 0.0, &mut rng, &mut acts).unwrap();
        println!(
            "{}chain {:?} q {:?} -> {}",
            sim::textmap::print(&env),
            c.skills(),
            q.row(0)
                .iter()
                .map(|v| (v * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            acts[0]
        );
        let r = env.step(acts[0]);
        f.observe(&r);
        if r.done() {
            println!("done {:?}", r);
            break;
        }
    }
}
