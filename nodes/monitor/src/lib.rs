//! The monitor node: attaches to a run by name and shows, live, its nodes (alive, pid,
//! restarts), ticks and env steps per second, episodes, success and mean return over a recent
//! window per task and per order, dropped messages, and the learner's and replay's figures.
//!
//! It is a subscriber of the run's `metrics` stream (safe overflow: a slow or stopped monitor
//! never holds a publisher back, so attaching or detaching changes nothing in the run). What
//! happened before it attached it reads from the run's metrics file, which the launcher appends
//! every record to; the two overlap and episodes are counted once.
//!
//! What it reads and how it aggregates it (the run folder, the metrics file's records, the
//! snapshot) is the `runfolder` library's, shared with the launcher; `io` is the attach loop and
//! the text view.

pub mod io;
