"""A learner's env steps/s and updates/s over a window of a stage, from its run's metrics file.

    python3 bench/learner_rates.py runs/RUN/ARM/metrics.jsonl 60 240

reads the learner's records (kind "learner": unix_ms, env_steps, updates) and prints the rates
between the records nearest T0 and T1 seconds after the file's first record.
"""
import json
import sys


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    path, t0, t1 = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    start, points = None, []
    with open(path) as f:
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if start is None:
                start = r["unix_ms"]
            if r.get("kind") == "learner":
                points.append(((r["unix_ms"] - start) / 1000, r["env_steps"], r.get("updates", 0)))
    if len(points) < 2:
        sys.exit(f"{path}: fewer than two learner records")

    def nearest(t):
        return min(points, key=lambda p: abs(p[0] - t))

    a, b = nearest(t0), nearest(t1)
    if b[0] <= a[0]:
        sys.exit(f"{path}: the window {t0}-{t1} s holds no two records")
    dt = b[0] - a[0]
    print(f"{path}: {a[0]:.0f} to {b[0]:.0f} s: env steps {a[1]} to {b[1]} ({(b[1] - a[1]) / dt:.0f}/s), "
          f"updates {a[2]} to {b[2]} ({(b[2] - a[2]) / dt:.1f}/s)")


if __name__ == "__main__":
    main()
