//! `replay_status` (replay → actors) and `sample` (learner ⇄ replay, request/response).

use iceoryx2::prelude::*;

use crate::Transition;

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
#[type_name("sos.SampledTransition.v3")]
pub struct SampledTransition {
    pub key: u64,
    pub slot: u32,
    pub weight: f32,
    pub transition: Transition,
}

impl ReplayStatus {
    /// Whether a sample is one the replay sends: one status, a 0/1 flag and a time no later
    /// than a minute from now (a later one would pass the freshness test for good).
    pub fn plausible(items: &[ReplayStatus]) -> bool {
        matches!(items, [s] if s.accepting <= 1 && s.unix_ms <= crate::unix_ms() + 60_000)
    }
}
