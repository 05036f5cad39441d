//! A node set's life: its programs started as processes with their environment and logs
//! ([`process`]), supervised until the run ends (restarts, hang detection, the metrics file, the
//! status; [`supervise`]), the control requests of a live run ([`control`]) and the live swap of
//! one node ([`swap`]).

pub mod control;
pub mod process;
pub mod supervise;
pub mod swap;
