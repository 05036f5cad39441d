//! `sos oracle`: the exact n-th order oracles on the composite tasks, and the paper's Table 2.

use std::collections::BTreeMap;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use sim::oracle::{evaluate, EvalSource, Order, OrderResult, Tally};
use sim::{Domain, EnvConfig, Task};

use crate::cli::OracleArgs;
use crate::env_cmd::{load_map, parse_domain};

/// The most states the exact Placement oracle may enumerate for a text map (the widest config,
/// 64 × 4, needs 7.8 M).
const MAX_ORACLE_STATES: u64 = 10_000_000;

pub const TABLE2_EPISODES: u64 = 10_000;
pub const TABLE2_ORDERS: [Order; 5] = [
    Order::N(1),
    Order::N(2),
    Order::N(3),
    Order::N(4),
    Order::Inf,
];

#[derive(Serialize, Debug)]
pub struct TaskJson {
    pub return_mean: f64,
    pub success: f64,
    pub episodes: u64,
}

#[derive(Serialize, Debug)]
pub struct OrderJson {
    pub order: String,
    pub return_mean: f64,
    pub return_se: f64,
    pub success: f64,
    pub steps_mean: f64,
    pub per_task: BTreeMap<String, TaskJson>,
}

#[derive(Serialize, Debug)]
pub struct DomainJson {
    pub domain: String,
    pub episodes: u64,
    pub orders: Vec<OrderJson>,
}

fn tally_json(t: &Tally) -> TaskJson {
    TaskJson {
        return_mean: t.return_mean(),
        success: t.success_rate(),
        episodes: t.episodes,
    }
}

pub fn to_json(domain: Domain, episodes: u64, results: &[OrderResult]) -> DomainJson {
    DomainJson {
        domain: domain.name().into(),
        episodes,
        orders: results
            .iter()
            .map(|r| OrderJson {
                order: r.order.map(Order::label).unwrap_or_default(),
                return_mean: r.all.return_mean(),
                return_se: r.all.return_se(),
                success: r.all.success_rate(),
                steps_mean: r.all.steps_mean(),
                per_task: r
                    .per_task
                    .iter()
                    .map(|(k, v)| (k.to_string(), tally_json(v)))
                    .collect(),
            })
            .collect(),
    }
}

/// `--orders`: each once, none beyond Table 2's 4 and the longest sketch of `domain` (an order as
/// long as the sketch hands a chain the whole remaining sketch: `inf`).
pub fn parse_orders(s: &str, domain: Domain) -> Result<Vec<Order>> {
    let orders: Vec<Order> = s
        .split(',')
        .filter(|t| !t.trim().is_empty())
        .map(Order::parse)
        .collect::<Result<_, _>>()
        .map_err(anyhow::Error::msg)?;
    if orders.is_empty() {
        bail!("--orders names no order");
    }
    let longest = Task::composite_tasks(domain)
        .iter()
        .map(|t| t.sketch().len())
        .max()
        .unwrap_or(1);
    let limit = longest.max(4);
    for (i, o) in orders.iter().enumerate() {
        if orders[..i].contains(o) {
            bail!("--orders names order {} twice", o.label());
        }
        if let Order::N(n) = o {
            if *n as usize > limit {
                bail!("--orders {n}: {domain}'s longest sketch has {longest} entries, so every order above {limit} is `inf`; ask for inf");
            }
        }
    }
    Ok(orders)
}

pub fn threads(requested: Option<usize>) -> usize {
    requested.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The composite tasks of a domain with default settings, drawn uniformly per episode.
pub fn composite_source(domain: Domain) -> EvalSource {
    let tasks = Task::composite_tasks(domain);
    EvalSource::Random {
        config: EnvConfig::new(tasks[0]),
        tasks,
    }
}

/// Table 2 for both domains: what `sos oracle --table2` prints and `sos bench sim` times.
pub fn table2(seed: u64, threads: usize) -> Vec<(Domain, Vec<OrderResult>)> {
    Domain::ALL
        .iter()
        .copied()
        .map(|d| {
            (
                d,
                evaluate(
                    &composite_source(d),
                    &TABLE2_ORDERS,
                    TABLE2_EPISODES,
                    seed,
                    threads,
                ),
            )
        })
        .collect()
}

pub fn run(a: &OracleArgs) -> Result<()> {
    let threads = threads(a.threads);
    if a.table2 {
        if a.map.is_some() || a.domain.is_some() || a.task.is_some() {
            bail!("--table2 runs both domains on random layouts: drop --domain, --task and --map");
        }
        let started = std::time::Instant::now();
        let rows = table2(a.seed, threads);
        let seconds = started.elapsed().as_secs_f64();
        if a.json {
            for (d, res) in &rows {
                out!(
                    "{}",
                    serde_json::to_string(&to_json(*d, TABLE2_EPISODES, res))?
                );
            }
        } else {
            print_table2(&rows, seconds);
        }
        return Ok(());
    }
    let (domain, source, episodes) = match &a.map {
        Some(path) => {
            let env = load_map(path)?;
            if let sim::Env::Placement(p) = &env {
                let states = sim::oracle::PlacementSpace::state_bound(&p.layout);
                if states > MAX_ORACLE_STATES {
                    bail!("{}: the exact Placement oracle would search {states} states on this map (at most {MAX_ORACLE_STATES}, a few GB); use fewer free cells", path.display());
                }
            }
            if !env.task().is_composite() {
                bail!(
                    "{}: task {} is a skill task; the oracle evaluates composite tasks",
                    path.display(),
                    env.task().name()
                );
            }
            if let Some(d) = &a.domain {
                if parse_domain(d)? != env.domain() {
                    bail!("{} is a {} map, not {d}", path.display(), env.domain());
                }
            }
            (env.domain(), EvalSource::Fixed(env), a.episodes)
        }
        None => {
            let d = parse_domain(
                a.domain
                    .as_deref()
                    .context("--domain is required (or --map, or --table2)")?,
            )?;
            let source = match &a.task {
                Some(t) => {
                    let task = Task::parse(d, t).map_err(anyhow::Error::msg)?;
                    if !task.is_composite() {
                        bail!("task {t} is a skill task; the oracle evaluates composite tasks");
                    }
                    EvalSource::Random {
                        config: EnvConfig::new(task),
                        tasks: vec![task],
                    }
                }
                None => composite_source(d),
            };
            (d, source, a.episodes)
        }
    };
    if episodes == 0 {
        bail!("--episodes must be positive");
    }
    let orders = parse_orders(&a.orders, domain)?;
    let results = evaluate(&source, &orders, episodes, a.seed, threads);
    if a.json {
        out!(
            "{}",
            serde_json::to_string(&to_json(domain, episodes, &results))?
        );
        return Ok(());
    }
    out!(
        "{domain}: composite-task oracle, {episodes} episodes, seed {}",
        a.seed
    );
    for r in &results {
        let label = r.order.map(Order::label).unwrap_or_default();
        out!(
            "order {label:>3}: return {:.3} ± {:.3}  success {:5.1}%  steps {:.1}",
            r.all.return_mean(),
            r.all.return_se(),
            100.0 * r.all.success_rate(),
            r.all.steps_mean()
        );
        if r.per_task.len() > 1 {
            for (task, t) in &r.per_task {
                out!(
                    "    {task:<8} return {:.3}  success {:5.1}%  ({} episodes)",
                    t.return_mean(),
                    100.0 * t.success_rate(),
                    t.episodes
                );
            }
        }
    }
    Ok(())
}

fn print_table2(rows: &[(Domain, Vec<OrderResult>)], seconds: f64) {
    out!("Table 2. n-th order HRL oracle return ({TABLE2_EPISODES} episodes per domain, mean ± standard error)");
    out!("{:<10}{:>22}{:>22}", "order", "Placement", "Crafting");
    for (i, order) in TABLE2_ORDERS.iter().enumerate() {
        let label = match order {
            Order::N(1) => "1st".to_string(),
            Order::N(2) => "2nd".to_string(),
            Order::N(3) => "3rd".to_string(),
            Order::N(n) => format!("{n}th"),
            Order::Inf => "∞".to_string(),
        };
        let cell = |d: usize| {
            let t = &rows[d].1[i].all;
            format!("{:.3} ± {:.3}", t.return_mean(), t.return_se())
        };
        out!("{label:<10}{:>22}{:>22}", cell(0), cell(1));
    }
    out!("\nsuccess rate");
    for (i, order) in TABLE2_ORDERS.iter().enumerate() {
        let s = |d: usize| format!("{:.1}%", 100.0 * rows[d].1[i].all.success_rate());
        out!("{:<10}{:>22}{:>22}", order.label(), s(0), s(1));
    }
    out!("\nCrafting per task (return / success):");
    let tasks: Vec<&str> = rows[1].1[0].per_task.keys().copied().collect();
    crate::say::print(&format!("{:<10}", "order"));
    for t in &tasks {
        crate::say::print(&format!("{t:>15}"));
    }
    out!();
    for r in &rows[1].1 {
        crate::say::print(&format!(
            "{:<10}",
            r.order.map(Order::label).unwrap_or_default()
        ));
        for t in &tasks {
            let x = &r.per_task[t];
            crate::say::print(&format!(
                "{:>15}",
                format!("{:.3} / {:.0}%", x.return_mean(), 100.0 * x.success_rate())
            ));
        }
        out!();
    }
    out!("\n({seconds:.1} s)");
}
