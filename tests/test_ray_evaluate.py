"""``train.evaluate --ray`` (platoon_gym.train.ray_jobs): the report of a run whose case
groups and sweeps are Ray tasks equals the local run's, number for number; a job's
own error comes back as itself; bad settings, a missing extra and an unreachable
cluster are named errors.

The tests that start Ray skip without the ``ray`` extra; the others run everywhere.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest

import platoon_gym  # noqa: F401

pytest.importorskip("stable_baselines3")

from platoon_gym.train.evaluate import evaluate, main  # noqa: E402
from platoon_gym.train.policy_specs import PRETRAINED_DIR  # noqa: E402

try:
    import ray  # noqa: F401

    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray is not installed (pip install 'platoon-gym[ray]')")

LOCAL = PRETRAINED_DIR / "ppo_local_heterogeneous"
#: drives one length only: on the suite's others every case is an error record, which must travel back too
CENTRALISED = PRETRAINED_DIR / "ppo_centralised_weak_followers"


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()


@needs_ray
def test_the_ray_report_is_the_local_report_number_for_number(tmp_path, local_ray):
    policies = ["cacc", "acc", str(LOCAL), str(CENTRALISED)]
    # 4 and 6 trucks: two case groups, so tasks of unequal lengths, and a length the centralised policy cannot drive
    local = evaluate(policies, "quick", n_trucks=[4, 6], output=tmp_path / "local")
    remote = evaluate(policies, "quick", n_trucks=[4, 6], output=tmp_path / "ray", ray=True)
    assert len(remote.records) == len(local.records) == local.n_cases * (len(policies) + 1)  # + the optimum
    statuses = {record["status"] for record in remote.records}
    assert statuses == {"ok", "error"}, statuses  # the centralised policy's other lengths: error records
    assert remote.sweeps.keys() == local.sweeps.keys() and remote.errors == local.errors
    for name in ("metrics.csv", "results.jsonl"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    # the figures and animations, drawn by Ray tasks into their temporary files and written here, as drawn here
    for folder in ("figures", "gifs"):
        drawn = {p.name: p.read_bytes() for p in (tmp_path / "local" / folder).iterdir()}
        assert drawn and drawn == {p.name: p.read_bytes() for p in (tmp_path / "ray" / folder).iterdir()}, folder


@needs_ray
def test_a_jobs_own_error_comes_back_as_itself(local_ray):
    from platoon_gym.train.policies import load_policy
    from platoon_gym.train.ray_jobs import RayJobs

    with RayJobs() as tasks:
        ok = tasks.submit(divmod, 7, 2)
        bad = tasks.submit(load_policy, "no_such_policy", dt=0.1)
        assert [job.result() for job in tasks.as_completed([ok])] == [(3, 1)]
        tasks.wait()
        with pytest.raises(FileNotFoundError, match="no such policy"):
            bad.result()
        with pytest.raises(TypeError, match="first argument"):
            tasks.submit(time.time)


@needs_ray
def test_an_unreachable_ray_address_is_a_named_error_within_30_s(tmp_path):
    with socket.socket() as s:  # a loopback port where nothing listens: bound, then closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.perf_counter()
    # a process of its own, as the command runs: an initialised Ray (another test's) would be used as it is
    done = subprocess.run([sys.executable, "-m", "platoon_gym.train.evaluate", "--suite", "quick", "--policies", "cacc",
                           "-o", str(tmp_path), "--ray-address", f"127.0.0.1:{port}"],
                          capture_output=True, text=True, timeout=60)
    assert time.perf_counter() - start < 30 + 10  # + the interpreter's start and imports
    assert done.returncode != 0, done.stdout
    assert f"error: cannot reach a Ray cluster at '127.0.0.1:{port}'" in done.stderr, done.stderr[-2000:]
    assert not (tmp_path / "results.jsonl").exists()  # refused before the run began


def test_a_missing_ray_extra_names_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an environment without Ray imports
    with pytest.raises(SystemExit, match=r"evaluate --ray needs Ray.*pip install 'platoon-gym\[ray\]'"):
        main(["--suite", "quick", "--policies", "cacc", "-o", str(tmp_path), "--ray"])


@pytest.mark.parametrize("kwargs, message", [
    ({"ray": True, "batched": False}, "batched=False"),
    ({"ray_num_cpus": 2}, "give it with ray=True"),
    ({"ray": True, "ray_num_cpus": 0}, "ray_num_cpus must be an integer >= 1, got 0"),
])
def test_bad_ray_settings_are_named(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        evaluate(["cacc"], "quick", output=tmp_path, gifs=False, **kwargs)
