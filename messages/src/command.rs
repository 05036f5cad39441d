//! `command`: planner → executor, every tick.

use iceoryx2::prelude::*;

use crate::MAX_ORDER;

/// The skill chain an environment runs (planner → executor), g1 first.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.EnvCommand.v1")]
pub struct EnvCommand {
    pub episode: u64,
    pub chain: [u8; MAX_ORDER],
    pub chain_len: u8,
    /// The planner's order setting (0 = the whole remaining sketch).
    pub order: u8,
    pub _pad: [u8; 2],
}

impl EnvCommand {
    /// Whether a sample is one tick of this run's planner: a command per environment, each a
    /// chain of at most MAX_ORDER of the domain's `skills`.
    pub fn tick_fits(items: &[EnvCommand], envs: usize, skills: usize) -> bool {
        items.len() == envs
            && items.iter().all(|c| {
                (c.chain_len as usize) <= MAX_ORDER
                    && c.chain[..c.chain_len as usize]
                        .iter()
                        .all(|&g| (g as usize) < skills)
            })
    }
}
