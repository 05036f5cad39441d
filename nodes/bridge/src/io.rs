//! The bridge node's iceoryx2 and Zenoh code. One loop: samples of the outbound streams are read
//! off the local bus and put on Zenoh as frames; frames of the inbound streams are taken off
//! Zenoh, checked (run, sequence) and published on the local bus as if their sender were here.
//!
//! - Zenoh keys: `sos/<run>/<host>/<stream>` for what actor hosts send (so the learner host's
//!   bridge tells the senders apart), `sos/<run>/<stream>` for what the learner host sends.
//! - Transitions and metrics go out through Zenoh's advanced publisher: reliable, blocking
//!   congestion control, sequenced, a cache of the newest `bridge.cache` samples, so the learner
//!   host's advanced subscriber recovers what a broken link lost (it asks the cache for what its
//!   sequence numbers say is missing, and every 500 ms for anything newer). No publisher
//!   heartbeat: zenoh-ext puts it from Zenoh's own runtime with the link's congestion control,
//!   and while blocking puts fill the link that put waits on the link's queue and the link stalls
//!   until Zenoh closes it (measured: `sos bench bus --hosts 2` carried nothing after its first
//!   second with the heartbeat on).
//! - While the learner host's bridge is not there to receive (the link is down, or it is
//!   restarting), `bridge.on_link_loss` says what the actors do. `pause`: what they send stays on
//!   the local bus, the executor's lossless publisher holds it back, and so does the replay
//!   status that stops arriving. `continue`: the bridge takes it off the bus into a spool of
//!   `bridge.spool` frames per stream, sends it in order when the link is back, and meanwhile
//!   stands in for the replay's status (accepting while the spool has room), so the episodes go
//!   on.
//! - Weights and the replay status go out with drop congestion control and arrive into a
//!   one-slot ring: only the newest counts.

use agent::RunSetup;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use config::{LinkLoss, RunConfig};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use messages::{
    send, Bus, Ipc, Metric, NodeDetail, NodeRecord, Pub, Record, ReplayStatus, Sub, TickHeader,
    Transition,
};
use zenoh::handlers::{FifoChannel, FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::QueryTarget;
use zenoh::sample::Sample;
use zenoh::Wait;
use zenoh_ext::{
    AdvancedPublisher, AdvancedPublisherBuilderExt, AdvancedSubscriber,
    AdvancedSubscriberBuilderExt, CacheConfig, MissDetectionConfig, RecoveryConfig,
};

use messages::frame::{self as wire, Arrival, Item, Sequence, Stream};

/// The Zenoh session of one side: peer mode, the learner host listening on the endpoint and the
/// actor hosts connecting to it, retrying for ever. Nothing else: no multicast scouting, no
/// gossip, no listening on any other address.
pub fn zenoh_config(endpoint: &str, listen: bool) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let endpoints = format!("[\"{endpoint}\"]");
    let (listen_on, connect_to) = if listen {
        (endpoints.as_str(), "[]")
    } else {
        ("[]", endpoints.as_str())
    };
    for (key, value) in [
        ("mode", "\"peer\""),
        ("listen/endpoints", listen_on),
        ("connect/endpoints", connect_to),
        ("scouting/multicast/enabled", "false"),
        ("scouting/gossip/enabled", "false"),
    ] {
        c.insert_json5(key, value)
            .map_err(|e| anyhow!("Zenoh setting {key} = {value}: {e}"))?;
    }
    Ok(c)
}

/// The key under which `host`'s bridge answers with its part's shared settings.
fn settings_key(run: &str, host: &str) -> String {
    format!("sos/{run}/settings/{host}")
}

/// The line of a settings query that names the asking host.
const ASKING: &str = "asking_host";

/// Shared settings as text, one `key = value` a line ([`RunConfig::shared_settings`]).
fn settings_text(settings: &BTreeMap<String, String>) -> String {
    settings
        .iter()
        .map(|(k, v)| format!("{k} = {v}\n"))
        .collect()
}

fn parse_settings(text: &str) -> BTreeMap<String, String> {
    text.lines()
        .filter_map(|l| l.split_once(" = "))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// The settings in which `theirs` (host `host`'s) differ from `ours`, one line each.
fn differences(
    ours: &BTreeMap<String, String>,
    theirs: &BTreeMap<String, String>,
    host: &str,
) -> Vec<String> {
    let keys: std::collections::BTreeSet<&String> = ours.keys().chain(theirs.keys()).collect();
    let none = "(unset)".to_string();
    keys.into_iter()
        .filter(|k| ours.get(*k) != theirs.get(*k))
        .map(|k| {
            format!(
                "{k}: {} here, {} on '{host}'",
                ours.get(k).unwrap_or(&none),
                theirs.get(k).unwrap_or(&none)
            )
        })
        .collect()
}

/// An actor host asks the learner host's bridge for its shared settings, sending its own (the
/// learner host logs a mismatch too). None: no answer yet (the link is not up); Some(lines):
/// the settings that differ, empty when the parts agree.
fn ask_learner_host(
    session: &zenoh::Session,
    run: &str,
    host: &str,
    learner_host: &str,
    ours: &BTreeMap<String, String>,
) -> Result<Option<Vec<String>>> {
    let replies = session
        .get(settings_key(run, learner_host))
        .payload(format!("{ASKING} = {host}\n{}", settings_text(ours)))
        .target(QueryTarget::All)
        .timeout(Duration::from_millis(500))
        .wait()
        .map_err(|e| anyhow!("asking the learner host for its settings: {e}"))?;
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            let theirs = parse_settings(&String::from_utf8_lossy(&sample.payload().to_bytes()));
            return Ok(Some(differences(ours, &theirs, learner_host)));
        }
    }
    Ok(None)
}

/// The key of a stream: under the sending host for what actor hosts send.
fn key(run: &str, stream: Stream, host: Option<&str>) -> String {
    match host {
        Some(h) => format!("sos/{run}/{h}/{}", stream.name()),
        None => format!("sos/{run}/{}", stream.name()),
    }
}

enum ZPub {
    Advanced(AdvancedPublisher<'static>),
    Plain(Publisher<'static>),
}

impl ZPub {
    fn put(&self, bytes: Vec<u8>) -> Result<()> {
        match self {
            ZPub::Advanced(p) => p.put(bytes).wait(),
            ZPub::Plain(p) => p.put(bytes).wait(),
        }
        .map_err(|e| anyhow!("putting on Zenoh: {e}"))
    }

    /// Whether a subscriber on the other side is there to receive.
    fn matching(&self) -> bool {
        match self {
            ZPub::Advanced(p) => p.matching_status().wait(),
            ZPub::Plain(p) => p.matching_status().wait(),
        }
        .is_ok_and(|m| m.matching())
    }
}

enum ZSub {
    Advanced(AdvancedSubscriber<FifoChannelHandler<Sample>>),
    Ring(Subscriber<RingChannelHandler<Sample>>),
    Fifo(Subscriber<FifoChannelHandler<Sample>>),
}

impl ZSub {
    fn try_recv(&self) -> Option<Sample> {
        match self {
            ZSub::Advanced(s) => s.try_recv().ok().flatten(),
            ZSub::Ring(s) => s.try_recv().ok().flatten(),
            ZSub::Fifo(s) => s.try_recv().ok().flatten(),
        }
    }

    fn recv_timeout(&self, d: Duration) -> Option<Sample> {
        match self {
            ZSub::Advanced(s) => s.recv_timeout(d).ok().flatten(),
            ZSub::Ring(s) => s.recv_timeout(d).ok().flatten(),
            ZSub::Fifo(s) => s.recv_timeout(d).ok().flatten(),
        }
    }
}

/// Counts of one bridge, for its heartbeat.
#[derive(Default)]
struct Counts {
    sent: u64,
    received: u64,
    bad_frames: u64,
    foreign: u64,
    /// Frames whose items do not fit the local stream (another config on the other side).
    oversized: u64,
}

/// One outbound stream: local subscriber → Zenoh.
struct Out<T: Item + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static> {
    stream: Stream,
    local: Sub<T>,
    zpub: ZPub,
    seq: u64,
    /// Whether the other side was there at the last look, and when that was.
    matching: (bool, Instant),
    /// Frames taken off the bus while the other side is away, oldest first, and the items they
    /// hold; at most `spool_max` frames (0: a lossless stream waits on the bus instead).
    spool: VecDeque<Vec<u8>>,
    spool_items: u64,
    spool_max: usize,
    /// Forward only what this host part's nodes sent (`TickHeader::origin`), not what another
    /// bridge brought here: metrics cross both ways.
    origin: Option<u32>,
}

/// A bounded batch per turn, so inbound streams and heartbeats are served too.
const BATCH: usize = 256;

impl<T: Item + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static> Out<T> {
    /// A stream from frame 1 whose other side is looked for at the first pump; a lossless one
    /// spools up to `spool_max` frames while the other side is away.
    fn new(stream: Stream, local: Sub<T>, zpub: ZPub, spool_max: usize) -> Self {
        Out {
            stream,
            local,
            zpub,
            seq: 0,
            matching: (false, Instant::now() - Duration::from_secs(1)),
            spool: VecDeque::new(),
            spool_items: 0,
            spool_max,
            origin: None,
        }
    }

    /// The same, forwarding only the samples of this host part's own nodes.
    fn own(self, origin: u32) -> Self {
        Out {
            origin: Some(origin),
            ..self
        }
    }

    /// Whether the other side of a lossless stream is there (looked at every 50 ms).
    fn other_side(&mut self) -> bool {
        if self.matching.1.elapsed() >= Duration::from_millis(50) {
            self.matching = (self.zpub.matching(), Instant::now());
        }
        self.matching.0
    }

    /// Whether the spool takes another frame (never with `on_link_loss = "pause"`).
    fn spool_has_room(&self) -> bool {
        self.spool.len() < self.spool_max
    }

    /// The next sample of this run on the local stream, encoded as the next frame into `buf`,
    /// with its item count.
    fn next_frame(
        &mut self,
        run_id: u64,
        epoch: u64,
        buf: &mut Vec<u8>,
        counts: &mut Counts,
    ) -> Result<Option<usize>> {
        loop {
            let Some(s) = self
                .local
                .receive()
                .map_err(|e| anyhow!("receiving {}: {e:?}", self.stream.name()))?
            else {
                return Ok(None);
            };
            let header: TickHeader = *s.user_header();
            if header.run_id != run_id {
                counts.foreign += 1;
                continue;
            }
            if self.origin.is_some_and(|o| o != header.origin) {
                continue;
            }
            self.seq += 1;
            wire::encode(buf, self.stream, epoch, self.seq, &header, s.payload());
            return Ok(Some(s.payload().len()));
        }
    }

    /// Forwards what the local stream holds. While nobody on the other side of a lossless
    /// stream listens, its samples wait on the bus, or go to the spool while it has room; the
    /// spool goes out first once the other side is back. Returns how many frames were handled.
    fn pump(
        &mut self,
        run_id: u64,
        epoch: u64,
        buf: &mut Vec<u8>,
        counts: &mut Counts,
    ) -> Result<usize> {
        let mut n = 0;
        if self.stream.lossless() {
            if !self.other_side() {
                while n < BATCH && self.spool_has_room() {
                    let Some(items) = self.next_frame(run_id, epoch, buf, counts)? else {
                        break;
                    };
                    self.spool.push_back(std::mem::take(buf));
                    self.spool_items += items as u64;
                    n += 1;
                }
                return Ok(n);
            }
            while n < BATCH {
                let Some(frame) = self.spool.pop_front() else {
                    self.spool_items = 0;
                    break;
                };
                self.zpub.put(frame)?;
                counts.sent += 1;
                n += 1;
            }
            if !self.spool.is_empty() {
                return Ok(n);
            }
        }
        while n < BATCH {
            if self.next_frame(run_id, epoch, buf, counts)?.is_none() {
                break;
            }
            self.zpub.put(std::mem::take(buf))?;
            counts.sent += 1;
            n += 1;
        }
        Ok(n)
    }
}

/// One inbound stream: Zenoh → local publisher.
struct In<T: Item + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static> {
    stream: Stream,
    zsub: ZSub,
    local: Pub<T>,
    max_len: usize,
    /// Per sending host (the key the frame came on).
    sequences: HashMap<String, Sequence>,
    items: Vec<T>,
    /// The last item published here.
    newest: Option<T>,
    wake: Vec<Notifier<Ipc>>,
}

impl<T: Item + Copy + std::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static> In<T> {
    fn new(
        stream: Stream,
        zsub: ZSub,
        local: Pub<T>,
        max_len: usize,
        wake: Vec<Notifier<Ipc>>,
    ) -> Self {
        In {
            stream,
            zsub,
            local,
            max_len,
            sequences: HashMap::new(),
            items: Vec::new(),
            newest: None,
            wake,
        }
    }

    fn deliver(&mut self, sample: Sample, run_id: u64, counts: &mut Counts) -> Result<()> {
        let bytes = sample.payload().to_bytes();
        let head = match wire::decode(&bytes, self.stream, &mut self.items) {
            Ok(h) => h,
            Err(e) => {
                counts.bad_frames += 1;
                tracing::warn!(
                    "dropped a {} frame from {}: {e}",
                    self.stream.name(),
                    sample.key_expr()
                );
                return Ok(());
            }
        };
        if head.header.run_id != run_id {
            counts.foreign += 1;
            return Ok(());
        }
        if self.stream.lossless() {
            let seq = self
                .sequences
                .entry(sample.key_expr().to_string())
                .or_default();
            let joined = seq.epoch() != Some(head.epoch);
            match seq.arrive(head.epoch, head.seq) {
                Arrival::Duplicate => return Ok(()),
                Arrival::Late => tracing::info!(
                    "{} frame {} from {} arrived late (recovered)",
                    self.stream.name(),
                    head.seq,
                    sample.key_expr()
                ),
                Arrival::InOrder if joined => {
                    tracing::info!(
                        "receiving {} from {} (its bridge's epoch {}, from frame {})",
                        self.stream.name(),
                        sample.key_expr(),
                        head.epoch,
                        head.seq
                    )
                }
                Arrival::InOrder => {}
            }
        }
        if self.items.len() > self.max_len {
            counts.oversized += 1;
            tracing::warn!(
                "a {} frame of {} items does not fit this host's stream ({} at most): is the other host's config this one?",
                self.stream.name(),
                self.items.len(),
                self.max_len
            );
            return Ok(());
        }
        send(&self.local, head.header, &self.items)
            .map_err(|e| anyhow!("publishing {}: {e}", self.stream.name()))?;
        self.newest = self.items.last().copied().or(self.newest);
        for w in &self.wake {
            let _ = w.notify();
        }
        counts.received += 1;
        Ok(())
    }

    fn drain(&mut self, run_id: u64, counts: &mut Counts) -> Result<usize> {
        let mut n = 0;
        while n < 256 {
            let Some(sample) = self.zsub.try_recv() else {
                break;
            };
            self.deliver(sample, run_id, counts)?;
            n += 1;
        }
        Ok(n)
    }

    fn gaps(&self) -> (u64, u64, u64) {
        self.sequences.values().fold((0, 0, 0), |(g, d, r), s| {
            (g + s.gaps, d + s.duplicates + s.stale, r + s.reorders)
        })
    }
}

pub fn run(part: &str, config: &RunConfig) -> Result<()> {
    let (run, Some(host)) = messages::split_part(part) else {
        bail!("the bridge runs in one host's part of a run split over hosts (--run RUN@HOST), not in '{part}'");
    };
    let learner_host = config
        .learner_host()
        .context("no host of [hosts] runs the replay")?;
    let learner_side = host == learner_host;
    let endpoint = config.bridge_endpoint(host);
    let bus = Bus::open(part, "bridge").context("opening the bus")?;
    let session = zenoh::open(zenoh_config(endpoint, learner_side)?)
        .wait()
        .map_err(|e| anyhow!("opening Zenoh on {endpoint}: {e}"))?;
    tracing::info!(
        "{} host '{host}': Zenoh {} {endpoint}",
        if learner_side { "learner" } else { "actor" },
        if learner_side {
            "listening on"
        } else {
            "connecting to"
        }
    );
    // This incarnation: a restarted bridge's frames are told from its predecessor's.
    let epoch = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_nanos() as u64);
    let k = config.env.envs;
    let transitions_max = k;
    let (queue, cache) = (config.bridge.queue, config.bridge.cache);
    let skills_len = if config.learner.enabled {
        agent::net::param_count(&config.skills_spec().map_err(anyhow::Error::msg)?)
    } else {
        0
    };
    let high_len = if config.high.enabled {
        agent::net::param_count(&config.high_spec().map_err(anyhow::Error::msg)?)
    } else {
        0
    };

    let lossless_pub = |stream: Stream| -> Result<ZPub> {
        let p = session
            .declare_publisher(key(run, stream, Some(host)))
            .congestion_control(CongestionControl::Block)
            .cache(CacheConfig::default().max_samples(cache))
            .sample_miss_detection(MissDetectionConfig::default())
            .wait()
            .map_err(|e| anyhow!("declaring the {} publisher: {e}", stream.name()))?;
        Ok(ZPub::Advanced(p))
    };
    let newest_pub = |stream: Stream| -> Result<ZPub> {
        let p = session
            .declare_publisher(key(run, stream, None))
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow!("declaring the {} publisher: {e}", stream.name()))?;
        Ok(ZPub::Plain(p))
    };
    let lossless_sub = |stream: Stream| -> Result<ZSub> {
        let s = session
            .declare_subscriber(key(run, stream, Some("*")))
            .with(FifoChannel::new(queue))
            .advanced()
            .recovery(RecoveryConfig::default().periodic_queries(Duration::from_millis(500)))
            .wait()
            .map_err(|e| anyhow!("declaring the {} subscriber: {e}", stream.name()))?;
        Ok(ZSub::Advanced(s))
    };
    let newest_sub = |stream: Stream| -> Result<ZSub> {
        let s = session
            .declare_subscriber(key(run, stream, None))
            .with(RingChannel::new(1))
            .wait()
            .map_err(|e| anyhow!("declaring the {} subscriber: {e}", stream.name()))?;
        Ok(ZSub::Ring(s))
    };
    // Every part answers with its shared settings; the learner host also says which actor host
    // asked with different ones (that host refuses to join).
    let ours = config.shared_settings();
    let answer = settings_text(&ours);
    let (me, answering) = (host.to_string(), ours.clone());
    let _settings = session
        .declare_queryable(settings_key(run, host))
        .callback(move |query| {
            if let Some(mut theirs) = query.payload().map(|p| parse_settings(&String::from_utf8_lossy(&p.to_bytes()))) {
                let asking = theirs.remove(ASKING).unwrap_or_else(|| "an actor host".into());
                let differ = differences(&answering, &theirs, &asking);
                if !differ.is_empty() {
                    tracing::error!("host '{me}': host '{asking}' asked to join with a different config, and refuses: {}", differ.join("; "));
                }
            }
            if let Err(e) = query.reply(query.key_expr().clone(), answer.clone()).wait() {
                tracing::warn!("answering a settings query: {e}");
            }
        })
        .wait()
        .map_err(|e| anyhow!("declaring the settings queryable: {e}"))?;
    let mut counts = Counts::default();
    let metric_pub = bus.metric_publisher()?;
    let mut buf = Vec::with_capacity(1 << 16);
    let (mut link_up, mut outages) = (false, 0u32);
    let mut beats = nodekit::Heartbeat::new();
    let mut frames = 0u64;
    if learner_side {
        // Out: weights and the replay's status. In: transitions (woken: the replay) and metrics.
        let mut weights = config
            .learner
            .enabled
            .then(|| {
                Ok::<_, anyhow::Error>(Out::new(
                    Stream::Weights,
                    bus.weights_subscriber(false)?,
                    newest_pub(Stream::Weights)?,
                    0,
                ))
            })
            .transpose()?;
        let mut high_weights = config
            .high
            .enabled
            .then(|| {
                Ok::<_, anyhow::Error>(Out::new(
                    Stream::HighWeights,
                    bus.weights_subscriber(true)?,
                    newest_pub(Stream::HighWeights)?,
                    0,
                ))
            })
            .transpose()?;
        let mut status = Out::<ReplayStatus>::new(
            Stream::ReplayStatus,
            bus.replay_status_subscriber()?,
            newest_pub(Stream::ReplayStatus)?,
            0,
        );
        // This host's nodes' metrics go to the actor hosts too (their monitors show every host),
        // dropping rather than holding this bridge when a link is slow.
        let mut own_metrics = Out::<Metric>::new(
            Stream::Metrics,
            bus.metric_subscriber()?,
            newest_pub(Stream::Metrics)?,
            0,
        )
        .own(bus.origin);
        let mut transitions = In::<Transition>::new(
            Stream::Transition,
            lossless_sub(Stream::Transition)?,
            bus.transition_publisher(transitions_max)?,
            transitions_max,
            vec![bus.wake_notifier("replay")?],
        );
        let mut metrics = In::<Metric>::new(
            Stream::Metrics,
            lossless_sub(Stream::Metrics)?,
            bus.metric_publisher()?,
            messages::METRICS_PER_SAMPLE,
            Vec::new(),
        );
        while bus.alive() {
            // Block briefly on the busiest stream: transitions.
            if let Some(s) = transitions.zsub.recv_timeout(Duration::from_millis(2)) {
                transitions.deliver(s, bus.run_id, &mut counts)?;
            }
            frames += transitions.drain(bus.run_id, &mut counts)? as u64;
            frames += metrics.drain(bus.run_id, &mut counts)? as u64;
            for out in [weights.as_mut(), high_weights.as_mut()]
                .into_iter()
                .flatten()
            {
                frames += out.pump(bus.run_id, epoch, &mut buf, &mut counts)? as u64;
            }
            frames += status.pump(bus.run_id, epoch, &mut buf, &mut counts)? as u64;
            frames += own_metrics.pump(bus.run_id, epoch, &mut buf, &mut counts)? as u64;
            if beats.due().is_some() {
                let (g1, d1, r1) = transitions.gaps();
                let (g2, d2, r2) = metrics.gaps();
                check_link(&session, &mut link_up, &mut outages, host);
                beat(
                    &bus,
                    &metric_pub,
                    &counts,
                    frames,
                    (link_up, outages, 0),
                    (g1 + g2, d1 + d2, r1 + r2),
                )?;
            }
        }
    } else {
        // Out: transitions (woken as the replay would be) and metrics. In: weights, status.
        let listener: Listener<Ipc> = bus.wake_listener("replay")?;
        let spool = if config.bridge.on_link_loss == LinkLoss::Continue {
            config.bridge.spool
        } else {
            0
        };
        let mut transitions = Out::<Transition>::new(
            Stream::Transition,
            bus.transition_subscriber()?,
            lossless_pub(Stream::Transition)?,
            spool,
        );
        let mut metrics = Out::<Metric>::new(
            Stream::Metrics,
            bus.metric_subscriber()?,
            lossless_pub(Stream::Metrics)?,
            spool,
        )
        .own(bus.origin);
        let learner_metrics = session
            .declare_subscriber(key(run, Stream::Metrics, None))
            .with(FifoChannel::new(queue))
            .wait()
            .map_err(|e| anyhow!("declaring the learner host's metrics subscriber: {e}"))?;
        let mut learner_metrics = In::<Metric>::new(
            Stream::Metrics,
            ZSub::Fifo(learner_metrics),
            bus.metric_publisher()?,
            messages::METRICS_PER_SAMPLE,
            Vec::new(),
        );
        let mut inbound_f32 = Vec::new();
        if config.learner.enabled {
            inbound_f32.push(In::<f32>::new(
                Stream::Weights,
                newest_sub(Stream::Weights)?,
                bus.weights_publisher(false, skills_len)?,
                skills_len,
                Vec::new(),
            ));
        }
        if config.high.enabled {
            inbound_f32.push(In::<f32>::new(
                Stream::HighWeights,
                newest_sub(Stream::HighWeights)?,
                bus.weights_publisher(true, high_len)?,
                high_len,
                Vec::new(),
            ));
        }
        let wake_actors = vec![
            bus.wake_notifier("executor")?,
            bus.wake_notifier("planner")?,
        ];
        let mut status = In::<ReplayStatus>::new(
            Stream::ReplayStatus,
            newest_sub(Stream::ReplayStatus)?,
            bus.replay_status_publisher()?,
            1,
            wake_actors,
        );
        // The replay's newest word, and when this bridge last stood in for it.
        let (mut replay_said, mut stood_in): (Option<ReplayStatus>, Instant) =
            (None, Instant::now());
        // Nothing crosses until the learner host's part has answered with the same shared
        // settings, asked again whenever the link comes back (its part may have been restarted).
        let (mut agreed, mut asked) = (false, Instant::now() - Duration::from_secs(1));
        while bus.alive() {
            if !agreed {
                if asked.elapsed() >= Duration::from_millis(500) {
                    asked = Instant::now();
                    match ask_learner_host(&session, run, host, learner_host, &ours)? {
                        Some(differ) if differ.is_empty() => {
                            agreed = true;
                            tracing::info!("host '{host}': the learner host '{learner_host}' runs the same settings");
                        }
                        Some(differ) => {
                            return Err(nodekit::Refused(format!(
                                "host '{host}' refuses to join: its config differs from the learner host's in {} setting(s): {}",
                                differ.len(),
                                differ.join("; ")
                            ))
                            .into());
                        }
                        None => {}
                    }
                }
                if beats.due().is_some() {
                    check_link(&session, &mut link_up, &mut outages, host);
                    beat(
                        &bus,
                        &metric_pub,
                        &counts,
                        frames,
                        (link_up, outages, 0),
                        (0, 0, 0),
                    )?;
                }
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            messages::wait(&listener, Duration::ZERO, Duration::from_millis(2));
            frames += transitions.pump(bus.run_id, epoch, &mut buf, &mut counts)? as u64;
            frames += metrics.pump(bus.run_id, epoch, &mut buf, &mut counts)? as u64;
            for i in inbound_f32.iter_mut() {
                frames += i.drain(bus.run_id, &mut counts)? as u64;
            }
            frames += status.drain(bus.run_id, &mut counts)? as u64;
            frames += learner_metrics.drain(bus.run_id, &mut counts)? as u64;
            replay_said = status.newest.or(replay_said);
            // Continuing through an outage: the replay's status, as this bridge's spool allows.
            if spool > 0
                && !transitions.matching.0
                && stood_in.elapsed() >= Duration::from_millis(100)
            {
                if let Some(said) = replay_said {
                    stood_in = Instant::now();
                    let accepting = transitions.spool_has_room() && metrics.spool_has_room();
                    let word = ReplayStatus {
                        inserts: said.inserts + transitions.spool_items,
                        unix_ms: messages::unix_ms(),
                        accepting: accepting as u8,
                        ..said
                    };
                    send(&status.local, bus.header(word.inserts, 0), &[word])?;
                    for w in &status.wake {
                        let _ = w.notify();
                    }
                }
            }
            if beats.due().is_some() {
                let was_up = link_up;
                check_link(&session, &mut link_up, &mut outages, host);
                // Back after an outage: the learner host's part may be another config now. (In
                // `continue`, the spool holds what the actors send meanwhile.)
                if link_up && !was_up {
                    agreed = false;
                }
                let spooled = (transitions.spool.len() + metrics.spool.len()) as u32;
                beat(
                    &bus,
                    &metric_pub,
                    &counts,
                    frames,
                    (link_up, outages, spooled),
                    learner_metrics.gaps(),
                )?;
            }
        }
        // Stopping (the launcher stops the bridge last): what the actors sent before they
        // stopped, their last heartbeats included, still goes out.
        let deadline = Instant::now() + Duration::from_secs(2);
        beat(
            &bus,
            &metric_pub,
            &counts,
            frames,
            (link_up, outages, 0),
            (0, 0, 0),
        )?;
        while Instant::now() < deadline && transitions.other_side() {
            let n = transitions.pump(bus.run_id, epoch, &mut buf, &mut counts)?
                + metrics.pump(bus.run_id, epoch, &mut buf, &mut counts)?;
            if n == 0 {
                break;
            }
        }
        let unsent = transitions.spool.len() + metrics.spool.len();
        if unsent > 0 {
            tracing::warn!("stopping with the link down: {unsent} spooled frames ({} transitions) never went out", transitions.spool_items);
        }
        tracing::info!(
            "stopping: {} messages sent, {} received",
            counts.sent,
            counts.received
        );
        // Puts return once queued: give the link's queue a moment to empty before the session goes.
        std::thread::sleep(Duration::from_millis(300));
    }
    let _ = session.close().wait();
    Ok(())
}

/// Notes the link's state: up while Zenoh sees a peer.
fn check_link(session: &zenoh::Session, up: &mut bool, outages: &mut u32, host: &str) {
    let now = session.info().peers_zid().wait().next().is_some();
    if now != *up {
        if now {
            tracing::info!("host '{host}': link up");
        } else {
            *outages += 1;
            tracing::warn!("host '{host}': link down (outage {})", outages);
        }
        *up = now;
    }
}

/// The bridge's heartbeat: what crossed and what went wrong.
fn beat(
    bus: &Bus,
    metric_pub: &Pub<Metric>,
    c: &Counts,
    frames: u64,
    (link_up, outages, spooled): (bool, u32, u32),
    (gaps, duplicates, reorders): (u64, u64, u64),
) -> Result<()> {
    let m = Record::Node(NodeRecord {
        pid: std::process::id(),
        tick: 0,
        ticks: frames,
        stale: duplicates,
        invalid: c.bad_frames + c.oversized,
        foreign: c.foreign,
        detail: NodeDetail::Bridge {
            link_up,
            outages,
            sent: c.sent,
            received: c.received,
            gaps,
            duplicates: duplicates as u32,
            reorders: reorders as u32,
            spooled,
        },
    });
    send(metric_pub, bus.header(0, 0), &[m.encode()])?;
    Ok(())
}
