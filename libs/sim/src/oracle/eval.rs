//! Evaluating the composite oracle over many episodes (paper Table 2), in parallel over cores,
//! reproducible from one seed whatever the number of threads.

use std::collections::BTreeMap;

use super::{run_composite, Episode, Order, SkillOracle};
use crate::env::{Env, EnvConfig, Task};
use crate::rng::Rng;

/// Running sums for a mean, its standard error, and a success rate.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Tally {
    pub episodes: u64,
    pub ret_sum: f64,
    pub ret_sq_sum: f64,
    pub successes: u64,
    pub steps_sum: u64,
}

impl Tally {
    pub fn add(&mut self, ep: &Episode) {
        self.episodes += 1;
        self.ret_sum += ep.ret;
        self.ret_sq_sum += ep.ret * ep.ret;
        self.successes += ep.success as u64;
        self.steps_sum += ep.steps as u64;
    }

    pub fn merge(&mut self, o: &Tally) {
        self.episodes += o.episodes;
        self.ret_sum += o.ret_sum;
        self.ret_sq_sum += o.ret_sq_sum;
        self.successes += o.successes;
        self.steps_sum += o.steps_sum;
    }

    pub fn return_mean(&self) -> f64 {
        self.ret_sum / self.episodes.max(1) as f64
    }

    /// Standard error of the mean return (sample standard deviation / √n).
    pub fn return_se(&self) -> f64 {
        let n = self.episodes as f64;
        if n < 2.0 {
            return 0.0;
        }
        let mean = self.ret_sum / n;
        let var = ((self.ret_sq_sum - n * mean * mean) / (n - 1.0)).max(0.0);
        (var / n).sqrt()
    }

    pub fn success_rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }

    pub fn steps_mean(&self) -> f64 {
        self.steps_sum as f64 / self.episodes.max(1) as f64
    }
}

/// One order's result: overall and per task (keyed by task name).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OrderResult {
    pub order: Option<Order>,
    pub all: Tally,
    pub per_task: BTreeMap<&'static str, Tally>,
}

/// Which episodes to run: a base config (domain and options), the tasks to draw from uniformly,
/// or one fixed starting state.
#[derive(Clone, Debug)]
pub enum EvalSource {
    Random { config: EnvConfig, tasks: Vec<Task> },
    Fixed(Env),
}

/// Evaluates each order on the same `episodes` episodes (same layouts and tasks for every order,
/// so orders are compared on common random numbers). Episode i draws its task and layout from
/// `Rng::derived(seed, i)` and breaks ties from a stream of its own.
pub fn evaluate(
    source: &EvalSource,
    orders: &[Order],
    episodes: u64,
    seed: u64,
    threads: usize,
) -> Vec<OrderResult> {
    let threads = threads.clamp(1, 64).min(episodes.max(1) as usize);
    let chunk = episodes.div_ceil(threads as u64);
    let parts: Vec<Vec<OrderResult>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads as u64)
            .map(|t| {
                let range = (t * chunk).min(episodes)..((t + 1) * chunk).min(episodes);
                scope.spawn(move || run_range(source, orders, range, seed))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("evaluation thread panicked"))
            .collect()
    });
    let mut total: Vec<OrderResult> = orders
        .iter()
        .map(|&o| OrderResult {
            order: Some(o),
            ..Default::default()
        })
        .collect();
    for part in parts {
        for (t, p) in total.iter_mut().zip(part) {
            t.all.merge(&p.all);
            for (name, tally) in p.per_task {
                t.per_task.entry(name).or_default().merge(&tally);
            }
        }
    }
    total
}

fn run_range(
    source: &EvalSource,
    orders: &[Order],
    range: std::ops::Range<u64>,
    seed: u64,
) -> Vec<OrderResult> {
    let mut results: Vec<OrderResult> = orders
        .iter()
        .map(|&o| OrderResult {
            order: Some(o),
            ..Default::default()
        })
        .collect();
    let mut oracle = SkillOracle::new();
    for i in range {
        let mut layout_rng = Rng::derived(seed, i);
        let start = match source {
            EvalSource::Fixed(env) => env.clone(),
            EvalSource::Random { config, tasks } => {
                let mut c = *config;
                let task = tasks[layout_rng.below(tasks.len())];
                c.set_task(task)
                    .expect("tasks belong to the config's domain");
                Env::new(&c, &mut layout_rng)
            }
        };
        for (k, (&order, res)) in orders.iter().zip(results.iter_mut()).enumerate() {
            let mut env = start.clone();
            let mut tie_rng = Rng::derived(seed ^ 0x05EE_D0F0_CA1E, i * 16 + k as u64);
            let ep = run_composite(&mut env, order, &mut oracle, &mut tie_rng);
            res.all.add(&ep);
            res.per_task
                .entry(start.task().name())
                .or_default()
                .add(&ep);
        }
    }
    results
}
