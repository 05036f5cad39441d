//! An experiment's results from its finished runs (their `eval.json`, checks and wall times):
//! `results.csv`, `table1.md`, `fig3.png`, `fig5.png`, `fig4.png` and `skill_checks.png` (the
//! skills' composed checks during pre-training) in `experiments/<EXP>/`.
//! `sos experiment CONFIG --redraw` writes them again without training.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use config::Arm;
use report::{ArmRow, Curve, Heatmap, OracleRow, Panel};
use serde_json::Value;
use sim::oracle::{Order, SkillOracle};
use sim::{Env, EnvConfig, Skill};

use crate::runs::{run_dir, write_atomic};
use crate::training::experiment::{Experiment, Job};

/// A finished run's evaluation, and its checks per arm.
struct Evaluated<'a> {
    job: &'a Job,
    eval: Value,
}

/// A run's `eval.json`: Err(None) when it is not there (not evaluated yet), Err(Some(why))
/// when it is there but cannot be read as an evaluation with every arm of the run.
pub fn read_eval(job: &Job) -> Result<Value, Option<String>> {
    let path = run_dir(&job.run).join("eval.json");
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(None),
        Err(e) => return Err(Some(format!("{}: {e}", path.display()))),
    };
    let eval: Value =
        serde_json::from_slice(&bytes).map_err(|e| Some(format!("{}: {e}", path.display())))?;
    let have = arms(&eval);
    if let Some(arm) = job
        .config
        .train
        .arms()
        .iter()
        .find(|a| !have.iter().any(|(h, _)| h == *a))
    {
        return Err(Some(format!("{}: no result for arm {arm}", path.display())));
    }
    Ok(eval)
}

/// The arms of a run's eval, in table order.
fn arms(eval: &Value) -> Vec<(Arm, &Value)> {
    [Arm::FirstOrder, Arm::Sos, Arm::ThirdOrder]
        .into_iter()
        .filter_map(|a| eval.get(a.name()).filter(|v| v.is_object()).map(|v| (a, v)))
        .collect()
}

fn rows(done: &[Evaluated]) -> Vec<ArmRow> {
    let mut out = Vec::new();
    for e in done {
        let order: Vec<String> = crate::training::train::eval_tasks(&e.job.config)
            .map(|t| t.iter().map(|t| t.name().to_string()).collect())
            .unwrap_or_default();
        for (arm, a) in arms(&e.eval) {
            let f = |k: &str| a.get(k).and_then(Value::as_f64);
            let per_task = order
                .iter()
                .filter_map(|t| Some((t.clone(), a["per_task"][&t]["hl_return_mean"].as_f64()?)))
                .collect();
            let wall = crate::training::train::wall_time(&run_dir(&e.job.run).join(arm.name()));
            out.push(ArmRow {
                config: e.job.entry.clone(),
                domain: e.job.domain.name().into(),
                arm: arm.name().into(),
                seed: e.job.seed,
                mode: if e.job.config.run.deterministic {
                    "deterministic"
                } else {
                    "free-running"
                }
                .into(),
                env_steps: a["env_steps"].as_u64().unwrap_or(0)
                    + a["high_env_steps"].as_u64().unwrap_or(0),
                hl_return: f("hl_return_mean"),
                hl_success: f("hl_success"),
                sketch_success: f("sketch_success").unwrap_or(0.0),
                per_task,
                wall_s: crate::training::train::stage_seconds(&wall),
                code_version: e.eval["code_version"].as_str().unwrap_or("unknown").into(),
            });
        }
    }
    out
}

/// The ∞-order oracle's return on each entry's composite tasks (cached in `oracle.json`).
fn oracle_rows(exp: &Experiment) -> Result<Vec<OracleRow>> {
    let path = exp.dir.join("oracle.json");
    let mut cache: BTreeMap<String, f64> = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let mut out = Vec::new();
    for job in &exp.jobs {
        if out.iter().any(|o: &OracleRow| o.config == job.entry) {
            continue;
        }
        if !cache.contains_key(&job.entry) {
            let envs = crate::training::train::composite_envs(&job.config)?;
            let tasks = crate::training::train::eval_tasks(&job.config)?;
            let source = sim::oracle::EvalSource::Random {
                config: envs[0],
                tasks,
            };
            let r = sim::oracle::evaluate(&source, &[Order::Inf], 2000, 0x0AC1E, 2).remove(0);
            cache.insert(job.entry.clone(), r.all.return_mean());
        }
        out.push(OracleRow {
            config: job.entry.clone(),
            domain: job.domain.name().into(),
            return_mean: cache[&job.entry],
        });
    }
    write_atomic(&path, &serde_json::to_string_pretty(&cache)?)?;
    Ok(out)
}

/// Curves per experiment entry, per arm, every seed's checks: the high level's (`high_checks`,
/// its return: Figure 3) or the skills' (`checks`, their composed success).
fn check_panels(done: &[Evaluated], checks: &str, value: &str) -> Vec<Panel> {
    let mut panels: Vec<Panel> = Vec::new();
    for e in done {
        let title = capitalised(&e.job.entry);
        if !panels.iter().any(|p| p.title == title) {
            panels.push(Panel {
                title: title.clone(),
                curves: Vec::new(),
            });
        }
        let panel = panels.iter_mut().find(|p| p.title == title).unwrap();
        for (arm, a) in arms(&e.eval) {
            let label = report::arm_label(arm.name());
            let points: Vec<(f64, f64)> = a[checks]
                .as_array()
                .map(|v| {
                    v.iter()
                        .filter_map(|c| Some((c["env_steps"].as_f64()?, c[value].as_f64()?)))
                        .collect()
                })
                .unwrap_or_default();
            match panel.curves.iter_mut().find(|c| c.label == label) {
                Some(c) => c.seeds.push(points),
                None => panel.curves.push(Curve {
                    label,
                    seeds: vec![points],
                }),
            }
        }
    }
    panels
}

fn capitalised(s: &str) -> String {
    let mut c = s.chars();
    c.next()
        .map(|f| f.to_uppercase().collect::<String>() + c.as_str())
        .unwrap_or_default()
}

/// Writes everything the finished runs allow, and says what it wrote and what is missing.
pub fn write(exp: &Experiment) -> Result<()> {
    std::fs::create_dir_all(&exp.dir).with_context(|| format!("creating {}", exp.dir.display()))?;
    let mut done: Vec<Evaluated> = Vec::new();
    let (mut missing, mut damaged) = (Vec::new(), Vec::new());
    for job in &exp.jobs {
        match read_eval(job) {
            Ok(eval) => done.push(Evaluated { job, eval }),
            Err(None) => missing.push(job.run.as_str()),
            Err(Some(why)) => {
                say!("[experiment] {}: its evaluation is damaged ({why}); `sos experiment` evaluates it again", job.run);
                damaged.push(format!("{} ({why})", job.run));
            }
        }
    }
    let rows = rows(&done);
    write_atomic(&exp.dir.join("results.csv"), &report::csv(&rows))?;
    write_atomic(&exp.dir.join("summary.csv"), &report::summary_csv(&rows))?;
    let oracle = oracle_rows(exp)?;
    let mut table = report::table1(
        &format!(
            "Table 1, experiment {} ({} of {} runs)",
            exp.name,
            done.len(),
            exp.jobs.len()
        ),
        &rows,
        &oracle,
    );
    if !missing.is_empty() {
        table += &format!("\nNot finished yet: {}.\n", missing.join(", "));
    }
    if !damaged.is_empty() {
        table += &format!(
            "\nDamaged evaluations, left out (`sos experiment` evaluates them again): {}.\n",
            damaged.join("; ")
        );
    }
    write_atomic(&exp.dir.join("table1.md"), &table)?;
    let mut wrote = vec!["results.csv", "summary.csv", "table1.md"];
    let figures = [
        (
            "fig3.png",
            report::fig3(&check_panels(&done, "high_checks", "return_mean")),
        ),
        (
            "skill_checks.png",
            report::skill_checks(&check_panels(&done, "checks", "success")),
        ),
    ];
    for (name, figure) in figures {
        match figure {
            Ok(png) => {
                std::fs::write(exp.dir.join(name), png)
                    .with_context(|| format!("writing {name}"))?;
                wrote.push(name);
            }
            Err(report::PlotError::Empty(_)) => {}
            Err(e) => return Err(e.into()),
        }
    }
    if let Some(png) = fig5(&done, &rows)? {
        std::fs::write(exp.dir.join("fig5.png"), png).context("writing fig5.png")?;
        wrote.push("fig5.png");
    }
    match fig4(exp)? {
        Some(png) => {
            std::fs::write(exp.dir.join("fig4.png"), png).context("writing fig4.png")?;
            wrote.push("fig4.png");
        }
        None => say!("[experiment] fig4.png needs a Crafting run's SOS checkpoint; none yet"),
    }
    crate::say::print(&table);
    out!("wrote {} in {}", wrote.join(", "), exp.dir.display());
    Ok(())
}

/// Figure 5: per-task high-level returns of the first entry with more than one composite task.
fn fig5(done: &[Evaluated], rows: &[ArmRow]) -> Result<Option<Vec<u8>>> {
    let Some(e) = done
        .iter()
        .find(|e| crate::training::train::eval_tasks(&e.job.config).is_ok_and(|t| t.len() > 1))
    else {
        return Ok(None);
    };
    let entry = &e.job.entry;
    let tasks: Vec<String> = crate::training::train::eval_tasks(&e.job.config)?
        .iter()
        .map(|t| t.name().to_string())
        .collect();
    let mut arms: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for arm in [Arm::FirstOrder, Arm::Sos, Arm::ThirdOrder] {
        let of_arm: Vec<&ArmRow> = rows
            .iter()
            .filter(|r| r.config == *entry && r.arm == arm.name())
            .collect();
        if of_arm.is_empty() {
            continue;
        }
        let bars = tasks
            .iter()
            .map(|t| {
                let xs: Vec<f64> = of_arm.iter().filter_map(|r| r.task(t)).collect();
                report::mean_std(&xs).map_or((0.0, 0.0), |m| (m.mean, m.std))
            })
            .collect();
        arms.push((
            format!("{} ({} seeds)", report::arm_label(arm.name()), of_arm.len()),
            bars,
        ));
    }
    Ok(Some(report::fig5(
        &format!("{} per-task high-level return", capitalised(entry)),
        &tasks,
        &arms,
    )?))
}

/// Figure 4's map: an 8×8 Crafting room with wood (α) on two cells and the workbench (β),
/// α2 next to β and α1 across the room.
pub fn fig4_map(config: &EnvConfig) -> Option<(sim::crafting::Crafting, [(usize, usize); 3])> {
    use sim::crafting::{object_id, Crafting, WOOD, WORKBENCH};
    let EnvConfig::Crafting(mut c) = *config else {
        return None;
    };
    if (c.width, c.height) != (8, 8) {
        return None;
    }
    c.task = sim::crafting::CraftTask::Skill(WOOD);
    // Walls on the border, the floor empty but for the three objects.
    let border = |i: usize| i % 8 == 0 || i % 8 == 7 || i / 8 == 0 || i / 8 == 7;
    let mut grid: Vec<u8> = (0..64)
        .map(|i| {
            if border(i) {
                sim::OBS_WALL
            } else {
                sim::OBS_EMPTY
            }
        })
        .collect();
    let cells = [(2, 2), (5, 5), (6, 6)];
    for (&(x, y), kind) in cells.iter().zip([WOOD, WOOD, WORKBENCH]) {
        grid[y * 8 + x] = object_id(kind);
    }
    Some((Crafting::from_parts(c, grid, 9, 0, 0, 0), cells))
}

/// The value of each agent cell of `env` (the best of its 4 directions) under `value`.
fn value_map(
    env: &sim::crafting::Crafting,
    title: &str,
    cells: &[(usize, usize); 3],
    mut value: impl FnMut(&Env) -> Result<f64>,
) -> Result<Heatmap> {
    let (w, h) = (env.config.width, env.config.height);
    let mut values = vec![None; w * h];
    for (i, slot) in values.iter_mut().enumerate() {
        if env.grid[i] == sim::OBS_WALL {
            continue;
        }
        let mut best = f64::NEG_INFINITY;
        for dir in 0..4 {
            let e = Env::Crafting(sim::crafting::Crafting::from_parts(
                env.config,
                env.grid.clone(),
                i as u16,
                dir,
                0,
                0,
            ));
            best = best.max(value(&e)?);
        }
        *slot = Some(best);
    }
    let labels = cells
        .iter()
        .zip(["α1", "α2", "β"])
        .map(|(&(x, y), l)| (x, y, l.to_string()))
        .collect();
    Ok(Heatmap {
        title: title.into(),
        width: w,
        height: h,
        values,
        labels,
    })
}

/// Figure 4 from a Crafting run's SOS checkpoint: the oracle's optimal values
/// γ^(steps−1) for α, β and α→β, and the learned network's max_a ψ for the same chains.
fn fig4(exp: &Experiment) -> Result<Option<Vec<u8>>> {
    use sim::crafting::{WOOD, WORKBENCH};
    // The Crafting run whose SOS skills compose best (the sketch follower at order 2, from its
    // eval), else the first with an SOS checkpoint.
    let with_checkpoint = |j: &&Job| {
        j.domain == sim::Domain::Crafting
            && j.config.train.arms().contains(&Arm::Sos)
            && crate::training::train::arm_config(&j.config, Arm::Sos, &run_dir(&j.run)).is_ok_and(
                |c| {
                    !agent::learner::list_checkpoints(&Path::new(&c.run.state_dir).join("learner"))
                        .is_empty()
                },
            )
    };
    let composed = |j: &Job| {
        read_eval(j)
            .ok()
            .and_then(|e| e["sos"]["success"].as_f64())
            .unwrap_or(-1.0f64)
    };
    let Some(job) = exp.jobs.iter().filter(with_checkpoint).max_by(|a, b| {
        composed(a)
            .total_cmp(&composed(b))
            .then(b.seed.cmp(&a.seed))
    }) else {
        return Ok(None);
    };
    let arm_config = crate::training::train::arm_config(&job.config, Arm::Sos, &run_dir(&job.run))?;
    let learner_dir = Path::new(&arm_config.run.state_dir).join("learner");
    let env_config = arm_config.env.env_config().map_err(anyhow::Error::msg)?;
    let Some((env, cells)) = fig4_map(&env_config) else {
        say!(
            "[experiment] fig4.png draws the 8×8 Crafting room; {} trains another size",
            job.run
        );
        return Ok(None);
    };
    let gamma = job.config.learner.gamma;
    let chains: [(&str, Vec<Skill>); 3] = [
        ("V_α (wood)", vec![Skill(WOOD)]),
        ("V_β (workbench)", vec![Skill(WORKBENCH)]),
        ("V_α→β", vec![Skill(WOOD), Skill(WORKBENCH)]),
    ];
    let mut oracle = SkillOracle::new();
    let mut optimal = Vec::new();
    for (title, chain) in &chains {
        optimal.push(value_map(&env, title, &cells, |e| {
            Ok(oracle
                .chain_cost(e, chain)
                .map_or(0.0, |n| gamma.powi(n as i32 - 1)))
        })?);
    }
    let spec = crate::training::train::node_spec(&arm_config)?;
    let params = agent::learner::load_policy(&learner_dir, &spec)?;
    let mut learned = Vec::new();
    let mut obs = vec![0u8; env_config.obs_len()];
    for (_, chain) in &chains {
        let skills: Vec<u8> = chain.iter().map(|g| g.0).collect();
        let c = agent::Chain::new(&skills).context("a chain of one or two skills")?;
        let name = if chain.len() == 1 {
            if chain[0].0 == WOOD {
                "α"
            } else {
                "β"
            }
        } else {
            "α→β"
        };
        learned.push(value_map(
            &env,
            &format!("max_a ψ(s, a, {name})"),
            &cells,
            |e| {
                e.write_obs(&mut obs);
                let mut rows = agent::net::Rows::default();
                rows.push(&spec, &obs, &c);
                let q = agent::net::q_rows(&params, &rows)?;
                Ok(agent::net::max(q.row(0)) as f64)
            },
        )?);
    }
    let title =
        format!("α = wood on two cells, β = the workbench; values at each agent cell, γ = {gamma}");
    let rows = vec![
        ("the oracle's optimal values γ^(steps−1)".to_string(), optimal),
        (format!("the learned SOS network ({}, its newest checkpoint; the run whose SOS skills compose best)", job.run), learned),
    ];
    Ok(Some(report::fig4(&title, &rows)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figure_4s_room_prefers_the_wood_next_to_the_workbench() {
        let config = sim::EnvConfig::Crafting(sim::crafting::CraftingConfig::default());
        let (env, cells) = fig4_map(&config).unwrap();
        let mut oracle = SkillOracle::new();
        let at = |x: usize, y: usize, dir: u8| {
            Env::Crafting(sim::crafting::Crafting::from_parts(
                env.config,
                env.grid.clone(),
                (y * 8 + x) as u16,
                dir,
                0,
                0,
            ))
        };
        let wood = [Skill(sim::crafting::WOOD)];
        let pair = [Skill(sim::crafting::WOOD), Skill(sim::crafting::WORKBENCH)];
        // Halfway between the two woods, wood alone is as near either way; the pair is nearer
        // through α2, next to β.
        let (a1, a2) = (cells[0], cells[1]);
        assert_eq!((a1, a2), ((2, 2), (5, 5)));
        let alone = oracle.chain_cost(&at(3, 4, 0), &wood).unwrap();
        let through = oracle.chain_cost(&at(3, 4, 0), &pair).unwrap();
        assert!(through > alone);
        let map = value_map(&env, "V", &cells, |e| {
            Ok(oracle
                .chain_cost(e, &pair)
                .map_or(0.0, |n| 0.9f64.powi(n as i32 - 1)))
        })
        .unwrap();
        assert_eq!(
            map.values.iter().filter(|v| v.is_none()).count(),
            28,
            "the 28 border walls"
        );
        let v = |x: usize, y: usize| map.values[y * 8 + x].unwrap();
        assert!(
            v(4, 5) > v(3, 2),
            "next to α2 the pair is worth more than next to α1: {} vs {}",
            v(4, 5),
            v(3, 2)
        );
    }
}
