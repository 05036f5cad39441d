#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use agent::learner::Item;
use agent::{Chain, Learner, LearnerConfig, Spec};
use sim::{Domain, EnvConfig, Task};
fn main() {
    let cfg = EnvConfig::new(Task::parse(Domain::Placement, "red").unwrap());
    let spec = Spec::new(&cfg, 2, 8, 256).unwrap();
    let mut l = Learner::new(spec, LearnerConfig::default(), 1).unwrap();
    let obs = vec![1u8; 34];
    let items: Vec<Item> = (0..32).map(|i| Item { s: &obs, s_next: &obs, action: (i % 7) as u8, skill_rewards: [0.0; 6], chain: Chain::single(0), weight: 1.0 }).collect();
    for _ in 0..20 { l.update(&items, &[]).unwrap(); }
    let t = std::time::Instant::now();
    for _ in 0..200 { l.update(&items, &[]).unwrap(); }
    println!("update: {:.3} ms", t.elapsed().as_secs_f64() * 1000.0 / 200.0);
    let p = l.online();
    let mut rows = agent::net::Rows::default();
    for _ in 0..16 { rows.push(&spec, &obs, &Chain::single(0)); }
    let t = std::time::Instant::now();
    for _ in 0..200 { agent::net::q_rows(&p, &rows).unwrap(); }
    println!("act16: {:.3} ms", t.elapsed().as_secs_f64() * 1000.0 / 200.0);
}
#[allow(dead_code)]
fn parts() {}
