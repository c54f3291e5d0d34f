"""The training entry point (train.train) and policy loading (train.policies):
short runs per algorithm, the run folder, resume, reproducibility, Ctrl-C,
clear errors, and the shipped pretrained policy."""

from __future__ import annotations

import csv
import importlib.metadata
import importlib.resources
import shlex
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

import platoon_gym  # noqa: F401
from platoon_gym.metrics import collided, episode_metrics, minimum_gap
from platoon_gym.rollout import rollout

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from platoon_gym.train.cli import parse_env_kwargs  # noqa: E402
from platoon_gym.train.hyperparameters import HyperparameterError, resolve_hyperparams  # noqa: E402
from platoon_gym.train.policies import LearnedPolicy, check_policy_matches_env, load_policy  # noqa: E402
from platoon_gym.train.serialization import UntrustedFileError  # noqa: E402
from platoon_gym.train.train import build_parser, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "pretrained" / "ppo_local_heterogeneous"
EGO = "PlatoonGym/HeterogeneousEgo-v1"
TINY = {
    "ppo": {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 1, "policy_kwargs": {"net_arch": [8]}},
    "sac": {"learning_starts": 100, "batch_size": 32, "buffer_size": 1000, "policy_kwargs": {"net_arch": [8]}},
    "td3": {"learning_starts": 100, "batch_size": 32, "buffer_size": 1000, "policy_kwargs": {"net_arch": [8]}},
}


def quick(algo: str, tmp_path: Path, n: int = 300, **kwargs) -> Path:
    kwargs.setdefault("hyperparams", TINY[algo])
    kwargs.setdefault("eval_freq", 150)
    kwargs.setdefault("eval_episodes", 1)
    return train(algo, kwargs.pop("env_id", EGO), n, kwargs.pop("seed", 0), log_folder=tmp_path, **kwargs)


def recorded_command(run_dir: Path) -> tuple[str, object]:
    """command.txt's first line: (the program, its arguments as build_parser reads them)."""
    program, *args = shlex.split((run_dir / "command.txt").read_text().splitlines()[0])
    return program, build_parser().parse_args(args)


def eval_rows(run_dir: Path) -> list[dict]:
    with open(run_dir / "evaluations.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_short_run_saves_reloads_and_evaluates(algo, tmp_path):
    run_dir = quick(algo, tmp_path)
    assert run_dir == tmp_path / algo / "HeterogeneousEgo-v1_1"
    for name in ("config.yaml", "command.txt", "model.zip", "evaluations.csv", "metrics.json"):
        assert (run_dir / name).is_file(), name
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    checkpoints = sorted((run_dir / "checkpoints").iterdir())  # every tenth of the run, and the end
    assert checkpoints[-1].name == f"step_{config['trained_timesteps']:012d}" and len(checkpoints) >= 3
    assert (checkpoints[-1] / "model.zip").read_bytes() == (run_dir / "model.zip").read_bytes()
    assert config["algo"] == algo and config["setup"] == "local" and config["seed"] == 0
    assert config["env_kwargs"]["control"] == "ego" and config["status"] == "finished"
    # the built-in file, named by the installed package's data folder: the same on every machine
    assert config["hyperparams_source"] == f"platoon_gym.train/hyperparams/{algo}.yml [{EGO}]"
    package, folder_and_file = config["hyperparams_source"].split(" ")[0].split("/", 1)
    assert importlib.resources.files(package).joinpath(folder_and_file).read_text().startswith(("#", "default:"))
    # command.txt of an in-process run: the console script with the flags that make the same call
    program, args = recorded_command(run_dir)
    assert program == "platoon-train"
    assert (args.algo, args.env, args.n_timesteps, args.seed, args.log_folder) == (algo, EGO, 300, 0, str(tmp_path))
    assert (args.eval_freq, args.eval_episodes, args.threads) == (150, 1, 1)
    assert parse_env_kwargs(args.hyperparams) == TINY[algo] and not args.env_kwargs
    assert set(eval_rows(run_dir)[0]) >= {"timesteps", "mean_return", "std_return", "mean_episode_length", "collision_rate"}
    policy = load_policy(str(run_dir), dt=0.1)
    assert isinstance(policy, LearnedPolicy) and policy.name
    for n_trucks in (4, 7):  # a local policy drives every follower of any platoon
        env = gym.make("PlatoonGym/Heterogeneous-v1", n_trucks=n_trucks)
        check_policy_matches_env(policy, env)
        traj = rollout(env, policy, seed=1, max_steps=50)
        assert traj.u_commanded.shape[1] == n_trucks and np.all(np.isfinite(traj.u_commanded))  # may crash: untrained
    batched, _ = policy.predict(np.tile(env.reset(seed=0)[0], (3, 1, 1)))
    assert batched.shape == (3, 6)
    assert (tmp_path / algo / "HeterogeneousEgo-v1_2") == quick(algo, tmp_path, n=1, eval_episodes=0)  # n increments


def test_cli_centralised_run_and_mismatch(tmp_path):
    params = ["n_envs:1", "n_steps:128", "batch_size:64", "n_epochs:1", "policy_kwargs:{'net_arch':[8]}"]
    cmd = [sys.executable, "-m", "platoon_gym.train.train", "--algo", "ppo", "--env", "PlatoonGym/Heterogeneous-v1", "-n", "128",
           "--seed", "1", "-f", str(tmp_path), "--eval-freq", "128", "--eval-episodes", "1", "--no-progress",
           "-params", *params]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    run_dir = tmp_path / "ppo" / "Heterogeneous-v1_1"
    # the command as typed, behind the console script that pyproject.toml installs for this main()
    assert (run_dir / "command.txt").read_text() == shlex.join(["platoon-train", *cmd[3:]]) + "\n"
    scripts = {e.name: e.value for e in importlib.metadata.entry_points(group="console_scripts")}
    assert scripts["platoon-train"] == "platoon_gym.train.train:main"
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["setup"] == "centralised"
    policy = load_policy(str(run_dir / "model.zip"), dt=0.1)
    traj = rollout(gym.make("PlatoonGym/Heterogeneous-v1"), policy, seed=0, max_steps=20)
    assert traj.n_steps == 20
    longer = gym.make("PlatoonGym/Heterogeneous-v1", n_trucks=6)
    with pytest.raises(ValueError, match="trained on 3 followers"):
        check_policy_matches_env(policy, longer)
    with pytest.raises(ValueError, match="trained on 3 followers.*holds 5 followers"):
        policy.predict(longer.reset(seed=0)[0])
    bad = subprocess.run([*cmd[:6], "PlatoonGym/Heterogenous-v0", "-n", "10"], cwd=tmp_path, capture_output=True, text=True)
    assert bad.returncode != 0 and "did you mean 'PlatoonGym/Heterogeneous-v1'" in bad.stderr


def test_a_users_hyperparameter_file_is_recorded_relative_to_the_run(tmp_path):
    mine = tmp_path / "configs" / "mine.yml"
    mine.parent.mkdir()
    mine.write_text(yaml.safe_dump({"default": TINY["ppo"]}))
    run_dir = quick("ppo", tmp_path / "runs", n=64, hyperparams=None, hyperparams_file=mine, eval_freq=0,
                    eval_episodes=0)
    source = yaml.safe_load((run_dir / "config.yaml").read_text())["hyperparams_source"]
    relative, entry = source.split(" ")
    assert entry == "[default]" and not Path(relative).is_absolute()
    assert (run_dir / relative).resolve() == mine.resolve()
    assert recorded_command(run_dir)[1].conf_file == str(mine)  # the command keeps the file as the user named it


def test_resume_adds_steps_and_appends_log(tmp_path):
    run_dir = quick("ppo", tmp_path, n=256, eval_freq=128)
    rows = len(eval_rows(run_dir))
    assert train("ppo", EGO, 256, resume=run_dir, eval_freq=128, eval_episodes=1) == run_dir
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["trained_timesteps"] == 512 and config["resumed"][0]["at_step"] == 256
    assert len(eval_rows(run_dir)) > rows and int(eval_rows(run_dir)[-1]["timesteps"]) == 512
    resumed = (run_dir / "command.txt").read_text().splitlines()[1]
    assert resumed.endswith("   # resume 1 at step 256")
    assert shlex.split(resumed.split("   #")[0])[:3] == ["platoon-train", "--resume", str(run_dir)]


def test_seeded_run_is_reproducible(tmp_path):
    from stable_baselines3 import PPO

    params = {}
    for folder, seed, n in (("a", 3, 256), ("b", 3, 256), ("other_seed", 4, 256), ("longer", 3, 384)):
        run_dir = quick("ppo", tmp_path / folder, n=n, seed=seed, eval_freq=0, eval_episodes=0)
        state = PPO.load(run_dir / "model.zip", device="cpu").policy.state_dict()
        params[folder] = np.concatenate([value.numpy().ravel() for value in state.values()])
    np.testing.assert_array_equal(params["a"], params["b"])
    # not equal for want of anything to differ: the seed and the training both change the weights
    assert not np.array_equal(params["a"], params["other_seed"]) and not np.array_equal(params["a"], params["longer"])


def test_interrupt_saves_model_and_note(tmp_path, monkeypatch):
    from stable_baselines3 import PPO

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(PPO, "learn", interrupted)
    run_dir = quick("ppo", tmp_path, n=256)
    assert (run_dir / "model.zip").is_file() and (run_dir / "vecnormalize.json").is_file()
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["status"] == "interrupted at step 0"


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="did you mean 'PlatoonGym/HeterogeneousEgo-v1'"):
        train("ppo", "PlatoonGym/HeterogenousEgo-v0", 10, log_folder=tmp_path)
    with pytest.raises(ValueError, match="unknown algorithm 'ppo2'.*did you mean 'ppo'"):
        train("ppo2", EGO, 10, log_folder=tmp_path)
    bad = tmp_path / "bad.yml"
    bad.write_text("default:\n  n_envs: [1,\n")
    with pytest.raises(HyperparameterError, match="malformed YAML in .*bad.yml"):
        resolve_hyperparams("ppo", EGO, bad)
    bad.write_text("default:\n  learning_rat: 0.001\n")
    with pytest.raises(HyperparameterError, match="bad.yml.*unknown key 'learning_rat'.*did you mean 'learning_rate'"):
        train("ppo", EGO, 10, log_folder=tmp_path, hyperparams_file=bad)
    bad.write_text("default:\n  policy_kwargs: {activation_fn: 'nn.Tanh'}\n")
    with pytest.raises(HyperparameterError, match="activation_fn"):
        resolve_hyperparams("ppo", EGO, bad)
    assert not (tmp_path / "ppo").exists()  # no run folder for a failed start
    from stable_baselines3 import PPO

    PPO("MlpPolicy", "CartPole-v1", device="cpu").save(tmp_path / "cartpole.zip")
    with pytest.raises(UntrustedFileError, match="cartpole.zip: an SB3 model without a platoon_gym config.yaml.*trust=True"):
        load_policy(str(tmp_path / "cartpole.zip"), dt=0.1)
    with pytest.raises(ValueError, match="model spaces do not match its PlatoonGym columns"):
        load_policy(str(tmp_path / "cartpole.zip"), dt=0.1, trust=True)
    with pytest.raises(FileNotFoundError, match="neither a baseline name nor a run folder"):
        load_policy("no_such_policy", dt=0.1)
    assert load_policy("cacc", dt=0.1).name == "cacc"


@pytest.mark.skipif(not (SHIPPED / "model.zip").is_file(), reason="no shipped policy")
def test_shipped_policy_keeps_gaps_positive():
    policy = load_policy(str(SHIPPED), dt=0.1)
    assert policy.setup == "local"
    thesis = rollout(gym.make("PlatoonGym/Thesis-v1"), policy, seed=0)
    assert minimum_gap(thesis) > 0 and not bool(thesis.terminated)
    assert episode_metrics(thesis)["n_steps"] == 300
    ten = rollout(gym.make("PlatoonGym/Thesis-v1", n_trucks=10), policy, seed=0)
    assert not collided(ten) and ten.n_steps == 300


@pytest.mark.skipif(not (SHIPPED / "model.zip").is_file(), reason="no shipped policy")
def test_loading_a_policy_builds_no_optimiser():
    """A loaded policy only predicts; a torch optimiser would import torch._dynamo (about
    1.4 s of the default report). Checked in a fresh interpreter, where nothing imported it yet."""
    script = ("import sys; from platoon_gym.train.policies import load_policy; "
              f"p = load_policy({str(SHIPPED)!r}, dt=0.1); "
              "print(type(p.model.optimizer).__name__, 'torch._dynamo' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["_NoOptimizer", "False"]


def test_the_batched_training_env_gives_the_dummy_vec_env_s_episodes():
    """PlatoonSB3VecEnv with scenario draws, the PolicyIO layer and VecNormalize, as
    train.train builds it, against SB3's DummyVecEnv of gym.make envs with the same layers
    as wrappers: the same seed gives the same observations, rewards, ends and terminal
    observations, through autoresets; so PPO learns the same network on either (up to
    float32 round-off: torch's kernels depend on how the input arrays are aligned)."""
    import torch
    from stable_baselines3 import PPO

    from platoon_gym.sb3_vec_env import PlatoonSB3VecEnv
    from platoon_gym.train.envs import SUITE_WEIGHTS, apply_setup, make_train_env
    from platoon_gym.train.policy_io import PolicyIO

    io = PolicyIO(residual="static_feedback", action_scale=1.0, deadzone=0.3)
    kwargs = apply_setup("local", {"initial_spacing_error_std": 0.3, "duration": 4.0})

    def build(vec_env: str):
        return make_train_env(EGO, kwargs, 4, 3, io, SUITE_WEIGHTS, {"norm_obs": True, "norm_reward": True},
                              vec_env=vec_env)  # fmt: skip

    ours, ref = build("platoon"), build("dummy")
    assert isinstance(ours.venv.venv.venv, PlatoonSB3VecEnv)
    np.testing.assert_array_equal(ours.reset(), ref.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(200):  # 40-step episodes, and collisions: autoresets with new scenario draws
        action = rng.uniform(-1, 1, (4, 1)).astype(np.float32)
        got, want = ours.step(action), ref.step(action)
        for x, y in zip(got[:3], want[:3]):
            np.testing.assert_array_equal(x, y)
        for a, b in zip(got[3], want[3]):
            assert ("terminal_observation" in a) == ("terminal_observation" in b)
            if "terminal_observation" in a:
                np.testing.assert_array_equal(a["terminal_observation"], b["terminal_observation"])
                assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
        ends += int(got[2].sum())
    assert ends >= 20
    torch.set_num_threads(1)
    models = [PPO("MlpPolicy", build(v), n_steps=64, batch_size=64, n_epochs=2, seed=3, device="cpu").learn(512)
              for v in ("platoon", "dummy")]  # fmt: skip
    for k, value in models[1].policy.state_dict().items():
        torch.testing.assert_close(models[0].policy.state_dict()[k], value, rtol=1e-4, atol=1e-5)
