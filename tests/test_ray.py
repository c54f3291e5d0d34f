"""Ray Tune sweeps (platoon_gym.train.tune) and Ray tasks (platoon_gym.train.ray_cluster):
the search space's named errors, the missing extra, an unreachable cluster refused
quickly, a sweep writing train's run folders, a sweep interrupted by SIGINT and
restored without redoing its finished trials, and jobs run as tasks returning what
they return locally, in order.

The tests that start Ray skip without the ``ray`` extra; the others run everywhere.
Ray's processes are heavy on a 2-core machine: each test that starts a sweep starts
one Ray instance of 2 CPUs, and the trials are a few thousand PPO steps.
"""

from __future__ import annotations

import functools
import hashlib
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

import platoon_gym  # noqa: F401

pytest.importorskip("stable_baselines3")

from platoon_gym.train.ray_cluster import MissingExtraError, RayAddressError, import_ray  # noqa: E402
from platoon_gym.train.run_folder import read_eval_rows  # noqa: E402
from platoon_gym.train.tune import SearchSpaceError, read_search_space  # noqa: E402

try:
    import ray.tune  # noqa: F401

    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray Tune is not installed (pip install 'platoon-gym[ray]')")

EGO = "PlatoonGym/HeterogeneousEgo-v1"
#: a PPO that trains a few thousand steps in seconds
TINY_SPACE = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs.net_arch": [8]}
TUNE = [sys.executable, "-m", "platoon_gym.train.tune"]


def write_space(folder: Path, space: dict) -> Path:
    path = folder / "space.yml"
    path.write_text(yaml.safe_dump(space))
    return path


# --- no Ray needed -------------------------------------------------------------------------------


@pytest.mark.parametrize("space, message", [
    ({"learning_rat": {"loguniform": [1e-4, 1e-3]}}, "unknown key 'learning_rat' for ppo (did you mean 'learning_rate'?)"),
    ({"learning_rate": {"logunifrom": [1e-4, 1e-3]}}, "unknown distribution 'logunifrom' (did you mean 'loguniform'?)"),
    ({"learning_rate": {"loguniform": [0.0, 1e-3]}}, "loguniform needs low > 0"),
    ({"learning_rate": {"uniform": [1e-3, 1e-4]}}, "needs low < high"),
    ({"learning_rate": {"uniform": [1e-4]}}, "takes [low, high]"),
    ({"n_steps": {"choice": []}}, "non-empty list"),
    ({"n_steps": {"choice": [256, 0]}}, "n_steps = 0: "),
    ({"n_steps": {"randint": [64, 128.5]}}, "as integers"),
    ({"gamma": {"uniform": [0.9, 1.5]}}, "gamma = 1.5: "),
    ({"policy_kwargs.net_arch": {"choice": [[64], "wide"]}}, "policy_kwargs.net_arch = 'wide'"),
    ({"policy_kwargs.net_arc": [8]}, "unknown key policy_kwargs.net_arc"),
    # a misspelt distribution on a mapping hyperparameter is a typo, not a mapping constant
    ({"policy_kwargs.net_arch": {"choise": [[8], [16]]}}, "unknown distribution 'choise' (did you mean 'choice'?)"),
    ({"normalize": {"gird": [{"norm_obs": True}]}}, "unknown distribution 'gird' (did you mean 'grid'?)"),
    ({"seed.x": [1]}, "a dotted key sets one entry"),
    ({"seed": {"grid": [0, -1]}}, "seed must be an integer"),
    ({"n_timesteps": {"choice": [1000, 2000]}}, "n_timesteps cannot be searched"),
    ([1, 2], "expected a non-empty mapping"),
])
def test_search_space_errors_name_the_key(tmp_path, space, message):
    with pytest.raises(SearchSpaceError) as error:
        read_search_space(write_space(tmp_path, space), "ppo", EGO)
    assert message in str(error.value) and "space.yml" in str(error.value)


def test_search_space_yaml_aliases_are_refused(tmp_path):
    path = tmp_path / "space.yml"
    path.write_text("n_steps: &a {choice: [64, 128]}\nbatch_size: *a\n")
    with pytest.raises(SearchSpaceError, match="aliases"):
        read_search_space(path, "ppo", EGO)


def test_a_valid_search_space_reads_as_written(tmp_path):
    space = {"learning_rate": {"loguniform": [1e-4, 1e-3]}, "n_steps": {"choice": [256, 512]},
             "normalize": {"norm_obs": False}, "seed": {"grid": [0, 1, 2]}, "policy_kwargs.net_arch": [8],
             "env_kwargs.randomize": {"tau": [0.4, 1.0]}}  # one-key mapping constants, on a plain and a dotted key
    assert read_search_space(write_space(tmp_path, space), "ppo", EGO) == space


def test_a_missing_extra_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an environment without Ray imports
    monkeypatch.setitem(sys.modules, "ray.tune", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'platoon-gym\[ray\]'"):
        import_ray("platoon-tune", module="ray.tune")
    from platoon_gym.train.tune import main

    with pytest.raises(SystemExit, match=r"platoon-gym\[ray\]"):
        main(["--search-space", "space.yml"])


# --- Ray -----------------------------------------------------------------------------------------


def closed_port() -> int:
    """A port on the loopback address where nothing listens (bound, then closed)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@needs_ray
def test_an_unreachable_address_is_a_named_error_within_30_s(tmp_path):
    from platoon_gym.train.ray_cluster import connect

    port = closed_port()
    start = time.perf_counter()
    with pytest.raises(RayAddressError, match=f"127.0.0.1:{port}"):
        connect(f"127.0.0.1:{port}")
    assert time.perf_counter() - start < 30
    with pytest.raises(RayAddressError, match="is not HOST:PORT"):
        connect("http://127.0.0.1:8265/")


@needs_ray
def test_an_address_that_answers_but_is_not_ray_is_refused_within_30_s(tmp_path):
    """A port that accepts connections and says nothing: ray.init alone waits minutes there."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    accepted = []
    threading.Thread(target=lambda: accepted.extend(server.accept() for _ in range(8)), daemon=True).start()
    address = f"127.0.0.1:{server.getsockname()[1]}"
    start = time.perf_counter()
    done = subprocess.run([*TUNE, "--search-space", str(write_space(tmp_path, TINY_SPACE)), "-n", "128",
                           "--ray-address", address, "-f", str(tmp_path)], capture_output=True, text=True, timeout=60)
    server.close()
    assert time.perf_counter() - start < 30 + 10  # + the interpreter's start and imports
    assert done.returncode != 0 and address in done.stderr and "error:" in done.stderr


def folder_digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def run_statuses(experiment: Path) -> dict[Path, str]:
    out = {}
    for config in experiment.glob("trial_*/ppo/*/config.yaml"):
        try:
            out[config.parent] = yaml.safe_load(config.read_text()).get("status")
        except (yaml.YAMLError, OSError, AttributeError):  # being replaced right now
            pass
    return out


@needs_ray
def test_a_sweep_interrupted_by_sigint_resumes_without_redoing_finished_trials(tmp_path):
    space = write_space(tmp_path, {**TINY_SPACE, "seed": {"grid": [0, 1, 2, 3]}})
    experiment = tmp_path / "sweeps" / "four"
    start = [*TUNE, "--search-space", str(space), "-n", "4096", "--eval-freq", "512", "--eval-episodes", "1",
             "-f", str(tmp_path / "sweeps"), "--name", "four", "--num-cpus", "2", "--max-concurrent", "1", "-v", "0"]
    sweep = subprocess.Popen(start, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 300
    # one trial at a time: the second is early in its run when it has written its first checkpoint
    try:  # interrupt once a trial has finished and another is mid-run with a checkpoint to resume from
        while time.monotonic() < deadline and sweep.poll() is None:
            statuses = run_statuses(experiment)
            if "finished" in statuses.values() and any(
                    status == "running" and any((run / "checkpoints").glob("step_*")) for run, status in statuses.items()):
                break
            time.sleep(0.2)
        assert sweep.poll() is None, f"the sweep ended before it could be interrupted:\n{sweep.communicate()[0][-3000:]}"
        sweep.send_signal(signal.SIGINT)
        output, _ = sweep.communicate(timeout=120)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 130, output[-3000:]
    assert f"platoon-tune --resume {experiment}" in output
    finished = {run: folder_digest(run) for run, status in run_statuses(experiment).items() if status == "finished"}
    interrupted = [run for run, status in run_statuses(experiment).items() if status != "finished"]
    assert finished and interrupted

    done = subprocess.run([*TUNE, "--resume", str(experiment), "--num-cpus", "2", "-v", "0"],
                          capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "4 trials finished, 0 errored, 0 unfinished" in done.stdout
    statuses = run_statuses(experiment)
    assert len(statuses) == 4 and set(statuses.values()) == {"finished"}  # one run folder per trial
    for run, digest in finished.items():
        assert folder_digest(run) == digest, f"{run} was trained again"
    for run in interrupted:  # continued from its checkpoint, not started again
        assert yaml.safe_load((run / "config.yaml").read_text())["resumed"]
    summary = (experiment / "summary.csv").read_text().splitlines()
    assert len(summary) == 5 and all(",TERMINATED," in line for line in summary[1:])


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@needs_ray
def test_a_sweep_writes_one_train_run_folder_per_trial(tmp_path, local_ray):
    from platoon_gym.train.tune import SUMMARY_FILE, sweep

    space = {**TINY_SPACE, "learning_rate": {"loguniform": [1e-4, 1e-3]}}
    experiment, statuses = sweep(space, env_id=EGO, n_timesteps=256, seeds=[0, 1], log_folder=tmp_path,
                                 name="two", eval_freq=128, eval_episodes=1, verbose=0)
    assert experiment == tmp_path / "two" and sorted(statuses.values()) == ["TERMINATED"] * 2
    settings = yaml.safe_load((experiment / "platoon_tune.yaml").read_text())
    assert settings["search_space"]["seed"] == {"grid": [0, 1]}
    rows = (experiment / SUMMARY_FILE).read_text().splitlines()
    header = rows[0].split(",")
    seeds = set()
    for line in rows[1:]:
        row = dict(zip(header, line.split(",")))
        run = experiment / row["run_folder"]  # relative to the experiment folder
        assert run.parent.parent.name == row["trial"] and run.name == "HeterogeneousEgo-v1_1"
        config = yaml.safe_load((run / "config.yaml").read_text())
        assert config["status"] == "finished" and config["hyperparams"]["n_steps"] == 64
        assert config["hyperparams"]["policy_kwargs"]["net_arch"] == [8]  # the dotted key, over the file's others
        assert config["hyperparams"]["policy_kwargs"]["log_std_init"] == -2.0
        assert abs(config["hyperparams"]["learning_rate"] - float(row["config/learning_rate"])) < 1e-15
        seeds.add(config["seed"])
        assert (run / "model.zip").is_file() and (run / "metrics.json").is_file()
        evaluations = read_eval_rows(run / "evaluations.csv")
        assert [int(r["timesteps"]) for r in evaluations] == [128, 256]
        assert float(row["mean_return"]) == float(evaluations[-1]["mean_return"])  # what Tune was told
    assert seeds == {0, 1}


@needs_ray
def test_jobs_run_as_tasks_return_the_local_results_in_order(local_ray):
    from platoon_gym.train.callbacks import evaluate_episodes
    from platoon_gym.train.policies import load_policy
    from platoon_gym.train.ray_cluster import run_jobs, run_jobs_locally
    from platoon_gym.train.run_folder import plain

    policy = load_policy("static_feedback", dt=0.1)
    # jobs of different lengths, the longest first, so that the tasks finish out of order
    jobs = [functools.partial(evaluate_episodes, policy, "PlatoonGym/Thesis-v1", {"n_trucks": n_trucks}, n, seed)
            for seed, n, n_trucks in ((0, 4, 10), (5, 1, 4), (7, 2, 6), (9, 1, 4))]
    remote = run_jobs(jobs)
    assert plain(remote) == plain(run_jobs_locally(jobs))  # number for number
    assert [len(r) for r in remote] == [4, 1, 2, 1]
    assert run_jobs([]) == []
    with pytest.raises(FileNotFoundError, match="no such policy"):  # the job's own exception type
        run_jobs([functools.partial(load_policy, "no_such_policy", dt=0.1)])


def test_unfinished_tasks_are_cancelled_without_force_and_finished_ones_are_left_alone():
    # a forced cancel of a task whose result is on its way back aborted the driver (Ray 2.60, in CI)
    from platoon_gym.train.ray_cluster import cancel_unfinished

    class FakeRay:
        def __init__(self) -> None:
            self.cancelled: list[tuple[str, bool]] = []

        def wait(self, refs, num_returns, timeout):
            assert timeout == 0 and num_returns == len(refs)
            return [r for r in refs if r.startswith("done")], [r for r in refs if not r.startswith("done")]

        def cancel(self, ref, force=False):
            self.cancelled.append((ref, force))

    fake = FakeRay()
    cancel_unfinished(fake, ["done-1", "running-2", "queued-3", "done-4"])
    assert fake.cancelled == [("running-2", False), ("queued-3", False)]
