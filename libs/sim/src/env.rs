//! The vectorised environment that steps K environments in lockstep
//! without allocating (what the env node runs).

use crate::core::*;
pub use crate::registry::{Env, EnvConfig, Task};
use crate::rng::Rng;

/// K environments stepped in lockstep. A finished episode is reset at once and its observation
/// is the new episode's first; the step's `StepResult` still reports how the old one ended.
pub struct VecEnv {
    pub envs: Vec<Env>,
    rngs: Vec<Rng>,
    /// Episode counter per environment (starts at 0, +1 on every reset).
    pub episode: Vec<u64>,
    obs_len: usize,
}

impl VecEnv {
    pub fn new(config: &EnvConfig, k: usize, seed: u64) -> VecEnv {
        let mut rngs: Vec<Rng> = (0..k as u64).map(|i| Rng::derived(seed, i)).collect();
        let envs = rngs.iter_mut().map(|r| Env::new(config, r)).collect();
        VecEnv {
            envs,
            rngs,
            episode: vec![0; k],
            obs_len: config.obs_len(),
        }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn obs_len(&self) -> usize {
        self.obs_len
    }

    /// Writes all K observations, back to back, into `obs` (`len() * obs_len()` bytes).
    pub fn write_obs(&self, obs: &mut [u8]) {
        for (env, out) in self.envs.iter().zip(obs.chunks_exact_mut(self.obs_len)) {
            env.write_obs(out);
        }
    }

    /// Steps every environment with its action, resets finished ones, and writes the results
    /// and the next observations. No allocation.
    pub fn step(&mut self, actions: &[u8], results: &mut [StepResult], obs: &mut [u8]) {
        let it = self
            .envs
            .iter_mut()
            .zip(self.rngs.iter_mut())
            .zip(self.episode.iter_mut());
        for ((((env, rng), episode), (&a, r)), out) in it
            .zip(actions.iter().zip(results.iter_mut()))
            .zip(obs.chunks_exact_mut(self.obs_len))
        {
            *r = env.step(a);
            if r.done() {
                env.reset(rng);
                *episode += 1;
            }
            env.write_obs(out);
        }
    }
}

/// Whether skill-task training may run `chain` for an episode: it starts with the episode's
/// skill (`first`; None: any), and none of its later skills is done yet (`done`, a
/// [`Env::skills_done_mask`]). The sampler planner's rule, and `inprocess::skills`'s.
pub fn chain_fits(chain: &[u8], first: Option<u8>, done: u8) -> bool {
    chain.first().is_some_and(|&g| first.is_none_or(|f| f == g))
        && chain[1..].iter().all(|&h| done & (1 << h) == 0)
}

impl Env {
    /// Bit g set when skill g's goal already holds (Placement: the ball is in the zone;
    /// Crafting: the resource is held).
    pub fn skills_done_mask(&self) -> u8 {
        (0..self.domain().num_skills() as u8)
            .filter(|&g| self.skill_done(Skill(g)))
            .fold(0, |m, g| m | (1 << g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_has_a_code_that_names_it_back() {
        for domain in [Domain::Placement, Domain::Crafting] {
            let all = Task::all(domain);
            assert!(Task::composite_tasks(domain)
                .iter()
                .all(|t| all.contains(t)));
            for (i, &t) in all.iter().enumerate() {
                assert_eq!(t.code() as usize, i, "{}: its index in Task::all", t.name());
                assert_eq!(Task::from_code(domain, t.code()), Some(t), "{}", t.name());
            }
            assert_eq!(Task::from_code(domain, all.len() as u8), None);
            assert_eq!(Task::from_code(domain, 200), None);
        }
    }
}
