// Whether a Crafting checkpoint's second-order skills look ahead (`agent::eval::lookahead`): from
// the start of each composite task, the sketch's first skill g1 runs greedily to its success,
// as the single skill and as the pair g1 → g2; the exact oracle then counts the steps g2 needs
// from where g1 left the agent. The oracle's own first-order g1 and its pair (the optimum of the
// sum) run from the same layouts.
//   cargo run --release -p sos-agent --example crafting_lookahead -- CHECKPOINT_DIR [EPISODES]
// Per task: the mean steps of g1 then g2 for the oracle's pair (optimal), the oracle's single,
// the learned single and the learned pair; the share of the oracle's gain the learned pair gets
// over the learned single; and, over the layouts where the oracle's single is not optimal
// (where looking ahead pays), how often each learned skill reaches the optimum; and on those
// layouts, how often the learned single g2 values where the oracle's pair finishes g1 above where
// the oracle's single does (the pair's hand-over target), and how often the learned pair values
// the states 1, 2 and 4 steps before the oracle pair's g1 succeeded above those as many steps
// before the oracle single's g1 did, and the states where the two oracles' paths part.
use agent::eval::{lookahead, Skills};
use sim::{Domain, EnvConfig, Task};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let dir = std::path::Path::new(&a[1]);
    let episodes: usize = a.get(2).and_then(|s| s.parse().ok()).unwrap_or(200);
    let (newest, p, meta) =
        agent::checkpoint::load_newest_as_saved(dir).unwrap_or_else(|e| panic!("{e}"));
    println!(
        "{} (update {}, {} env steps)",
        newest.display(),
        meta.updates,
        meta.extra["env_steps"]
    );
    println!(
        "{:<8} {:>9} {:>8} {:>8} {:>8} {:>9} | {:>6} {:>8} {:>8} | {:>6} {:>23}",
        "task",
        "pair",
        "oracle 1",
        "single",
        "pair",
        "captured",
        "decide",
        "single",
        "pair",
        "g2",
        "pair ranks, at depth  parted"
    );
    println!(
        "{:<8} {:>9} {:>8} {:>8} {:>8} {:>9} | {:>6} {:>8} {:>8} | {:>6} {:>5} {:>5} {:>5} {:>7}",
        "",
        "(optimum)",
        "",
        "learned",
        "learned",
        "",
        "share",
        "optimal",
        "optimal",
        "ranks",
        1,
        2,
        4,
        ""
    );
    let mut all = Vec::new();
    for task in Task::composite_tasks(Domain::Crafting) {
        let l = lookahead(Skills::Learned(&p), &EnvConfig::new(task), episodes, 11).unwrap();
        println!(
            "{:<8} {:>9.2} {:>8.2} {:>8.2} {:>8.2} {:>9.2} | {:>6.2} {:>8.2} {:>8.2} | {:>6.2} {:>5.2} {:>5.2} {:>5.2} {:>7.2}   ({} layouts; g1 failed: single {}, pair {})",
            task.name(),
            l.optimum,
            l.oracle_single,
            l.single,
            l.pair,
            l.captured(),
            l.decide,
            l.single_optimal,
            l.pair_optimal,
            l.g2_ranked,
            l.pair_ranked[0],
            l.pair_ranked[1],
            l.pair_ranked[2],
            l.parted_ranked,
            l.layouts,
            l.single_failed,
            l.pair_failed
        );
        all.push(l);
    }
    let m = agent::eval::Lookahead::mean_over(&all);
    println!(
        "mean     {:>9.2} {:>8.2} {:>8.2} {:>8.2} {:>9.2} | {:>6.2} {:>8.2} {:>8.2} | {:>6.2} {:>5.2} {:>5.2} {:>5.2} {:>7.2}",
        m.optimum,
        m.oracle_single,
        m.single,
        m.pair,
        m.captured(),
        m.decide,
        m.single_optimal,
        m.pair_optimal,
        m.g2_ranked,
        m.pair_ranked[0],
        m.pair_ranked[1],
        m.pair_ranked[2],
        m.parted_ranked
    );
}
