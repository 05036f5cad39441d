//! The executor node's only iceoryx2 code: act when the observation and the command of the
//! same tick are both in.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use config::RunConfig;
use messages::{send, Bus, EnvCommand, EnvObs, Metric, C_FOREIGN, C_INVALID, C_STALE, C_TICKS, METRIC_NODE, NODE_EXECUTOR};

use crate::{Backend, Executor};

pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let env_config = config.env.env_config().map_err(anyhow::Error::msg)?;
    let backend = Backend::parse(&config.executor.backend).context("executor.backend")?;
    let k = config.env.envs;
    let bus = Bus::open(run, "executor").context("opening the bus")?;
    let obs_sub = bus.obs_subscriber()?;
    let cmd_sub = bus.command_subscriber()?;
    let action_pub = bus.action_publisher(k)?;
    let transition_pub = bus.transition_publisher(k)?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener("executor")?;
    let wake_env = bus.wake_notifier("env")?;
    let mut exec = Executor::new(backend, env_config, config.executor.rho, config.executor.skill_step_limit, k, config.run.seed);
    let (mut obs, mut obs_tick): (Vec<EnvObs>, Option<u64>) = (Vec::new(), None);
    let (mut cmds, mut cmd_tick): (Vec<EnvCommand>, Option<u64>) = (Vec::new(), None);
    let (mut actions, mut transitions) = (Vec::new(), Vec::new());
    let (mut acted_tick, mut ticks, mut foreign) = (None, 0u64, 0u64);
    let needs_commands = backend == Backend::Oracle;
    let mut last_stats = Instant::now();
    while bus.alive() {
        messages::wait(&listener, Duration::from_millis(100));
        if let Some(t) = messages::receive_newest(&obs_sub, bus.run_id, &mut obs, &mut foreign)? {
            obs_tick = Some(t);
        }
        if let Some(t) = messages::receive_newest(&cmd_sub, bus.run_id, &mut cmds, &mut foreign)? {
            cmd_tick = Some(t);
        }
        // Commands of an older tick never serve a newer observation: wait for this tick's.
        let ready = obs_tick.is_some() && obs_tick != acted_tick && (!needs_commands || cmd_tick == obs_tick);
        if ready {
            if !needs_commands {
                cmds.clear();
            }
            exec.act(&obs, &cmds, &mut actions, &mut transitions);
            let tick = obs_tick.unwrap();
            send(&action_pub, bus.header(tick, 0), &actions)?;
            let _ = wake_env.notify();
            if !transitions.is_empty() {
                send(&transition_pub, bus.header(tick, 0), &transitions)?;
            }
            acted_tick = obs_tick;
            ticks += 1;
        } else {
            let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(&action_pub);
        }
        if last_stats.elapsed() >= Duration::from_secs(1) {
            last_stats = Instant::now();
            let mut m = Metric { kind: METRIC_NODE, node: NODE_EXECUTOR, pid: std::process::id(), tick: acted_tick.unwrap_or(0), ..Default::default() };
            m.counters[C_TICKS] = ticks;
            m.counters[C_STALE] = exec.stats.stale_commands;
            m.counters[C_INVALID] = exec.stats.bad_observations;
            m.counters[C_FOREIGN] = foreign;
            m.steps = exec.stats.timed_out as u32;
            send(&metric_pub, bus.header(m.tick, 0), &[m])?;
        }
    }
    Ok(())
}
