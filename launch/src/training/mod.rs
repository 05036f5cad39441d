//! Training runs: an arm's stages and their configs ([`train`]), the composed checks while a
//! stage trains ([`checks`]), experiments over seeds and domains ([`experiment`]) and their
//! results: Table 1, the figures and `results.csv` ([`results`]).

pub mod checks;
pub mod experiment;
pub mod results;
pub mod train;
