//! `sos bench bus --hosts 2`: what the bridge carries between two host parts on loopback,
//! against the local bus in the same command.
//!
//! Two real bridge processes (the learner host's and an actor host's) join two iceoryx2 domains
//! of one run over Zenoh on 127.0.0.1. This process publishes Placement transitions on the
//! actor side as fast as the lossless stream takes them (16 per sample, as K = 16 envs send)
//! and counts what arrives on the learner side; then weights of the paper's network go the other
//! way, one every 100 ms, each stamped with its send time, for the latency. The same publisher
//! and subscriber on one domain, without a bridge, is the baseline. The frames' encoding and
//! decoding is timed alone, so the cost splits into the bus's copies, serialisation and Zenoh.

use agent::RunSetup;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use messages::frame::{self, Stream};
use messages::{send, Bus, TickHeader, Transition};
use serde::Serialize;

use crate::cli::BenchBusArgs;

/// Transitions per sample: what the executor sends per tick at K = 16.
const PER_SAMPLE: usize = 16;

#[derive(Serialize, Default)]
pub struct BridgeBench {
    pub local_transitions_per_s: f64,
    pub bridge_transitions_per_s: f64,
    pub local_weights_latency_ms: (f64, f64),
    pub bridge_weights_latency_ms: (f64, f64),
    pub weights_floats: usize,
    /// Nanoseconds per transition: encoding and decoding a frame, the local bus alone, and what
    /// remains of the bridge's time per transition (Zenoh, the bridge's own loop and copies).
    pub serialise_ns: f64,
    pub local_bus_ns: f64,
    pub zenoh_and_rest_ns: f64,
    pub lost: u64,
}

fn transition(obs_len: usize, i: u64) -> Transition {
    let mut t = Transition {
        episode: i,
        policy_version: 1,
        step: (i % 100) as u32,
        action: (i % 7) as u8,
        chain: [0; messages::MAX_ORDER],
        chain_len: 1,
        terminated: 0,
        truncated: 0,
        obs_len: obs_len as u16,
        table: messages::TABLE_SKILLS,
        steps: 1,
        reward: 0.0,
        skill_rewards: [0.0; messages::MAX_SKILLS],
        s: [0; messages::MAX_OBS_LEN],
        s_next: [0; messages::MAX_OBS_LEN],
    };
    for k in 0..obs_len {
        t.s[k] = (k as u64 + i) as u8 % 5;
        t.s_next[k] = (k as u64 + i + 1) as u8 % 5;
    }
    t
}

/// Publishes transitions on `from` until `stop`, as fast as the lossless stream takes them;
/// returns how many went out.
fn flood(
    from: String,
    obs_len: usize,
    stop: Arc<AtomicBool>,
    sent: Arc<std::sync::atomic::AtomicU64>,
) -> Result<()> {
    let bus = Bus::open(&from, "bench_tx")?;
    let publisher = bus.transition_publisher(PER_SAMPLE)?;
    let wake = bus.wake_notifier("replay")?;
    let items: Vec<Transition> = (0..PER_SAMPLE as u64)
        .map(|i| transition(obs_len, i))
        .collect();
    let mut tick = 0u64;
    while !stop.load(Ordering::Relaxed) && bus.alive() {
        tick += 1;
        send(&publisher, bus.header(tick, 0), &items)?;
        let _ = wake.notify();
        sent.fetch_add(PER_SAMPLE as u64, Ordering::Relaxed);
    }
    Ok(())
}

/// Transitions per second from `from` to `to` over `seconds` after a second of warm-up, and
/// how many sent were never received once the sender stopped.
fn throughput(from: &str, to: &str, obs_len: usize, seconds: f64) -> Result<(f64, u64)> {
    let bus = Bus::open(to, "bench_rx")?;
    let sub = bus.transition_subscriber()?;
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let tx = {
        let (from, stop, sent) = (from.to_string(), stop.clone(), sent.clone());
        std::thread::spawn(move || flood(from, obs_len, stop, sent))
    };
    let mut received = 0u64;
    let drain = |received: &mut u64| -> Result<()> {
        // iceoryx2 catches SIGTERM and SIGINT for the bus: without this the bench would not stop.
        if !bus.alive() {
            bail!("interrupted");
        }
        while let Some(s) = sub
            .receive()
            .map_err(|e| anyhow::anyhow!("receiving: {e:?}"))?
        {
            *received += s.payload().len() as u64;
        }
        Ok(())
    };
    let warm = Instant::now();
    while warm.elapsed() < Duration::from_secs(1) {
        drain(&mut received)?;
    }
    let (t0, r0) = (Instant::now(), received);
    while t0.elapsed().as_secs_f64() < seconds {
        drain(&mut received)?;
    }
    let rate = (received - r0) as f64 / t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    tx.join()
        .map_err(|_| anyhow::anyhow!("the sender thread panicked"))??;
    let done = Instant::now();
    while done.elapsed() < Duration::from_secs(2) && received < sent.load(Ordering::Relaxed) {
        drain(&mut received)?;
    }
    Ok((rate, sent.load(Ordering::Relaxed).saturating_sub(received)))
}

/// Median and 99th percentile of the weights' latency from `from` to `to`, in ms: `n` vectors
/// of `len` floats, 100 ms apart, each stamped with its send time.
fn weights_latency(from: &str, to: &str, len: usize, n: usize) -> Result<(f64, f64)> {
    let tx = Bus::open(from, "bench_wtx")?;
    let rx = Bus::open(to, "bench_wrx")?;
    let publisher = tx.weights_publisher(false, len)?;
    let sub = rx.weights_subscriber(false)?;
    let weights = vec![0.5f32; len];
    let epoch = Instant::now();
    let mut latencies = Vec::new();
    // The first vectors set the route up; they are not counted.
    for i in 0..n + 3 {
        let sent_ns = epoch.elapsed().as_nanos() as u64;
        send(
            &publisher,
            TickHeader {
                policy_version: sent_ns,
                ..tx.header(i as u64, 0)
            },
            &weights,
        )?;
        let deadline = Instant::now() + Duration::from_millis(100);
        while Instant::now() < deadline {
            if let Some(s) = sub
                .receive()
                .map_err(|e| anyhow::anyhow!("receiving: {e:?}"))?
            {
                let at = epoch.elapsed().as_nanos() as u64;
                if i >= 3 && s.user_header().policy_version == sent_ns {
                    latencies.push((at - sent_ns) as f64 / 1e6);
                }
            }
            std::thread::sleep(Duration::from_micros(50));
        }
    }
    if latencies.len() < n / 2 {
        bail!(
            "only {} of {n} weight vectors arrived within 100 ms",
            latencies.len()
        );
    }
    latencies.sort_by(f64::total_cmp);
    let at = |q: f64| latencies[((latencies.len() - 1) as f64 * q).round() as usize];
    Ok((at(0.5), at(0.99)))
}

/// Nanoseconds per transition to encode a frame of `PER_SAMPLE` and decode it again.
fn serialise_ns(obs_len: usize) -> f64 {
    let items: Vec<Transition> = (0..PER_SAMPLE as u64)
        .map(|i| transition(obs_len, i))
        .collect();
    let header = TickHeader::default();
    let (mut buf, mut out) = (Vec::new(), Vec::new());
    let started = Instant::now();
    let mut rounds = 0u64;
    while started.elapsed() < Duration::from_millis(500) {
        for _ in 0..100 {
            frame::encode(&mut buf, Stream::Transition, 1, rounds, &header, &items);
            frame::decode::<Transition>(&buf, Stream::Transition, &mut out)
                .expect("a frame just written");
            rounds += 1;
        }
    }
    std::hint::black_box(&out);
    started.elapsed().as_nanos() as f64 / (rounds * PER_SAMPLE as u64) as f64
}

/// The run whose one domain, without a bridge, is the local baseline.
fn baseline(run: &str) -> String {
    format!("{run}local")
}

struct Bridges(Vec<Child>, String);

impl Drop for Bridges {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(c.id() as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
        for part in ["learner", "actors"] {
            crate::nodeset::process::remove_domain_files(&messages::part_name(&self.1, part));
        }
        // The local baseline's domain too, however the bench ended.
        crate::nodeset::process::remove_domain_files(&baseline(&self.1));
    }
}

pub fn run(a: &BenchBusArgs) -> Result<()> {
    if !(a.seconds > 0.0 && a.seconds.is_finite()) {
        bail!("--seconds must be a positive number, got {}", a.seconds);
    }
    let run = format!("benchbridge{}", std::process::id());
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let dir = std::env::temp_dir().join(format!("sos-bench-bridge-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let text = format!(
        "[env]\ndomain = \"placement\"\ntask = \"skills\"\nenvs = {PER_SAMPLE}\n[planner]\nkind = \"sampler\"\n[executor]\nbackend = \"learned\"\n[learner]\nenabled = true\n\
         [bridge]\nendpoint = \"tcp/127.0.0.1:{port}\"\n[hosts.learner]\nnodes = [\"replay\", \"learner\"]\n[hosts.actors]\nnodes = [\"env\", \"planner\", \"executor\"]\n"
    );
    let path = dir.join("bench.toml");
    std::fs::write(&path, &text)?;
    let config = config::RunConfig::load(&path, &[])?;
    let obs_len = config
        .env
        .env_config()
        .map_err(anyhow::Error::msg)?
        .obs_len();
    let weights_len = agent::net::param_count(&config.skills_spec().map_err(anyhow::Error::msg)?);
    let bin = crate::nodeset::process::node_binary(config::Node::Bridge)?;
    let mut bridges = Bridges(Vec::new(), run.clone());
    for host in ["learner", "actors"] {
        let log = std::fs::File::create(dir.join(format!("bridge-{host}.log")))?;
        let child = Command::new(&bin)
            .args(["--run", &messages::part_name(&run, host), "--config"])
            .arg(&path)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .context("starting a bridge")?;
        bridges.0.push(child);
    }
    let (learner, actors) = (
        messages::part_name(&run, "learner"),
        messages::part_name(&run, "actors"),
    );
    let local = baseline(&run);
    // The link is up once transitions cross (Zenoh's session start and connect take seconds).
    let up = Instant::now();
    loop {
        let (rate, _) = throughput(&actors, &learner, obs_len, 1.0)?;
        if rate > 0.0 {
            break;
        }
        if up.elapsed() > Duration::from_secs(60) {
            bail!(
                "the bridges did not link within 60 s (logs in {})",
                dir.display()
            );
        }
    }
    let mut r = BridgeBench {
        weights_floats: weights_len,
        ..Default::default()
    };
    let (local_rate, _) = throughput(&local, &local, obs_len, a.seconds)?;
    let (bridge_rate, lost) = throughput(&actors, &learner, obs_len, a.seconds)?;
    r.local_transitions_per_s = local_rate;
    r.bridge_transitions_per_s = bridge_rate;
    r.lost = lost;
    r.local_weights_latency_ms = weights_latency(&local, &local, weights_len, 20)?;
    r.bridge_weights_latency_ms = weights_latency(&learner, &actors, weights_len, 20)?;
    r.serialise_ns = serialise_ns(obs_len);
    r.local_bus_ns = 1e9 / local_rate;
    r.zenoh_and_rest_ns = (1e9 / bridge_rate - r.serialise_ns - r.local_bus_ns).max(0.0);
    drop(bridges);
    let _ = std::fs::remove_dir_all(&dir);
    if a.json {
        out!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    out!("transitions ({PER_SAMPLE} per sample, {obs_len}-byte observations), one sender, as fast as the lossless stream takes them:");
    out!("  local bus        {:>10.0}/s", r.local_transitions_per_s);
    out!(
        "  across the bridge {:>9.0}/s  (bridge/local {:.3}; {} sent after the last count never arrived)",
        r.bridge_transitions_per_s,
        r.bridge_transitions_per_s / r.local_transitions_per_s,
        r.lost
    );
    out!(
        "weights ({} floats, {:.1} MB), one every 100 ms, latency p50 / p99:",
        weights_len,
        weights_len as f64 * 4.0 / 1e6
    );
    out!(
        "  local bus        {:.3} / {:.3} ms",
        r.local_weights_latency_ms.0,
        r.local_weights_latency_ms.1
    );
    out!(
        "  across the bridge {:.3} / {:.3} ms",
        r.bridge_weights_latency_ms.0,
        r.bridge_weights_latency_ms.1
    );
    out!(
        "where a transition's {:.0} ns across the bridge go: serialisation {:.0} ns (encode + decode), the local bus {:.0} ns, Zenoh and the bridge's loop {:.0} ns",
        1e9 / r.bridge_transitions_per_s,
        r.serialise_ns,
        r.local_bus_ns,
        r.zenoh_and_rest_ns
    );
    Ok(())
}
