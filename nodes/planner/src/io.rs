//! The planner node's only iceoryx2 code.

use agent::RunSetup;
use std::time::Duration;

use anyhow::{Context, Result};
use config::RunConfig;
use messages::{send, Bus, EnvObs, NodeDetail, NodeRecord, Record, ReplayStatus};

use crate::high::HighLevel;
use crate::{order_from_config, Kind, Planner};

pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let env_config = config.env.env_config().map_err(anyhow::Error::msg)?;
    let kind = config.planner.kind;
    let k = config.env.envs;
    let bus = Bus::open(run, "planner").context("opening the bus")?;
    let obs_sub = bus.obs_subscriber()?;
    let cmd_pub = bus.command_publisher(k)?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener("planner")?;
    let wake_executor = bus.wake_notifier("executor")?;
    let chains = config
        .chain_set(&config.planner.chains)
        .map_err(anyhow::Error::msg)?;
    let mut planner = Planner::new(
        kind,
        env_config.task(),
        order_from_config(config.planner.order),
        k,
        messages::part_seed(config.run.seed, bus.origin),
    )
    .with_chains(chains.clone());
    let obs_len = env_config.obs_len();
    let mut high = if kind == Kind::Dqn {
        Some(HighNode::open(&bus, config)?)
    } else {
        None
    };
    let mut commands = Vec::with_capacity(k);
    let mut obs: Vec<EnvObs> = Vec::with_capacity(k);
    let (mut last_tick, mut ticks, mut foreign) = (None, 0u64, 0u64);
    let mut obs_tick: Option<u64> = None;
    let mut beats = nodekit::Heartbeat::new();
    while bus.alive() {
        messages::wait(&listener, config.spin(), Duration::from_millis(100));
        if let Some(h) = high.as_mut() {
            h.receive(&bus, &mut foreign)?;
        }
        let fits = |o: &[EnvObs]| EnvObs::tick_fits(o, k, obs_len);
        if let Some(tick) = messages::receive_newest_valid(
            &obs_sub,
            bus.run_id,
            &mut obs,
            &mut foreign,
            &mut planner.invalid_obs,
            fits,
        )?
        .map(|h| h.tick)
        {
            obs_tick = Some(tick);
        }
        let weights_ok = match high.as_mut() {
            Some(h) => h.weights_ready()?,
            None => true,
        };
        match obs_tick {
            Some(tick) if last_tick != Some(tick) && weights_ok => {
                match high.as_mut() {
                    Some(h) => h.plan(&bus, tick, &obs, &mut commands)?,
                    None => planner.plan(&obs, &mut commands),
                }
                send(
                    &cmd_pub,
                    bus.header(tick, high.as_ref().map_or(0, |h| h.level.policy_version())),
                    &commands,
                )?;
                let _ = wake_executor.notify();
                last_tick = Some(tick);
                ticks += 1;
            }
            _ => {
                let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
                    &cmd_pub,
                );
            }
        }
        if beats.due().is_some() {
            let (s, version, epsilon) = high.as_ref().map_or((Default::default(), 0, 0.0), |h| {
                (h.level.stats, h.level.policy_version(), h.level.epsilon)
            });
            let m = Record::Node(NodeRecord {
                pid: std::process::id(),
                tick: last_tick.unwrap_or(0),
                ticks,
                stale: 0,
                invalid: planner.invalid_obs + high.as_ref().map_or(0, |h| h.bad_weights),
                foreign,
                detail: NodeDetail::Planner {
                    timed_out: s.timed_out as u32,
                    policy_version: version,
                    decisions: s.decisions,
                    random_decisions: s.random_decisions,
                    epsilon: epsilon as f32,
                },
            });
            send(
                &metric_pub,
                bus.header(last_tick.unwrap_or(0), 0),
                &[m.encode()],
            )?;
        }
    }
    Ok(())
}

/// The dqn planner's ports: its weights (the high-level learner's, or a checkpoint), the
/// replay's status (its ε schedule counts the high table's env steps) and its SMDP transitions.
struct HighNode {
    level: HighLevel,
    spec: agent::Spec,
    weights_sub: Option<messages::Sub<f32>>,
    status_sub: Option<messages::Sub<ReplayStatus>>,
    transition_pub: Option<messages::Pub<messages::Transition>>,
    wake_replay: iceoryx2::port::notifier::Notifier<messages::Ipc>,
    high: config::HighSection,
    status: Option<ReplayStatus>,
    weights: Vec<f32>,
    statuses: Vec<ReplayStatus>,
    transitions: Vec<messages::Transition>,
    /// Weights and statuses dropped as malformed.
    bad_weights: u64,
    /// The deterministic mode ([`config::Lockstep`]): plan with the weights the schedule names.
    lockstep: Option<config::Follower<agent::Policy>>,
    wake_learner: iceoryx2::port::notifier::Notifier<messages::Ipc>,
}

impl HighNode {
    fn open(bus: &Bus, config: &RunConfig) -> Result<HighNode> {
        let h = &config.high;
        let spec = config.high_spec().map_err(anyhow::Error::msg)?;
        let actions = config.high_actions().map_err(anyhow::Error::msg)?;
        let mut level = HighLevel::new(
            actions,
            h.gamma,
            config.executor.rho,
            config.executor.skill_step_limit,
            config.env.envs,
            messages::part_seed(config.run.seed, bus.origin),
        );
        level.epsilon = if h.enabled { annealed(h, 0) } else { h.epsilon };
        let from_checkpoint = !config.planner.checkpoint.is_empty();
        level.warmup_random = h.warmup_random && !from_checkpoint;
        let weights_sub = if from_checkpoint {
            let path = std::path::Path::new(&config.planner.checkpoint);
            let (params, meta) = agent::learner::load_policy_with_meta(path, &spec)
                .with_context(|| format!("planner.checkpoint {}", path.display()))?;
            tracing::info!(
                "choosing chains from checkpoint {} (update {})",
                path.display(),
                meta.updates
            );
            level.policy = Some(agent::Policy::new(params, 1));
            None
        } else {
            Some(bus.weights_subscriber(true)?)
        };
        let learning = h.enabled;
        Ok(HighNode {
            level,
            spec,
            weights_sub,
            status_sub: if learning {
                Some(bus.replay_status_subscriber()?)
            } else {
                None
            },
            transition_pub: if learning {
                Some(bus.transition_publisher(config.env.envs)?)
            } else {
                None
            },
            wake_replay: bus.wake_notifier("replay")?,
            lockstep: (config.run.deterministic && learning && !from_checkpoint)
                .then(|| config::Follower::new(config::Lockstep::of(config, true))),
            wake_learner: bus.wake_notifier("high_learner")?,
            high: h.clone(),
            status: None,
            weights: Vec::new(),
            statuses: Vec::new(),
            transitions: Vec::new(),
            bad_weights: 0,
        })
    }

    /// The newest weights and replay status.
    fn receive(&mut self, bus: &Bus, foreign: &mut u64) -> Result<()> {
        if let Some(sub) = &self.weights_sub {
            let n = agent::net::param_count(&self.spec);
            if let Some(version) = messages::receive_newest_valid(
                sub,
                bus.run_id,
                &mut self.weights,
                foreign,
                &mut self.bad_weights,
                |w| w.len() == n,
            )?
            .map(|h| h.policy_version)
            {
                let in_force = self.level.policy_version();
                if self.lockstep.is_some() && version < in_force {
                    tracing::warn!("deterministic mode: the high-level learner restarted (version {version} after {in_force}); planning free-running from here");
                    self.lockstep = None;
                }
                let holding = self.lockstep.is_some() && self.level.policy.is_some();
                if holding {
                    let f = self
                        .lockstep
                        .as_mut()
                        .expect("holding implies the lockstep");
                    if f.wants(version, in_force) {
                        match agent::Params::from_flat(&self.spec, &self.weights) {
                            Ok(p) => f.hold(version, agent::Policy::new(p, version)),
                            Err(_) => self.bad_weights += 1,
                        }
                    }
                } else if version > in_force || self.level.policy.is_none() {
                    match agent::Params::from_flat(&self.spec, &self.weights) {
                        Ok(p) => self.level.policy = Some(agent::Policy::new(p, version)),
                        Err(_) => self.bad_weights += 1,
                    }
                    let sent = self.status.map_or(0, |s| s.high_env_steps);
                    if let Some(f) = self.lockstep.as_mut().filter(|_| version > 1) {
                        // A restarted planner joins the schedule where the learner stands.
                        f.join(version, sent);
                        tracing::warn!("deterministic mode: joined at update {} after {} env steps; from here the run is not identical to another run of its seed", f.acting, f.sent);
                    }
                }
            }
        }
        if let Some(sub) = &self.status_sub {
            if messages::receive_newest_valid(
                sub,
                bus.run_id,
                &mut self.statuses,
                foreign,
                &mut self.bad_weights,
                ReplayStatus::plausible,
            )?
            .is_some()
            {
                self.status = self.statuses.last().copied();
            }
        }
        Ok(())
    }

    /// Whether the weights the deterministic schedule asks for next are in force (always
    /// outside it): takes the held version when its turn comes.
    fn weights_ready(&mut self) -> Result<bool> {
        let Some(f) = self.lockstep.as_mut() else {
            return Ok(true);
        };
        let (taken, ready) = f
            .advance(self.level.policy_version())
            .map_err(|e| anyhow::anyhow!("high level: {e}"))?;
        if taken.is_some() {
            self.level.policy = taken;
            let _ = self.wake_learner.notify();
        }
        Ok(ready)
    }

    /// Plans one tick and sends its SMDP transitions (one sample every tick, empty or not, so
    /// the replay can count ticks it never got).
    fn plan(
        &mut self,
        bus: &Bus,
        tick: u64,
        obs: &[EnvObs],
        commands: &mut Vec<messages::EnvCommand>,
    ) -> Result<()> {
        if let Some(f) = &self.lockstep {
            self.level.epsilon = annealed(&self.high, f.sent);
        } else if let Some(s) = self.status {
            self.level.epsilon = annealed(&self.high, s.high_env_steps);
        }
        self.level.plan(obs, commands, &mut self.transitions);
        if let Some(f) = self.lockstep.as_mut() {
            // Env steps as the replay counts them: each SMDP transition spans its chain's steps.
            f.acted(self.transitions.iter().map(|t| t.steps.max(1) as u64).sum());
        }
        if let Some(p) = &self.transition_pub {
            send(
                p,
                bus.header(tick, self.level.policy_version()),
                &self.transitions,
            )?;
            let _ = self.wake_replay.notify();
        }
        Ok(())
    }
}

/// ε after `env_steps` of high-level experience: `epsilon_start` annealed linearly to
/// `epsilon` over `epsilon_decay_steps`.
pub fn annealed(h: &config::HighSection, env_steps: u64) -> f64 {
    config::anneal(h.epsilon_start, h.epsilon, h.epsilon_decay_steps, env_steps)
}
