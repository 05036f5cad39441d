//! `sos-replay --run RUN --config FILE`: started by `sos run`; see lib.rs for what it does.

// Small-network training churns allocations; mimalloc measured 1.2–1.8× faster here.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    nodekit::node_main("replay", replay_node::io::run)
}
