//! The executor node's only iceoryx2 code: act when the observation and the command of the
//! same tick are both in (and, when a learner runs, while the replay's rate limiter accepts
//! inserts); take the newest weights whenever they arrive.

use agent::RunSetup;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use config::RunConfig;
use messages::{send, Bus, EnvCommand, EnvObs, NodeDetail, NodeRecord, Record, ReplayStatus};

use crate::{Backend, Executor};

/// How long ago the replay's word may have last changed before the executor stops acting (the
/// replay, or the link to its host, may be gone: its transitions would be lost). Measured by
/// this host's clock when each new word arrives, never by the replay's: across hosts the two
/// clocks need not agree.
const STATUS_FRESH: Duration = Duration::from_secs(1);

pub fn run(run: &str, config: &RunConfig) -> Result<()> {
    let env_config = config.env.env_config().map_err(anyhow::Error::msg)?;
    let backend = config.executor.backend;
    let k = config.env.envs;
    let bus = Bus::open(run, "executor").context("opening the bus")?;
    let obs_sub = bus.obs_subscriber()?;
    let cmd_sub = bus.command_subscriber()?;
    let action_pub = bus.action_publisher(k)?;
    let transition_pub = bus.transition_publisher(k)?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener("executor")?;
    let wake_env = bus.wake_notifier("env")?;
    let wake_replay = bus.wake_notifier("replay")?;
    let wake_learner = bus.wake_notifier("learner")?;
    let mut exec = Executor::new(
        backend,
        env_config,
        config.executor.rho,
        config.executor.skill_step_limit,
        k,
        messages::part_seed(config.run.seed, bus.origin),
    );
    exec.epsilon = config.executor.epsilon;
    exec.warmup_random = config.executor.warmup_random && config.executor.checkpoint.is_empty();
    let spec = config.skills_spec().map_err(anyhow::Error::msg)?;
    let weights_sub = if backend == Backend::Learned && config.executor.checkpoint.is_empty() {
        Some(bus.weights_subscriber(false)?)
    } else {
        None
    };
    if backend == Backend::Learned && !config.executor.checkpoint.is_empty() {
        let path = std::path::Path::new(&config.executor.checkpoint);
        let (params, meta) = agent::learner::load_policy_with_meta(path, &spec)
            .with_context(|| format!("executor.checkpoint {}", path.display()))?;
        tracing::info!(
            "acting from checkpoint {} (update {})",
            path.display(),
            meta.updates
        );
        exec.policy = Some(agent::Policy::new(params, 1));
    }
    // With a learner of either level the replay's rate limiter paces the actors; only the
    // skills' learner takes the executor's transitions.
    let status_sub = if config.learning() {
        Some(bus.replay_status_subscriber()?)
    } else {
        None
    };
    let sends_transitions = config.learner.enabled;
    // The deterministic mode ([`config::Lockstep`]): act with the weights the schedule names.
    let mut lockstep: Option<config::Follower<agent::Policy>> = (config.run.deterministic
        && weights_sub.is_some())
    .then(|| config::Follower::new(config::Lockstep::of(config, false)));
    let mut status: Option<ReplayStatus> = None;
    // When the replay's word last changed here (None until a second word: the first one a new
    // subscriber gets is the stream's history, which a dead replay leaves behind).
    let mut status_changed: Option<Instant> = None;
    let mut statuses = Vec::new();
    let mut weights = Vec::new();
    // Samples dropped as malformed before they could hide a good one of the same stream.
    let (mut bad_weights, mut bad_samples, mut held_us) = (0u64, 0u64, 0u64);
    // Since when a tick ready to act on has waited (None: it has not).
    let mut held_since: Option<Instant> = None;
    let (obs_len, skills) = (env_config.obs_len(), env_config.domain().num_skills());
    let weights_len = agent::net::param_count(&spec);
    let (mut obs, mut obs_tick): (Vec<EnvObs>, Option<u64>) = (Vec::new(), None);
    let (mut cmds, mut cmd_tick): (Vec<EnvCommand>, Option<u64>) = (Vec::new(), None);
    let (mut actions, mut transitions) = (Vec::new(), Vec::new());
    let (mut acted_tick, mut ticks, mut foreign) = (None, 0u64, 0u64);
    let needs_commands = backend != Backend::Random;
    let mut beats = nodekit::Heartbeat::new();
    let send_heartbeat =
        |exec: &Executor, acted_tick: Option<u64>, ticks, bad, foreign, held_us| {
            send(
                &metric_pub,
                bus.header(acted_tick.unwrap_or(0), 0),
                &[heartbeat(exec, acted_tick, ticks, bad, foreign, held_us).encode()],
            )
        };
    while bus.alive() {
        messages::wait(&listener, config.spin(), Duration::from_millis(100));
        let fits = |o: &[EnvObs]| EnvObs::tick_fits(o, k, obs_len);
        if let Some(t) = messages::receive_newest_valid(
            &obs_sub,
            bus.run_id,
            &mut obs,
            &mut foreign,
            &mut bad_samples,
            fits,
        )?
        .map(|h| h.tick)
        {
            obs_tick = Some(t);
        }
        let fits = |c: &[EnvCommand]| EnvCommand::tick_fits(c, k, skills);
        if let Some(t) = messages::receive_newest_valid(
            &cmd_sub,
            bus.run_id,
            &mut cmds,
            &mut foreign,
            &mut bad_samples,
            fits,
        )?
        .map(|h| h.tick)
        {
            cmd_tick = Some(t);
        }
        if let Some(sub) = &weights_sub {
            let fits = |w: &[f32]| w.len() == weights_len;
            if let Some(version) = messages::receive_newest_valid(
                sub,
                bus.run_id,
                &mut weights,
                &mut foreign,
                &mut bad_weights,
                fits,
            )?
            .map(|h| h.policy_version)
            {
                let in_force = exec.policy_version();
                if lockstep.is_some() && version < in_force {
                    // A restarted learner: its schedule no longer meets this one's.
                    tracing::warn!("deterministic mode: the learner restarted (version {version} after {in_force}); acting free-running from here");
                    lockstep = None;
                }
                let holding = lockstep.is_some() && exec.policy.is_some();
                if holding {
                    let f = lockstep.as_mut().expect("holding implies the lockstep");
                    if f.wants(version, in_force) {
                        match agent::Params::from_flat(&spec, &weights) {
                            Ok(p) => f.hold(version, agent::Policy::new(p, version)),
                            Err(_) => bad_weights += 1,
                        }
                    }
                } else if version > in_force || exec.policy.is_none() {
                    match agent::Params::from_flat(&spec, &weights) {
                        Ok(p) => exec.policy = Some(agent::Policy::new(p, version)),
                        Err(_) => bad_weights += 1,
                    }
                    if let Some(f) = lockstep.as_mut().filter(|_| version > 1) {
                        // A restarted executor joins the schedule where the learner stands:
                        // the run goes on, no longer identical to another of its seed.
                        f.join(version, status.map_or(0, |s| s.inserts));
                        tracing::warn!("deterministic mode: joined at update {} after {} env steps; from here the run is not identical to another run of its seed", f.acting, f.sent);
                    }
                }
            }
        }
        if let Some(sub) = &status_sub {
            if messages::receive_newest_valid(
                sub,
                bus.run_id,
                &mut statuses,
                &mut foreign,
                &mut bad_samples,
                ReplayStatus::plausible,
            )?
            .is_some()
            {
                let new = statuses.last().copied();
                if lockstep.is_some()
                    && status
                        .zip(new)
                        .is_some_and(|(old, new)| new.inserts < old.inserts)
                {
                    tracing::warn!("deterministic mode: the replay restarted from a snapshot; acting free-running from here");
                    lockstep = None;
                }
                if status.is_some() && new != status {
                    status_changed = Some(Instant::now());
                }
                status = new;
            }
        }
        // With a learner, act only while the replay takes inserts (its rate limiter) and is alive
        // (it republishes its word, with its own time in it, at least every 200 ms). In the
        // deterministic mode the weights pace the actors instead.
        let replay_ok = status_sub.is_none()
            || ((lockstep.is_some() || status.is_some_and(|s| s.accepting != 0))
                && status_changed.is_some_and(|t| t.elapsed() < STATUS_FRESH));
        let weights_ok = match lockstep.as_mut() {
            None => true,
            Some(f) => {
                let (taken, ready) = f
                    .advance(exec.policy_version())
                    .map_err(anyhow::Error::msg)?;
                if taken.is_some() {
                    exec.policy = taken;
                    // The learner publishes the next version once it sees this one acted with.
                    let _ = wake_learner.notify();
                }
                ready
            }
        };
        // Commands of an older tick never serve a newer observation: wait for this tick's.
        let ready = obs_tick.is_some()
            && obs_tick != acted_tick
            && (!needs_commands || cmd_tick == obs_tick);
        if ready && !(replay_ok && weights_ok) {
            held_since.get_or_insert_with(Instant::now);
        }
        let ready = ready && weights_ok;
        if ready && replay_ok {
            if let Some(t) = held_since.take() {
                held_us += t.elapsed().as_micros() as u64;
            }
            // ε counts the env steps the replay took in; in the deterministic mode those this
            // executor sent (the same count, free of the status word's timing).
            let steps = if let Some(f) = &lockstep {
                f.sent
            } else {
                status.map_or(ticks * k as u64, |s| s.inserts)
            };
            exec.epsilon = annealed_epsilon(&config.executor, config.replay.min_size, steps);
            if !needs_commands {
                cmds.clear();
            }
            exec.act(&obs, &cmds, &mut actions, &mut transitions);
            let tick = obs_tick.unwrap();
            let version = exec.policy_version();
            send(&action_pub, bus.header(tick, version), &actions)?;
            let _ = wake_env.notify();
            // With a replay server, every acted tick sends its sample (empty when every env just
            // started), so that the replay can count ticks it never received.
            if sends_transitions {
                send(&transition_pub, bus.header(tick, version), &transitions)?;
                let _ = wake_replay.notify();
            }
            if let Some(f) = lockstep.as_mut() {
                f.acted(if sends_transitions {
                    transitions.len() as u64
                } else {
                    0
                });
            }
            acted_tick = obs_tick;
            ticks += 1;
        } else {
            let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
                &action_pub,
            );
        }
        if beats.due().is_some() {
            send_heartbeat(
                &exec,
                acted_tick,
                ticks,
                bad_weights + bad_samples,
                foreign,
                held_us,
            )?;
        }
    }
    // The last word: every tick acted on is counted (the replay's tally of the ticks it received
    // and missed is checked against it).
    send_heartbeat(
        &exec,
        acted_tick,
        ticks,
        bad_weights + bad_samples,
        foreign,
        held_us,
    )?;
    Ok(())
}

fn heartbeat(
    exec: &Executor,
    acted_tick: Option<u64>,
    ticks: u64,
    bad: u64,
    foreign: u64,
    held_us: u64,
) -> Record {
    let st = exec.stats;
    Record::Node(NodeRecord {
        pid: std::process::id(),
        tick: acted_tick.unwrap_or(0),
        ticks,
        stale: st.stale_commands,
        invalid: st.bad_observations + st.bad_commands + bad,
        foreign,
        detail: NodeDetail::Executor {
            timed_out: st.timed_out as u32,
            policy_version: exec.policy_version(),
            held_us,
            without_policy: st.without_policy,
        },
    })
}

/// ε after `steps` env steps: `epsilon_start` until learning starts (`learn_start`, the replay's
/// `min_size`), then linear to `epsilon` over `epsilon_decay_steps`, as in Dopamine's DQN.
pub fn annealed_epsilon(e: &config::ExecutorSection, learn_start: u64, steps: u64) -> f64 {
    config::anneal(
        e.epsilon_start,
        e.epsilon,
        e.epsilon_decay_steps,
        steps.saturating_sub(learn_start),
    )
}
