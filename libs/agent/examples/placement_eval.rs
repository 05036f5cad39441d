// Evaluates Placement skills checkpoints: each skill greedy alone on its skill task, and the
// sketch follower on the composite task (both balls into the zone) at orders 1 and 2, 200
// episodes each.
//   cargo run --release -p sos-agent --example placement_eval -- CHECKPOINT_DIR...
use sim::oracle::Order;
use sim::{Domain, EnvConfig, Task};
fn main() {
    for dir in std::env::args().skip(1) {
        let (_, p, meta) =
            agent::checkpoint::load_newest_as_saved(std::path::Path::new(&dir)).unwrap();
        let mut line = format!("{dir} (update {}):", meta.updates);
        for n in ["red", "blue"] {
            let c = agent::eval::compose(
                &p,
                &EnvConfig::new(Task::parse(Domain::Placement, n).unwrap()),
                Order::N(1),
                200,
                16,
                7,
            )
            .unwrap();
            line += &format!(" {n} alone {:.2}", c.success);
        }
        for o in [1u8, 2] {
            let c = agent::eval::compose(
                &p,
                &EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap()),
                Order::N(o),
                200,
                16,
                7,
            )
            .unwrap();
            line += &format!(" both order {o} {:.2}", c.success);
        }
        println!("{line}");
    }
}
