//! Learning second-order skills (paper §3, Algorithm 1):
//!
//! - [`spec`]: what the network sees — per-cell object ids, direction, the domain's flags and
//!   one one-hot slot per chain position — and [`Chain`], a skill chain g1 → … → gn;
//! - [`net`]: the UVFA Q-network ψ(s, a, chain) in candle: per-cell embeddings, a 3-layer MLP
//!   and a dueling head, with the first layer computed exactly from per-(cell, object)
//!   projections so that a batch costs a gather instead of a dense product;
//! - [`relabel`]: the SOS reward r ← 1[r_g1 > ρ]·ψ̄(s, a, rest of chain), its next-state variant,
//!   termination on success, n-th order by recursion, and the double-DQN target;
//! - [`high`]: what the high level's actions stand for: the chains it chooses among;
//! - [`learner`]: one double-DQN step with PER importance weights, a host-side Huber gradient,
//!   gradient-norm clipping and Adam; checkpoints in safetensors;
//! - [`replay`] (the `sos-replay-table` crate, re-exported): prioritized replay tables (sum and
//!   min trees, FIFO eviction), the samples-per-insert rate limiter, and checksummed snapshot
//!   framing;
//!
//! The same pipeline in one deterministic process, without the bus, is the `sos-inprocess`
//! crate (`libs/inprocess`).

pub mod adam;
pub mod checkpoint;
pub mod eval;
pub mod high;
pub mod learner;
pub mod net;
pub mod relabel;
pub mod setup;
pub mod spec;

pub use high::HighActions;
pub use learner::{Learner, LearnerConfig, UpdateStats};
pub use net::{Params, Policy};
pub use setup::RunSetup;
pub use spec::{Chain, Spec, View};

pub use config::anneal;
pub use replay::{self, snapshot};

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// (Not a `source`: a cause chain would print the message twice.)
    #[error("candle: {0}")]
    Candle(candle_core::Error),
    #[error("{0}")]
    Invalid(String),
    #[error("{path}: {message}")]
    File { path: String, message: String },
}

impl From<candle_core::Error> for AgentError {
    fn from(e: candle_core::Error) -> Self {
        AgentError::Candle(e)
    }
}

pub type Result<T> = std::result::Result<T, AgentError>;
