//! `obs`: env → planner, executor, every tick.

use iceoryx2::prelude::*;

use crate::{MAX_OBS_LEN, MAX_SKILLS};

/// One environment's state after a tick.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("sos.EnvObs.v3")]
pub struct EnvObs {
    /// Run-wide episode id (unique across the K environments).
    pub episode: u64,
    /// The environment's step counter (0 at an episode's first observation).
    pub step: u32,
    pub obs_len: u16,
    /// Bit g: skill g's goal already holds / its item is held (the sketch follower skips it).
    pub skills_done: u8,
    /// Bit g: skill g succeeded on the step that led here.
    pub skill_success: u8,
    pub terminated: u8,
    pub truncated: u8,
    /// 1 on an episode's first observation.
    pub first: u8,
    /// The object id under the agent (Crafting), which the observation draws over: the oracle
    /// executor needs it to search the real state; learned policies ignore it.
    pub under: u8,
    /// The skill of a skill-task episode (pre-training: the planner's chains start with it),
    /// NO_SKILL for a composite task.
    pub task_skill: u8,
    /// The episode's task (`sim::Task::code`, within the run's domain): a planner that maps
    /// its actions onto the task's sketch reads it when tasks are drawn per episode.
    pub task: u8,
    pub _pad: [u8; 2],
    pub reward: f32,
    pub skill_rewards: [f32; MAX_SKILLS],
    pub obs: [u8; MAX_OBS_LEN],
}

pub const NO_SKILL: u8 = 0xFF;

impl EnvObs {
    /// Whether a sample is one tick of this run's env: one observation per environment, each of
    /// the env's length.
    pub fn tick_fits(items: &[EnvObs], envs: usize, obs_len: usize) -> bool {
        items.len() == envs && items.iter().all(|o| o.obs_len as usize == obs_len)
    }
}
