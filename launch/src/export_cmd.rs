//! `sos export --run R --format csv|tensorboard`: a run's metrics as scalar series under
//! CleanRL's names, against `global_step` (env steps), for TensorBoard or a spreadsheet.
//!
//! - `charts/episodic_return`, `charts/episodic_length`, `charts/success` at each episode's end;
//! - `charts/SPS`: env steps per second between the env's heartbeats;
//! - `losses/td_loss`, `losses/q_values` (and `losses/high_td_loss`, `losses/high_q_values` of
//!   the high-level learner) at the env steps the learner had trained on.
//!
//! `global_step` of an episode or of the env's rate adds up the env's steps over its processes
//! in the order the metrics files hold them (a restarted env, or a training run's next stage,
//! counts on from the last); a learner's is its own count.

use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use messages::{LearnerNode, NodeDetail, Record};

use crate::cli::{ExportArgs, ExportFormat};
use crate::runs::{self, run_dir};

/// One point of a series.
#[derive(Clone, Debug, PartialEq)]
pub struct Point {
    pub tag: &'static str,
    pub step: u64,
    pub value: f64,
    /// Unix seconds.
    pub wall_time: f64,
}

pub fn export(a: &ExportArgs) -> Result<()> {
    let run = runs::resolve_any(a.run.as_deref())?;
    let dir = run_dir(&run);
    let state = runs::read_state(&run)?;
    if !state.parts.is_empty() {
        bail!("run '{run}' trained its arms at once, each as a run of its own with its metrics: export one of {}", state.parts.join(", "));
    }
    let mut files = vec![dir.join("metrics.1.jsonl"), dir.join("metrics.jsonl")];
    files.retain(|f| f.exists());
    if files.is_empty() {
        bail!(
            "run '{run}' has no metrics file yet ({})",
            dir.join("metrics.jsonl").display()
        );
    }
    let mut lines = Vec::new();
    for f in &files {
        let bytes = std::fs::read(f).with_context(|| format!("reading {}", f.display()))?;
        lines.extend(bytes.split(|&b| b == b'\n').filter_map(|l| {
            std::str::from_utf8(l)
                .ok()
                .and_then(runfolder::record::from_json)
        }));
    }
    let points = series(&lines);
    let out = a.out.clone().unwrap_or_else(|| dir.join("export"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let path = match a.format {
        ExportFormat::Csv => write_csv(&points, out.join("scalars.csv"))?,
        ExportFormat::Tensorboard => write_events(&points, &out)?,
    };
    let tags: std::collections::BTreeSet<&str> = points.iter().map(|p| p.tag).collect();
    out!(
        "wrote {} points of {} series ({}) to {}",
        points.len(),
        tags.len(),
        tags.into_iter().collect::<Vec<_>>().join(", "),
        path.display()
    );
    Ok(())
}

/// The env's steps over its processes: a process's count goes on from the last one's.
#[derive(Default)]
struct EnvSteps {
    /// The steps of the processes before the current one.
    base: u64,
    current: Option<u32>,
    /// The current process's newest count.
    newest: u64,
}

impl EnvSteps {
    /// The run's env steps at process `pid`'s count `steps`.
    fn at(&mut self, pid: u32, steps: u64) -> u64 {
        if self.current != Some(pid) {
            if self.current.is_some() {
                self.base += self.newest;
            }
            (self.current, self.newest) = (Some(pid), 0);
        }
        self.newest = self.newest.max(steps);
        self.base + steps
    }
}

/// The series of a run's records, in the order they arrived.
pub fn series(records: &[(Record, u64)]) -> Vec<Point> {
    let mut points = Vec::new();
    let mut steps = EnvSteps::default();
    // Each env process's previous heartbeat: (its count, when it arrived).
    let mut beats: HashMap<u32, (u64, u64)> = HashMap::new();
    let mut push = |tag, step, value: f64, at: u64| {
        points.push(Point {
            tag,
            step,
            value,
            wall_time: at as f64 / 1000.0,
        })
    };
    for &(ref record, at) in records {
        match record {
            Record::Episode(e) => {
                let step = steps.at(e.pid, e.env_step);
                push("charts/episodic_return", step, e.ret as f64, at);
                push("charts/episodic_length", step, e.steps as f64, at);
                push("charts/success", step, e.success as u8 as f64, at);
            }
            Record::Node(n) => {
                let NodeDetail::Env { .. } = n.detail else {
                    continue;
                };
                let step = steps.at(n.pid, n.ticks);
                if let Some(&(ticks0, at0)) = beats.get(&n.pid) {
                    if at > at0 && n.ticks >= ticks0 {
                        push(
                            "charts/SPS",
                            step,
                            (n.ticks - ticks0) as f64 * 1000.0 / (at - at0) as f64,
                            at,
                        );
                    }
                }
                beats.insert(n.pid, (n.ticks, at));
            }
            Record::Learner(l) => {
                let (loss, q) = match l.node {
                    LearnerNode::Learner => ("losses/td_loss", "losses/q_values"),
                    LearnerNode::HighLearner => ("losses/high_td_loss", "losses/high_q_values"),
                };
                if l.updates > 0 {
                    push(loss, l.env_steps, l.td_loss as f64, at);
                    push(q, l.env_steps, l.mean_q as f64, at);
                }
            }
            Record::Replay(_) => {}
        }
    }
    points
}

fn write_csv(points: &[Point], path: PathBuf) -> Result<PathBuf> {
    let mut text = String::from("global_step,wall_time,tag,value\n");
    for p in points {
        text += &format!("{},{:.3},{},{}\n", p.step, p.wall_time, p.tag, p.value);
    }
    crate::runs::write_atomic(&path, &text)?;
    Ok(path)
}

fn write_events(points: &[Point], out: &std::path::Path) -> Result<PathBuf> {
    let started = points.first().map_or(0.0, |p| p.wall_time);
    let path = out.join(format!("events.out.tfevents.{}.sos", started as u64));
    let tmp = path.with_extension("tmp");
    let file = std::io::BufWriter::new(
        std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?,
    );
    let write = || -> std::io::Result<()> {
        let mut w = report::tfevents::EventWriter::new(file, started)?;
        for p in points {
            w.scalar(p.tag, p.step as i64, p.value as f32, p.wall_time)?;
        }
        w.finish()?.flush()
    };
    write().with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use messages::{EpisodeRecord, LearnerRecord, NodeRecord};

    use super::*;

    fn episode(pid: u32, env_step: u64, ret: f32) -> Record {
        Record::Episode(EpisodeRecord {
            pid,
            env_step,
            ret,
            steps: 10,
            success: ret > 0.0,
            ..Default::default()
        })
    }

    fn env(pid: u32, ticks: u64) -> Record {
        Record::Node(NodeRecord {
            pid,
            tick: ticks,
            ticks,
            stale: 0,
            invalid: 0,
            foreign: 0,
            detail: NodeDetail::Env {
                episodes: 0,
                tick_p50_us: 0,
                tick_p99_us: 0,
            },
        })
    }

    /// A restarted env counts from 0 again: its episodes' global_step goes on from the old
    /// process's last count; the rate comes from one process's heartbeats.
    #[test]
    fn global_step_goes_on_across_an_env_restart() {
        let learner = Record::Learner(LearnerRecord {
            node: LearnerNode::Learner,
            pid: 3,
            updates: 5,
            env_steps: 150,
            policy_version: 1,
            handovers: 0,
            td_loss: 0.5,
            mean_q: 0.25,
            updates_per_s: 5.0,
            sample_age: 0.0,
        });
        let records = [
            (env(1, 0), 0),
            (episode(1, 100, 1.0), 500),
            (env(1, 200), 1000),
            (learner, 1000),
            (env(2, 0), 2000),
            (episode(2, 50, 0.0), 2500),
        ];
        let points = series(&records);
        let at = |tag: &str| {
            points
                .iter()
                .filter(|p| p.tag == tag)
                .map(|p| (p.step, p.value))
                .collect::<Vec<_>>()
        };
        assert_eq!(at("charts/episodic_return"), [(100, 1.0), (250, 0.0)]);
        assert_eq!(at("charts/success"), [(100, 1.0), (250, 0.0)]);
        assert_eq!(at("charts/SPS"), [(200, 200.0)]);
        assert_eq!(at("losses/td_loss"), [(150, 0.5)]);
        assert_eq!(at("losses/q_values"), [(150, 0.25)]);
    }
}
