//! The env node: steps K simulators in lockstep ticks. Subscribes to `action`; publishes `obs`
//! (per env: observation, every skill's reward and success, task reward, terminated /
//! truncated, episode id, step) and `metrics` (one record per finished episode, counters ~1/s).
//!
//! A finished episode is published as it ended (its terminal observation, which transitions
//! need as s'); the environment resets on the next tick and publishes the new episode's first
//! observation. An action for another tick or episode, or outside 0–6, is counted and dropped.

pub mod io;

use messages::{EnvAction, EnvObs, EpisodeRecord, Metric, Record, TickHeader, MAX_OBS_LEN};
use sim::{Env, EnvConfig, Rng, StepResult, Task, NUM_ACTIONS};

/// Why an incoming action message was (partly) dropped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Drops {
    pub stale: u64,
    pub invalid: u64,
    pub foreign: u64,
}

pub struct EnvNode {
    pub config: EnvConfig,
    envs: Vec<Env>,
    rngs: Vec<Rng>,
    episode: Vec<u64>,
    next_episode: u64,
    last: Vec<StepResult>,
    pending_reset: Vec<bool>,
    first: Vec<bool>,
    ret: Vec<f64>,
    order: Vec<u8>,
    start_ms: Vec<u64>,
    pub tick: u64,
    pub run_id: u64,
    pub env_steps: u64,
    pub drops: Drops,
    /// Episode ends since the last `take_finished`.
    finished: Vec<Metric>,
    /// Each episode draws one of these tasks uniformly (skill pre-training, or the high level over
    /// several composite tasks); empty: always the config's task.
    tasks: Vec<Task>,
}

impl EnvNode {
    pub fn new(config: EnvConfig, k: usize, seed: u64, run_id: u64) -> Self {
        Self::with_tasks(config, Vec::new(), k, seed, run_id)
    }

    /// Numbers the episodes from `first` on (the current ones included).
    pub fn number_episodes_from(&mut self, first: u64) {
        let k = self.episode.len() as u64;
        self.episode = (first..first + k).collect();
        self.next_episode = first + k;
    }

    /// An env node whose every episode runs one of `tasks`, uniformly (none: always the
    /// config's task).
    pub fn with_tasks(
        config: EnvConfig,
        tasks: Vec<Task>,
        k: usize,
        seed: u64,
        run_id: u64,
    ) -> Self {
        let mut rngs: Vec<Rng> = (0..k as u64).map(|i| Rng::derived(seed, i)).collect();
        let envs = rngs
            .iter_mut()
            .map(|r| {
                let mut env = Env::new(&config, r);
                if !tasks.is_empty() {
                    env.set_task(r.choose(&tasks))
                        .expect("tasks of the config's domain");
                    env.reset(r);
                }
                env
            })
            .collect();
        let now = messages::unix_ms();
        EnvNode {
            config,
            envs,
            rngs,
            episode: (0..k as u64).collect(),
            next_episode: k as u64,
            last: vec![StepResult::default(); k],
            pending_reset: vec![false; k],
            first: vec![true; k],
            ret: vec![0.0; k],
            order: vec![0; k],
            start_ms: vec![now; k],
            tick: 0,
            run_id,
            env_steps: 0,
            drops: Drops::default(),
            finished: Vec::new(),
            tasks,
        }
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Applies one action message. Returns true when the tick advanced (some environment acted).
    pub fn apply(&mut self, header: &TickHeader, actions: &[EnvAction]) -> bool {
        if header.run_id != self.run_id {
            self.drops.foreign += 1;
            return false;
        }
        if header.tick != self.tick {
            self.drops.stale += 1;
            return false;
        }
        let mut acted = false;
        for (i, a) in actions.iter().enumerate().take(self.envs.len()) {
            if a.episode != self.episode[i] {
                self.drops.stale += 1;
                continue;
            }
            if a.action as usize >= NUM_ACTIONS {
                self.drops.invalid += 1;
                continue;
            }
            acted = true;
            self.step_one(i, a);
        }
        if actions.len() > self.envs.len() {
            self.drops.invalid += 1;
        }
        if acted {
            self.tick += 1;
        }
        acted
    }

    fn step_one(&mut self, i: usize, a: &EnvAction) {
        self.first[i] = false;
        if self.pending_reset[i] {
            if !self.tasks.is_empty() {
                let task = self.rngs[i].choose(&self.tasks);
                self.envs[i]
                    .set_task(task)
                    .expect("tasks of the config's domain");
            }
            self.envs[i].reset(&mut self.rngs[i]);
            self.pending_reset[i] = false;
            self.first[i] = true;
            self.episode[i] = self.next_episode;
            self.next_episode += 1;
            self.ret[i] = 0.0;
            self.last[i] = StepResult::default();
            self.start_ms[i] = messages::unix_ms();
            return;
        }
        if self.envs[i].step_count() == 0 {
            self.order[i] = a.order;
        }
        let r = self.envs[i].step(a.action);
        self.env_steps += 1;
        self.ret[i] += r.reward;
        self.last[i] = r;
        if r.done() {
            self.pending_reset[i] = true;
            let record = Record::Episode(EpisodeRecord {
                pid: std::process::id(),
                episode: self.episode[i],
                order: self.order[i],
                // The episode's skill task (NO_SKILL: composite), for the monitor's by_task.
                task_skill: self.observation_task_skill(i),
                success: r.terminated,
                ret: self.ret[i] as f32,
                steps: self.envs[i].step_count(),
                tick: self.tick,
                start_unix_ms: self.start_ms[i],
                end_unix_ms: messages::unix_ms(),
                env_step: self.env_steps,
            });
            self.finished.push(record.encode());
        }
    }

    /// Episode-end records since the last call.
    pub fn take_finished(&mut self) -> std::vec::Drain<'_, Metric> {
        self.finished.drain(..)
    }

    fn observation_task_skill(&self, i: usize) -> u8 {
        match self.envs[i].task() {
            t if t.is_composite() => messages::NO_SKILL,
            t => t.sketch()[0].0,
        }
    }

    /// The observation of environment `i` as it goes on the wire.
    pub fn observation(&self, i: usize) -> EnvObs {
        let env = &self.envs[i];
        let r = &self.last[i];
        let mut obs = [0u8; MAX_OBS_LEN];
        let n = env.obs_len();
        env.write_obs(&mut obs[..n]);
        let mut skill_rewards = [0f32; messages::MAX_SKILLS];
        for (d, s) in skill_rewards.iter_mut().zip(r.skill_rewards) {
            *d = s as f32;
        }
        EnvObs {
            episode: self.episode[i],
            step: env.step_count(),
            obs_len: n as u16,
            skills_done: env.skills_done_mask(),
            skill_success: r.skill_success,
            terminated: r.terminated as u8,
            truncated: r.truncated as u8,
            first: self.first[i] as u8,
            under: env.under_agent(),
            task_skill: self.observation_task_skill(i),
            task: env.task().code(),
            _pad: [0; 2],
            reward: r.reward as f32,
            skill_rewards,
            obs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node() -> EnvNode {
        EnvNode::new(
            EnvConfig::new(sim::Task::parse(sim::Domain::Placement, "both").unwrap()),
            2,
            0,
            7,
        )
    }

    fn header(tick: u64, run_id: u64) -> TickHeader {
        TickHeader {
            tick,
            run_id,
            ..Default::default()
        }
    }

    fn act(episode: u64, action: u8) -> EnvAction {
        EnvAction {
            episode,
            action,
            ..Default::default()
        }
    }

    #[test]
    fn stale_foreign_and_out_of_range_actions_are_dropped_and_counted() {
        let mut n = node();
        assert!(
            !n.apply(&header(5, 7), &[act(0, 2), act(1, 2)]),
            "stale tick"
        );
        assert!(
            !n.apply(&header(0, 8), &[act(0, 2), act(1, 2)]),
            "other run"
        );
        assert!(
            !n.apply(&header(0, 7), &[act(0, 9), act(1, 200)]),
            "out of range"
        );
        assert_eq!(
            n.drops,
            Drops {
                stale: 1,
                invalid: 2,
                foreign: 1
            }
        );
        assert_eq!((n.tick, n.env_steps), (0, 0), "nothing acted on");
        assert!(
            n.apply(&header(0, 7), &[act(0, 0), act(5, 0)]),
            "env 0 acts, env 1 has the wrong episode"
        );
        assert_eq!((n.tick, n.env_steps, n.drops.stale), (1, 1, 2));
        assert_eq!(n.observation(0).step, 1);
        assert_eq!(n.observation(1).step, 0);
    }

    #[test]
    fn skill_pretraining_draws_each_episodes_task() {
        let d = sim::Domain::Placement;
        let tasks = vec![
            sim::Task::parse(d, "red").unwrap(),
            sim::Task::parse(d, "blue").unwrap(),
        ];
        let mut n = EnvNode::with_tasks(EnvConfig::new(tasks[0]), tasks, 8, 3, 7);
        let mut seen = [0usize; 2];
        for t in 0..400 {
            for i in 0..8 {
                let o = n.observation(i);
                if o.first != 0 {
                    seen[o.task_skill as usize] += 1;
                }
            }
            let acts: Vec<EnvAction> = (0..8).map(|i| act(n.observation(i).episode, 6)).collect();
            assert!(n.apply(&header(t, 7), &acts));
        }
        assert!(seen[0] > 20 && seen[1] > 20, "{seen:?}");
    }

    #[test]
    fn finished_episodes_publish_their_end_then_reset() {
        let mut n = node();
        for t in 0..50 {
            assert!(n.apply(&header(t, 7), &[act(0, 6), act(1, 6)]));
        }
        let o = n.observation(0);
        assert_eq!((o.truncated, o.step, o.first), (1, 50, 0));
        assert_eq!(n.take_finished().count(), 2);
        assert!(n.apply(&header(50, 7), &[act(0, 6), act(1, 6)]));
        let o = n.observation(0);
        assert_eq!((o.first, o.step, o.episode), (1, 0, 2));
        assert_eq!(n.observation(1).episode, 3);
    }
}
