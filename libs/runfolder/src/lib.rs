//! A run's folder `runs/<RUN>/` and what is read from it: the launcher writes it, and the
//! monitor, `sos ps`, `sos eval`, `sos export` and the control commands read it, live or after
//! the run ended.
//!
//! - `runs`: the folder itself (paths, the launcher's node table and state, the status
//!   snapshot, the control requests `sos swap` leaves for the launcher);
//! - `record`: the metrics file's JSON lines;
//! - `aggregate`: records → a run's snapshot (nodes, rates, success and return over a recent
//!   window per task and per order, the learner's and replay's figures).

pub mod aggregate;
pub mod record;
pub mod runs;

pub use aggregate::{progress_line, Aggregator, Snapshot};
