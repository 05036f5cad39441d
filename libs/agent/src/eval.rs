//! Composing skills on a composite task (paper Table 1), K environments in lockstep, one
//! forward per step for all of them: [`compose`], the sketch-following high-level policy
//! handing the greedy learned skills the chain of the next n sketch entries; [`compose_high`],
//! the learned high-level DQN choosing chains over learned or oracle skills (Table 1's figure).

use sim::oracle::{Order, SketchFollower, SkillOracle};
use sim::{Env, EnvConfig, Rng, Skill};

use crate::high::HighActions;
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

impl Composed {
    /// The mean over tasks, each weighing the same (Table 1's mean over Crafting's 8 tasks):
    /// means of the rates, returns and steps; the standard error of a mean of independent means.
    pub fn mean_over(parts: &[Composed]) -> Composed {
        let n = parts.len().max(1) as f64;
        let mean = |f: fn(&Composed) -> f64| parts.iter().map(f).sum::<f64>() / n;
        Composed {
            episodes: parts.iter().map(|c| c.episodes).sum(),
            success: mean(|c| c.success),
            return_mean: mean(|c| c.return_mean),
            return_se: parts
                .iter()
                .map(|c| c.return_se * c.return_se)
                .sum::<f64>()
                .sqrt()
                / n,
            steps_mean: mean(|c| c.steps_mean),
        }
    }
}

/// Runs `episodes` composite episodes of `config`'s task with the learned skills of `params`
/// at chain order `order` (capped by the network's maximum order), `k` at a time.
pub fn compose(
    params: &Params,
    config: &EnvConfig,
    order: Order,
    episodes: usize,
    k: usize,
    seed: u64,
) -> Result<Composed> {
    compose_trained(params, config, order, &[], episodes, k, seed)
}

/// As [`compose`], with every chain cut to its longest beginning among `trained` (the chains
/// the skills learned; empty: none cut). The sketch follower skips entries already done, which
/// can join two skills the arm never trained together (axe's workbench → toolshed with the
/// iron held).
pub fn compose_trained(
    params: &Params,
    config: &EnvConfig,
    order: Order,
    trained: &[Chain],
    episodes: usize,
    k: usize,
    seed: u64,
) -> Result<Composed> {
    let task = config.task();
    let max = params.spec.max_order as u8;
    let order = match order {
        Order::N(n) => Order::N(n.min(max)),
        Order::Inf => Order::N(max),
    };
    let mut policy = Policy::new(params.clone(), 0);
    let mut rngs: Vec<Rng> = (0..k as u64).map(|i| Rng::derived(seed, i)).collect();
    let mut envs: Vec<Env> = rngs.iter_mut().map(|r| Env::new(config, r)).collect();
    let mut followers: Vec<SketchFollower> = (0..k)
        .map(|_| SketchFollower::new(task.sketch(), order))
        .collect();
    let mut tally = Tally::new(episodes, k);
    let obs_len = config.obs_len();
    let mut obs = vec![vec![0u8; obs_len]; k];
    let mut chain = Vec::<Skill>::new();
    let (mut idx, mut chains) = (Vec::with_capacity(k), Vec::with_capacity(k));
    let mut actions = Vec::with_capacity(k);
    let mut act_rng = Rng::derived(seed, 0xAC7);
    while tally.running() {
        idx.clear();
        chains.clear();
        for i in 0..k {
            if !tally.active[i] {
                continue;
            }
            envs[i].write_obs(&mut obs[i]);
            followers[i].chain(&envs[i], &mut chain);
            let skills: Vec<u8> = chain.iter().map(|g| g.0).collect();
            // An empty chain (sketch used up) cannot happen before termination; fall back to
            // the last sketch skill all the same.
            let c = Chain::longest_trained(&skills, trained)
                .unwrap_or_else(|| Chain::single(task.sketch().last().map_or(0, |g| g.0)));
            idx.push(i);
            chains.push(c);
        }
        let batch: Vec<(&[u8], Chain)> = idx
            .iter()
            .zip(&chains)
            .map(|(&i, &c)| (obs[i].as_slice(), c))
            .collect();
        policy.act(&batch, 0.0, &mut act_rng, &mut actions)?;
        for (&i, &a) in idx.iter().zip(&actions) {
            let r = envs[i].step(a);
            followers[i].observe(&r);
            if tally.count(i, &r) {
                envs[i].reset(&mut rngs[i]);
                followers[i].restart(task.sketch());
            }
        }
    }
    Ok(tally.summary())
}

/// The chain-end rule of the high level: a chain ends when its first skill's reward `r1`
/// exceeds ρ (the skill's termination, paper eq. 2), when the episode ends, or after
/// `step_limit` steps. The planner node and [`compose_high`] both apply it.
pub fn chain_ends(r1: f64, episode_done: bool, steps: u32, rho: f64, step_limit: u32) -> bool {
    r1 > rho || episode_done || steps >= step_limit
}

/// The skills a high-level policy runs.
#[derive(Clone, Copy)]
pub enum Skills<'a> {
    /// The learned UVFA, greedy.
    Learned(&'a Params),
    /// The exact n-th order oracle skill of each chain.
    Oracle,
}

/// The chain-end settings of a composition: ρ and the per-chain step limit (the executor's).
#[derive(Clone, Copy, Debug)]
pub struct ChainRule {
    pub rho: f64,
    pub step_limit: u32,
}

/// Runs `episodes` episodes of `config`'s task with the greedy high-level DQN `high` choosing
/// one of `high_actions` whenever a chain ends ([`chain_ends`]) and `skills` executing the chain in
/// force, `k` environments at a time, one forward per step for each network: Table 1's figure.
/// Every action is open at every choice.
#[allow(clippy::too_many_arguments)]
pub fn compose_high(
    skills: Skills,
    high: &Params,
    high_actions: &HighActions,
    config: &EnvConfig,
    rule: ChainRule,
    episodes: usize,
    k: usize,
    seed: u64,
) -> Result<Composed> {
    if high_actions.len() != high.spec.actions {
        return Err(crate::AgentError::Invalid(format!(
            "the high-level network chooses among {} actions, {} given",
            high.spec.actions,
            high_actions.len()
        )));
    }
    let mut high_policy = Policy::new(high.clone(), 0);
    let mut low_policy = match skills {
        Skills::Learned(p) => Some(Policy::new(p.clone(), 0)),
        Skills::Oracle => None,
    };
    let mut oracles: Vec<SkillOracle> = (0..k).map(|_| SkillOracle::new()).collect();
    let mut rngs: Vec<Rng> = (0..k as u64).map(|i| Rng::derived(seed, i)).collect();
    let mut envs: Vec<Env> = rngs.iter_mut().map(|r| Env::new(config, r)).collect();
    let mut tally = Tally::new(episodes, k);
    // Per env: the chain in force (None: choose one now) and its steps.
    let mut current: Vec<Option<(Chain, u32)>> = vec![None; k];
    let obs_len = config.obs_len();
    let mut obs = vec![vec![0u8; obs_len]; k];
    let (mut choose, mut act) = (Vec::with_capacity(k), Vec::with_capacity(k));
    let (mut chosen, mut actions) = (Vec::with_capacity(k), Vec::with_capacity(k));
    let mut act_rng = Rng::derived(seed, 0xAC7);
    let mut skill_chain = Vec::new();
    while tally.running() {
        choose.clear();
        for i in 0..k {
            if tally.active[i] {
                envs[i].write_obs(&mut obs[i]);
                if current[i].is_none() {
                    choose.push(i);
                }
            }
        }
        let batch: Vec<(&[u8], Chain)> = choose
            .iter()
            .map(|&i| (obs[i].as_slice(), Chain::single(0)))
            .collect();
        high_policy.act(&batch, 0.0, &mut act_rng, &mut chosen)?;
        for (&i, &c) in choose.iter().zip(&chosen) {
            current[i] = Some((high_actions.chain(c as usize), 0));
        }
        act.clear();
        act.extend((0..k).filter(|&i| tally.active[i]));
        match low_policy.as_mut() {
            Some(p) => {
                let batch: Vec<(&[u8], Chain)> = act
                    .iter()
                    .map(|&i| (obs[i].as_slice(), current[i].expect("chosen above").0))
                    .collect();
                p.act(&batch, 0.0, &mut act_rng, &mut actions)?;
            }
            None => {
                actions.clear();
                for &i in &act {
                    skill_chain.clear();
                    skill_chain.extend(current[i].expect("chosen above").0.to_skills());
                    actions.push(
                        oracles[i]
                            .act(&envs[i], &skill_chain, &mut rngs[i])
                            .unwrap_or(sim::ACTION_DONE),
                    );
                }
            }
        }
        for (&i, &a) in act.iter().zip(&actions) {
            let r = envs[i].step(a);
            let (chain, n) = current[i].as_mut().expect("chosen above");
            *n += 1;
            let r1 = r.skill_rewards[chain.first() as usize];
            if chain_ends(r1, r.done(), *n, rule.rho, rule.step_limit) {
                current[i] = None;
            }
            if tally.count(i, &r) {
                envs[i].reset(&mut rngs[i]);
            }
        }
    }
    Ok(tally.summary())
}

/// The episode bookkeeping of [`compose`] and [`compose_high`]: `episodes` episodes run on `k`
/// environments, each env starting a new one when its episode ends until all have started.
struct Tally {
    episodes: usize,
    started: usize,
    /// Whether env i is still running an episode.
    active: Vec<bool>,
    /// The return so far of each env's episode.
    rets: Vec<f64>,
    returns: Vec<f64>,
    successes: usize,
    steps: u64,
}

impl Tally {
    fn new(episodes: usize, k: usize) -> Tally {
        let started = k.min(episodes);
        Tally {
            episodes,
            started,
            active: (0..k).map(|i| i < started).collect(),
            rets: vec![0.0; k],
            returns: Vec::with_capacity(episodes),
            successes: 0,
            steps: 0,
        }
    }

    fn running(&self) -> bool {
        self.returns.len() < self.episodes
    }

    /// Counts env i's step; true when its episode ended and it starts another (the caller
    /// resets it), false otherwise (a finished env left over stays inactive).
    fn count(&mut self, i: usize, r: &sim::StepResult) -> bool {
        self.rets[i] += r.reward;
        self.steps += 1;
        if !r.done() {
            return false;
        }
        self.returns.push(std::mem::take(&mut self.rets[i]));
        self.successes += r.terminated as usize;
        if self.started < self.episodes {
            self.started += 1;
            true
        } else {
            self.active[i] = false;
            false
        }
    }

    fn summary(&self) -> Composed {
        let n = self.returns.len() as f64;
        let mean = self.returns.iter().sum::<f64>() / n;
        let var = self.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        Composed {
            episodes: self.returns.len(),
            success: self.successes as f64 / n,
            return_mean: mean,
            return_se: (var / n).sqrt(),
            steps_mean: self.steps as f64 / n,
        }
    }
}

/// Whether second-order skills look ahead, on one composite task: from the task's start, its
/// sketch's first skill g1 runs greedily until it succeeds, as the single skill and as the pair
/// g1 → g2 (the sketch's next entry), and the exact oracle counts the steps g2 then needs. The
/// oracle's own first-order g1 and its pair (the optimum of the sum) run from the same layouts.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Lookahead {
    /// Layouts where every runner finished g1 (the means are over these).
    pub layouts: usize,
    /// Mean steps of g1, then g2 as the oracle runs it: the oracle's pair (optimal), the
    /// oracle's single, the learned single, the learned pair.
    pub optimum: f64,
    pub oracle_single: f64,
    pub single: f64,
    pub pair: f64,
    /// The share of layouts where the oracle's single is not optimal (where looking ahead pays),
    /// and on those, how often the learned single and pair reach the optimum.
    pub decide: f64,
    pub single_optimal: f64,
    pub pair_optimal: f64,
    /// Layouts where the learned single or pair did not finish g1 within the episode.
    pub single_failed: usize,
    pub pair_failed: usize,
    /// Where the look-ahead can go wrong, over the layouts where looking ahead pays: states on
    /// the oracle pair's path against states on the oracle single's, each pair of states ranked
    /// right when the learned greedy value is higher where the exact chain cost is lower, over
    /// the pairs whose costs and values both differ (learned skills only; NaN over the oracle's
    /// and where no pair is compared). `g2_ranked`: the single g2 at the states after g1
    /// succeeded (max_a ψ(s, a, g2) there is the hand-over target of g1 → g2).
    /// `pair_ranked[i]`: the pair g1 → g2 at the states [`RANK_DEPTHS`]`[i]` steps before g1
    /// succeeded on each path (depth 1: what the hand-over rows teach it; deeper, what it must
    /// carry back). `parted_ranked`: the pair at the first step where the two paths'
    /// observations differ, the states the first action the two oracles choose differently
    /// reaches (what the pair's greedy choice there needs).
    pub g2_ranked: f64,
    pub pair_ranked: [f64; 3],
    pub parted_ranked: f64,
}

impl Lookahead {
    /// The mean over tasks, each weighing the same (as [`Composed::mean_over`]): means of the
    /// steps and rates; the layouts and unfinished counts summed.
    pub fn mean_over(parts: &[Lookahead]) -> Lookahead {
        let n = parts.len().max(1) as f64;
        let mean = |f: fn(&Lookahead) -> f64| parts.iter().map(f).sum::<f64>() / n;
        let sum = |f: fn(&Lookahead) -> usize| parts.iter().map(f).sum::<usize>();
        Lookahead {
            layouts: sum(|l| l.layouts),
            optimum: mean(|l| l.optimum),
            oracle_single: mean(|l| l.oracle_single),
            single: mean(|l| l.single),
            pair: mean(|l| l.pair),
            decide: mean(|l| l.decide),
            single_optimal: mean(|l| l.single_optimal),
            pair_optimal: mean(|l| l.pair_optimal),
            single_failed: sum(|l| l.single_failed),
            pair_failed: sum(|l| l.pair_failed),
            g2_ranked: mean(|l| l.g2_ranked),
            pair_ranked: std::array::from_fn(|i| {
                parts.iter().map(|l| l.pair_ranked[i]).sum::<f64>() / n
            }),
            parted_ranked: mean(|l| l.parted_ranked),
        }
    }

    /// The share of the oracle's look-ahead gain (its single's steps minus its pair's) the
    /// learned pair gets over the learned single.
    pub fn captured(&self) -> f64 {
        (self.single - self.pair) / (self.oracle_single - self.optimum).max(1e-9)
    }
}

/// [`Lookahead`] of `skills` on `config`'s composite task over `episodes` layouts. Over the
/// oracle skills the "learned" single and pair are the oracle's own first- and second-order g1.
pub fn lookahead(
    skills: Skills,
    config: &EnvConfig,
    episodes: usize,
    seed: u64,
) -> Result<Lookahead> {
    match skills {
        Skills::Learned(p) => lookahead_of(
            p.spec.max_order,
            Some(Greedy::Policy(Box::new(Policy::new(p.clone(), 0)))),
            config,
            episodes,
            seed,
        ),
        Skills::Oracle => lookahead_of(2, None, config, episodes, seed),
    }
}

/// Q-values of skill chains from a network other than [`Params`]'s, such as a probe's: one row
/// of `spec::NUM_ACTIONS` values per (observation, chain), row after row.
pub trait ChainValues {
    /// The chain slots the network takes (its highest order).
    fn max_order(&self) -> usize;
    fn q_values(&self, items: &[(&[u8], Chain)]) -> Result<Vec<f32>>;
}

/// [`lookahead`] of the greedy skills of `net`.
pub fn lookahead_values(
    net: &dyn ChainValues,
    config: &EnvConfig,
    episodes: usize,
    seed: u64,
) -> Result<Lookahead> {
    lookahead_of(
        net.max_order(),
        Some(Greedy::Values(net)),
        config,
        episodes,
        seed,
    )
}

/// A greedy learned skill: the UVFA's policy, or another network's values.
enum Greedy<'a> {
    Policy(Box<Policy>),
    Values(&'a dyn ChainValues),
}

impl Greedy<'_> {
    /// The greedy action at `obs` for `chain` (the policy draws its ties; a network's values,
    /// the first of them).
    fn act(&mut self, obs: &[u8], chain: Chain, rng: &mut Rng, out: &mut Vec<u8>) -> Result<u8> {
        match self {
            Greedy::Policy(p) => {
                p.act(&[(obs, chain)], 0.0, rng, out)?;
                Ok(out[0])
            }
            Greedy::Values(net) => Ok(crate::net::argmax(&net.q_values(&[(obs, chain)])?) as u8),
        }
    }

    /// The greedy value of each (observation, chain).
    fn values(&mut self, items: &[(&[u8], Chain)]) -> Result<Vec<f32>> {
        match self {
            Greedy::Policy(p) => p.values(items),
            Greedy::Values(net) => Ok(net
                .q_values(items)?
                .chunks(crate::spec::NUM_ACTIONS)
                .map(crate::net::max)
                .collect()),
        }
    }
}

fn lookahead_of(
    order: usize,
    mut policy: Option<Greedy>,
    config: &EnvConfig,
    episodes: usize,
    seed: u64,
) -> Result<Lookahead> {
    let sketch = config.task().sketch();
    if sketch.len() < 2 || order < 2 {
        return Err(crate::AgentError::Invalid(format!("look-ahead needs a sketch of two entries or more and second-order skills ({} entries, order {order})", sketch.len())));
    }
    let (g1, g2) = (sketch[0], sketch[1]);
    let (mut oracle, mut finisher) = (SkillOracle::new(), SkillOracle::new());
    let mut rng = Rng::new(seed);
    // The oracle pair's own run (for the rankings) draws its ties from a stream of its own, so
    // the layouts and the other runs are those of the measure without it.
    let mut rng_o2 = Rng::new(seed ^ 0x9e37_79b9_7f4a_7c15);
    // Each chain as the learned network takes it and as the oracle does.
    let single = (Chain::single(g1.0), &[g1][..]);
    let pair = (
        Chain::new(&[g1.0, g2.0]).expect("two skills make a chain"),
        &[g1, g2][..],
    );
    let run = |env: Env,
               (chain, skills): (Chain, &[Skill]),
               policy: &mut Option<Greedy>,
               rng: &mut Rng,
               oracle: &mut SkillOracle,
               finisher: &mut SkillOracle| {
        let runner = match policy.as_mut() {
            Some(p) => G1::Learned(p, chain),
            None => G1::Oracle(oracle, skills),
        };
        g1_then_g2(env, g1, g2, runner, rng, finisher)
    };
    let mut sums = [0u64; 4];
    let (mut decide, mut single_optimal, mut pair_optimal) = (0usize, 0usize, 0usize);
    let (mut g2_ranked, mut ranked) = (0usize, 0usize);
    let (mut pair_ranked, mut pair_compared) = ([0usize; 4], [0usize; 4]);
    let rate = |k: usize, n: usize| {
        if n == 0 {
            f64::NAN
        } else {
            k as f64 / n as f64
        }
    };
    let mut out = Lookahead::default();
    let mut obs = [vec![0u8; config.obs_len()], vec![0u8; config.obs_len()]];
    for _ in 0..episodes {
        let env = Env::new(config, &mut rng);
        let optimum = finisher.chain_cost(&env, &[g1, g2]);
        let o1 = g1_then_g2(
            env.clone(),
            g1,
            g2,
            G1::Oracle(&mut oracle, single.1),
            &mut rng,
            &mut finisher,
        )?;
        let o2 = match policy {
            Some(_) => g1_then_g2(
                env.clone(),
                g1,
                g2,
                G1::Oracle(&mut oracle, pair.1),
                &mut rng_o2,
                &mut finisher,
            )?,
            None => None,
        };
        let s = run(
            env.clone(),
            single,
            &mut policy,
            &mut rng,
            &mut oracle,
            &mut finisher,
        )?;
        let p = run(env, pair, &mut policy, &mut rng, &mut oracle, &mut finisher)?;
        out.single_failed += s.is_none() as usize;
        out.pair_failed += p.is_none() as usize;
        let (Some(opt), Some(o1), Some(s), Some(p)) = (optimum, o1, s, p) else {
            continue;
        };
        for (sum, x) in sums.iter_mut().zip([opt, o1.steps, s.steps, p.steps]) {
            *sum += x as u64;
        }
        out.layouts += 1;
        if o1.steps > opt {
            decide += 1;
            single_optimal += (s.steps == opt) as usize;
            pair_optimal += (p.steps == opt) as usize;
            if let (Some(policy), Some(o2)) = (policy.as_mut(), o2.filter(|o2| o2.steps == opt)) {
                // Where the two paths part: ranked after the depths (index 3).
                let parted = (0..o2.path.len().min(o1.path.len())).find(|&j| {
                    o2.path[j].write_obs(&mut obs[0]);
                    o1.path[j].write_obs(&mut obs[1]);
                    obs[0] != obs[1]
                });
                // Greedy values of a chain on the oracle pair's path and the single's.
                let mut values = |[a, b]: [&Env; 2], chain: Chain| -> Result<[f32; 2]> {
                    a.write_obs(&mut obs[0]);
                    b.write_obs(&mut obs[1]);
                    let v = policy.values(&[(&obs[0], chain), (&obs[1], chain)])?;
                    Ok([v[0], v[1]])
                };
                // Only where the exact costs tell the two states apart; right when the higher
                // value is the lower cost.
                let mut rank =
                    |[a, b]: [&Env; 2], rest: &[Skill], chain: Chain| -> Result<Option<bool>> {
                        let (Some(ca), Some(cb)) =
                            (finisher.chain_cost(a, rest), finisher.chain_cost(b, rest))
                        else {
                            return Ok(None);
                        };
                        let [va, vb] = values([a, b], chain)?;
                        Ok((ca != cb && va != vb).then_some((va > vb) == (ca < cb)))
                    };
                if let Some(right) = rank([&o2.after, &o1.after], &[g2], Chain::single(g2.0))? {
                    ranked += 1;
                    g2_ranked += right as usize;
                }
                let at = RANK_DEPTHS
                    .iter()
                    .map(|&depth| {
                        o2.path
                            .len()
                            .checked_sub(depth)
                            .zip(o1.path.len().checked_sub(depth))
                    })
                    .chain([parted.map(|j| (j, j))]);
                for (i, at) in at.enumerate() {
                    let Some((x, y)) = at else { continue };
                    if let Some(right) = rank([&o2.path[x], &o1.path[y]], &[g1, g2], pair.0)? {
                        pair_compared[i] += 1;
                        pair_ranked[i] += right as usize;
                    }
                }
            }
        }
    }
    let n = out.layouts.max(1) as f64;
    [out.optimum, out.oracle_single, out.single, out.pair] = sums.map(|x| x as f64 / n);
    out.decide = decide as f64 / n;
    out.single_optimal = single_optimal as f64 / decide.max(1) as f64;
    out.pair_optimal = pair_optimal as f64 / decide.max(1) as f64;
    // Over the oracle's skills nothing was ranked: NaN.
    out.g2_ranked = rate(g2_ranked, ranked);
    out.pair_ranked = std::array::from_fn(|i| rate(pair_ranked[i], pair_compared[i]));
    out.parted_ranked = rate(pair_ranked[3], pair_compared[3]);
    Ok(out)
}

/// The depths, in steps before g1 succeeded, at which [`Lookahead::pair_ranked`] compares the
/// pair's values on two paths.
pub const RANK_DEPTHS: [usize; 3] = [1, 2, 4];

/// How [`g1_then_g2`] ended: the steps of g1 plus the exact steps of g2 from where g1 left the
/// agent; the state before each of g1's steps, and the state after the last.
struct Finish {
    steps: u32,
    path: Vec<Env>,
    after: Env,
}

/// How [`lookahead`] runs g1: a learned chain, or the oracle's skill of a chain.
enum G1<'a, 'n> {
    Learned(&'a mut Greedy<'n>, Chain),
    Oracle(&'a mut SkillOracle, &'a [Skill]),
}

/// The steps until g1 succeeds plus the exact steps g2 needs from there; None when g1 did not
/// succeed within the episode, or g2 became impossible.
fn g1_then_g2(
    mut env: Env,
    g1: Skill,
    g2: Skill,
    mut runner: G1,
    rng: &mut Rng,
    finisher: &mut SkillOracle,
) -> Result<Option<Finish>> {
    let mut obs = vec![0u8; env.config().obs_len()];
    let mut out = Vec::new();
    let mut path = Vec::new();
    for steps in 1.. {
        let a = match &mut runner {
            G1::Learned(p, chain) => {
                env.write_obs(&mut obs);
                p.act(&obs, *chain, rng, &mut out)?
            }
            G1::Oracle(o, chain) => match o.act(&env, chain, rng) {
                Some(a) => a,
                None => return Ok(None),
            },
        };
        path.push(env.clone());
        let r = env.step(a);
        if r.skill_success & (1 << g1.0) != 0 {
            return Ok(finisher.chain_cost(&env, &[g2]).map(|c| Finish {
                steps: steps + c,
                path,
                after: env,
            }));
        }
        if r.done() {
            return Ok(None);
        }
    }
    unreachable!("an episode ends")
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::{Domain, Task};

    /// Over the oracle skills the pair is the optimum, layout by layout, and the single is not
    /// where the next skill's target decides: on plank (wood, then the toolshed) it pays in
    /// about four layouts in ten.
    #[test]
    fn over_the_oracle_the_pair_captures_the_whole_look_ahead() {
        let config = EnvConfig::new(Task::parse(Domain::Crafting, "plank").unwrap());
        let l = lookahead(Skills::Oracle, &config, 200, 3).unwrap();
        assert_eq!((l.single_failed, l.pair_failed), (0, 0), "{l:?}");
        assert!(l.layouts >= 190, "{l:?}");
        assert_eq!(l.pair, l.optimum, "{l:?}");
        assert_eq!(l.pair_optimal, 1.0, "{l:?}");
        assert!(
            l.optimum + 0.5 < l.oracle_single && l.decide > 0.25,
            "looking ahead pays on plank: {l:?}"
        );
        assert!((l.captured() - 1.0).abs() < 0.2, "{l:?}");
        // The value rankings are the learned networks' own.
        assert!(
            l.g2_ranked.is_nan()
                && l.parted_ranked.is_nan()
                && l.pair_ranked.iter().all(|x| x.is_nan()),
            "{l:?}"
        );
        // One sketch entry: nothing to look ahead to.
        assert!(lookahead(
            Skills::Oracle,
            &EnvConfig::new(Task::parse(Domain::Crafting, "wood").unwrap()),
            1,
            3
        )
        .is_err());
    }

    /// The exact ψ* of every action, from the state an observation shows (`ChainValues` of a
    /// network that has learned them all).
    struct Exact {
        config: EnvConfig,
        oracle: std::cell::RefCell<SkillOracle>,
    }

    impl ChainValues for Exact {
        fn max_order(&self) -> usize {
            2
        }

        fn q_values(&self, items: &[(&[u8], Chain)]) -> Result<Vec<f32>> {
            let mut oracle = self.oracle.borrow_mut();
            let mut q = Vec::new();
            for (obs, chain) in items {
                let env = Env::from_observation(&self.config, obs, 0, 1)
                    .map_err(crate::AgentError::Invalid)?;
                let skills = chain.to_skills();
                for a in 0..crate::spec::NUM_ACTIONS {
                    let mut next = env.clone();
                    let r = next.step(a as u8);
                    let rest = if r.skill_success & (1 << skills[0].0) != 0 {
                        Some(&skills[1..])
                    } else {
                        (!r.done()).then_some(&skills[..])
                    };
                    let cost = rest.and_then(|rest| {
                        if rest.is_empty() {
                            Some(0)
                        } else {
                            oracle.chain_cost(&next, rest)
                        }
                    });
                    q.push(cost.map_or(0.0, |c| 0.9f32.powi(1 + c as i32)));
                }
            }
            Ok(q)
        }
    }

    /// A network's values drive the measure as the learned policy's do: greedy on the exact
    /// values, the pair takes the optimum and ranks the states right. An observation does not
    /// show what the agent stands on (`Exact` takes it for an empty cell), so where a path
    /// crosses an object the values are those of another state: a few runs fail and a few
    /// rankings go wrong, as they would for a network that had learned the exact values.
    #[test]
    fn greedy_on_exact_values_the_pair_is_the_optimum_and_ranks_the_states_right() {
        let config = EnvConfig::new(Task::parse(Domain::Crafting, "plank").unwrap());
        let exact = Exact {
            config,
            oracle: std::cell::RefCell::new(SkillOracle::new()),
        };
        let l = lookahead_values(&exact, &config, 60, 3).unwrap();
        assert!(
            l.single_failed + l.pair_failed <= 6 && l.layouts >= 50,
            "{l:?}"
        );
        assert_eq!(l.pair, l.optimum, "{l:?}");
        assert_eq!(l.pair_optimal, 1.0, "{l:?}");
        assert!(l.decide > 0.2 && (l.captured() - 1.0).abs() < 0.2, "{l:?}");
        assert!(
            l.g2_ranked >= 0.9 && l.parted_ranked >= 0.9 && l.pair_ranked.iter().all(|&x| x >= 0.9),
            "{l:?}"
        );
        // The single alone, greedy on its exact values, is no better than the oracle's single.
        assert!(l.single >= l.oracle_single - 0.3, "{l:?}");
    }
}
