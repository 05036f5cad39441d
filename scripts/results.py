#!/usr/bin/env python3
"""Writes docs/results.md and docs/figures/ from the project's own commands and finished runs.

    python3 scripts/results.py [--experiments placement,crafting-oracle-skills] [--note TEXT]

Runs `sos oracle --table2`, `sos bench sim --python`, `sos bench bus` and `sos bench learner
--torch` (about 3 minutes; the Python baselines install minigrid and torch into bench/.venv on
first use), and gathers
each named experiment from experiments/<NAME>/ (run `sos experiment configs/experiments/<NAME>.toml`
first): its table, its per-run rows and its figures. Every section says the command that made it
and the commit it ran on. `--note` records what else ran on the machine. Build first:
`cargo build --release --workspace --bins`.
"""

import argparse
import csv
import datetime
import json
import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SOS = os.path.join(ROOT, "target", "release", "sos")


def run(args):
    """Runs `sos ARGS` from the repository root and returns its standard output."""
    print("+ sos " + " ".join(args), file=sys.stderr)
    out = subprocess.run([SOS] + args, cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"sos {' '.join(args)} failed ({out.returncode}):\n{out.stderr}")
    return out.stdout


def commit():
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    # The page and its figures are what this script writes: only changes elsewhere make the code differ from the commit.
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)docs", ":(exclude)README.md"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    return rev + ("-dirty" if dirty else "")


def machine():
    model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {model}"


def table2():
    lines = [l for l in run(["oracle", "--table2", "--json"]).splitlines() if l.strip()]
    by_domain = {d["domain"]: d for d in map(json.loads, lines)}
    paper = {"placement": {"1": "0", "2": "1", "3": "1", "4": "1"}, "crafting": {"1": "0.89", "2": "1.01", "3": "1.02", "4": "1.02"}}
    orders = [o["order"] for o in by_domain["placement"]["orders"]]
    out = ["| order | Placement | paper | Crafting | paper |", "|---|---|---|---|---|"]
    for order in orders:
        cells = []
        for d in ["placement", "crafting"]:
            o = next(o for o in by_domain[d]["orders"] if o["order"] == order)
            cells += [f"{o['return_mean']:.3f} ± {o['return_se']:.3f}", paper[d].get(order, "")]
        out.append(f"| {'∞' if order == 'inf' else order} | " + " | ".join(cells) + " |")
    episodes = by_domain["placement"]["episodes"]
    return out, episodes


def benches():
    sim = json.loads(run(["bench", "sim", "--python", "--json"]))
    bus = json.loads(run(["bench", "bus", "--json"]))
    learner = json.loads(run(["bench", "learner", "--torch", "--json"]))
    return sim, bus, learner


def experiment(name, figures_dir):
    folder = os.path.join(ROOT, "experiments", name)
    config = os.path.join("configs", "experiments", name + ".toml")
    if not os.path.isfile(os.path.join(folder, "results.csv")):
        sys.exit(f"experiments/{name}/results.csv is missing: run `target/release/sos experiment {config}` first")
    about = []
    try:
        with open(os.path.join(ROOT, config)) as f:
            for line in f:
                if not line.startswith("#"):
                    break
                text = line[1:].strip()
                if text.startswith("sos experiment"):
                    continue
                about.append(text)
    except OSError:
        about = []
    while about and not about[-1]:
        about.pop()
    with open(os.path.join(folder, "results.csv")) as f:
        rows = list(csv.DictReader(f))
    versions = sorted({r["code_version"] for r in rows})
    wall = sum(float(r["wall_s"] or 0) for r in rows)
    with open(os.path.join(folder, "table1.md")) as f:
        table = f.read().strip().splitlines()
    table = [("##" + l) if l.startswith("#") else l for l in table]
    out = [f"## Experiment `{name}`", ""]
    out += [" ".join(l for l in about if l) if about else ""]
    out += ["", f"Command: `sos experiment {config}`; the runs' code: {', '.join('`' + v + '`' for v in versions)}; "
            f"{len(rows)} arm rows, {wall / 60:.0f} min of training summed over the arms (a seed's arms may train at once).", ""]
    out += table
    out += ["", "| domain | config | arm | seed | env steps | hl return | hl success | sketch success | wall |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['domain']} | {r['config']} | {r['arm']} | {r['seed']} | {int(float(r['env_steps'])):,} | {float(r['hl_return']):.3f} | "
                   f"{float(r['hl_success']):.2f} | {float(r['sketch_success']):.3f} | {float(r['wall_s']) / 60:.1f} min |")
    for fig in ["fig3", "fig4", "fig5", "skill_checks"]:
        src = os.path.join(folder, fig + ".png")
        if os.path.isfile(src):
            dst = f"{name}-{fig}.png"
            shutil.copyfile(src, os.path.join(figures_dir, dst))
            out += ["", f"![{name}: {fig}](figures/{dst})"]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", default="", help="comma-separated experiment names (experiments/NAME/)")
    ap.add_argument("--note", default="nothing else ran on the machine", help="what else ran while the benches ran")
    a = ap.parse_args()
    if not os.access(SOS, os.X_OK):
        sys.exit(f"{SOS} is missing: cargo build --release --workspace --bins")
    figures = os.path.join(ROOT, "docs", "figures")
    os.makedirs(figures, exist_ok=True)
    for f in os.listdir(figures):
        if f.endswith(".png"):
            os.remove(os.path.join(figures, f))
    here = commit()
    day = datetime.date.today().isoformat()
    command = "python3 scripts/results.py" + (f" --experiments {a.experiments}" if a.experiments else "")
    t2, episodes = table2()
    sim, bus, learner = benches()
    md = ["# Results", "",
          f"Generated by `{command}` at commit `{here}` on {day}, on {machine()} ({a.note}). "
          "Each section names the command that made it; run the script again to replace them all.", ""]
    md += ["## Table 2: the exact oracles", "",
           f"Command: `sos oracle --table2` ({episodes:,} episodes per domain, seed 0; mean return ± standard error). "
           "The paper's columns are its Table 2.", ""] + t2 + [""]
    for name in filter(None, a.experiments.split(",")):
        md += experiment(name, figures) + [""]
    ks = sorted(bus["bus_steps_per_s"], key=int)
    md += ["## Benchmarks", "",
           "### The simulators", "",
           "Command: `sos bench sim --python` (random policy, one core, observation encoding and resets included; "
           "the baseline is Minigrid in Python, `MiniGrid-Empty-8x8-v0`, the library the authors' domains build on, "
           "stepped by `bench/minigrid_steps.py` in the same command).", "",
           "| | env steps/s | against Minigrid |", "|---|---|---|",
           f"| Placement | {sim['placement_steps_per_s'] / 1e6:.1f} M | {sim['placement_steps_per_s'] / sim['minigrid_steps_per_s']:,.0f}× |",
           f"| Crafting | {sim['crafting_steps_per_s'] / 1e6:.1f} M | {sim['crafting_steps_per_s'] / sim['minigrid_steps_per_s']:,.0f}× |",
           f"| Minigrid in Python | {sim['minigrid_steps_per_s']:,.0f} | 1× |", "",
           f"The whole Table 2 (both domains, orders 1–4 and ∞, 10 000 episodes each): {sim['table2_seconds']:.2f} s.", "",
           "### The bus", "",
           "Command: `sos bench bus` (real node sets on Placement's composite task with a random executor, beside the same loop in one process).", "",
           "| K | bus env steps/s | in one process | ratio | tick p50 / p99 |", "|---|---|---|---|---|"]
    for k in ks:
        b, p = bus["bus_steps_per_s"][k], bus["in_process_steps_per_s"][k]
        md.append(f"| {k} | {b:,.0f} | {p / 1e6:.1f} M | {b / p:.3f} | {bus['tick_p50_us'][k]} / {bus['tick_p99_us'][k]} µs |")
    md += ["", "### The learner", "",
           "Command: `sos bench learner --torch` (one thread; PyTorch runs the same update in `bench/torch_learner.py`).", "",
           f"The paper's network ({learner['network']}):", "",
           "| batch | candle updates/s | PyTorch updates/s | ratio | dense-form bound | of bound |", "|---|---|---|---|---|---|"]
    for b in ["32", "128"]:
        c, t, bound = learner["candle_updates_per_s"][b], learner["torch_updates_per_s"][b], learner["bound_updates_per_s"][b]
        md.append(f"| {b} | {c:.0f} | {t:.0f} | {c / t:.2f}× | {bound:.0f} | {100 * c / bound:.0f} % |")
    md += ["", f"The bound is the dense form's FLOPs at the measured matmul rate ({learner['matmul_gflops']:.1f} GFLOP/s); the exact first layer needs fewer FLOPs, so it can pass 100 %.",
           "", f"Crafting's SOS learner ({learner['crafting_network']}), updates/s by relabelling:", "",
           "| relabelling | rows at 32 | updates/s at 32 | rows at 128 | updates/s at 128 |", "|---|---|---|---|---|"]
    for mode, r in learner["crafting_sos_updates_per_s"].items():
        rows = learner["crafting_sos_rows"][mode]
        md.append(f"| {mode} | {rows['32']} | {r['32']:.0f} | {rows['128']} | {r['128']:.0f} |")
    md += ["", "`sampled4_quick` is `configs/crafting.toml`'s learner: the object set encoder and its relabelling; "
           "`sampled4_quick_2threads` the same update with its batch's two shards on two threads (`learner.threads = 2`, the same numbers).", "",
           "That learner against PyTorch (`bench/torch_objects.py`: the same update at the same sizes, one thread) and against its matrix products' "
           "single-core bound (the update's matrix-product FLOPs at the rate measured on its hidden layer's product):", "",
           "| batch | one thread | two threads | PyTorch | ratio | matrix-product bound | of bound |", "|---|---|---|---|---|---|---|"]
    quick = learner["crafting_sos_updates_per_s"].get("sampled4_quick", {})
    two = learner["crafting_sos_updates_per_s"].get("sampled4_quick_2threads", {})
    for b in ["32", "128"]:
        if b not in quick:
            continue
        c, bound = quick[b], learner["crafting_sos_bound_updates_per_s"][b]
        t = learner.get("torch_crafting_sos_updates_per_s") if b == "32" else None
        torch_cells = f"{t:.0f} | {c / t:.2f}×" if t else "- | -"
        md.append(f"| {b} | {c:.0f} | {two.get(b, 0):.0f} | {torch_cells} | {bound:.0f} | {100 * c / bound:.0f} % |")
    md += ["",
           "The replay table:", "",
           f"- {learner['replay_inserts_per_s'] / 1e6:.1f} M inserts/s when full, {learner['replay_first_fill_inserts_per_s'] / 1e6:.1f} M/s on its first fill, "
           f"{learner['replay_create_s']:.2f} s to create a table of 1 M transitions;",
           f"- a prioritized batch of 256 from 1 M: {learner['replay_sample_256_us']:.1f} µs.", ""]
    with open(os.path.join(ROOT, "docs", "results.md"), "w") as f:
        f.write("\n".join(md))
    print("wrote docs/results.md", file=sys.stderr)


if __name__ == "__main__":
    main()
