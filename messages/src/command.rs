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
