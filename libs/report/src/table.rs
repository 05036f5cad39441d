//! `results.csv` and `table1.md`.

use std::fmt::Write;

/// One (domain, seed, arm) of an experiment: what `sos eval` measured on the run.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmRow {
    /// The experiment entry (its domain's name unless it has one of its own).
    pub config: String,
    pub domain: String,
    pub arm: String,
    pub seed: u64,
    /// `deterministic` (`run.deterministic`: the row is a function of its config and seed) or
    /// `free-running`.
    pub mode: String,
    /// Env steps of the arm's two stages together.
    pub env_steps: u64,
    /// The greedy high-level DQN over the greedy skills (Table 1); None without a high level.
    pub hl_return: Option<f64>,
    pub hl_success: Option<f64>,
    /// The sketch follower over the same skills at the arm's own order.
    pub sketch_success: f64,
    /// The high-level return per composite task, in the domain's task order.
    pub per_task: Vec<(String, f64)>,
    pub wall_s: f64,
    pub code_version: String,
}

impl ArmRow {
    /// The high-level return on `task`.
    pub fn task(&self, task: &str) -> Option<f64> {
        self.per_task
            .iter()
            .find(|(t, _)| t == task)
            .map(|(_, r)| *r)
    }
}

/// The ∞-order oracle's return on a domain's composite tasks (`sos oracle`).
#[derive(Clone, Debug, PartialEq)]
pub struct OracleRow {
    pub config: String,
    pub domain: String,
    pub return_mean: f64,
}

/// The name Table 1 gives an arm.
pub fn arm_label(arm: &str) -> String {
    match arm {
        "first_order" => "DQN 1st-order".into(),
        "sos" => "DQN 2nd-order".into(),
        "third_order" => "DQN 3rd-order".into(),
        other => other.to_string(),
    }
}

fn opt(x: Option<f64>) -> String {
    x.map_or(String::new(), |v| format!("{v:.4}"))
}

/// The CSV: a header, then one row per (domain, seed, arm) in the order given. Every task any
/// row has gets a `return_<task>` column; a row without that task leaves it empty.
pub fn csv(rows: &[ArmRow]) -> String {
    let mut tasks: Vec<&str> = Vec::new();
    for r in rows {
        for (t, _) in &r.per_task {
            if !tasks.contains(&t.as_str()) {
                tasks.push(t);
            }
        }
    }
    let mut out =
        String::from("domain,config,arm,seed,mode,env_steps,hl_return,hl_success,sketch_success");
    for t in &tasks {
        let _ = write!(out, ",return_{t}");
    }
    out.push_str(",wall_s,code_version\n");
    for r in rows {
        let _ = write!(
            out,
            "{},{},{},{},{},{},{},{},{:.4}",
            r.domain,
            r.config,
            r.arm,
            r.seed,
            r.mode,
            r.env_steps,
            opt(r.hl_return),
            opt(r.hl_success),
            r.sketch_success
        );
        for t in &tasks {
            let _ = write!(out, ",{}", opt(r.task(t)));
        }
        let _ = writeln!(out, ",{:.0},{}", r.wall_s, r.code_version.replace(',', ";"));
    }
    out
}

/// What the spread over seeds is made of: deterministic runs give the same row for the same
/// seed whatever the machine's load; free-running ones also vary with it.
fn modes(rows: &[ArmRow]) -> String {
    let det = rows.iter().filter(|r| r.mode == "deterministic").count();
    match (det, rows.len() - det) {
        (_, 0) => "Every run is deterministic (`run.deterministic`): the spread is over seeds alone.".into(),
        (0, _) => "Every run is free-running: the spread is over seeds and over how the processes interleaved.".into(),
        (d, f) => format!("{d} rows are deterministic (`run.deterministic`), {f} free-running (their spread includes how the processes interleaved)."),
    }
}

/// Mean and (population) standard deviation over seeds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl std::fmt::Display for MeanStd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.2} ± {:.2}", self.mean, self.std)
    }
}

pub fn mean_std(xs: &[f64]) -> Option<MeanStd> {
    if xs.is_empty() {
        return None;
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    Some(MeanStd {
        mean,
        std: var.sqrt(),
        n: xs.len(),
    })
}

/// The interquartile mean and its 95 % interval by the stratified bootstrap (Agarwal et al.,
/// "Deep RL at the edge of the statistical precipice", 2021, the method of rliable): the mean of
/// the middle half of every (run, task) score, and the 2.5th and 97.5th percentiles of the same
/// statistic over `BOOTSTRAP_REPS` resamplings that draw the runs with replacement within each
/// task separately.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Iqm {
    pub iqm: f64,
    pub lo: f64,
    pub hi: f64,
    /// Runs (seeds) and tasks it is over.
    pub runs: usize,
    pub tasks: usize,
}

impl std::fmt::Display for Iqm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.2} [{:.2}, {:.2}]", self.iqm, self.lo, self.hi)
    }
}

/// Resamplings of [`iqm`]'s interval (rliable's default).
pub const BOOTSTRAP_REPS: usize = 2000;

/// The mean of the middle half of `xs`: a quarter (rounded down) of the sorted scores left out
/// at each end, as `scipy.stats.trim_mean(xs, 0.25)`.
pub fn interquartile_mean(xs: &[f64]) -> Option<f64> {
    if xs.is_empty() {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    Some(mid.iter().sum::<f64>() / mid.len() as f64)
}

/// [`Iqm`] of `scores[run][task]` (every run has every task), its interval from a fixed seed so
/// that a table is written the same every time.
pub fn iqm(scores: &[Vec<f64>]) -> Option<Iqm> {
    let tasks = scores.first()?.len();
    if tasks == 0 || scores.iter().any(|r| r.len() != tasks) {
        return None;
    }
    let runs = scores.len();
    let all: Vec<f64> = scores.iter().flatten().copied().collect();
    let point = interquartile_mean(&all)?;
    // SplitMix64: the resampling needs no more than a fixed, well-mixed stream.
    let mut state = 0x5EED_1B0D_u64;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    // Per task, its runs' scores: each resampling draws the runs within each task on its own.
    let by_task: Vec<Vec<f64>> = (0..tasks)
        .map(|t| scores.iter().map(|r| r[t]).collect())
        .collect();
    let mut stats = Vec::with_capacity(BOOTSTRAP_REPS);
    let mut draw = Vec::with_capacity(all.len());
    for _ in 0..BOOTSTRAP_REPS {
        draw.clear();
        for column in &by_task {
            for _ in 0..runs {
                draw.push(column[(next() % runs as u64) as usize]);
            }
        }
        stats.push(interquartile_mean(&draw)?);
    }
    stats.sort_by(f64::total_cmp);
    let at = |q: f64| {
        stats[((q * (BOOTSTRAP_REPS - 1) as f64).round() as usize).min(BOOTSTRAP_REPS - 1)]
    };
    Some(Iqm {
        iqm: point,
        lo: at(0.025),
        hi: at(0.975),
        runs,
        tasks,
    })
}

/// The rows of `arm` in experiment entry `config`, one per seed.
fn of<'a>(rows: &'a [ArmRow], arm: &'a str, config: &'a str) -> impl Iterator<Item = &'a ArmRow> {
    rows.iter()
        .filter(move |r| r.arm == arm && r.config == config)
}

/// The (run, task) scores of `arm` in entry `config`: each run's per-task returns, or its
/// overall return where it has no tasks ([`iqm`] refuses runs whose tasks differ).
fn scores(rows: &[ArmRow], arm: &str, config: &str) -> Vec<Vec<f64>> {
    of(rows, arm, config)
        .filter_map(|r| {
            if r.per_task.is_empty() {
                r.hl_return.map(|x| vec![x])
            } else {
                Some(r.per_task.iter().map(|(_, x)| *x).collect())
            }
        })
        .collect()
}

/// One line per (entry, arm): runs, mean ± std of the runs' returns, and the IQM with its
/// interval over (run, task) scores (`summary.csv`).
pub fn summary_csv(rows: &[ArmRow]) -> String {
    let mut out = String::from("domain,config,arm,runs,mean,std,iqm,iqm_lo,iqm_hi,tasks\n");
    let mut seen: Vec<(&str, &str)> = Vec::new();
    for r in rows {
        if seen.contains(&(r.config.as_str(), r.arm.as_str())) {
            continue;
        }
        seen.push((&r.config, &r.arm));
        let xs: Vec<f64> = of(rows, &r.arm, &r.config)
            .filter_map(|x| x.hl_return)
            .collect();
        let Some(m) = mean_std(&xs) else { continue };
        let q = iqm(&scores(rows, &r.arm, &r.config));
        let _ = writeln!(
            out,
            "{},{},{},{},{:.4},{:.4},{},{},{},{}",
            r.domain,
            r.config,
            r.arm,
            m.n,
            m.mean,
            m.std,
            opt(q.map(|q| q.iqm)),
            opt(q.map(|q| q.lo)),
            opt(q.map(|q| q.hi)),
            q.map_or(0, |q| q.tasks)
        );
    }
    out
}

/// The paper's Table 1 (8 seeds), by arm and domain.
fn paper(arm: &str, domain: &str) -> Option<&'static str> {
    Some(match (arm, domain) {
        ("first_order", "placement") => "0 ± 0",
        ("sos", "placement") => "1 ± 0",
        ("first_order", "crafting") => "0.67 ± 0.04",
        ("sos", "crafting") => "0.82 ± 0.03",
        ("oracle", "placement") => "1",
        ("oracle", "crafting") => "1.02",
        _ => return None,
    })
}

/// A markdown table's head: `first` (the row-label cell), one cell per name, the rule below.
fn header(out: &mut String, first: &str, cells: impl IntoIterator<Item = String>) {
    out.push_str(first);
    let mut n = 1;
    for c in cells {
        let _ = write!(out, " {c} |");
        n += 1;
    }
    out.push('\n');
    out.push_str(&"|---".repeat(n));
    out.push_str("|\n");
}

/// Table 1 in the paper's layout: rows by arm (then the ∞-order oracle), a column pair per
/// domain (ours, mean ± std over seeds, and the paper's). `title` heads the file.
pub fn table1(title: &str, rows: &[ArmRow], oracle: &[OracleRow]) -> String {
    // A column pair per experiment entry: (entry, its domain).
    let mut columns: Vec<(&str, &str)> = Vec::new();
    let mut arms: Vec<&str> = Vec::new();
    for (config, domain) in rows
        .iter()
        .map(|r| (&r.config, &r.domain))
        .chain(oracle.iter().map(|o| (&o.config, &o.domain)))
    {
        if !columns.iter().any(|c| c.0 == config.as_str()) {
            columns.push((config, domain));
        }
    }
    for r in rows {
        if !arms.contains(&r.arm.as_str()) {
            arms.push(&r.arm);
        }
    }
    let mut out = format!("# {title}\n\nThe high-level DQN's return over the greedy skills (mean ± std over seeds; seeds in brackets), beside the paper's Table 1 (8 seeds). {}\n\n", modes(rows));
    header(
        &mut out,
        "| |",
        columns
            .iter()
            .flat_map(|(c, d)| [c.to_string(), format!("{d} (paper)")]),
    );
    for arm in &arms {
        let _ = write!(out, "| {} |", arm_label(arm));
        for (c, d) in &columns {
            let xs: Vec<f64> = of(rows, arm, c).filter_map(|r| r.hl_return).collect();
            let ours = mean_std(&xs).map_or("–".to_string(), |m| format!("{m} ({})", m.n));
            let _ = write!(out, " {ours} | {} |", paper(arm, d).unwrap_or("–"));
        }
        out.push('\n');
    }
    if !oracle.is_empty() {
        out.push_str("| Oracle ∞-order |");
        for (c, d) in &columns {
            let ours = oracle
                .iter()
                .find(|o| o.config == *c)
                .map_or("–".to_string(), |o| format!("{:.2}", o.return_mean));
            let _ = write!(out, " {ours} | {} |", paper("oracle", d).unwrap_or("–"));
        }
        out.push('\n');
    }
    // The same runs as the field now reports them (rliable): the IQM over (seed, task) scores
    // with its stratified bootstrap interval.
    let _ = write!(out, "\nThe same, as the interquartile mean over every (seed, task) return with its 95 % stratified bootstrap interval (rliable's method, {BOOTSTRAP_REPS} resamplings):\n\n");
    header(&mut out, "| |", columns.iter().map(|(c, _)| c.to_string()));
    for arm in &arms {
        let _ = write!(out, "| {} |", arm_label(arm));
        for (c, _) in &columns {
            let cell = iqm(&scores(rows, arm, c)).map_or("–".to_string(), |q| {
                format!("{q} ({}×{})", q.runs, q.tasks)
            });
            let _ = write!(out, " {cell} |");
        }
        out.push('\n');
    }
    // The sketch follower over the same skills (what a run without a high level reports).
    out.push_str("\nThe sketch follower over the same skills at the arm's own order (success, mean ± std over seeds):\n\n");
    header(&mut out, "| |", columns.iter().map(|(c, _)| c.to_string()));
    for arm in &arms {
        let _ = write!(out, "| {} |", arm_label(arm));
        for (c, _) in &columns {
            let xs: Vec<f64> = of(rows, arm, c).map(|r| r.sketch_success).collect();
            let _ = write!(
                out,
                " {} |",
                mean_std(&xs).map_or("–".to_string(), |m| format!("{m} ({})", m.n))
            );
        }
        out.push('\n');
    }
    let mut tasks: Vec<(&str, &str)> = Vec::new();
    for r in rows {
        for (t, _) in &r.per_task {
            if r.per_task.len() > 1 && !tasks.contains(&(r.config.as_str(), t.as_str())) {
                tasks.push((&r.config, t));
            }
        }
    }
    if !tasks.is_empty() {
        out.push_str("\nPer task (Figure 5), the high-level return:\n\n");
        header(&mut out, "| task |", arms.iter().map(|a| arm_label(a)));
        for (c, t) in &tasks {
            let _ = write!(out, "| {c} {t} |");
            for arm in &arms {
                let xs: Vec<f64> = of(rows, arm, c).filter_map(|r| r.task(t)).collect();
                let _ = write!(
                    out,
                    " {} |",
                    mean_std(&xs).map_or("–".to_string(), |m| m.to_string())
                );
            }
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(domain: &str, arm: &str, seed: u64, ret: f64, tasks: &[(&str, f64)]) -> ArmRow {
        ArmRow {
            config: domain.into(),
            domain: domain.into(),
            arm: arm.into(),
            seed,
            mode: "deterministic".into(),
            env_steps: 500_000,
            hl_return: Some(ret),
            hl_success: Some(ret.min(1.0)),
            sketch_success: 0.5,
            per_task: tasks.iter().map(|(t, r)| (t.to_string(), *r)).collect(),
            wall_s: 60.4,
            code_version: "abc123".into(),
        }
    }

    #[test]
    fn the_iqm_trims_a_quarter_at_each_end_and_its_interval_holds_it() {
        assert_eq!(
            interquartile_mean(&[0.0, 1.0, 2.0, 3.0, 100.0, -50.0, 4.0, 5.0]),
            Some(2.5)
        );
        assert_eq!(
            interquartile_mean(&[1.0, 2.0, 3.0]),
            Some(2.0),
            "under 4 scores: the mean"
        );
        let scores = vec![
            vec![0.9, 0.5, 1.1],
            vec![0.8, 0.4, 1.0],
            vec![1.0, 0.6, 1.2],
        ];
        let q = iqm(&scores).unwrap();
        assert!((q.iqm - interquartile_mean(&scores.concat()).unwrap()).abs() < 1e-12);
        assert!(q.lo <= q.iqm && q.iqm <= q.hi && q.lo < q.hi, "{q:?}");
        assert!(q.lo >= 0.4 && q.hi <= 1.2, "within the scores: {q:?}");
        assert_eq!(iqm(&scores), Some(q), "a fixed resampling");
        let same = vec![vec![0.7, 0.7]; 3];
        let q = iqm(&same).unwrap();
        assert_eq!((q.iqm, q.lo, q.hi), (0.7, 0.7, 0.7), "no spread, no width");
        assert_eq!(
            iqm(&[vec![1.0], vec![1.0, 2.0]]),
            None,
            "runs with different tasks"
        );
    }

    #[test]
    fn the_csv_has_one_column_per_task_and_leaves_missing_ones_empty() {
        let rows = [
            row("placement", "sos", 1, 1.0, &[("both", 1.0)]),
            row("crafting", "sos", 1, 0.8, &[("axe", 0.5), ("bed", 0.25)]),
        ];
        let text = csv(&rows);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "domain,config,arm,seed,mode,env_steps,hl_return,hl_success,sketch_success,return_both,return_axe,return_bed,wall_s,code_version");
        assert_eq!(
            lines[1],
            "placement,placement,sos,1,deterministic,500000,1.0000,1.0000,0.5000,1.0000,,,60,abc123"
        );
        assert_eq!(
            lines[2],
            "crafting,crafting,sos,1,deterministic,500000,0.8000,0.8000,0.5000,,0.5000,0.2500,60,abc123"
        );
        assert_eq!(lines.len(), 3);
        assert!(lines.iter().all(|l| l.split(',').count() == 14));
    }

    #[test]
    fn table1_gives_mean_and_std_over_seeds_beside_the_paper() {
        let rows = [
            row("placement", "first_order", 1, 0.0, &[("both", 0.0)]),
            row("placement", "first_order", 2, 0.0, &[("both", 0.0)]),
            row("placement", "sos", 1, 1.0, &[("both", 1.0)]),
            row("placement", "sos", 2, 1.0, &[("both", 1.0)]),
            row("crafting", "sos", 1, 0.7, &[("axe", 0.4), ("bed", 0.6)]),
            row("crafting", "sos", 2, 0.9, &[("axe", 0.6), ("bed", 0.6)]),
        ];
        let oracle = [
            OracleRow {
                config: "placement".into(),
                domain: "placement".into(),
                return_mean: 1.0,
            },
            OracleRow {
                config: "crafting".into(),
                domain: "crafting".into(),
                return_mean: 1.0188,
            },
        ];
        let t = table1("Table 1", &rows, &oracle);
        assert!(t.contains("Every run is deterministic"), "{t}");
        let mut free = rows.to_vec();
        free[0].mode = "free-running".into();
        assert!(
            table1("Table 1", &free, &oracle).contains("5 rows are deterministic"),
            "the table says how many rows vary with the machine's load"
        );
        assert!(
            t.contains("| DQN 1st-order | 0.00 ± 0.00 (2) | 0 ± 0 | – | 0.67 ± 0.04 |"),
            "{t}"
        );
        assert!(
            t.contains(
                "| DQN 2nd-order | 1.00 ± 0.00 (2) | 1 ± 0 | 0.80 ± 0.10 (2) | 0.82 ± 0.03 |"
            ),
            "{t}"
        );
        assert!(
            t.contains("| Oracle ∞-order | 1.00 | 1 | 1.02 | 1.02 |"),
            "{t}"
        );
        assert!(t.contains("| crafting axe | – | 0.50 ± 0.10 |"), "{t}");
        assert!(
            t.contains("| DQN 2nd-order | 0.50 ± 0.00 (2) | 0.50 ± 0.00 (2) |"),
            "the sketch follower's block: {t}"
        );
        assert!(
            !t.contains("placement both"),
            "a one-task domain has no per-task rows: {t}"
        );
        // Two configs of one domain side by side, each beside the paper's figure.
        let mut paper_settings = rows[2].clone();
        (paper_settings.config, paper_settings.hl_return) = ("placement-paper".into(), Some(0.0));
        let t = table1("Table 1", &[rows[2].clone(), paper_settings], &[]);
        assert!(
            t.contains("| | placement | placement (paper) | placement-paper | placement (paper) |"),
            "{t}"
        );
        assert!(
            t.contains("| DQN 2nd-order | 1.00 ± 0.00 (1) | 1 ± 0 | 0.00 ± 0.00 (1) | 1 ± 0 |"),
            "{t}"
        );
        let t = table1("Table 1", &[rows[4].clone()], &[]);
        assert!(
            t.contains("| DQN 2nd-order | 0.50 [0.50, 0.50] (1×2) |"),
            "the IQM block: {t}"
        );
        assert_eq!(mean_std(&[]), None);
    }
}
