//! The wire between the nodes: `#[repr(C)]` zero-copy payloads with pinned, versioned type
//! names, the service names under a run's prefix, and one `open_*` helper per service that sets
//! every QoS knob, so every process opens a service identically (iceoryx2 does not check the
//! settings an opener leaves out).
//!
//! Flows (docs/architecture.md): env →obs→ planner, executor; planner →command→ executor;
//! executor →action→ env; executor →transition→ replay; every node →metrics→ launcher/monitor.
//! Every data service has a wake-up event service per receiving node: a sender notifies the
//! receiver's `wake/<node>` after sending, so idle nodes block instead of spinning.
//!
//! Isolation: each run gets its own iceoryx2 domain (config prefix `sos_<run>.`), so runs and
//! tests never see each other. A run split over hosts has one part per host, named `RUN@HOST`,
//! each with its own domain (`sos-<host>.<run>.`); the bridge node joins them over Zenoh.

use iceoryx2::prelude::*;

mod action;
mod bus;
mod command;
pub mod frame;
mod metric;
mod obs;
mod replay;
mod shutdown;
pub use shutdown::running;
mod transition;

pub use action::*;
pub use bus::*;
pub use command::*;
pub use metric::*;
pub use obs::*;
pub use replay::*;
pub use transition::*;

pub type Ipc = ipc::Service;

/// Limits of the fixed-size payload fields (checked by the config before any node starts).
pub const MAX_ENVS: usize = 64;
pub const MAX_OBS_LEN: usize = 256;
/// The chain and per-skill fields are sized by what the simulators and networks take.
pub use sim::{MAX_ORDER, MAX_SKILLS};
/// At most this many metric records travel in one sample.
pub const METRICS_PER_SAMPLE: usize = 16;

/// The exit code of a node that refuses to run as configured (a host part whose config differs
/// from its peers'): restarting it cannot help, so the launcher stops the run and quotes why.
pub const EXIT_REFUSED: u8 = 3;

#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("run name '{0}' must be 1–40 characters of a-z, A-Z, 0-9, - and _")]
    BadRunName(String),
    #[error("host name '{0}' must be 1–40 characters of a-z, A-Z, 0-9, - and _")]
    BadHostName(String),
    #[error("iceoryx2: {0}")]
    Ipc(String),
}

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> BusError + '_ {
    move |e| BusError::Ipc(format!("{what}: {e:?}"))
}

/// Carried by every data sample: the run's tick, the run id (a hash of its name) and, for
/// anything learned, the policy version, so late joiners and restarted nodes resynchronise.
/// `origin` names the host part the sender runs in (a hash of its host name; 0 in a run on one
/// host), so that (origin, sender_pid) names one sender across hosts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.TickHeader.v2")]
pub struct TickHeader {
    pub tick: u64,
    pub run_id: u64,
    pub policy_version: u64,
    pub sender_pid: u32,
    pub origin: u32,
}

impl TickHeader {
    /// One sender across every host of a run.
    pub fn sender(&self) -> u64 {
        (self.origin as u64) << 32 | self.sender_pid as u64
    }
}

// The payload layouts, pinned: a field added, removed or resized changes one of these, and the
// type's `type_name` version must change with it.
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
