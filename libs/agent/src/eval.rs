//! Composing learned skills on a composite task (paper Table 1): the sketch-following
//! high-level policy hands the greedy learned policy the chain of the next n sketch entries,
//! K environments in lockstep, one forward per step for all of them.

use sim::oracle::{Order, SketchFollower};
use sim::{Env, EnvConfig, Rng, Skill};

use crate::net::{Params, Policy};
use crate::spec::Chain;
use crate::Result;

#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Composed {
    pub episodes: usize,
    pub success: f64,
    pub return_mean: f64,
    pub return_se: f64,
    pub steps_mean: f64,
}

/// Runs `episodes` composite episodes of `config`'s task with the learned skills of `params`
/// at chain order `order` (capped by the network's maximum order), `k` at a time.
pub fn compose(params: &Params, config: &EnvConfig, order: Order, episodes: usize, k: usize, seed: u64) -> Result<Composed> {
    let task = config.task();
    let max = params.spec.max_order as u8;
    let order = match order {
        Order::N(n) => Order::N(n.min(max)),
        Order::Inf => Order::N(max),
    };
    let mut policy = Policy::new(params.clone(), 0);
    let mut rngs: Vec<Rng> = (0..k as u64).map(|i| Rng::derived(seed, i)).collect();
    let mut envs: Vec<Env> = rngs.iter_mut().map(|r| Env::new(config, r)).collect();
    let mut followers: Vec<SketchFollower> = (0..k).map(|_| SketchFollower::new(task.sketch(), order)).collect();
    let mut rets = vec![0.0f64; k];
    let mut started = k.min(episodes);
    let mut active: Vec<bool> = (0..k).map(|i| i < started).collect();
    let (mut returns, mut successes, mut steps) = (Vec::with_capacity(episodes), 0usize, 0u64);
    let obs_len = config.obs_len();
    let mut obs = vec![vec![0u8; obs_len]; k];
    let mut chain = Vec::<Skill>::new();
    let mut batch_chains = Vec::with_capacity(k);
    let mut actions = Vec::with_capacity(k);
    let mut act_rng = Rng::derived(seed, 0xAC7);
    while returns.len() < episodes {
        batch_chains.clear();
        for i in 0..k {
            if !active[i] {
                continue;
            }
            envs[i].write_obs(&mut obs[i]);
            followers[i].chain(&envs[i], &mut chain);
            let skills: Vec<u8> = chain.iter().map(|g| g.0).collect();
            // An empty chain (sketch used up) cannot happen before termination; fall back to
            // the last sketch skill all the same.
            let c = Chain::new(&skills).unwrap_or_else(|| Chain::single(task.sketch().last().map_or(0, |g| g.0)));
            batch_chains.push((i, c));
        }
        let batch: Vec<(&[u8], Chain)> = batch_chains.iter().map(|(i, c)| (obs[*i].as_slice(), *c)).collect();
        policy.act(&batch, 0.0, &mut act_rng, &mut actions)?;
        for (&(i, _), &a) in batch_chains.iter().zip(&actions) {
            let r = envs[i].step(a);
            followers[i].observe(&r);
            rets[i] += r.reward;
            steps += 1;
            if r.done() {
                returns.push(rets[i]);
                successes += r.terminated as usize;
                rets[i] = 0.0;
                if started < episodes {
                    started += 1;
                    envs[i].reset(&mut rngs[i]);
                    followers[i].restart(task.sketch());
                } else {
                    active[i] = false;
                }
            }
        }
    }
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    Ok(Composed { episodes: returns.len(), success: successes as f64 / n, return_mean: mean, return_se: (var / n).sqrt(), steps_mean: steps as f64 / n })
}
