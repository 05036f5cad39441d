//! The learner node's only iceoryx2 code.

use agent::RunSetup;
use std::time::{Duration, Instant};

use agent::Learner;
use anyhow::{anyhow, bail, Context, Result};
use config::RunConfig;
use messages::{
    send, Bus, LearnerRecord, NodeDetail, NodeRecord, PendingSample, Record, SampleRequest,
    SampledTransition, MAX_BATCH,
};

use crate::{spec, LearnerNode, Role};

/// A request unanswered this long is sent again (the replay server may have restarted).
const RESEND_AFTER: Duration = Duration::from_secs(2);

pub fn run(run: &str, config: &RunConfig, role: Role) -> Result<()> {
    let spec = spec(config, role).map_err(anyhow::Error::msg)?;
    let lc = config.learner_config(role.high());
    let dir = config.state_dir(run).join(role.node());
    let mut learner = match Learner::resume(&dir, &spec, lc)? {
        Some((l, meta)) => {
            tracing::info!("resumed from update {} ({})", meta.updates, dir.display());
            l
        }
        None => {
            // A run that had checkpoints never starts over silently.
            let found = agent::learner::list_checkpoints(&dir);
            if !found.is_empty() {
                bail!("none of the {} checkpoints in {} can be resumed (each is named above); move them away to train from scratch", found.len(), dir.display());
            }
            Learner::new(spec, lc, config.run.seed)?
        }
    };
    learner.set_threads(config.learner.threads);
    let mut node = LearnerNode::new(learner, config, role).map_err(anyhow::Error::msg)?;
    let l = config.dqn(role.high());
    let bus = Bus::open(run, role.node()).context("opening the bus")?;
    let client = bus.sample_client()?;
    let weights_pub = bus.weights_publisher(role.high(), agent::net::param_count(&spec))?;
    let metric_pub = bus.metric_publisher()?;
    let listener = bus.wake_listener(role.node())?;
    let wake_replay = bus.wake_notifier("replay")?;
    let wake_actor = bus.wake_notifier(role.actor())?;
    let publish = |node: &LearnerNode| -> Result<u64> {
        let version = node.learner.updates + 1;
        send(
            &weights_pub,
            bus.header(node.learner.updates, version),
            &node.learner.flat_weights(),
        )?;
        let _ = wake_actor.notify();
        Ok(version)
    };
    // The deterministic mode ([`config::Lockstep`]): a batch's priorities go with the request
    // after it (no batch is asked for while one trains), and a version is published only once
    // the actor has acted with the one before (the version in its actions' or commands'
    // headers), so that none it needs is overwritten unread.
    let deterministic = config.run.deterministic;
    let watch = if deterministic {
        Some(ActorWatch::open(&bus, role)?)
    } else {
        None
    };
    let (mut published, mut acted, mut hold_publish) = (publish(&node)?, 0u64, false);
    // Checkpoints kept: the checks compose the first one past each mark, which in the
    // deterministic mode must still be there when the launcher looks.
    let keep = if deterministic { 8 } else { 2 };
    // The replay's counts with the last batch: env steps its table took in, and its inserts.
    let (mut seq, mut inserts, mut table_inserts) = (0u64, 0u64, 0u64);
    let mut failing = false;
    let mut pending: Option<(PendingSample, Instant)> = None;
    let mut batch: Vec<SampledTransition> = Vec::with_capacity(MAX_BATCH);
    let mut window = Window::default();
    let mut beats = nodekit::Heartbeat::new();
    let mut last_publish_seen = Instant::now();
    let mut finished = false;
    while bus.alive() {
        if let Some(w) = &watch {
            acted = acted.max(w.newest_version(bus.run_id)?);
        }
        if hold_publish && acted >= published {
            published = publish(&node)?;
            hold_publish = false;
        }
        // A request unanswered for long is sent again; in the deterministic mode only to a
        // replay that went away (a batch drawn for the old one must not be lost).
        let resend = |(p, at): &(PendingSample, Instant)| {
            at.elapsed() >= RESEND_AFTER && (!deterministic || !p.is_connected())
        };
        if !hold_publish && pending.as_ref().is_none_or(resend) {
            pending = Some((
                request(&client, &mut node, bus.run_id, &mut seq, &l, role)?,
                Instant::now(),
            ));
            let _ = wake_replay.notify();
        }
        messages::wait(&listener, config.spin(), Duration::from_millis(100));
        let mut got = false;
        if let Some((p, _)) = &pending {
            while let Some(resp) = p
                .receive()
                .map_err(|e| anyhow!("receiving a batch: {e:?}"))?
            {
                batch.clear();
                batch.extend_from_slice(resp.payload());
                inserts = resp.user_header().tick;
                table_inserts = resp.user_header().policy_version;
                got = true;
            }
        }
        if got {
            if l.budget_env_steps > 0 && inserts >= l.budget_env_steps {
                finished = true;
                break;
            }
            if deterministic {
                // The next request, with this batch's priorities, goes after training.
                pending = None;
            } else {
                // Ask for the next batch before training on this one: the replay server samples
                // while we compute (its priorities then lag one batch behind).
                pending = Some((
                    request(&client, &mut node, bus.run_id, &mut seq, &l, role)?,
                    Instant::now(),
                ));
                let _ = wake_replay.notify();
            }
            let stats = node.train(&batch)?;
            window.add(&stats, &batch, table_inserts);
            let updates = node.learner.updates;
            if updates % l.publish_every == 0 {
                if deterministic && acted < published {
                    hold_publish = true;
                } else {
                    published = publish(&node)?;
                }
                last_publish_seen = Instant::now();
            }
            if updates % l.checkpoint_every == 0 {
                checkpoint(&node, &dir, inserts, keep, &mut failing)?;
            }
        } else if last_publish_seen.elapsed() >= Duration::from_millis(500) {
            // Late joiners (a restarted executor) get the newest weights from the history.
            let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(
                &weights_pub,
            );
            last_publish_seen = Instant::now();
        }
        if let Some(dt) = beats.due() {
            let detail = if role.high() {
                NodeDetail::HighLearner
            } else {
                NodeDetail::Learner
            };
            let beat = Record::Node(NodeRecord {
                pid: std::process::id(),
                tick: inserts,
                ticks: node.learner.updates,
                stale: 0,
                invalid: 0,
                foreign: 0,
                detail,
            });
            let [td_loss, mean_q, updates_per_s, sample_age] = window.take(dt);
            let progress = Record::Learner(LearnerRecord {
                node: if role.high() {
                    messages::LearnerNode::HighLearner
                } else {
                    messages::LearnerNode::Learner
                },
                pid: std::process::id(),
                updates: node.learner.updates,
                env_steps: inserts,
                policy_version: node.learner.updates + 1,
                handovers: window.handovers,
                td_loss,
                mean_q,
                updates_per_s,
                sample_age,
            });
            send(
                &metric_pub,
                bus.header(inserts, 0),
                &[beat.encode(), progress.encode()],
            )?;
        }
    }
    // The last checkpoint must land: a full disk gets a few more tries before the node fails
    // (with the path in its error; the previous checkpoints stay whole).
    let mut tries = 0;
    while !checkpoint(&node, &dir, inserts, keep, &mut failing)? {
        tries += 1;
        if tries >= FINAL_TRIES {
            bail!("the final checkpoint could not be written to {} after {tries} tries (is the disk full?); the newest complete one is kept", dir.display());
        }
        std::thread::sleep(Duration::from_secs(2));
    }
    publish(&node)?;
    if finished {
        tracing::info!(
            "budget of {} env steps spent after {} updates; final checkpoint in {}",
            l.budget_env_steps,
            node.learner.updates,
            dir.display()
        );
        let path = dir.join("finished.json");
        agent::snapshot::write_atomic(
            &path,
            format!(
                "{{\"updates\": {}, \"env_steps\": {inserts}}}\n",
                node.learner.updates
            )
            .as_bytes(),
        )
        .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The version the actor acts with, from the headers of what it sends: the executor's actions
/// (skills) or the planner's commands (high level).
enum ActorWatch {
    Executor(messages::Sub<messages::EnvAction>),
    Planner(messages::Sub<messages::EnvCommand>),
}

impl ActorWatch {
    fn open(bus: &Bus, role: Role) -> Result<ActorWatch> {
        Ok(match role {
            Role::Skills => ActorWatch::Executor(bus.action_subscriber()?),
            Role::High => ActorWatch::Planner(bus.command_subscriber()?),
        })
    }

    /// The newest version acted with among the samples that arrived (0 if none).
    fn newest_version(&self, run_id: u64) -> Result<u64> {
        fn newest<T: std::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
            sub: &messages::Sub<T>,
            run_id: u64,
        ) -> Result<u64> {
            let mut v = 0;
            while let Some(s) = sub.receive().map_err(|e| anyhow!("receiving: {e:?}"))? {
                if s.user_header().run_id == run_id {
                    v = v.max(s.user_header().policy_version);
                }
            }
            Ok(v)
        }
        match self {
            ActorWatch::Executor(sub) => newest(sub, run_id),
            ActorWatch::Planner(sub) => newest(sub, run_id),
        }
    }
}

/// Tries of the final checkpoint, 2 s apart.
const FINAL_TRIES: u32 = 5;

/// Writes a checkpoint. One that cannot be written (a full disk: the error names the file) is
/// skipped, said once per run of failures, and training goes on: the next one tries again.
/// Non-finite weights are an error. Returns whether it was written.
fn checkpoint(
    node: &LearnerNode,
    dir: &std::path::Path,
    inserts: u64,
    keep: usize,
    failing: &mut bool,
) -> Result<bool> {
    match node
        .learner
        .save_checkpoint(dir, serde_json::json!({ "env_steps": inserts }), keep)
    {
        Ok(_) => {
            if std::mem::take(failing) {
                tracing::info!(
                    "checkpoints written again (update {})",
                    node.learner.updates
                );
            }
            Ok(true)
        }
        Err(agent::AgentError::File { path, message }) => {
            if !std::mem::replace(failing, true) {
                tracing::warn!("cannot write checkpoint {path}: {message}; checkpoints are paused, training goes on, the newest complete checkpoint is kept");
            }
            Ok(false)
        }
        Err(e) => Err(e).with_context(|| format!("checkpointing to {}", dir.display())),
    }
}

/// Learner figures over the last second.
#[derive(Default)]
struct Window {
    updates: u64,
    loss: f64,
    q: f64,
    age: f64,
    handovers: u64,
}

impl Window {
    fn add(&mut self, s: &agent::UpdateStats, batch: &[SampledTransition], inserts: u64) {
        self.updates += 1;
        self.loss += s.loss;
        self.q += s.mean_q;
        self.handovers += s.handovers as u64;
        self.age += batch
            .iter()
            .map(|b| inserts.saturating_sub(b.key) as f64)
            .sum::<f64>()
            / batch.len().max(1) as f64;
    }

    /// [td loss, mean Q, updates per second, mean sample age], and starts over.
    fn take(&mut self, dt: f64) -> [f32; 4] {
        let n = self.updates.max(1) as f64;
        let v = [
            (self.loss / n) as f32,
            (self.q / n) as f32,
            (self.updates as f64 / dt) as f32,
            (self.age / n) as f32,
        ];
        let handovers = self.handovers;
        *self = Window {
            handovers,
            ..Default::default()
        };
        v
    }
}

/// Sends a sample request carrying the priorities of the last trained batch.
fn request(
    client: &messages::SampleClient,
    node: &mut LearnerNode,
    run_id: u64,
    seq: &mut u64,
    l: &config::Dqn,
    role: Role,
) -> Result<PendingSample> {
    let mut req = SampleRequest {
        run_id,
        seq: *seq,
        batch: l.batch as u32,
        n_updates: 0,
        beta: l.beta as f32,
        table: role.table(),
        _pad: [0; 3],
        updates: [Default::default(); MAX_BATCH],
    };
    let n = node.updates_pending.len().min(MAX_BATCH);
    req.n_updates = n as u32;
    req.updates[..n].copy_from_slice(&node.updates_pending[..n]);
    node.updates_pending.clear();
    *seq += 1;
    client
        .send_copy(req)
        .map_err(|e| anyhow!("sending a sample request: {e:?}"))
}
