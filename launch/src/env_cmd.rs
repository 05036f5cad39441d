//! `sos env sample | replay | render`.

use std::fs;
use std::io::{IsTerminal, Write};
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use sim::{textmap, Domain, Env, EnvConfig, Rng, Task, NUM_ACTIONS};

use crate::cli::{RenderArgs, ReplayArgs, SampleArgs};

pub fn parse_domain(name: &str) -> Result<Domain> {
    Domain::parse(name).with_context(|| {
        format!(
            "unknown domain '{name}' (expected one of {})",
            Domain::names()
        )
    })
}

pub fn sample(a: &SampleArgs) -> Result<()> {
    let domain = parse_domain(&a.domain)?;
    let task = Task::parse(domain, &a.task).map_err(anyhow::Error::msg)?;
    let given = [
        ("curriculum", a.curriculum, "--curriculum"),
        ("dist_bonus", a.dist_bonus, "--dist-bonus"),
        ("ring", a.no_ring, "--no-ring"),
    ];
    for (option, set, flag) in given {
        if set && !domain.options().contains(&option) {
            bail!(
                "{flag} is not a {domain} option ({domain} takes: {})",
                domain.options().join(", ")
            );
        }
    }
    if a.size == Some(0) {
        bail!("--size must be positive");
    }
    let defaults = sim::domain::EnvOptions::default();
    let options = sim::domain::EnvOptions {
        size: a.size.unwrap_or(0),
        max_steps: a.max_steps.unwrap_or(defaults.max_steps),
        curriculum: a.curriculum,
        dist_bonus: a.dist_bonus,
        ring: !a.no_ring,
        ..defaults
    };
    let config = EnvConfig::configure(task, &options);
    config.validate().map_err(anyhow::Error::msg)?;
    let env = Env::new(&config, &mut Rng::new(a.seed));
    crate::say::print(&textmap::print(&env));
    Ok(())
}

pub fn load_map(path: &Path) -> Result<Env> {
    let text =
        fs::read_to_string(path).with_context(|| format!("cannot read map {}", path.display()))?;
    textmap::parse(&text).with_context(|| format!("{}", path.display()))
}

pub fn parse_actions(s: &str) -> Result<Vec<u8>> {
    s.split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .enumerate()
        .map(|(i, t)| match t.parse::<i64>() {
            Ok(a) if (0..NUM_ACTIONS as i64).contains(&a) => Ok(a as u8),
            _ => bail!("action {} is '{t}': actions are whole numbers 0–6", i + 1),
        })
        .collect()
}

#[derive(Serialize)]
struct StepJson<'a> {
    step: u32,
    action: u8,
    reward: f64,
    terminated: bool,
    truncated: bool,
    agent: [usize; 3],
    carrying: Option<&'static str>,
    inventory: Vec<&'static str>,
    map: &'a str,
}

pub fn replay(a: &ReplayArgs) -> Result<()> {
    let actions = parse_actions(&a.actions)?;
    let mut env = load_map(&a.map)?;
    let stdout = std::io::stdout();
    let color = stdout.is_terminal();
    let mut out = stdout.lock();
    if !a.json {
        writeln!(out, "start\n{}", sim::render::terminal(&env, color))?;
    }
    for &action in &actions {
        let r = env.step(action);
        let (x, y, dir) = env.agent();
        let (carrying, inventory) = (env.carrying(), env.inventory());
        if a.json {
            let map = textmap::rows(&env).join("\n");
            let line = StepJson {
                step: env.step_count(),
                action,
                reward: r.reward,
                terminated: r.terminated,
                truncated: r.truncated,
                agent: [x, y, dir as usize],
                carrying,
                inventory,
                map: &map,
            };
            writeln!(out, "{}", serde_json::to_string(&line)?)?;
        } else {
            writeln!(
                out,
                "step {} action {} ({}) reward {:.4} terminated {} truncated {} carrying {} inventory [{}]",
                env.step_count(),
                action,
                sim::ACTION_NAMES[action as usize],
                r.reward,
                r.terminated,
                r.truncated,
                carrying.unwrap_or("-"),
                inventory.join(",")
            )?;
            writeln!(out, "{}", sim::render::terminal(&env, color))?;
        }
        if r.done() {
            break;
        }
    }
    Ok(())
}

pub fn render(a: &RenderArgs) -> Result<()> {
    let env = load_map(&a.map)?;
    match &a.png {
        Some(path) => {
            let file = fs::File::create(path)
                .with_context(|| format!("cannot create {}", path.display()))?;
            sim::render::png(&env, std::io::BufWriter::new(file))
                .with_context(|| format!("writing {}", path.display()))?;
            say!("wrote {}", path.display());
        }
        None => crate::say::print(&sim::render::terminal(
            &env,
            std::io::stdout().is_terminal(),
        )),
    }
    Ok(())
}
