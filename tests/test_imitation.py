"""DAgger onto a pure local policy (train.imitation): the cloning loop fits a known
expert, the saturation-aware loss, a tiny run end to end (run folder loadable without
trust), Ctrl-C / SIGTERM saves, recipe errors name the key, and the shipped policy."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

import platoon_gym  # noqa: F401
from platoon_gym import observation as columns

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from platoon_gym.baselines.static_feedback import StaticFeedbackPolicy  # noqa: E402
from platoon_gym.train import imitation  # noqa: E402
from platoon_gym.train.hyperparameter_types import HyperparameterError  # noqa: E402
from platoon_gym.train.imitation_recipe import resolve_recipe  # noqa: E402
from platoon_gym.train.policies import load_policy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EGO = "PlatoonGym/HeterogeneousEgo-v1"
SHIPPED = ROOT / "pretrained" / "dagger_mpc_local"
#: a DAgger run of a few seconds: 2 rounds of 3 short 3-truck episodes, a small expert horizon
TINY = {"dagger": {"iterations": 2, "platoons": 3, "n_trucks": [3], "duration": 4.0, "time_budget_s": 60},
        "fit": {"epochs_per_iteration": 1, "final_epochs": 1, "batch_size": 256},
        "expert": {"horizon": 10}, "network": {"net_arch": [16]}}


def test_cloning_loop_reproduces_the_static_feedback():
    """Behaviour cloning of a known, stateless expert: on held-out rows of its own
    trajectories the clone's command is within 0.03 m/s^2 RMS of the expert's
    (measured: 0.019, labels spread 0.27 m/s^2)."""
    torch.set_num_threads(1)  # one thread is several times faster than two on a shared 2-core machine
    recipe, _ = resolve_recipe(EGO, overrides={
        "network": {"net_arch": [64, 64]},
        "platoons": {"limits": {"unlimited": 1}, "initial_spacing_error_std": [0.5]},
        "scenarios": {"weights": {"sinusoid": 1, "random": 1}},
        "dagger": {"duration": 20.0, "platoons": 8, "n_trucks": [4]}})
    expert = StaticFeedbackPolicy()
    io = imitation.policy_io_of(recipe)
    model = imitation.build_model(EGO, recipe, seed=0)
    rng = np.random.default_rng(0)
    original = imitation.make_expert
    imitation.make_expert = lambda recipe: expert
    try:
        train_rows = imitation.collect(model.policy, io, recipe, rng, 0, imitation.env_base_kwargs(EGO))
        test_rows = imitation.collect(model.policy, io, recipe, rng, 0, imitation.env_base_kwargs(EGO))
    finally:
        imitation.make_expert = original
    data = imitation.Dataset(io)
    data.add(train_rows["observations"], train_rows["labels"])
    labels = expert.command(test_rows["observations"], None)[0]
    assert np.allclose(labels, test_rows["labels"])  # unsaturated: the label is the expert's command
    spread = float(np.std(labels))
    before = np.sqrt(np.mean((imitation.network_commands(model.policy, io, test_rows["observations"]) - labels) ** 2))
    optimizer = torch.optim.Adam(model.policy.parameters(), lr=3e-3)
    torch.manual_seed(0)
    imitation.fit(model.policy, optimizer, data, 200, (3e-3, 1e-4), 512, rng)
    after = np.sqrt(np.mean((imitation.network_commands(model.policy, io, test_rows["observations"]) - labels) ** 2))
    assert spread > 0.2, spread  # the labels vary: matching them is not trivial
    assert after < 0.03 < before, (before, after)


def test_saturation_aware_loss_is_one_sided_at_the_limit():
    low, high = torch.tensor([-3.0, -3.0, -3.0]), torch.tensor([1.0, 1.0, 1.0])
    label = torch.tensor([1.0, -3.0, 0.0])  # at u_max, at u_min, inside
    beyond = torch.tensor([1.5, -3.5, 0.0])  # past the limits: the truck saturates the same way
    assert imitation.saturation_aware_loss(beyond, label, low, high).item() == 0.0
    short = torch.tensor([0.5, -2.5, 0.5])  # falling short of the limit, and off inside
    assert imitation.saturation_aware_loss(short, label, low, high).item() == pytest.approx(0.75 / 3)


def test_tiny_dagger_run_writes_a_loadable_run_folder(tmp_path):
    run_dir = imitation.imitate(EGO, seed=3, log_folder=tmp_path, overrides=TINY, verbose=0)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["status"] == "finished" and config["seed"] == 3 and config["wall_time_s"] > 0
    assert config["policy_io"]["residual"] is None and config["policy_io"]["deadzone"] == 0.0
    assert config["recipe"]["dagger"]["iterations"] == 2 and "versions" in config
    assert (run_dir / "command.txt").read_text().startswith(imitation.IMITATION_COMMAND)
    metrics = yaml.safe_load((run_dir / "metrics.json").read_text())
    assert [r["round"] for r in metrics["rounds"]] == [0, 1] and metrics["rows"] == metrics["rounds"][-1]["aggregate_rows"]
    assert set(metrics["thesis_rms_max"]) == {"thesis/homogeneous/unlimited/n4/s0", "thesis/homogeneous/unlimited/n10/s0"}
    policy = load_policy(str(run_dir), dt=0.1)  # no trust: config + weights, nothing unpickled
    import gymnasium as gym

    env = gym.make("PlatoonGym/Heterogeneous-v1", n_trucks=4, scenario="brake")
    obs = np.stack([env.reset(seed=seed)[0] for seed in (0, 1)]).astype(np.float64)  # (2 platoons, 3 followers, F)
    obs[..., columns.SPACING_ERROR] += [[1.0, -0.5, 0.0], [0.0, 2.0, -1.0]]  # rows that need a command
    action, _ = policy.predict(obs)
    assert action.shape == (2, 3) and np.all(np.isfinite(action))
    # the same network behind load_policy and the training loop's commands
    from platoon_gym.actions import action_to_command

    expected = imitation.network_commands(policy.model, policy.io, obs)
    command = action_to_command(action, obs[..., columns.U_MIN], obs[..., columns.U_MAX])
    assert np.allclose(command, np.clip(expected, obs[..., columns.U_MIN], obs[..., columns.U_MAX]), atol=1e-5)


def test_interrupt_saves_the_network_fitted_so_far(tmp_path, monkeypatch):
    calls = []
    original = imitation.collect

    def collect_then_interrupt(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(imitation, "collect", collect_then_interrupt)
    run_dir = imitation.imitate(EGO, seed=0, log_folder=tmp_path, overrides=TINY, verbose=0)
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["status"] == "interrupted in round 1"
    load_policy(str(run_dir), dt=0.1)


def test_sigterm_saves_the_run(tmp_path):
    """A real SIGTERM to the command line, sent once the first round is fitted."""
    params = ["dagger.iterations:50", "dagger.platoons:3", "dagger.n_trucks:[3]", "dagger.duration:4.0",
              "expert.horizon:10", "network.net_arch:[16]", "fit.final_epochs:1"]
    process = subprocess.Popen([sys.executable, "-m", "platoon_gym.train.imitation", "-f", str(tmp_path),
                                "-params", *params], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                               cwd=tmp_path)
    deadline = time.monotonic() + 60
    for line in process.stderr:
        if line.startswith("round 0:") or time.monotonic() > deadline:
            break
    process.send_signal(signal.SIGTERM)
    out, _ = process.communicate(timeout=60)
    assert process.returncode == 130, out
    run_dir = next((tmp_path / "dagger").iterdir())
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["status"].startswith("interrupted in round")
    load_policy(str(run_dir), dt=0.1)


@pytest.mark.parametrize("override, message", [
    ({"dagger": {"iteration": 2}}, r"unknown key dagger\.iteration; allowed: iterations"),
    ({"daggr": {}}, r"unknown section 'daggr'"),
    ({"dagger": {"iterations": 0}}, r"dagger\.iterations: must be an integer in \[1, 1e\+06\], got 0"),
    ({"fit": {"learning_rate": 2.0}}, r"fit\.learning_rate: must be a number in \[1e-09, 1\], got 2\.0"),
    ({"platoons": {"tau": [1.2, 0.4]}}, r"platoons\.tau: needs low <= high"),
    ({"platoons": {"limits": {"tigth": 1}}}, r"platoons\.limits: unknown name 'tigth'"),
    ({"scenarios": {"weights": {"brake": 0}}}, r"scenarios\.weights: weights sum to 0"),
])
def test_bad_recipe_names_the_key(override, message):
    with pytest.raises(HyperparameterError, match=message):
        resolve_recipe(EGO, overrides=override)


def test_bad_override_syntax_is_named():
    with pytest.raises(ValueError, match="expected section.key:value"):
        imitation.parse_overrides(["iterations=3"])


@pytest.mark.skipif(not (SHIPPED / "model.zip").is_file(), reason="no shipped DAgger policy")
def test_shipped_policy_loads_without_trust_and_brakes_without_collision():
    from platoon_gym.batch_rollout import batch_rollout
    from platoon_gym.metrics import minimum_gap
    from platoon_gym.train.suites import Case, case_env_kwargs

    config = yaml.safe_load((SHIPPED / "config.yaml").read_text())
    assert config["status"].startswith("finished") and config["policy_io"]["residual"] is None
    assert config["policy_io"]["deadzone"] == 0.0 and config["wall_time_s"] <= 20 * 60
    assert sum(f.stat().st_size for f in SHIPPED.iterdir()) < 2 * 2**20
    policy = load_policy(str(SHIPPED), dt=0.1)
    case = Case("hard_brake", "descending", "tight", 10, 12)  # a seed the benchmark does not use either
    traj = batch_rollout(policy, n_platoons=1, seeds=[case.seed], **case_env_kwargs(case, 0.1)).episode(0)
    assert not bool(np.asarray(traj.terminated)) and minimum_gap(traj) > 0.0


def test_round_estimate_uses_the_rounds_of_the_same_length():
    dagger = {"n_trucks": [4, 10]}
    rounds = [{"n_trucks": 4, "seconds": 10.0}, {"n_trucks": 10, "seconds": 300.0}, {"n_trucks": 4, "seconds": 12.0}]
    assert imitation.round_estimate(rounds, dagger, 3) == 300.0  # round 3 is a 10-truck one, not the last round's 12 s
    assert imitation.round_estimate(rounds[:1], dagger, 1) == pytest.approx(10.0 * 9 / 3)  # scaled by the followers


def test_network_input_has_no_subnormal_floats():
    """Errors decayed to ~1e-39 would be float32 subnormals, on which a forward pass ran 13x slower."""
    from platoon_gym.train.policy_io import PolicyIO

    io = PolicyIO.from_config({"action": "physical"})
    obs = np.zeros((5, columns.N_FEATURES))
    obs[..., columns.TAU], obs[..., columns.H], obs[..., columns.U_MIN], obs[..., columns.U_MAX] = 0.8, 0.5, -4.0, 2.0
    obs[:, columns.SPACING_ERROR] = [1e-40, -3e-39, 1e-30, 0.2, 0.0]
    x = io.scale_observation(obs)
    tiny = np.finfo(np.float32).tiny
    assert not np.any((x != 0) & (np.abs(x) < tiny))
    e = x[:, io.columns.index("spacing_error")]
    assert e[0] == 0.0 and e[1] == 0.0 and e[2] == np.float32(1e-30 / 0.5) and e[3] == np.float32(0.4)
