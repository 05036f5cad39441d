//! The monitor node: attaches to a run by name and shows, live, its nodes (alive, pid,
//! restarts), ticks and env steps per second, episodes, success and mean return over a recent
//! window per task and per order, dropped messages, and the learner's and replay's figures.
//!
//! It is a subscriber of the run's `metrics` stream (safe overflow: a slow or stopped monitor
//! never holds a publisher back, so attaching or detaching changes nothing in the run). What
//! happened before it attached it reads from the run's metrics file, which the launcher appends
//! every record to; the two overlap and episodes are counted once.
//!
//! - `aggregate`: records → snapshot (also used by the launcher for `status.json`);
//! - `record`: the metrics file's JSON lines;
//! - `runs`: the run folder (node table, paths) shared with the launcher;
//! - `io`: the attach loop and the text view.

pub mod aggregate;
pub mod io;
pub mod record;
pub mod runs;

pub use aggregate::{progress_line, Aggregator, Snapshot};
