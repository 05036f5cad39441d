// The quick Placement config's SOS arm in one deterministic process (`inprocess::skills`, as the
// learning test trains it) over several seeds, two at a time: each skill greedy alone and the
// composite task at order 2, to tell how often a seed's skills fail to learn.
//   cargo run --release -p sos-inprocess --example placement_seeds -- FIRST_SEED LAST_SEED [BUDGET]
use agent::Chain;
use inprocess::skills::{train, LocalConfig};
use sim::oracle::Order;
use sim::{Domain, EnvConfig, Task};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (first, last): (u64, u64) = (a[1].parse().unwrap(), a[2].parse().unwrap());
    let budget: u64 = a.get(3).and_then(|s| s.parse().ok()).unwrap_or(400_000);
    let seeds: Vec<u64> = (first..=last).collect();
    for pair in seeds.chunks(2) {
        std::thread::scope(|s| {
            let runs: Vec<_> = pair
                .iter()
                .map(|&seed| {
                    s.spawn(move || {
                        let sos = LocalConfig::placement(
                            vec![
                                Chain::single(0),
                                Chain::single(1),
                                Chain::new(&[0, 1]).unwrap(),
                            ],
                            seed,
                            budget,
                        )
                        .unwrap();
                        let net = train(&sos, |_, _| {}).unwrap().online();
                        let alone = |name: &str| {
                            agent::eval::compose(
                                &net,
                                &EnvConfig::new(Task::parse(Domain::Placement, name).unwrap()),
                                Order::N(1),
                                200,
                                16,
                                6,
                            )
                            .unwrap()
                            .success
                        };
                        let both = agent::eval::compose(
                            &net,
                            &EnvConfig::new(Task::parse(Domain::Placement, "both").unwrap()),
                            Order::N(2),
                            200,
                            16,
                            5,
                        )
                        .unwrap()
                        .success;
                        (seed, alone("red"), alone("blue"), both)
                    })
                })
                .collect();
            for r in runs {
                let (seed, red, blue, both) = r.join().unwrap();
                println!("seed {seed}: red alone {red:.2}, blue alone {blue:.2}, both at order 2 {both:.2} ({budget} env steps)");
            }
        });
    }
}
