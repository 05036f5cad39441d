//! The wire between the nodes: `#[repr(C)]` zero-copy payloads with pinned, versioned type
//! names, the service names under a run's prefix, and one `open_*` helper per service that sets
//! every QoS knob, so every process opens a service identically (iceoryx2 does not check the
//! settings an opener leaves out).
//!
//! Flows (DESIGN.md): env →obs→ planner, executor; planner →command→ executor;
//! executor →action→ env; executor →transition→ replay; every node →metrics→ launcher/monitor.
//! Every data service has a wake-up event service per receiving node: a sender notifies the
//! receiver's `wake/<node>` after sending, so idle nodes block instead of spinning.
//!
//! Isolation: each run gets its own iceoryx2 domain (config prefix `sos_<run>_`), so runs and
//! tests never see each other.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

pub type Ipc = ipc::Service;

/// Limits of the fixed-size payload fields (checked by the config before any node starts).
pub const MAX_ENVS: usize = 64;
pub const MAX_OBS_LEN: usize = 256;
/// The chain and per-skill fields are sized by what the simulators and networks take.
pub use sim::{MAX_ORDER, MAX_SKILLS};
/// At most this many metric records travel in one sample.
pub const METRICS_PER_SAMPLE: usize = 16;

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("run name '{0}' must be 1–40 characters of a-z, A-Z, 0-9, - and _")]
    BadRunName(String),
    #[error("iceoryx2: {0}")]
    Ipc(String),
}

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> BusError + '_ {
    move |e| BusError::Ipc(format!("{what}: {e:?}"))
}

/// Carried by every data sample: the run's tick, the run id (a hash of its name) and, for
/// anything learned, the policy version, so late joiners and restarted nodes resynchronise.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.TickHeader.v1")]
pub struct TickHeader {
    pub tick: u64,
    pub run_id: u64,
    pub policy_version: u64,
    pub sender_pid: u32,
    pub _pad: u32,
}

/// One environment's state after a tick.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.EnvObs.v3")]
pub struct EnvObs {
    /// Run-wide episode id (unique across the K environments).
    pub episode: u64,
    /// The environment's step counter (0 at an episode's first observation).
    pub step: u32,
    pub obs_len: u16,
    /// Bit g: skill g's goal already holds / its item is held (the sketch follower skips it).
    pub skills_done: u8,
    /// Bit g: skill g succeeded on the step that led here.
    pub skill_success: u8,
    pub terminated: u8,
    pub truncated: u8,
    /// 1 on an episode's first observation.
    pub first: u8,
    /// The object id under the agent (Crafting), which the observation draws over: the oracle
    /// executor needs it to search the real state; learned policies ignore it.
    pub under: u8,
    /// The skill of a skill-task episode (pre-training: the planner's chains start with it),
    /// NO_SKILL for a composite task.
    pub task_skill: u8,
    /// The episode's task (`sim::Task::code`, within the run's domain): a planner that maps
    /// its actions onto the task's sketch reads it when tasks are drawn per episode.
    pub task: u8,
    pub _pad: [u8; 2],
    pub reward: f32,
    pub skill_rewards: [f32; MAX_SKILLS],
    pub obs: [u8; MAX_OBS_LEN],
}

pub const NO_SKILL: u8 = 0xFF;

/// The skill chain an environment runs (planner → executor), g1 first.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.EnvCommand.v1")]
pub struct EnvCommand {
    pub episode: u64,
    pub chain: [u8; MAX_ORDER],
    pub chain_len: u8,
    /// The planner's order setting (0 = the whole remaining sketch).
    pub order: u8,
    pub _pad: [u8; 2],
}

/// One environment's action (executor → env), with the chain it served.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.EnvAction.v1")]
pub struct EnvAction {
    pub episode: u64,
    pub action: u8,
    pub order: u8,
    pub chain_len: u8,
    pub chain: [u8; MAX_ORDER],
    pub _pad: u8,
    pub policy_version: u32,
}

/// (s, a, every skill's reward, s', terminated, truncated, chain, steps): all the SOS relabelling
/// needs.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.Transition.v3")]
pub struct Transition {
    pub episode: u64,
    pub policy_version: u32,
    pub step: u32,
    pub action: u8,
    pub chain: [u8; MAX_ORDER],
    pub chain_len: u8,
    pub terminated: u8,
    pub truncated: u8,
    pub obs_len: u16,
    /// The replay table it goes to (`TABLE_SKILLS`, `TABLE_HIGH`).
    pub table: u8,
    /// How many env steps it spans (n-step returns, `learner.n_step`): s is the first step's
    /// observation, `action` its action, s' the observation after the last step, and
    /// `skill_rewards`, `reward`, `terminated` and `truncated` the last step's (every earlier
    /// step of the window had all skill rewards 0). 0 reads as 1.
    pub steps: u8,
    pub reward: f32,
    pub skill_rewards: [f32; MAX_SKILLS],
    pub s: [u8; MAX_OBS_LEN],
    pub s_next: [u8; MAX_OBS_LEN],
}

/// Replay tables: the skills' transitions (the executor's), and the high-level policy's SMDP
/// transitions (the planner's): s where a chain started, `action` = its index in the planner's
/// chain set, `reward` = R = Σ γ^t r_task over its k = `steps` env steps, s' where it ended,
/// `terminated`, `truncated`. The high-level learner trains on them.
pub const TABLE_SKILLS: u8 = 0;
pub const TABLE_HIGH: u8 = 1;
pub const TABLE_NAMES: [&str; 2] = ["skills", "high"];

/// The rate limiters' word to the actors (replay → executor, planner), republished on every
/// change and at least every 200 ms: the executor acts only while `accepting` is set (every
/// table with a learner takes inserts) and the status is fresh, so actors never run ahead of
/// the configured updates per env step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.ReplayStatus.v2")]
pub struct ReplayStatus {
    /// The skills table's inserts (its env steps), samples and size.
    pub inserts: u64,
    pub samples: u64,
    pub size: u64,
    pub unix_ms: u64,
    /// The env steps the high-level table's transitions span (the planner's ε schedule).
    pub high_env_steps: u64,
    pub accepting: u8,
    pub _pad: [u8; 7],
}

/// Most priority updates one sample request carries (the previous batch's).
pub const MAX_BATCH: usize = 256;

#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.PriorityUpdate.v1")]
pub struct PriorityUpdate {
    pub key: u64,
    pub slot: u32,
    /// |TD error| (the server applies ε and α).
    pub td_abs: f32,
}

/// learner → replay (request/response): the priorities of the previous batch and a request
/// for the next one.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.SampleRequest.v1")]
pub struct SampleRequest {
    pub run_id: u64,
    pub seq: u64,
    pub batch: u32,
    pub n_updates: u32,
    pub beta: f32,
    pub table: u8,
    pub _pad: [u8; 3],
    pub updates: [PriorityUpdate; MAX_BATCH],
}

/// replay → learner: one sampled transition, where it lives and its importance weight.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.SampledTransition.v1")]
pub struct SampledTransition {
    pub key: u64,
    pub slot: u32,
    pub weight: f32,
    pub transition: Transition,
}

pub const METRIC_EPISODE: u8 = 1;
pub const METRIC_NODE: u8 = 2;
/// Learner progress: counters [updates, env steps seen by the replay, policy version,
/// hand-over rows]; values [td loss, mean Q, updates per second, mean sample age in inserts].
pub const METRIC_LEARNER: u8 = 3;
/// Replay progress (the skills table): counters [inserts, samples, size, inserts that arrived
/// while the rate limiter held the actors]; values [inserts per second, samples per second,
/// blocked fraction of the actor, size of the high-level table].
pub const METRIC_REPLAY: u8 = 4;
pub const NODE_ENV: u8 = 0;
pub const NODE_PLANNER: u8 = 1;
pub const NODE_EXECUTOR: u8 = 2;
pub const NODE_REPLAY: u8 = 3;
pub const NODE_LEARNER: u8 = 4;
pub const NODE_HIGH_LEARNER: u8 = 5;
pub const NODE_NAMES: [&str; 6] = ["env", "planner", "executor", "replay", "learner", "high_learner"];

/// Counters in `Metric::counters` for METRIC_NODE.
pub const C_TICKS: usize = 0;
pub const C_STALE: usize = 1;
pub const C_INVALID: usize = 2;
pub const C_FOREIGN: usize = 3;

/// A metric record: an episode's end (from env) or a node's counters (every node, ~1/s).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.Metric.v3")]
pub struct Metric {
    pub kind: u8,
    pub node: u8,
    /// Episode: the order of the chains that ran it (0 = ∞).
    pub order: u8,
    pub success: u8,
    pub pid: u32,
    pub steps: u32,
    pub ret: f32,
    /// Episode: its id. Env node counters: the episodes it has ended since it started.
    pub episode: u64,
    pub tick: u64,
    pub start_unix_ms: u64,
    pub end_unix_ms: u64,
    /// Node: ticks processed, stale dropped, invalid dropped, foreign-run dropped.
    pub counters: [u64; 4],
    /// Env node: median and 99th percentile of the tick round trip (observation published →
    /// next action accepted) over the last second, in µs.
    pub tick_p50_us: u32,
    pub tick_p99_us: u32,
    /// Learner and replay figures (see METRIC_LEARNER, METRIC_REPLAY).
    pub values: [f32; 4],
}

impl Metric {
    /// A node's counters record (~1/s from every node).
    pub fn node_counters(node: u8, tick: u64, counters: [u64; 4]) -> Metric {
        Metric { kind: METRIC_NODE, node, pid: std::process::id(), tick, counters, ..Default::default() }
    }
}

/// Hash of a run name (FNV-1a): carried in every header to catch messages from other runs.
pub fn run_id(run: &str) -> u64 {
    run.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

pub fn check_run_name(run: &str) -> Result<(), BusError> {
    let ok = !run.is_empty() && run.len() <= 40 && run.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(BusError::BadRunName(run.to_string()))
    }
}

/// The file prefix of a run's iceoryx2 domain. It ends in '.', which run names cannot hold, so
/// no run's prefix begins another's: `sos_demo.` is not a prefix of `sos_demo_a.`.
pub fn domain_prefix(run: &str) -> String {
    format!("sos_{run}.")
}

/// The iceoryx2 domain of a run: its own file prefix, so nothing is shared with other runs.
pub fn domain_config(run: &str) -> Result<Config, BusError> {
    check_run_name(run)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(domain_prefix(run).as_bytes()).map_err(ipc("prefix"))?;
    Ok(config)
}

/// The shared-memory files of a run's domain (for cleanup after the last node is gone).
pub fn domain_files(run: &str) -> Vec<std::path::PathBuf> {
    files_with_prefix(std::path::Path::new("/dev/shm"), &domain_prefix(run))
}

fn files_with_prefix(dir: &std::path::Path, prefix: &str) -> Vec<std::path::PathBuf> {
    std::fs::read_dir(dir).into_iter().flatten().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(prefix)).map(|e| e.path()).collect()
}

fn weights_service(high: bool) -> &'static str {
    if high {
        "high_weights"
    } else {
        "weights"
    }
}

/// Streams whose every sample must arrive (the replay server learns from all of them).
fn lossless(service: &str) -> bool {
    service == "transition"
}

/// Subscriber buffer and subscriber count per stream: metrics buffer deeply (a reader polling a
/// few times a second loses no episode record), and so do transitions; weights keep only the
/// newest (large samples: every slot is preallocated in shared memory).
fn qos(service: &str) -> (usize, usize) {
    match service {
        "metrics" => (256, 8),
        "weights" | "high_weights" => (1, 4),
        // The replay server must not lose transitions while it snapshots or serves a batch.
        "transition" => (256, 4),
        _ => (4, 8),
    }
}

pub type SampleClient = iceoryx2::port::client::Client<Ipc, SampleRequest, (), [SampledTransition], TickHeader>;
pub type SampleServer = iceoryx2::port::server::Server<Ipc, SampleRequest, (), [SampledTransition], TickHeader>;
pub type PendingSample = iceoryx2::pending_response::PendingResponse<Ipc, SampleRequest, (), [SampledTransition], TickHeader>;
pub type ActiveSample = iceoryx2::active_request::ActiveRequest<Ipc, SampleRequest, (), [SampledTransition], TickHeader>;
pub type Pub<T> = Publisher<Ipc, [T], TickHeader>;
pub type Sub<T> = Subscriber<Ipc, [T], TickHeader>;

/// One process's connection to a run's bus.
pub struct Bus {
    pub node: Node<Ipc>,
    pub run: String,
    pub run_id: u64,
}

impl Bus {
    pub fn open(run: &str, node_name: &str) -> Result<Bus, BusError> {
        set_log_level(LogLevel::Error);
        let config = domain_config(run)?;
        let name = NodeName::new(node_name).map_err(ipc("node name"))?;
        let node = NodeBuilder::new().name(&name).config(&config).create::<Ipc>().map_err(ipc("node"))?;
        // iceoryx2 installs its signal capture on first use: let it, then chain ours after it.
        let interrupted = node.wait(Duration::ZERO).is_err();
        let flag = termination_flag();
        if interrupted {
            flag.store(true, Ordering::Relaxed);
        }
        // Dead nodes of an earlier process (kill -9) leave resources behind: clean them now.
        let _ = node.try_cleanup_dead_nodes();
        Ok(Bus { node, run: run.to_string(), run_id: run_id(run) })
    }

    fn service_name(&self, what: &str) -> Result<ServiceName, BusError> {
        ServiceName::new(&format!("sos/{}/{what}", self.run)).map_err(ipc("service name"))
    }

    /// The one place a data service's settings are chosen. Every data stream keeps the newest
    /// sample as history for late joiners; the metrics stream buffers deeply so that a reader
    /// polling a few times a second loses no episode record.
    fn data<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        what: &str,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [T], TickHeader>, BusError> {
        self.node
            .service_builder(&self.service_name(what)?)
            .publish_subscribe::<[T]>()
            .user_header::<TickHeader>()
            .max_publishers(8)
            .max_subscribers(qos(what).1)
            .history_size(1)
            .subscriber_max_buffer_size(qos(what).0)
            .subscriber_max_borrowed_samples(2)
            // Transitions are never dropped: a full replay buffer blocks the executor instead.
            .enable_safe_overflow(!lossless(what))
            .max_nodes(16)
            .open_or_create()
            .map_err(ipc(what))
    }

    fn publisher<T: std::fmt::Debug + ZeroCopySend + 'static>(&self, what: &str, max_len: usize) -> Result<Pub<T>, BusError> {
        use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
        let strategy = if lossless(what) { BackpressureStrategy::RetryUntilDelivered } else { BackpressureStrategy::DiscardData };
        let factory = self.data::<T>(what)?;
        factory.publisher_builder().initial_max_slice_len(max_len).max_loaned_samples(2).backpressure_strategy(strategy).create().map_err(ipc(what))
    }

    fn subscriber<T: std::fmt::Debug + ZeroCopySend + 'static>(&self, what: &str) -> Result<Sub<T>, BusError> {
        self.data::<T>(what)?.subscriber_builder().buffer_size(qos(what).0).history_request(1).create().map_err(|e| {
            if format!("{e:?}").contains("ExceedsMaxSupportedSubscribers") {
                BusError::Ipc(format!("the run's {what} stream has its {} readers already (the launcher and attached monitors); detach one first", qos(what).1))
            } else {
                BusError::Ipc(format!("{what}: {e:?}"))
            }
        })
    }

    pub fn obs_publisher(&self, k: usize) -> Result<Pub<EnvObs>, BusError> {
        self.publisher("obs", k)
    }
    pub fn obs_subscriber(&self) -> Result<Sub<EnvObs>, BusError> {
        self.subscriber("obs")
    }
    pub fn command_publisher(&self, k: usize) -> Result<Pub<EnvCommand>, BusError> {
        self.publisher("command", k)
    }
    pub fn command_subscriber(&self) -> Result<Sub<EnvCommand>, BusError> {
        self.subscriber("command")
    }
    pub fn action_publisher(&self, k: usize) -> Result<Pub<EnvAction>, BusError> {
        self.publisher("action", k)
    }
    pub fn action_subscriber(&self) -> Result<Sub<EnvAction>, BusError> {
        self.subscriber("action")
    }
    pub fn transition_publisher(&self, k: usize) -> Result<Pub<Transition>, BusError> {
        self.publisher("transition", k)
    }
    pub fn transition_subscriber(&self) -> Result<Sub<Transition>, BusError> {
        self.subscriber("transition")
    }
    pub fn metric_publisher(&self) -> Result<Pub<Metric>, BusError> {
        self.publisher("metrics", METRICS_PER_SAMPLE)
    }

    pub fn metric_subscriber(&self) -> Result<Sub<Metric>, BusError> {
        self.subscriber("metrics")
    }

    /// Versioned weights (learner → executor; with `high`, high-level learner → planner): the
    /// flat parameter vector, header `policy_version`; late joiners get the newest from history.
    pub fn weights_publisher(&self, high: bool, len: usize) -> Result<Pub<f32>, BusError> {
        self.publisher(weights_service(high), len)
    }
    pub fn weights_subscriber(&self, high: bool) -> Result<Sub<f32>, BusError> {
        self.subscriber(weights_service(high))
    }
    pub fn replay_status_publisher(&self) -> Result<Pub<ReplayStatus>, BusError> {
        self.publisher("replay_status", 1)
    }
    pub fn replay_status_subscriber(&self) -> Result<Sub<ReplayStatus>, BusError> {
        self.subscriber("replay_status")
    }

    /// The one place the batch service's settings are chosen (learner ↔ replay, same host).
    fn sampling(&self) -> Result<iceoryx2::service::port_factory::request_response::PortFactory<Ipc, SampleRequest, (), [SampledTransition], TickHeader>, BusError> {
        self.node
            .service_builder(&self.service_name("sample")?)
            .request_response::<SampleRequest, [SampledTransition]>()
            .response_user_header::<TickHeader>()
            .max_clients(2)
            .max_servers(2)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .max_borrowed_responses_per_pending_response(2)
            .enable_safe_overflow_for_requests(true)
            .enable_safe_overflow_for_responses(true)
            .max_nodes(16)
            .open_or_create()
            .map_err(ipc("sample"))
    }

    pub fn sample_client(&self) -> Result<SampleClient, BusError> {
        self.sampling()?.client_builder().create().map_err(ipc("sample client"))
    }

    pub fn sample_server(&self) -> Result<SampleServer, BusError> {
        self.sampling()?.server_builder().initial_max_slice_len(MAX_BATCH).create().map_err(ipc("sample server"))
    }

    fn wake(&self, node: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, BusError> {
        self.node.service_builder(&self.service_name(&format!("wake/{node}"))?).event().max_notifiers(8).max_listeners(4).max_nodes(16).open_or_create().map_err(ipc("wake"))
    }

    /// The listener a node blocks on.
    pub fn wake_listener(&self, node: &str) -> Result<Listener<Ipc>, BusError> {
        self.wake(node)?.listener_builder().create().map_err(ipc("listener"))
    }

    /// Wakes `node` after sending it something.
    pub fn wake_notifier(&self, node: &str) -> Result<Notifier<Ipc>, BusError> {
        self.wake(node)?.notifier_builder().create().map_err(ipc("notifier"))
    }

    pub fn header(&self, tick: u64, policy_version: u64) -> TickHeader {
        TickHeader { tick, run_id: self.run_id, policy_version, sender_pid: std::process::id(), _pad: 0 }
    }

    /// False once SIGTERM or SIGINT arrived (the node's shutdown path), and from then on.
    pub fn alive(&self) -> bool {
        self.wait(Duration::ZERO)
    }

    /// Sleeps up to `d` (less when a signal comes); false once SIGTERM or SIGINT arrived.
    pub fn wait(&self, d: Duration) -> bool {
        let flag = termination_flag();
        if flag.load(Ordering::Relaxed) {
            return false;
        }
        if self.node.wait(d).is_err() {
            flag.store(true, Ordering::Relaxed);
        }
        !flag.load(Ordering::Relaxed)
    }
}

/// Set for good by SIGINT or SIGTERM. iceoryx2 keeps only the *last* signal and clears it when
/// read, so a SIGCONT right after a SIGTERM (GNU `timeout` sends exactly that) would erase the
/// request to stop; this flag cannot be overwritten.
fn termination_flag() -> &'static std::sync::Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<std::sync::Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = std::sync::Arc::new(AtomicBool::new(false));
        for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            // Chains to the handler installed before (iceoryx2's), which keeps working.
            if let Err(e) = signal_hook::flag::register(signal, flag.clone()) {
                tracing::warn!("cannot watch signal {signal}: {e}");
            }
        }
        flag
    })
}

/// Sends `items` as one sample with `header`. Returns how many subscribers got it.
pub fn send<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(publisher: &Pub<T>, header: TickHeader, items: &[T]) -> Result<usize, BusError> {
    let mut sample = publisher.loan_slice_uninit(items.len()).map_err(ipc("loan"))?;
    *sample.user_header_mut() = header;
    let sample = sample.write_from_slice(items);
    sample.send().map_err(ipc("send"))
}

/// Drains `sub`, keeping the newest sample of this run in `out`: returns its header when one
/// arrived, and counts samples of other runs in `foreign` (they are dropped).
pub fn receive_newest<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(sub: &Sub<T>, run_id: u64, out: &mut Vec<T>, foreign: &mut u64) -> Result<Option<TickHeader>, BusError> {
    let mut header = None;
    while let Some(s) = sub.receive().map_err(ipc("receive"))? {
        if s.user_header().run_id != run_id {
            *foreign += 1;
            continue;
        }
        out.clear();
        out.extend_from_slice(s.payload());
        header = Some(*s.user_header());
    }
    Ok(header)
}

/// Blocks until a notification arrives or `timeout` passes, consuming every pending one; polls
/// for the first `spin` before it sleeps.
pub fn wait(listener: &Listener<Ipc>, spin: Duration, timeout: Duration) {
    // Polling first: waking a process that sleeps on the event costs ~40 µs on this kind of VM
    // (the idle vCPU halts), more than a whole tick of work.
    if !spin.is_zero() {
        let start = std::time::Instant::now();
        loop {
            let mut got = false;
            let _ = listener.try_wait(|_| got = true);
            if got {
                let _ = listener.try_wait(|_| {});
                return;
            }
            if start.elapsed() >= spin {
                break;
            }
            std::hint::spin_loop();
        }
    }
    let _ = listener.timed_wait(|_| {}, timeout);
    let _ = listener.try_wait(|_| {});
}

pub fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

impl Transition {
    /// Compact bytes for replay snapshots: the fixed fields, then `obs_len` bytes of s and s'.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let n = (self.obs_len as usize).min(MAX_OBS_LEN);
        out.extend_from_slice(&self.episode.to_le_bytes());
        out.extend_from_slice(&self.policy_version.to_le_bytes());
        out.extend_from_slice(&self.step.to_le_bytes());
        out.push(self.action);
        out.extend_from_slice(&self.chain);
        out.extend_from_slice(&[self.chain_len, self.terminated, self.truncated, self.steps]);
        out.extend_from_slice(&(n as u16).to_le_bytes());
        out.extend_from_slice(&self.reward.to_le_bytes());
        for r in &self.skill_rewards {
            out.extend_from_slice(&r.to_le_bytes());
        }
        out.extend_from_slice(&self.s[..n]);
        out.extend_from_slice(&self.s_next[..n]);
    }

    /// The inverse of `encode`; None for bytes that are not a whole transition.
    pub fn decode(b: &[u8]) -> Option<Transition> {
        const FIXED: usize = 8 + 4 + 4 + 1 + MAX_ORDER + 4 + 2 + 4 + 4 * MAX_SKILLS;
        if b.len() < FIXED {
            return None;
        }
        let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap());
        let n = u16::from_le_bytes(b[FIXED - 4 - 4 * MAX_SKILLS - 2..FIXED - 4 - 4 * MAX_SKILLS].try_into().unwrap()) as usize;
        if n > MAX_OBS_LEN || b.len() != FIXED + 2 * n {
            return None;
        }
        let mut t = Transition {
            episode: u64::from_le_bytes(b[0..8].try_into().unwrap()),
            policy_version: u32_at(8),
            step: u32_at(12),
            action: b[16],
            chain: b[17..17 + MAX_ORDER].try_into().unwrap(),
            chain_len: b[17 + MAX_ORDER],
            terminated: b[18 + MAX_ORDER],
            truncated: b[19 + MAX_ORDER],
            obs_len: n as u16,
            table: TABLE_SKILLS,
            steps: b[20 + MAX_ORDER],
            reward: f32::from_bits(u32_at(23 + MAX_ORDER)),
            skill_rewards: [0.0; MAX_SKILLS],
            s: [0; MAX_OBS_LEN],
            s_next: [0; MAX_OBS_LEN],
        };
        for (g, r) in t.skill_rewards.iter_mut().enumerate() {
            *r = f32::from_bits(u32_at(27 + MAX_ORDER + 4 * g));
        }
        t.s[..n].copy_from_slice(&b[FIXED..FIXED + n]);
        t.s_next[..n].copy_from_slice(&b[FIXED + n..]);
        Some(t)
    }
}

// The payload layouts, pinned: a field added, removed or resized changes one of these, and the
// type's `type_name` version must change with it (DESIGN.md "Conventions").
const _: () = {
    use std::mem::size_of;
    assert!(size_of::<TickHeader>() == 32);
    assert!(size_of::<EnvObs>() == 312);
    assert!(size_of::<EnvCommand>() == 16);
    assert!(size_of::<EnvAction>() == 24);
    assert!(size_of::<Transition>() == 568);
    assert!(size_of::<ReplayStatus>() == 48);
    assert!(size_of::<PriorityUpdate>() == 16);
    assert!(size_of::<SampleRequest>() == 4128);
    assert!(size_of::<SampledTransition>() == 584);
    assert!(size_of::<Metric>() == 104);
};

#[cfg(test)]
mod tests {
    use super::*;

    /// Two live domains whose run names share a beginning (`d<pid>` and `d<pid>_a`): each
    /// one's files are its own, so stopping one cannot remove the other's.
    #[test]
    fn a_runs_files_are_never_another_runs() {
        let short = format!("prefix{}", std::process::id());
        let long = format!("{short}_a");
        let a = Bus::open(&short, "t").unwrap();
        let b = Bus::open(&long, "t").unwrap();
        let _pa = a.metric_publisher().unwrap();
        let _pb = b.metric_publisher().unwrap();
        let (fa, fb) = (domain_files(&short), domain_files(&long));
        assert!(!fa.is_empty() && !fb.is_empty(), "each domain has shared memory: {fa:?} {fb:?}");
        let overlap = fa.iter().any(|f| fb.contains(f));
        drop((_pa, _pb, a, b));
        for f in domain_files(&short).into_iter().chain(domain_files(&long)) {
            let _ = std::fs::remove_file(f);
        }
        assert!(!overlap, "{fa:?} and {fb:?} overlap");
    }

    #[test]
    fn transitions_round_trip_through_snapshot_bytes() {
        let mut t = Transition {
            episode: 77,
            policy_version: 3,
            step: 9,
            action: 4,
            chain: [1, 0, 0, 0],
            chain_len: 2,
            terminated: 1,
            truncated: 0,
            obs_len: 34,
            table: TABLE_SKILLS,
            steps: 3,
            reward: 1.0,
            skill_rewards: [1.0, 0.0, 0.25, 0.0, 0.0, 0.5],
            s: [0; MAX_OBS_LEN],
            s_next: [0; MAX_OBS_LEN],
        };
        t.s[..34].fill(6);
        t.s_next[33] = 2;
        let mut b = Vec::new();
        t.encode(&mut b);
        let r = Transition::decode(&b).unwrap();
        assert_eq!((r.episode, r.action, r.chain, r.chain_len, r.skill_rewards, r.s, r.s_next), (t.episode, t.action, t.chain, t.chain_len, t.skill_rewards, t.s, t.s_next));
        assert_eq!((r.steps, r.reward, r.terminated, r.truncated, r.obs_len), (3, 1.0, 1, 0, 34));
        assert!(Transition::decode(&b[..b.len() - 1]).is_none());
    }
}
