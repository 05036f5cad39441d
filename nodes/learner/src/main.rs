//! `sos-learner --run RUN --config FILE`: started by `sos run`; see lib.rs for what it does.

// Small-network training churns allocations; mimalloc measured 1.2–1.8× faster here.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    // `--role high`: the high-level learner (the launcher's `high_learner` node).
    let args: Vec<String> = std::env::args().collect();
    let high = args.windows(2).any(|w| w[0] == "--role" && w[1] == "high");
    let role = if high {
        learner_node::Role::High
    } else {
        learner_node::Role::Skills
    };
    nodekit::node_main(role.node(), |run, config| {
        learner_node::io::run(run, config, role)
    })
}
