//! The bridge node (`sos-bridge`): one per host part of a run split over hosts. It carries the
//! run's publish-subscribe streams that must cross hosts between its host's iceoryx2 domain and
//! Zenoh: from actor hosts the transitions and metrics, from the learner host the weights and
//! the replay's status. No other node links Zenoh or knows whether its peers are local; the
//! learners' batch requests (request/response) never cross hosts.
//!
//! Every frame carries the sending bridge's epoch and sequence number; the receiving bridge
//! counts gaps, duplicates and late arrivals per sender and reports them in its heartbeat.

pub mod io;

pub use io::run;
