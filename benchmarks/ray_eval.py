"""Wall time of ``train.evaluate --ray`` on a local Ray instance of 1 and of 2 worker CPUs.

    python -m benchmarks.ray_eval                         # default suite, 1 and 2 workers, 3 timed runs each
    python -m benchmarks.ray_eval --no-gif --repeats 5    # without the animations

For each worker count a child process starts a local Ray instance with that many
CPUs (``ray.init(num_cpus=N)``: at most N tasks at once, one CPU each) and runs
the suite once untimed (Ray starts its worker processes, which import
platoon_gym and torch, on the first tasks; a cluster that is up has them). The
children stay up, and the timed runs of :func:`platoon_gym.train.evaluate.evaluate`
(default policies; the animations as the command writes them, ``--no-gif``
without them) go round-robin, one run per setting per round, ``--repeats``
rounds: a machine shared with other work loads every setting alike, and the
ratio of the two runs of one round is taken as well as the ratio of the medians.
A run's time is the whole call: loading the policies, the Ray tasks (the batch of
each case group per policy, the sweeps, the animations, the figures) and the
report files this process writes; "tasks" is the report's own wall time (from
the first batch to the last sweep). The local run (no Ray: this process and its
one worker process, :mod:`train.jobs`) is timed the same way, for reference.
Every run's metrics.csv and results.jsonl are compared with the local run's:
the table says whether all were identical byte for byte.

The load average before and after is printed: the machine may be shared.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMPARED = ("metrics.csv", "results.jsonl")


def _digest(folder: Path) -> str:
    return hashlib.sha256(b"".join((folder / name).read_bytes() for name in COMPARED)).hexdigest()


def child(workers: int, suite: str, gifs: bool, out: Path) -> None:
    """In a child process: (optionally) start Ray with ``workers`` CPUs and warm it up with one run, then one
    timed run per line read from stdin, each answered with a JSON line on stdout."""
    from platoon_gym.train.evaluate import evaluate

    ray_kwargs = {}
    if workers > 0:
        import ray

        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
        ray_kwargs = {"ray": True}

    def run(k: int) -> dict:
        folder = out / f"run_{k}"
        start = time.perf_counter()
        result = evaluate(None, suite, output=folder, gifs=gifs, **ray_kwargs)
        return {"run_s": time.perf_counter() - start, "tasks_s": result.wall_time, "digest": _digest(folder)}

    print(json.dumps(run(0)), flush=True)  # the warm-up
    for k, _ in enumerate(sys.stdin, start=1):
        print(json.dumps(run(k)), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="default", help="evaluation suite (default: %(default)s)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="Ray worker CPUs to compare")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per setting (default: %(default)s)")
    parser.add_argument("--no-gif", dest="gifs", action="store_false", help="skip the animations")
    parser.add_argument("--no-local", action="store_true", help="skip the local (no Ray) reference row")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)  # one setting, in a fresh process
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.repeats < 1 or any(w < 1 for w in args.workers):
        parser.error("--repeats and --workers must be >= 1")
    if args.child is not None:
        child(args.child, args.suite, args.gifs, Path(args.out))
        return 0
    settings = ([] if args.no_local else [0]) + list(args.workers)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        children = {}
        for workers in settings:
            command = [sys.executable, "-m", "benchmarks.ray_eval", "--child", str(workers), "--suite", args.suite,
                       "--out", str(Path(tmp) / f"w{workers}")] + ([] if args.gifs else ["--no-gif"])
            children[workers] = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            rows = {w: {"workers": w, "runs_s": [], "tasks_s": [], "digests": set()} for w in settings}
            for workers, proc in children.items():  # the warm-ups (the children run them at once, on start)
                rows[workers]["warmup_s"] = json.loads(proc.stdout.readline())["run_s"]
            for k in range(args.repeats):
                for workers, proc in children.items():
                    proc.stdin.write("run\n")
                    proc.stdin.flush()
                    answer = proc.stdout.readline()
                    if not answer:
                        raise SystemExit(f"the child with {workers} worker(s) ended")
                    done = json.loads(answer)
                    rows[workers]["runs_s"].append(done["run_s"])
                    rows[workers]["tasks_s"].append(done["tasks_s"])
                    rows[workers]["digests"].add(done["digest"])
                    print(f"  round {k + 1}: {workers or 'local'} {done['run_s']:.2f} s", file=sys.stderr, flush=True)
        finally:
            for proc in children.values():
                proc.stdin.close()
                proc.wait(timeout=120)
    rows = [{**row, "digests": sorted(row["digests"])} for row in rows.values()]
    load_after = os.getloadavg()
    reference = rows[0]["digests"] if rows else []
    identical = all(row["digests"] == reference and len(row["digests"]) == 1 for row in rows)
    print(f"suite {args.suite}, {args.repeats} timed runs each (after one warm-up), gifs {'on' if args.gifs else 'off'}, "
          f"{os.cpu_count()} CPUs, load average {load_before[0]:.2f} before, {load_after[0]:.2f} after")
    print("| setting | median run [s] | runs [s] | median tasks [s] | warm-up run [s] |")
    print("|---|---|---|---|---|")
    medians = {}
    for row in rows:
        label = "local (no Ray)" if row["workers"] == 0 else f"Ray, {row['workers']} worker(s)"
        medians[row["workers"]] = statistics.median(row["runs_s"])
        print(f"| {label} | {medians[row['workers']]:.2f} | {', '.join(f'{t:.2f}' for t in row['runs_s'])} | "
              f"{statistics.median(row['tasks_s']):.2f} | {row['warmup_s']:.2f} |")
    if 1 in medians and 2 in medians:
        one, two = (next(row["runs_s"] for row in rows if row["workers"] == w) for w in (1, 2))
        rounds = [a / b for a, b in zip(one, two)]
        print(f"speed-up, 2 workers over 1: {medians[1] / medians[2]:.2f}x the medians; per round "
              f"{', '.join(f'{r:.2f}' for r in rounds)} (median {statistics.median(rounds):.2f}x); target >= 1.6x")
    print(f"metrics.csv and results.jsonl identical in every run: {identical}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
