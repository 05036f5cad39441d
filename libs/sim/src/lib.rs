//! Placement and Crafting, exactly as docs/environments.md specifies them (the authors'
//! Minigrid-with-subtasks package, step for step), with text maps, rendering and the exact
//! n-th order oracles of the paper's Table 2. Pure domain code: no IPC, no allocation per step.
//!
//! - [`placement`], [`crafting`]: the two domains, each a [`domain::DomainModel`] registered in
//!   `registry.rs`, which generates [`Domain`], [`Task`], [`EnvConfig`] and [`Env`] over them;
//!   [`env::VecEnv`]: K environments in lockstep;
//! - [`textmap`]: parse and print layouts and mid-episode states; [`render`]: terminal and PNG;
//! - [`oracle`]: exact n-th order skills and the sketch-following composite oracle.

pub mod core;
pub mod crafting;
pub mod domain;
pub mod env;
pub mod oracle;
pub mod placement;
mod registry;
pub mod render;
pub mod rng;
pub mod textmap;

pub use crate::core::*;
pub use env::{chain_fits, Env, EnvConfig, Task, VecEnv};
pub use rng::Rng;
