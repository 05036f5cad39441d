//! The learning pipelines in one deterministic process, without the bus: a run config's skill
//! stage ([`skills`]: the learning test, `examples/placement_seeds.rs`) and a high-level stage
//! over frozen skills ([`high`]: `sos train-high`). They run what the nodes run (the same
//! network, learner, replay tables and composition, from `agent`), in one loop whose result a
//! seed fixes.

pub mod high;
pub mod skills;
