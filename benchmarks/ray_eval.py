"""Wall time of ``train.evaluate --ray`` on a local Ray instance of 1 and of 2 worker CPUs.

    python -m benchmarks.ray_eval                         # default suite, 1 and 2 workers, 3 timed runs each
    python -m benchmarks.ray_eval --no-gif --repeats 5    # without the animations

For each worker count a fresh process starts a local Ray instance with that many
CPUs (``ray.init(num_cpus=N)``: at most N tasks at once, one CPU each), runs the
suite once untimed (Ray starts its worker processes, which import platoon_gym
and torch, on the first tasks; a cluster that is up has them), then ``--repeats``
timed runs of :func:`platoon_gym.train.evaluate.evaluate` (default policies; the
animations as the command writes them, ``--no-gif`` without them). A run's time
is the whole call: loading the policies, the Ray tasks (the batch of each case
group per policy, the sweeps, the animations, the figures) and the report files
this process writes; "tasks" is the report's own wall time (from the first batch
to the last sweep). The local run (no Ray: this process and its one worker
process, :mod:`train.jobs`) is timed the same way, for reference. Every run's
metrics.csv and results.jsonl are compared with the local run's: the table says
whether all were identical byte for byte.

The speed-up is the median time with 1 worker over the median with 2. The
machine this runs on may be shared: the load average before and after is printed.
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


def measure(workers: int, suite: str, repeats: int, gifs: bool, out: Path) -> dict:
    """In this process: (optionally) start Ray with ``workers`` CPUs, one warm-up run, ``repeats`` timed runs."""
    from platoon_gym.train.evaluate import evaluate

    ray_kwargs = {}
    if workers > 0:
        import ray

        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
        ray_kwargs = {"ray": True}
    runs, tasks, digests = [], [], set()
    for k in range(repeats + 1):
        folder = out / f"run_{k}"
        start = time.perf_counter()
        result = evaluate(None, suite, output=folder, gifs=gifs, **ray_kwargs)
        elapsed = time.perf_counter() - start
        digests.add(_digest(folder))
        if k:  # the first run warms up Ray's workers
            runs.append(elapsed)
            tasks.append(result.wall_time)
        else:
            warmup = elapsed
        print(f"  {workers or 'local'}: run {k}{' (warm-up)' if not k else ''} {elapsed:.2f} s", file=sys.stderr,
              flush=True)
    return {"workers": workers, "warmup_s": warmup, "runs_s": runs, "tasks_s": tasks, "digests": sorted(digests)}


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
        print(json.dumps(measure(args.child, args.suite, args.repeats, args.gifs, Path(args.out))))
        return 0
    settings = ([] if args.no_local else [0]) + list(args.workers)
    rows = []
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for workers in settings:
            command = [sys.executable, "-m", "benchmarks.ray_eval", "--child", str(workers), "--suite", args.suite,
                       "--repeats", str(args.repeats), "--out", str(Path(tmp) / f"w{workers}")]
            if not args.gifs:
                command.append("--no-gif")
            done = subprocess.run(command, stdout=subprocess.PIPE, text=True, check=True)
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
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
        print(f"speed-up, 2 workers over 1: {medians[1] / medians[2]:.2f}x (target >= 1.6x)")
    print(f"metrics.csv and results.jsonl identical in every run: {identical}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
