//! The planner node's only iceoryx2 code.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use config::RunConfig;
use messages::{send, Bus, Metric, NODE_PLANNER};

use crate::{order_from_config, Kind, Planner};

pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let env_config = config.env.env_config().map_err(anyhow::Error::msg)?;
    let kind = Kind::parse(&config.planner.kind).context("planner.kind")?;
    let k = config.env.envs;
    let bus = Bus::open(run, "planner").context("opening the bus")?;
    let obs_sub = bus.obs_subscriber()?;
    let cmd_pub = bus.command_publisher(k)?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener("planner")?;
    let wake_executor = bus.wake_notifier("executor")?;
    let chains = config.chain_set(&config.planner.chains).map_err(anyhow::Error::msg)?;
    let mut planner = Planner::new(kind, env_config.task(), order_from_config(config.planner.order), k, config.run.seed).with_chains(chains);
    let mut commands = Vec::with_capacity(k);
    let mut obs = Vec::with_capacity(k);
    let (mut last_tick, mut ticks, mut foreign) = (None, 0u64, 0u64);
    let mut last_stats = Instant::now();
    while bus.alive() {
        messages::wait(&listener, config.spin(), Duration::from_millis(100));
        match messages::receive_newest(&obs_sub, bus.run_id, &mut obs, &mut foreign)?.map(|h| h.tick) {
            Some(tick) if last_tick != Some(tick) => {
                planner.plan(&obs, &mut commands);
                send(&cmd_pub, bus.header(tick, 0), &commands)?;
                let _ = wake_executor.notify();
                last_tick = Some(tick);
                ticks += 1;
            }
            _ => {
                let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(&cmd_pub);
            }
        }
        if last_stats.elapsed() >= Duration::from_secs(1) {
            last_stats = Instant::now();
            let m = Metric::node_counters(NODE_PLANNER, last_tick.unwrap_or(0), [ticks, 0, 0, foreign]);
            send(&metric_pub, bus.header(m.tick, 0), &[m])?;
        }
    }
    Ok(())
}
