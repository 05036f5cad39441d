//! The bus: a run's own iceoryx2 domain, one `open_*` helper per service with every QoS knob
//! set, and sending, receiving and waiting.

use std::sync::atomic::Ordering;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::shutdown::termination_flag;
use crate::*;

/// Hash of a run name (FNV-1a): carried in every header to catch messages from other runs.
pub fn run_id(run: &str) -> u64 {
    run.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

pub fn check_run_name(run: &str) -> Result<(), BusError> {
    let ok = !run.is_empty()
        && run.len() <= 40
        && run
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(BusError::BadRunName(run.to_string()))
    }
}

/// A host name (`[hosts.NAME]`, `sos run --host NAME`): the characters of a run name.
pub fn check_host_name(host: &str) -> Result<(), BusError> {
    check_run_name(host).map_err(|_| BusError::BadHostName(host.to_string()))
}

/// The part of run `run` on host `host`: what its launcher, run folder and nodes are named.
pub fn part_name(run: &str, host: &str) -> String {
    format!("{run}@{host}")
}

/// A run's name and, for a part of a run split over hosts (`RUN@HOST`), its host.
pub fn split_part(name: &str) -> (&str, Option<&str>) {
    match name.split_once('@') {
        Some((run, host)) => (run, Some(host)),
        None => (name, None),
    }
}

/// A run name, or a part name `RUN@HOST`.
pub fn check_part_name(name: &str) -> Result<(), BusError> {
    match split_part(name) {
        (run, Some(host)) => check_run_name(run).and_then(|()| check_host_name(host)),
        (run, None) => check_run_name(run),
    }
}

/// Which host part a sender runs in, as its headers say (`TickHeader::origin`): 0 on one host.
pub fn origin(part: &str) -> u32 {
    match split_part(part).1 {
        Some(host) => (run_id(host) as u32).max(1),
        None => 0,
    }
}

/// The seed of a host part's actors: the run's own on one host, a different one on each actor
/// host, so that two hosts never play the same episodes.
pub fn part_seed(seed: u64, origin: u32) -> u64 {
    if origin == 0 {
        seed
    } else {
        seed ^ ((origin as u64) << 32 | origin as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
    }
}

/// The first episode id of a host part's env: its origin in the high half, so that episode ids
/// are unique across the hosts of a run.
pub fn first_episode(origin: u32) -> u64 {
    (origin as u64) << 32
}

/// The file prefix of a run's iceoryx2 domain, or of one host part's (`sos-<host>.<run>.`). It
/// ends in '.', which names cannot hold, so no run's prefix begins another's: `sos_demo.` is
/// not a prefix of `sos_demo_a.`, nor of a part's (those begin `sos-`), and `sos-a.b_c.` is
/// not `sos-a_b.c.`.
pub fn domain_prefix(part: &str) -> String {
    match split_part(part) {
        (run, Some(host)) => format!("sos-{host}.{run}."),
        (run, None) => format!("sos_{run}."),
    }
}

/// Where iceoryx2 keeps a domain's shared-memory files on Linux.
const SHM: &str = "/dev/shm";

/// The machine-wide lock file of a run's (or a host part's) name, beside its shared memory: the
/// domain is named by the name alone, so one launcher per name may run on a machine, whatever
/// folder it runs from. It begins `sos.`, which no domain's prefix does (`sos_`, `sos-`).
pub fn launcher_lock_path(part: &str) -> std::path::PathBuf {
    std::path::Path::new(SHM).join(format!("sos.launcher.{part}"))
}

/// The iceoryx2 domain of a run (or of a host part): its own file prefix, so nothing is shared
/// with other runs or parts.
pub fn domain_config(run: &str) -> Result<Config, BusError> {
    check_part_name(run)?;
    let mut config = Config::default();
    config.global.prefix = FileName::new(domain_prefix(run).as_bytes()).map_err(ipc("prefix"))?;
    Ok(config)
}

/// The shared-memory files of a run's domain (for cleanup after the last node is gone).
pub fn domain_files(run: &str) -> Vec<std::path::PathBuf> {
    files_with_prefix(std::path::Path::new(SHM), &domain_prefix(run))
}

fn files_with_prefix(dir: &std::path::Path, prefix: &str) -> Vec<std::path::PathBuf> {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .map(|e| e.path())
        .collect()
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

pub type SampleClient =
    iceoryx2::port::client::Client<Ipc, SampleRequest, (), [SampledTransition], TickHeader>;
pub type SampleServer =
    iceoryx2::port::server::Server<Ipc, SampleRequest, (), [SampledTransition], TickHeader>;
pub type PendingSample = iceoryx2::pending_response::PendingResponse<
    Ipc,
    SampleRequest,
    (),
    [SampledTransition],
    TickHeader,
>;
pub type ActiveSample = iceoryx2::active_request::ActiveRequest<
    Ipc,
    SampleRequest,
    (),
    [SampledTransition],
    TickHeader,
>;
pub type Pub<T> = Publisher<Ipc, [T], TickHeader>;
pub type Sub<T> = Subscriber<Ipc, [T], TickHeader>;

/// One process's connection to a run's bus (on a run split over hosts, to its host part's).
pub struct Bus {
    pub node: Node<Ipc>,
    /// The run's name (without the host of a part).
    pub run: String,
    /// The hash of the run's name: the same on every host part.
    pub run_id: u64,
    /// This host part (`TickHeader::origin`).
    pub origin: u32,
}

impl Bus {
    /// Opens `run`'s bus, or a host part's (`RUN@HOST`) as node `node_name`.
    pub fn open(run: &str, node_name: &str) -> Result<Bus, BusError> {
        set_log_level(LogLevel::Error);
        let config = domain_config(run)?;
        let name = NodeName::new(node_name).map_err(ipc("node name"))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .create::<Ipc>()
            .map_err(ipc("node"))?;
        // iceoryx2 installs its signal capture on first use: let it, then chain ours after it.
        let interrupted = node.wait(Duration::ZERO).is_err();
        let flag = termination_flag();
        if interrupted {
            flag.store(true, Ordering::Relaxed);
        }
        // Dead nodes of an earlier process (kill -9) leave resources behind: clean them now.
        let _ = node.try_cleanup_dead_nodes();
        let name = split_part(run).0;
        Ok(Bus {
            node,
            run: name.to_string(),
            run_id: run_id(name),
            origin: origin(run),
        })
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
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [T], TickHeader>,
        BusError,
    > {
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

    fn publisher<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        what: &str,
        max_len: usize,
    ) -> Result<Pub<T>, BusError> {
        use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
        let strategy = if lossless(what) {
            BackpressureStrategy::RetryUntilDelivered
        } else {
            BackpressureStrategy::DiscardData
        };
        let factory = self.data::<T>(what)?;
        factory
            .publisher_builder()
            .initial_max_slice_len(max_len)
            .max_loaned_samples(2)
            .backpressure_strategy(strategy)
            .create()
            .map_err(ipc(what))
    }

    fn subscriber<T: std::fmt::Debug + ZeroCopySend + 'static>(
        &self,
        what: &str,
    ) -> Result<Sub<T>, BusError> {
        // A lossless stream's history is a sample its readers already had (or another reader
        // took): a new reader starts with what comes next.
        let history = if lossless(what) { 0 } else { 1 };
        self.data::<T>(what)?.subscriber_builder().buffer_size(qos(what).0).history_request(history).create().map_err(|e| {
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
    fn sampling(
        &self,
    ) -> Result<
        iceoryx2::service::port_factory::request_response::PortFactory<
            Ipc,
            SampleRequest,
            (),
            [SampledTransition],
            TickHeader,
        >,
        BusError,
    > {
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
        self.sampling()?
            .client_builder()
            .create()
            .map_err(ipc("sample client"))
    }

    pub fn sample_server(&self) -> Result<SampleServer, BusError> {
        self.sampling()?
            .server_builder()
            .initial_max_slice_len(MAX_BATCH)
            .create()
            .map_err(ipc("sample server"))
    }

    fn wake(
        &self,
        node: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, BusError> {
        self.node
            .service_builder(&self.service_name(&format!("wake/{node}"))?)
            .event()
            .max_notifiers(8)
            .max_listeners(4)
            .max_nodes(16)
            .open_or_create()
            .map_err(ipc("wake"))
    }

    /// The listener a node blocks on.
    pub fn wake_listener(&self, node: &str) -> Result<Listener<Ipc>, BusError> {
        self.wake(node)?
            .listener_builder()
            .create()
            .map_err(ipc("listener"))
    }

    /// Wakes `node` after sending it something.
    pub fn wake_notifier(&self, node: &str) -> Result<Notifier<Ipc>, BusError> {
        self.wake(node)?
            .notifier_builder()
            .create()
            .map_err(ipc("notifier"))
    }

    pub fn header(&self, tick: u64, policy_version: u64) -> TickHeader {
        TickHeader {
            tick,
            run_id: self.run_id,
            policy_version,
            sender_pid: std::process::id(),
            origin: self.origin,
        }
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

/// Sends `items` as one sample with `header`. Returns how many subscribers got it.
pub fn send<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
    publisher: &Pub<T>,
    header: TickHeader,
    items: &[T],
) -> Result<usize, BusError> {
    let mut sample = publisher
        .loan_slice_uninit(items.len())
        .map_err(ipc("loan"))?;
    *sample.user_header_mut() = header;
    let sample = sample.write_from_slice(items);
    sample.send().map_err(ipc("send"))
}

/// Drains `sub`, keeping the newest sample of this run in `out`: returns its header when one
/// arrived, and counts samples of other runs in `foreign` (they are dropped).
pub fn receive_newest<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
    sub: &Sub<T>,
    run_id: u64,
    out: &mut Vec<T>,
    foreign: &mut u64,
) -> Result<Option<TickHeader>, BusError> {
    let mut invalid = 0;
    receive_newest_valid(sub, run_id, out, foreign, &mut invalid, |_| true)
}

/// As [`receive_newest`], keeping only samples whose payload passes `valid`: a malformed sample
/// that arrives after a good one (a damaged or foreign sender) is counted in `invalid` and
/// never hides the good one.
pub fn receive_newest_valid<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
    sub: &Sub<T>,
    run_id: u64,
    out: &mut Vec<T>,
    foreign: &mut u64,
    invalid: &mut u64,
    valid: impl Fn(&[T]) -> bool,
) -> Result<Option<TickHeader>, BusError> {
    let mut header = None;
    while let Some(s) = sub.receive().map_err(ipc("receive"))? {
        if s.user_header().run_id != run_id {
            *foreign += 1;
            continue;
        }
        if !valid(s.payload()) {
            *invalid += 1;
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
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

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
        assert!(
            !fa.is_empty() && !fb.is_empty(),
            "each domain has shared memory: {fa:?} {fb:?}"
        );
        let overlap = fa.iter().any(|f| fb.contains(f));
        drop((_pa, _pb, a, b));
        for f in domain_files(&short).into_iter().chain(domain_files(&long)) {
            let _ = std::fs::remove_file(f);
        }
        assert!(!overlap, "{fa:?} and {fb:?} overlap");
    }
}
