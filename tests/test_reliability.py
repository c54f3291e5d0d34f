"""Training and loading under hostile conditions: files that would run code,
corrupt or missing files, hyperparameters of the wrong type, interrupted and
killed runs. Each test feeds a reproduction and asserts the clear error or the
correct result."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

import platoon_gym  # noqa: F401

pytest.importorskip("stable_baselines3")

from platoon_gym.train import atomic, checkpoints  # noqa: E402
from platoon_gym.train.hyperparameter_types import HYPERPARAMETER_TYPES, HyperparameterError  # noqa: E402
from platoon_gym.train.hyperparameters import algo_keys, resolve_hyperparams  # noqa: E402
from platoon_gym.train.policies import load_policy  # noqa: E402
from platoon_gym.train.run_folder import read_eval_rows  # noqa: E402
from platoon_gym.train.serialization import NormalizationStats, UntrustedFileError, algo_class  # noqa: E402
from platoon_gym.train.train import train  # noqa: E402

EGO = "PlatoonGym/HeterogeneousEgo-v1"
TINY = {
    "ppo": {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]},
            "normalize": {"norm_obs": True, "norm_reward": True}},
    "sac": {"learning_starts": 50, "batch_size": 16, "buffer_size": 1000, "policy_kwargs": {"net_arch": [8]}},
    "td3": {"learning_starts": 50, "batch_size": 16, "buffer_size": 1000, "policy_kwargs": {"net_arch": [8]}},
}


def tiny_run(algo: str, folder: Path, n: int = 256, **kwargs) -> Path:
    kwargs.setdefault("hyperparams", TINY[algo])
    return train(algo, EGO, n, 0, log_folder=folder, eval_freq=kwargs.pop("eval_freq", 0),
                 eval_episodes=kwargs.pop("eval_episodes", 0), **kwargs)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("runs")
    return {algo: tiny_run(algo, folder) for algo in ("ppo", "sac", "td3")}


def observations(n: int = 16) -> np.ndarray:
    import gymnasium as gym

    env = gym.make("PlatoonGym/Heterogeneous-v1")
    obs = [env.reset(seed=k)[0] for k in range(n)]
    return np.stack(obs)  # (n, 3 followers, features)


class Payload:
    """Unpickling this creates ``marker``: a stand-in for any command a crafted file could run."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def craft_zip(source: Path, target: Path, marker: Path) -> None:
    """``source`` (an SB3 zip) with a pickled payload in its data entry, where SB3's load unpickles."""
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w") as zout:
        for item in zin.infolist():
            content = zin.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                blob = base64.b64encode(pickle.dumps(Payload(marker))).decode()
                data["observation_space"] = {":type:": "<class 'gymnasium.spaces.box.Box'>", ":serialized:": blob}
                content = json.dumps(data).encode()
            zout.writestr(item, content)


# --- safe loading -------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_a_run_folder_loads_without_unpickling_and_acts_as_sb3_s_own_load(algo, runs):
    """The network rebuilt from config.yaml with weights read by torch.load(weights_only=True)
    gives the actions of SB3's (unpickling) Algorithm.load, through the same PolicyIO and statistics."""
    from platoon_gym.train.policies import LearnedPolicy

    run_dir = runs[algo]
    safe = load_policy(str(run_dir), dt=0.1)
    trusted_model = algo_class(algo).load(run_dir / "model.zip", device="cpu")
    trusted = LearnedPolicy(trusted_model, safe.io, safe.setup, safe.n_followers, "trusted",
                            obs_normalizer=safe.obs_normalizer)
    obs = observations()
    np.testing.assert_array_equal(safe.predict(obs)[0], trusted.predict(obs)[0])
    assert not isinstance(safe.model, type(trusted_model))  # a bare policy network, not the unpickled model


def test_the_normalisation_statistics_round_trip_exactly_through_json(runs, tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    stats = NormalizationStats.read(runs["ppo"] / "vecnormalize.json")
    assert stats.norm_obs and stats.obs_count > 0 and stats.return_var > 0
    stats.write(tmp_path / "copy.json")
    assert (tmp_path / "copy.json").read_text() == (runs["ppo"] / "vecnormalize.json").read_text()
    venv = stats.wrap(DummyVecEnv([lambda: _box_env(stats.obs_mean.shape)]))
    assert isinstance(venv, VecNormalize)
    x = np.random.default_rng(0).normal(size=(4, *stats.obs_mean.shape)).astype(np.float32)
    np.testing.assert_array_equal(venv.normalize_obs(x), stats.normalize_obs(x))  # SB3's formula, bit for bit


def _box_env(shape):
    import gymnasium as gym

    class Box(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, shape, np.float32)
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    return Box()


def test_a_crafted_model_zip_runs_nothing_from_a_run_folder_and_is_refused_bare(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["ppo"], run_dir)
    marker = tmp_path / "pwned"
    craft_zip(runs["ppo"] / "model.zip", run_dir / "model.zip", marker)
    policy = load_policy(str(run_dir), dt=0.1)  # the project's own folder: config.yaml + weights only
    assert policy.predict(observations(2))[0].shape == (2, 3) and not marker.exists()
    bare = tmp_path / "bare" / "model.zip"
    bare.parent.mkdir()
    shutil.copy(run_dir / "model.zip", bare)
    with pytest.raises(UntrustedFileError, match=r"bare.model\.zip.*trust=True.*--trust-model-code"):
        load_policy(str(bare), dt=0.1)
    assert not marker.exists()
    with pytest.raises(ValueError):  # trusted: SB3 unpickles the payload, which is not a space
        load_policy(str(bare), dt=0.1, trust=True)
    assert marker.exists()  # the crafted file was real: trusting it ran its code


def test_a_crafted_vecnormalize_pickle_is_refused_unless_trusted(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["ppo"], run_dir)
    (run_dir / "vecnormalize.json").unlink()
    marker = tmp_path / "pwned"
    (run_dir / "vecnormalize.pkl").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(UntrustedFileError, match=r"vecnormalize\.pkl: a pickled VecNormalize.*trust=True"):
        load_policy(str(run_dir), dt=0.1)
    assert not marker.exists()
    with pytest.raises(ValueError, match=r"vecnormalize\.pkl: not a readable VecNormalize pickle"):
        load_policy(str(run_dir), dt=0.1, trust=True)
    assert marker.exists()


def test_missing_corrupt_or_empty_statistics_are_named(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["ppo"], run_dir)
    stats = run_dir / "vecnormalize.json"
    stats.unlink()
    with pytest.raises(FileNotFoundError, match=r"normalize: .*norm_obs.*holds no vecnormalize\.json"):
        load_policy(str(run_dir), dt=0.1)
    for content in ("", "{not json", json.dumps({"format": "platoon_gym/vecnormalize-1"}),
                    (runs["ppo"] / "vecnormalize.json").read_text().replace('"clip_obs": 10.0', '"clip_obs": -1')):
        stats.write_text(content)
        with pytest.raises(ValueError, match=r"vecnormalize\.json: "):
            load_policy(str(run_dir), dt=0.1)
    (run_dir / "vecnormalize.pkl").write_bytes(b"")
    stats.unlink()
    with pytest.raises(ValueError, match=r"vecnormalize\.pkl: not a readable VecNormalize pickle \(EOFError"):
        load_policy(str(run_dir), dt=0.1, trust=True)


def test_a_config_naming_another_algorithm_than_its_zip_is_a_named_error(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["ppo"], run_dir)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    config["algo"] = "sac"
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config))
    with pytest.raises(ValueError, match=r"model\.zip: its weights do not fit the policy that .*config\.yaml \(sac"):
        load_policy(str(run_dir), dt=0.1)


def test_a_corrupt_model_zip_is_named(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["ppo"], run_dir)
    (run_dir / "model.zip").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match=r"model\.zip: not a readable stable-baselines3 model file"):
        load_policy(str(run_dir), dt=0.1)


# --- hyperparameters ----------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_every_constructor_argument_a_file_may_set_has_a_type(algo):
    assert algo_keys(algo) - {"policy_kwargs"} <= set(HYPERPARAMETER_TYPES)


@pytest.mark.parametrize("override, message", [
    ({"policy_kwargs": {"net_arch": "big"}}, r"policy_kwargs\.net_arch must be a list of layer widths"),
    ({"policy_kwargs": {"net_arch": [64, 0]}}, r"policy_kwargs\.net_arch must be"),
    ({"n_steps": "64"}, r"n_steps must be an integer in 1\.\.\d+, got '64'"),
    ({"gamma": float("nan")}, r"gamma must be a finite number in \[0, 1\], got nan"),
    ({"learning_rate": -1e-3}, r"learning_rate must be a finite number in \(0, inf\]"),
    ({"learning_rate": "lin_-3"}, r"learning_rate must be"),
    ({"batch_size": 1.5}, r"batch_size must be an integer"),
    ({"normalize": {"norm_obs": True, "clip_obs": -1}}, r"normalize\.clip_obs must be a finite number in \(0, inf\]"),
    ({"normalize": {"norm_obs": "yes"}}, r"normalize\.norm_obs must be one of True, False"),
    ({"use_sde": "no"}, r"use_sde must be one of True, False"),
    ({"n_envs": 0}, r"n_envs must be an integer in 1\.\."),
])
def test_hyperparameters_of_the_wrong_type_are_named_before_a_run_folder_exists(override, message, tmp_path):
    with pytest.raises(HyperparameterError, match=message):
        train("ppo", EGO, 64, log_folder=tmp_path, hyperparams={**TINY["ppo"], **override})
    assert not (tmp_path / "ppo").exists()


def test_what_sb3_itself_rejects_is_named_before_a_run_folder_exists(tmp_path):
    with pytest.raises(HyperparameterError, match=r"stable-baselines3 rejected the hyperparameters: .*n_steps"):
        train("ppo", EGO, 64, log_folder=tmp_path, hyperparams={**TINY["ppo"], "n_envs": 1, "n_steps": 1})
    assert not (tmp_path / "ppo").exists()


def test_a_yaml_alias_bomb_is_refused_before_it_expands(tmp_path):
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 9)}]" for k in range(1, 8)]
    bomb = tmp_path / "bomb.yml"
    bomb.write_text("\n".join(lines) + "\ndefault:\n  n_envs: 1\n  policy_kwargs: {net_arch: *a7}\n")
    started = time.perf_counter()
    with pytest.raises(HyperparameterError, match=r"bomb\.yml.*aliases \(\*name\) are not accepted"):
        resolve_hyperparams("ppo", EGO, bomb)
    assert time.perf_counter() - started < 5  # refused while parsing, not after expanding 9**8 nodes


# --- checkpoints and interruptions --------------------------------------------------------------


def test_incomplete_checkpoints_are_never_chosen(runs, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(runs["sac"], run_dir)
    newest = checkpoints.newest_checkpoint(run_dir)
    step = checkpoints.read_manifest(newest)["num_timesteps"]
    later = checkpoints.checkpoint_dir(run_dir, step + 1000)
    shutil.copytree(newest, later)
    manifest = json.loads((later / checkpoints.MANIFEST).read_text())
    (later / checkpoints.MANIFEST).write_text(json.dumps({**manifest, "num_timesteps": step + 1000}))
    assert checkpoints.newest_checkpoint(run_dir) == later  # a complete later one is chosen ...
    (later / "model.zip").write_bytes((later / "model.zip").read_bytes()[:100])  # ... but not once a file is cut
    partial = checkpoints.checkpoint_dir(run_dir, step + 2000).with_name(f".step_x{atomic.PARTIAL}-1")
    shutil.copytree(newest, partial)
    assert checkpoints.newest_checkpoint(run_dir) == newest


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_a_checkpoint_restores_weights_optimisers_counters_buffer_and_statistics(algo, runs, tmp_path):
    from platoon_gym.train.hyperparameters import algo_kwargs

    run_dir = runs[algo]
    folder = checkpoints.newest_checkpoint(run_dir)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    saved = algo_class(algo).load(folder / "model.zip", device="cpu")  # trusted: our own test file
    from platoon_gym.train.envs import make_train_env
    from platoon_gym.train.policy_io import PolicyIO

    venv = make_train_env(EGO, config["env_kwargs"], config["n_envs"], 5, PolicyIO.from_config(config["policy_io"]),
                          None, False)
    if config["normalize"]:
        venv = NormalizationStats.read(folder / "vecnormalize.json").wrap(venv)
    fresh = algo_class(algo)("MlpPolicy", venv, device="cpu", **algo_kwargs(algo, config["hyperparams"], 1))
    manifest = checkpoints.restore_checkpoint(fresh, folder)
    assert fresh.num_timesteps == manifest["num_timesteps"] == config["trained_timesteps"]
    assert fresh._n_updates == saved._n_updates > 0
    for name, state in saved.get_parameters().items():  # networks and optimiser states
        got = fresh.get_parameters()[name]
        flat = lambda s: [v for v in _leaves(s)]  # noqa: E731
        for a, b in zip(flat(state), flat(got), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if algo == "sac":
        with np.load(folder / checkpoints.REPLAY_BUFFER_FILE) as data:
            n = int(data["pos"])
            assert n > 0 and fresh.replay_buffer.pos == n
            np.testing.assert_array_equal(fresh.replay_buffer.observations[:n], data["observations"])
            np.testing.assert_array_equal(fresh.replay_buffer.rewards[:n], data["rewards"])
        assert float(fresh.log_ent_coef.detach()) == float(saved.log_ent_coef.detach())
    else:
        stats = NormalizationStats.read(folder / "vecnormalize.json")
        assert fresh.get_env().ret_rms.var == stats.return_var and fresh.get_env().obs_rms.count == stats.obs_count


def _leaves(state):
    import torch

    if isinstance(state, torch.Tensor):
        yield state.detach().numpy()
    elif isinstance(state, dict):
        for key in sorted(state, key=str):
            yield from _leaves(state[key])
    elif isinstance(state, (list, tuple)):
        for item in state:
            yield from _leaves(item)
    else:
        yield np.asarray(state)


def test_only_the_newest_checkpoint_keeps_the_replay_buffer(runs):
    with_buffer = [p for p in checkpoints.complete_checkpoints(runs["sac"])
                   if checkpoints.REPLAY_BUFFER_FILE in checkpoints.read_manifest(p)["files"]]
    assert with_buffer == [checkpoints.newest_checkpoint(runs["sac"])]
    assert len(checkpoints.complete_checkpoints(runs["sac"])) > 1


def test_a_second_interrupt_waits_for_the_save():
    events = []
    # Python's own Ctrl-C handler, whatever an earlier test in this process left (ray.init installs its own)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with atomic.signals_deferred():
                signal.raise_signal(signal.SIGINT)
                events.append("saved")  # reached: the signal waited
    finally:
        signal.signal(signal.SIGINT, previous)
    assert events == ["saved"]


def test_sigkill_loses_at_most_one_checkpoint_interval_and_resume_continues(tmp_path):
    """A training subprocess killed with SIGKILL: --resume picks the newest complete
    checkpoint, cuts evaluations.csv back to it, keeps the reward statistics and finishes."""
    params = ["n_envs:2", "n_steps:32", "batch_size:64", "n_epochs:1", "policy_kwargs:{'net_arch':[8]}",
              "normalize:{'norm_obs':True,'norm_reward':True}"]
    base = [sys.executable, "-m", "platoon_gym.train.train"]
    cmd = [*base, "--algo", "ppo", "--env", EGO, "-n", "1000000", "-f", str(tmp_path), "--save-freq", "128",
           "--eval-freq", "64", "--eval-episodes", "1", "--no-progress", "-params", *params]
    process = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    run_dir = tmp_path / "ppo" / "HeterogeneousEgo-v1_1"
    deadline = time.monotonic() + 120
    try:
        while len(checkpoints.complete_checkpoints(run_dir)) < 3 and time.monotonic() < deadline:
            assert process.poll() is None, process.stderr.read().decode()
            time.sleep(0.2)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    killed = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert killed["status"] == "running" and not (run_dir / "model.zip").exists()
    newest = checkpoints.newest_checkpoint(run_dir)
    step = checkpoints.read_manifest(newest)["num_timesteps"]
    stats = NormalizationStats.read(newest / "vecnormalize.json")
    rows_before = read_eval_rows(run_dir / "evaluations.csv")
    assert rows_before and max(int(r["timesteps"]) for r in rows_before) >= step - 128  # at most one interval lost
    with pytest.warns(UserWarning, match="did not finish.*newest checkpoint"):
        assert load_policy(str(run_dir), dt=0.1).predict(observations(1))[0].shape == (1, 3)

    done = subprocess.run([*base, "--resume", str(run_dir), "-n", "128", "--eval-freq", "64", "--eval-episodes", "1",
                           "--no-progress"], cwd=tmp_path, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["status"] == "finished" and config["trained_timesteps"] == step + 128
    assert config["resumed"] == [{**config["resumed"][0], "at_step": step, "n_timesteps": 128,
                                  "after": "an unclean stop: resumed from its newest checkpoint"}]
    steps = [int(r["timesteps"]) for r in read_eval_rows(run_dir / "evaluations.csv")]
    assert steps == sorted(set(steps)) and steps[-1] == step + 128  # no rows of the lost segment
    assert [s for s in steps if s <= step] == [int(r["timesteps"]) for r in rows_before if int(r["timesteps"]) <= step]
    resumed_stats = NormalizationStats.read(run_dir / "vecnormalize.json")
    assert resumed_stats.return_count > stats.return_count  # continued from the checkpoint's, not from zero
    assert resumed_stats.return_count == pytest.approx(stats.return_count + 128)
