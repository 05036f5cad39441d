//! Fitting the skills' network by regression to Crafting's exact values: can a network hold
//! the look-ahead at all, before TD has to find it? The first pairs g1 → g2 of the composite
//! tasks with two or more entries, on states drawn along the exact oracle's single and pair
//! paths and random walks from each task's start, with their exact values
//!   ψ*(s, a, g1 → g2) = γ^(1 + steps the chain still needs after a)
//! (γ^(1 + steps of g2) where a finishes g1; 0 where the chain becomes impossible), and g1
//! alone's likewise. `examples/crafting_fit` is the probe on top (TD targets, other networks,
//! reports); [`fit_exact`] is the plain fit, and its test holds the object set encoder's lead.

use sim::oracle::SkillOracle;
use sim::{Domain, Env, EnvConfig, Rng, Skill, Task};

use crate::eval::{lookahead, Lookahead, Skills};
use crate::{AgentError, Chain, Learner, Result};

/// The composite tasks of two or more entries, with their first pair g1 → g2.
pub fn first_pairs() -> Vec<(EnvConfig, Skill, Skill)> {
    Task::composite_tasks(Domain::Crafting).into_iter().filter(|t| t.sketch().len() >= 2).map(|t| (EnvConfig::new(t), t.sketch()[0], t.sketch()[1])).collect()
}

/// The exact ψ* of the chain g1 → g2 (or g1 alone, `g2` None) for every action at `env`.
pub fn optimal_values(env: &Env, g1: Skill, g2: Option<Skill>, actions: usize, gamma: f64, oracle: &mut SkillOracle) -> Vec<f32> {
    (0..actions)
        .map(|a| {
            let mut next = env.clone();
            let r = next.step(a as u8);
            let rest = match g2 {
                _ if r.skill_success & (1 << g1.0) != 0 => g2.map_or(Some(0), |g2| oracle.chain_cost(&next, &[g2])),
                _ if r.done() => None,
                Some(g2) => oracle.chain_cost(&next, &[g1, g2]),
                None => oracle.chain_cost(&next, &[g1]),
            };
            rest.map_or(0.0, |c| gamma.powi(1 + c as i32) as f32)
        })
        .collect()
}

/// A state of one of `tasks` where g1 has not finished yet: up to 5 steps from the task's start
/// along the oracle's pair (unless `pair_paths` is false), its single, or at random. Returns the
/// task's index and the environment there, or None where the walk finished g1 or ended.
pub fn draw_state(tasks: &[(EnvConfig, Skill, Skill)], pair_paths: bool, actions: usize, rng: &mut Rng, walker: &mut SkillOracle) -> Option<(usize, Env)> {
    let t = rng.below(tasks.len());
    let (config, g1, g2) = &tasks[t];
    let mut e = Env::new(config, rng);
    let (steps, how) = (rng.below(6), if pair_paths { rng.below(3) } else { 1 + rng.below(2) });
    for _ in 0..steps {
        let action = match how {
            0 => walker.act(&e, &[*g1, *g2], rng),
            1 => walker.act(&e, &[*g1], rng),
            _ => Some(rng.below(actions) as u8),
        };
        let Some(action) = action else { break };
        let r = e.step(action);
        if r.done() || r.skill_success & (1 << g1.0) != 0 {
            return None;
        }
    }
    Some((t, e))
}

/// A state of the pool: its observation, the chains [g1 → g2, g1] and their exact values (one
/// row of actions each, pair first).
pub struct Fitted {
    pub obs: Vec<u8>,
    pub chains: [Chain; 2],
    pub values: Vec<f32>,
}

/// `size` states of [`draw_state`] with their exact values.
pub fn exact_pool(tasks: &[(EnvConfig, Skill, Skill)], size: usize, actions: usize, gamma: f64, rng: &mut Rng) -> Result<Vec<Fitted>> {
    let (mut oracle, mut walker) = (SkillOracle::new(), SkillOracle::new());
    let mut pool = Vec::with_capacity(size);
    while pool.len() < size {
        let Some((t, e)) = draw_state(tasks, true, actions, rng, &mut walker) else { continue };
        let (config, g1, g2) = &tasks[t];
        let mut obs = vec![0u8; config.obs_len()];
        e.write_obs(&mut obs);
        let mut values = optimal_values(&e, *g1, Some(*g2), actions, gamma, &mut oracle);
        values.extend(optimal_values(&e, *g1, None, actions, gamma, &mut oracle));
        let pair = Chain::new(&[g1.0, g2.0]).ok_or_else(|| AgentError::Invalid(format!("{}: no chain {g1:?} → {g2:?}", config.task().name())))?;
        pool.push(Fitted { obs, chains: [pair, Chain::single(g1.0)], values });
    }
    Ok(pool)
}

/// `updates` regression steps of `learner` (`Learner::regress`: its own Adam) on batches of
/// `batch` states drawn from `pool`, a pair and a single row each. Returns the mean squared
/// error of the last tenth of the updates.
pub fn fit_exact(learner: &mut Learner, pool: &[Fitted], updates: usize, batch: usize, rng: &mut Rng) -> Result<f64> {
    let (mut items, mut targets) = (Vec::with_capacity(batch), Vec::new());
    let (mut sum, mut n) = (0.0, 0usize);
    for update in 0..updates {
        items.clear();
        targets.clear();
        for _ in 0..batch {
            let f = &pool[rng.below(pool.len())];
            items.push((&f.obs[..], &f.chains[..]));
            targets.extend_from_slice(&f.values);
        }
        let loss = learner.regress(&items, &targets)?;
        if update >= updates - updates / 10 {
            (sum, n) = (sum + loss, n + 1);
        }
    }
    Ok(sum / n.max(1) as f64)
}

/// The look-ahead of the learner's greedy pairs over `tasks` ([`lookahead`] on `layouts`
/// layouts a task), pooled over the tasks.
pub fn fitted_lookahead(learner: &Learner, tasks: &[(EnvConfig, Skill, Skill)], layouts: usize, seed: u64) -> Result<Lookahead> {
    let fitted = learner.online();
    let per_task = tasks.iter().map(|(config, _, _)| lookahead(Skills::Learned(&fitted), config, layouts, seed)).collect::<Result<Vec<_>>>()?;
    Ok(Lookahead::mean_over(&per_task))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adam::AdamConfig;
    use crate::{LearnerConfig, Spec, View};

    /// The object set encoder alone (`learner.objects`, two layers, no per-position encodings)
    /// holds Crafting's look-ahead where the paper's per-position network does not yet, fitted
    /// the same way to the same exact values: the claim behind `learner.positions = false`
    /// (README, "The object set encoder in the learner").
    #[test]
    fn with_exact_targets_the_object_encoder_alone_captures_far_more_of_craftings_look_ahead() {
        let tasks = first_pairs();
        let wood = EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap());
        let plain = Spec::new(&wood, 2, 8, 256).unwrap().with_view(View::EgocentricSectors);
        let pool = exact_pool(&tasks, 20_000, plain.actions, 0.9, &mut Rng::new(7)).unwrap();
        let config = LearnerConfig { adam: AdamConfig { lr: 3e-4, ..Default::default() }, ..Default::default() };
        let captured = |spec: Spec| {
            let mut learner = Learner::new(spec, config, 1).unwrap();
            let mse = fit_exact(&mut learner, &pool, UPDATES, 32, &mut Rng::new(8)).unwrap();
            let l = fitted_lookahead(&learner, &tasks, 100, 11).unwrap();
            eprintln!(
                "objects {} positions {}: mse {mse:.5}, captured {:.2}, pair optimal {:.2}, parted {:.2} over {} layouts",
                spec.objects,
                spec.positions,
                l.captured(),
                l.pair_optimal,
                l.parted_ranked,
                l.layouts
            );
            assert!(l.layouts >= 400, "the pairs finished g1 on {} layouts of 800", l.layouts);
            l.captured()
        };
        let encoder = captured(plain.with_objects(64).with_object_layers(2).with_positions(false));
        let per_position = captured(plain);
        assert!(encoder >= 0.5 && encoder >= per_position + 0.3, "captured: the encoder {encoder:.2}, the per-position network {per_position:.2}");
    }

    const UPDATES: usize = 6000;
}
