//! The env node's only iceoryx2 code: wait for actions, step, publish.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use config::RunConfig;
use messages::{send, Bus, Metric, NodeDetail, NodeRecord, Record};

use crate::EnvNode;

pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let env_config = config.env.env_config().map_err(anyhow::Error::msg)?;
    let k = config.env.envs;
    let bus = Bus::open(run, "env").context("opening the bus")?;
    let obs_pub = bus.obs_publisher(k)?;
    let metric_pub = bus.metric_publisher()?;
    let actions = bus.action_subscriber()?;
    let listener = bus.wake_listener("env")?;
    let wake = [
        bus.wake_notifier("planner")?,
        bus.wake_notifier("executor")?,
    ];
    let tasks = config.env.tasks().map_err(anyhow::Error::msg)?;
    let tasks = if tasks.len() > 1 { tasks } else { Vec::new() };
    // On a host part of a run split over hosts: its own seed and its own range of episode ids.
    let mut node = EnvNode::with_tasks(
        env_config,
        tasks,
        k,
        messages::part_seed(config.run.seed, bus.origin),
        bus.run_id,
    );
    node.number_episodes_from(messages::first_episode(bus.origin));
    let mut obs = Vec::with_capacity(k);
    let mut publish = |node: &EnvNode| -> Result<()> {
        obs.clear();
        obs.extend((0..node.len()).map(|i| node.observation(i)));
        send(&obs_pub, bus.header(node.tick, 0), &obs)?;
        for w in &wake {
            let _ = w.notify();
        }
        Ok(())
    };
    publish(&node)?;
    let mut published_at = Instant::now();
    let mut tick_us: Vec<u32> = Vec::with_capacity(1 << 16);
    let mut beats = nodekit::Heartbeat::new();
    let mut episodes_ended = 0u64;
    while bus.alive() {
        messages::wait(&listener, config.spin(), Duration::from_millis(100));
        let mut advanced = false;
        while let Some(sample) = actions.receive()? {
            advanced |= node.apply(sample.user_header(), sample.payload());
        }
        let finished: Vec<Metric> = node.take_finished().collect();
        episodes_ended += finished.len() as u64;
        for chunk in finished.chunks(messages::METRICS_PER_SAMPLE) {
            send(&metric_pub, bus.header(node.tick, 0), chunk)?;
        }
        if advanced {
            if tick_us.len() < 1 << 20 {
                tick_us.push(published_at.elapsed().as_micros() as u32);
            }
            publish(&node)?;
            published_at = Instant::now();
        } else {
            // Late joiners receive the newest observation from the history.
            let _ =
                iceoryx2::port::update_connections::UpdateConnections::update_connections(&obs_pub);
        }
        if beats.due().is_some() {
            let (mut tick_p50_us, mut tick_p99_us) = (0, 0);
            if !tick_us.is_empty() {
                tick_us.sort_unstable();
                tick_p50_us = tick_us[tick_us.len() / 2];
                tick_p99_us = tick_us[(tick_us.len() * 99 / 100).min(tick_us.len() - 1)];
                tick_us.clear();
            }
            let d = node.drops;
            // `episodes`: readers compare it with the episode records they got, so nothing lost
            // goes unseen.
            let m = Record::Node(NodeRecord {
                pid: std::process::id(),
                tick: node.tick,
                ticks: node.env_steps,
                stale: d.stale,
                invalid: d.invalid,
                foreign: d.foreign,
                detail: NodeDetail::Env {
                    episodes: episodes_ended,
                    tick_p50_us,
                    tick_p99_us,
                },
            });
            send(&metric_pub, bus.header(node.tick, 0), &[m.encode()])?;
        }
    }
    Ok(())
}
