"""RLlib on the platoon envs (platoon_gym.train.rllib_support): the registered envs,
multi-agent PPO with one shared policy trained 2 iterations on a local Ray of 2
CPUs, and the result driven through the project's predict and rollout as any
policy is. Skips without the ``rllib`` extra (its own environment: ray[rllib]
pins gymnasium==1.2.2)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import platoon_gym  # noqa: F401
from platoon_gym.observation import N_FEATURES

pytest.importorskip("stable_baselines3")
pytest.importorskip("pettingzoo", reason="the multi-agent env needs the pettingzoo extra")
try:
    import ray.rllib  # noqa: F401
except ImportError:
    pytest.skip("RLlib is not installed (pip install 'platoon-gym[rllib]', in its own environment: "
                "ray[rllib] pins gymnasium==1.2.2)", allow_module_level=True)

from platoon_gym.metrics import episode_metrics  # noqa: E402
from platoon_gym.rollout import rollout  # noqa: E402
from platoon_gym.train.rllib_support import (SHARED_POLICY, load_rllib_policy,  # noqa: E402
                                             make_multi_agent_env, make_single_env, shared_policy)
from platoon_gym.train.serialization import UntrustedFileError  # noqa: E402

THESIS = "PlatoonGym/Thesis-v1"


def test_the_envs_rllib_builds():
    single = make_single_env({"env_id": "PlatoonGym/ThesisEgo-v1"})
    obs, _ = single.reset(seed=0)
    assert obs.shape == single.observation_space.shape == (N_FEATURES,) and single.action_space.shape == (1,)
    single.step(np.zeros(1, dtype=np.float32))
    multi = make_multi_agent_env({"env_id": THESIS})
    obs, infos = multi.reset(seed=0)
    assert sorted(obs) == ["truck_2", "truck_3", "truck_4"] and all(o.shape == (N_FEATURES,) for o in obs.values())
    obs, rewards, terminations, truncations, _ = multi.step({agent: np.zeros(1, np.float32) for agent in obs})
    assert set(rewards) == {"truck_2", "truck_3", "truck_4"} and terminations["__all__"] is False
    assert {shared_policy(agent) for agent in obs} == {SHARED_POLICY}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    import ray

    from platoon_gym.train.rllib_support import main

    ray.init(address="local", num_cpus=2, include_dashboard=False)
    try:  # the command (the README's), on the local Ray of 2 CPUs started here
        out = tmp_path_factory.mktemp("rllib") / "shared_ppo"
        assert main(["--env", THESIS, "--iterations", "2", "--train-batch-size", "600", "--minibatch-size", "200",
                     "--num-epochs", "1", "--hidden", "16", "-o", str(out)]) == 0
        yield out
    finally:
        ray.shutdown()


def test_shared_ppo_trains_two_iterations_and_is_evaluated_through_predict(trained):
    import yaml

    info = yaml.safe_load((trained / "rllib_policy.yaml").read_text())
    assert [r["iteration"] for r in info["results"]] == [1, 2] and info["policies"] == [SHARED_POLICY]
    with pytest.raises(UntrustedFileError, match="trust=True"):
        load_rllib_policy(trained, dt=0.1)
    policy = load_rllib_policy(trained, dt=0.1, trust=True)
    env = gym.make(THESIS)
    trajectory = rollout(env, policy, seed=0, label=policy.name)
    metrics = episode_metrics(trajectory)  # what the report records for any policy
    assert trajectory.n_steps > 0 and np.isfinite(metrics["return"]) and policy.name == "rllib_shared_ppo"
    # one network per follower row: a 10-truck platoon and a batch of platoons are the same rows
    rows = np.asarray(env.reset(seed=1)[0])
    single, _ = policy.predict(rows)
    batched, _ = policy.predict(np.stack([rows, rows[::-1]]))
    assert single.shape == (3,) and batched.shape == (2, 3)
    np.testing.assert_allclose(batched[0], single, rtol=0, atol=1e-6)
    np.testing.assert_allclose(batched[1], single[::-1], rtol=0, atol=1e-6)
    ten = gym.make(THESIS, n_trucks=10)
    assert rollout(ten, policy, seed=0, max_steps=20).n_steps == 20
    with pytest.warns(UserWarning, match="dt = 0.05"):
        load_rllib_policy(trained, dt=0.05, trust=True)


def test_the_trained_folder_enters_the_evaluation_report_like_any_policy(trained, tmp_path):
    from platoon_gym.train import policies
    from platoon_gym.train.evaluate import evaluate
    from platoon_gym.train.rllib_support import POLICY_FILE

    assert policies.RLLIB_POLICY_FILE == POLICY_FILE  # how load_policy tells an RLlib folder
    with pytest.raises(ValueError, match="trust"):  # the checkpoint is unpickled: only with trust
        evaluate(["cacc", str(trained)], "quick", output=tmp_path / "untrusted", gifs=False)
    result = evaluate(["cacc", str(trained)], "quick", output=tmp_path / "report", gifs=False, trust_model_code=True)
    mine = [r for r in result.records if r["policy"] == "rllib_shared_ppo"]
    assert len(mine) == result.n_cases and all(r["status"] == "ok" for r in mine)
    assert "rllib_shared_ppo" in (tmp_path / "report" / "report.md").read_text()
    assert set(result.sweeps["homogeneous"]) == {"cacc", "rllib_shared_ppo"}


def test_bad_command_arguments_are_named(tmp_path):
    from platoon_gym.train.rllib_support import main

    with pytest.raises(SystemExit, match="--iterations must be an integer >= 1, got 0"):
        main(["--iterations", "0", "-o", str(tmp_path / "x")])
