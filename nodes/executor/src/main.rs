//! `sos-executor --run RUN --config FILE`: started by `sos run`; see lib.rs for what it does.

fn main() -> std::process::ExitCode {
    nodekit::node_main("executor", executor_node::io::run)
}
