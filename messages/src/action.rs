//! `action`: executor → env, every tick.

use iceoryx2::prelude::*;

use crate::MAX_ORDER;

/// One environment's action (executor → env), with the chain it served.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.EnvAction.v1")]
pub struct EnvAction {
    pub episode: u64,
    pub action: u8,
    pub order: u8,
    pub chain_len: u8,
    pub chain: [u8; MAX_ORDER],
    pub _pad: u8,
    pub policy_version: u32,
}
