"""A policy's ``predict`` on a batch of envs that gives every env exactly the actions it gets alone
(:class:`EnvByEnv`), so that a batched evaluation reproduces one env per case."""

from __future__ import annotations

import copy
from typing import Any, Callable

import numpy as np

from platoon_gym.baselines.policy import validate_observation
from platoon_gym.observation import N_FEATURES
from platoon_gym.train.policies import LearnedPolicy
from platoon_gym.wrappers import SafePolicy


class EnvByEnv:
    """A learned policy's ``predict`` on a batch of envs that gives every env the actions it gets alone.

    torch's float32 matmul (MKL on CPU) rounds a row's result differently with the number of rows in the
    call: the one-output layer of a local policy for any count, every layer for a one-row call (a
    centralised policy's single env). So the whole batch in one network call would not reproduce the
    numbers of one env at a time; here each env's rows go through the network in a call of their own,
    with the single env's shape. For SB3's Gaussian actor-critic (PPO, A2C) with a plain MLP the layers
    are called directly, as the torch functions their modules call (SB3's ``predict`` costs ~0.2 ms a
    call, a module call more than these small products; deterministic, SB3's action is the actor's mean,
    clipped to the action space, as here); any other model calls the policy's ``predict`` once per env.
    The analytic baselines compute row by row in numpy and need no wrapper.
    """

    stateful = False

    def __init__(self, policy: LearnedPolicy) -> None:
        self.policy = policy
        self.name = policy.name
        # a run folder loads as the SB3 policy itself; a trusted bare zip as the algorithm holding it
        self._actor = getattr(policy.model, "policy", policy.model)
        self._layers = self._plain_layers(self._actor)

    @staticmethod
    def _plain_layers(sb3: Any) -> list[tuple[Callable, tuple]] | None:
        """The actor's layers in call order (forward_actor's policy_net, then action_net) as (torch function,
        its parameters) when the deterministic action is exactly action_net(policy_net(flatten(obs))) of plain
        Linear / Tanh / ReLU modules without hooks; else None."""
        import torch as th
        from stable_baselines3.common.distributions import DiagGaussianDistribution
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor

        if not (isinstance(sb3, ActorCriticPolicy) and isinstance(sb3.action_dist, DiagGaussianDistribution)
                and not sb3.use_sde and not sb3.squash_output and type(sb3.pi_features_extractor) is FlattenExtractor
                and type(sb3.mlp_extractor) is MlpExtractor and type(sb3.mlp_extractor.policy_net) is th.nn.Sequential):
            return None
        layers = []
        for module in [*sb3.mlp_extractor.policy_net, sb3.action_net]:
            if module._forward_hooks or module._forward_pre_hooks:
                return None
            if type(module) is th.nn.Linear and module.bias is not None:
                # what F.linear calls for a 2-D input with a bias (ATen's linear), without its per-call transpose
                layers.append((lambda h, bias, weight_t, addmm=th.addmm: addmm(bias, h, weight_t),
                               (module.bias, module.weight.t())))
            elif type(module) is th.nn.Linear:
                layers.append((th.nn.functional.linear, (module.weight, None)))
            elif type(module) is th.nn.Tanh:
                layers.append((th.tanh, ()))
            elif type(module) is th.nn.ReLU and not module.inplace:
                layers.append((th.relu, ()))
            else:
                return None
        return layers

    def __repr__(self) -> str:
        return repr(self.policy)

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        obs = np.asarray(observation)
        policy = self.policy
        if obs.ndim != 3:  # one env (or a shape the policy itself rejects)
            return policy.predict(observation, state, episode_start, deterministic)
        wrong_length = policy.setup != "local" and obs.shape[-2] != policy.n_followers
        if self._layers is None or not deterministic or wrong_length:  # wrong_length: the policy's own error
            return np.stack([policy.predict(one, None, None, deterministic)[0] for one in obs]), None
        import torch as th

        obs = validate_observation(obs)
        # the rows of one env's network call: a local policy maps each follower row alone, but a single env
        # calls it with all of its followers at once; a centralised one takes an env as one row
        local = policy.setup == "local"
        x = policy._network_input(obs.reshape(-1, 1 if local else policy.n_followers, N_FEATURES))  # elementwise
        actor = self._actor
        if actor.training:  # as SB3's predict (set_training_mode walks every module: only when needed)
            actor.set_training_mode(False)
        with th.no_grad():
            # flattening is a reshape: done once for all rows; each env's slice then runs the network alone
            features = th.flatten(th.as_tensor(x, device=actor.device).float(), start_dim=1)
            means = []
            for h in features.split(obs.shape[1] if local else 1):
                for layer, parameters in self._layers:
                    h = layer(h, *parameters)
                means.append(h)
        space = actor.action_space
        network = np.clip(th.cat(means).cpu().numpy().reshape((-1, *space.shape)), space.low, space.high)
        return np.asarray(policy.io.env_action(network.reshape(obs.shape[:-1]), obs), dtype=np.float64), None


def batch_runner(policy: Any) -> Any:
    """The object whose batched ``predict`` equals ``policy``'s env by env (:class:`EnvByEnv` for a learned policy,
    also behind the safety filter)."""
    if isinstance(policy, SafePolicy) and isinstance(policy.policy, LearnedPolicy):
        runner = copy.copy(policy)
        runner.policy = EnvByEnv(policy.policy)
        return runner
    return EnvByEnv(policy) if isinstance(policy, LearnedPolicy) else policy
