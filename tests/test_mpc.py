"""The MPC baseline (platoon_gym.baselines.mpc): its arguments, its predictions of the
truck ahead, its layouts and batching, its solver's accuracy against a tight solve,
and the quality it reaches on the default suite's hard-brake case."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("osqp")

import oracle  # noqa: E402
from platoon_gym import observation as ob  # noqa: E402
from platoon_gym.actions import command_to_action  # noqa: E402
from platoon_gym.baselines import make_baseline, parse_baseline_spec  # noqa: E402
from platoon_gym.baselines.mpc import MpcPolicy, prediction_matrix  # noqa: E402
from platoon_gym.env import PlatoonEnv  # noqa: E402
from platoon_gym.optimum import clairvoyant_optimum, episode_cost  # noqa: E402
from platoon_gym.qp import TIGHT_SETTINGS, QPSolver  # noqa: E402
from platoon_gym.rollout import rollout  # noqa: E402
from platoon_gym.train.suites import Case, case_env_kwargs  # noqa: E402

DT = 0.1
#: the quality target's case: 1.2 x a prototype's 105 m^2
TARGET_CASE = Case("hard_brake", "ascending", "tight", 4, 1)
TARGET_SUM_E2 = 126.0


def hard_brake_env(**overrides) -> PlatoonEnv:
    return PlatoonEnv(**{**case_env_kwargs(TARGET_CASE, DT), **overrides})


def sum_e2(traj) -> float:
    return float(np.sum(traj.spacing_error[1:, 1:] ** 2))


def test_quality_target_on_the_hard_brake_case() -> None:
    """hard_brake/ascending/tight/n4/s1 of the default suite: the centralised MPC (hold,
    horizon 40) keeps the summed e^2 of 300 steps and 3 followers below 126 m^2 (measured
    71 m^2), where the static feedback needs ~3200 m^2; holding the leader's V2V command,
    which leaves out the disturbance, loses most of that."""
    env = hard_brake_env()
    mpc = rollout(env, make_baseline("mpc", dt=DT, horizon=40, prediction="hold"), seed=1)
    assert mpc.n_steps == 300 and not mpc.terminated
    assert sum_e2(mpc) <= TARGET_SUM_E2
    static = rollout(env, make_baseline("static_feedback"), seed=1)
    assert sum_e2(static) > 10 * sum_e2(mpc)
    command = rollout(env, make_baseline("mpc", dt=DT, prediction="hold_command"), seed=1)
    assert sum_e2(command) > 10 * sum_e2(mpc)
    assert episode_cost(clairvoyant_optimum(env, seed=1)) <= episode_cost(mpc)


def test_fast_settings_stay_close_to_a_tight_solve() -> None:
    """The speed-tuned OSQP settings (eps 1e-4, no polishing) against a tight solve of the same
    QP at every step of a hard brake: the objective is within a few per cent (it may also be
    a little lower: the fast answer meets the constraints only to eps), and the closed loop's
    episode cost within 2 % of an MPC that solves every step tightly."""
    env = hard_brake_env(duration=8.0)
    policy = make_baseline("mpc", dt=DT)
    tight_solvers: dict = {}
    excess = []
    original = QPSolver.solve

    def compare(solver: QPSolver, theta: np.ndarray):
        fast = original(solver, theta)
        if solver.settings.get("polishing"):
            return fast
        tight = tight_solvers.setdefault(id(solver), QPSolver(solver.qp, TIGHT_SETTINGS)).solve_polished(theta)
        objective = solver.qp.objective(tight.z, theta)
        excess.append((solver.qp.objective(fast.z, theta) - objective) / (1.0 + objective))
        return fast

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(QPSolver, "solve", compare)
        fast_run = rollout(env, policy, seed=1)
    excess = np.abs(np.asarray(excess))
    assert excess.size == fast_run.n_steps == 80
    assert np.median(excess) < 5e-3 and excess.max() < 0.1  # measured 1.2e-3 and 0.04
    tight_policy = make_baseline("mpc", dt=DT, solver_settings=dict(eps_abs=1e-8, eps_rel=1e-8, max_iter=100_000))
    tight_run = rollout(env, tight_policy, seed=1)
    assert episode_cost(fast_run) == pytest.approx(episode_cost(tight_run), rel=0.02)  # measured 0.15 %


def test_prediction_matrix_is_the_exact_step_of_a_held_input() -> None:
    tau, steps, v0, a0, u = 0.7, 12, 18.0, -1.5, -3.0
    ds, v_next = np.split(prediction_matrix(tau, DT, steps) @ np.array([v0, a0, u]), 2)
    s, v, a = 0.0, v0, a0
    for k in range(steps):
        s_next, v, a = oracle.truck_step(s, v, a, u, tau, DT)
        assert ds[k] == pytest.approx(s_next - s, abs=1e-12)
        assert v_next[k] == pytest.approx(v, abs=1e-12)
        s = s_next


def test_hold_estimates_the_input_that_drives_the_truck_ahead() -> None:
    """From two successive V2V accelerations the held input is the one that drove the truck
    ahead: a follower's command (exactly, up to the observation's float32), and the leader's
    saturated demand during the hard brake, where its V2V command (u_1) points the other way."""
    env = hard_brake_env()
    policy = make_baseline("mpc", dt=DT, layout="local")
    obs, _ = env.reset(seed=1)
    commands, u_min, u_max = np.array([-0.8, 0.4, -1.7]), -3.5, 1.0  # the tight limits of every truck
    worst = make_baseline("mpc", dt=DT, prediction="worst_case")
    for k in range(25):
        previous = obs.astype(np.float64)
        obs, _, _, _, info = env.step(command_to_action(commands, u_min, u_max) if k else np.zeros(3))
        rows = obs.astype(np.float64)
        if k == 0:
            continue
        for j in (1, 2):  # followers 3 and 4: their predecessor held commands[j - 1]
            held = policy.held_input(rows[j], previous[j, ob.PREDECESSOR_ACCELERATION])
            assert held == pytest.approx(commands[j - 1], abs=1e-4)
        assert worst.held_input(rows[0], previous[0, ob.PREDECESSOR_ACCELERATION]) == u_min
    # by now (t = 2.5 s) the leader brakes at its limit -3.5 through the whole period
    assert info["u_applied"][0] == -3.5 and rows[0, ob.PREDECESSOR_COMMAND] > 0.0
    assert policy.held_input(rows[0], previous[0, ob.PREDECESSOR_ACCELERATION]) == pytest.approx(-3.5, abs=1e-4)
    # without an earlier message it falls back on the V2V command, clipped at the braking limit
    row = rows[0].copy()
    row[ob.PREDECESSOR_COMMAND] = -9.0
    assert policy.held_input(row, np.nan) == -3.5


def test_layouts_batching_and_state() -> None:
    """One follower: local and centralised are the same QP. A batch of platoons gives what each
    platoon gives alone. The state is each row's predecessor acceleration, NaN at the start."""
    env = PlatoonEnv(n_trucks=2, tau=[0.5, 1.0], u_max=1.0, u_min=-3.5, scenario="brake",
                     scenario_params={"depth": 4.0, "duration": 2.0, "start": 0.5}, duration=4.0)  # fmt: skip
    local = rollout(env, make_baseline("mpc", dt=DT, layout="local"), seed=0)
    central = rollout(env, make_baseline("mpc", dt=DT), seed=0)
    np.testing.assert_array_equal(local.u_commanded, central.u_commanded)
    one, other = (hard_brake_env(n_trucks=n, order=order) for n, order in ((4, "ascending"), (4, "descending")))
    obs_one, obs_other = one.reset(seed=2)[0], other.reset(seed=2)[0]
    batch = np.stack([obs_one, obs_other])
    batched = make_baseline("mpc", dt=DT)
    action, state = batched.predict(batch, None)
    np.testing.assert_array_equal(action[0], make_baseline("mpc", dt=DT).predict(obs_one)[0])
    np.testing.assert_array_equal(action[1], make_baseline("mpc", dt=DT).predict(obs_other)[0])
    np.testing.assert_array_equal(state, batch[..., ob.PREDECESSOR_ACCELERATION].astype(np.float64))
    assert np.all(np.isnan(batched.initial_state(batch)))
    assert len(batched._solvers) == 2  # one factorised solver per distinct platoon


def test_solver_cache_is_bounded() -> None:
    policy = make_baseline("mpc", dt=DT, cache_size=2, horizon=5)
    for order in ("ascending", "descending", "random"):
        policy.predict(hard_brake_env(order=order).reset(seed=0)[0])
    assert len(policy._solvers) == 2


def test_ego_mode_runs_mpc_followers() -> None:
    env = PlatoonEnv(n_trucks=4, control="ego", ego=3, follower_baseline="mpc", duration=2.0)
    traj = rollout(env, make_baseline("static_feedback"), seed=0)
    assert traj.n_steps == 20 and np.all(np.isfinite(traj.u_commanded))


def test_bad_arguments_are_named_errors() -> None:
    for horizon in (0, -3, 2.5, True, "40", None):
        with pytest.raises(ValueError, match="horizon must be an integer in 1\\.\\.1000"):
            make_baseline("mpc", dt=DT, horizon=horizon)
    assert make_baseline("mpc", dt=DT, horizon=np.int64(1)).horizon == 1
    with pytest.raises(ValueError, match="layout must be one of 'centralised', 'local', got 'ring'"):
        make_baseline("mpc", dt=DT, layout="ring")
    with pytest.raises(ValueError, match="prediction must be one of 'hold', 'hold_command', 'worst_case'"):
        make_baseline("mpc", dt=DT, prediction="psychic")
    with pytest.raises(ValueError, match="dt"):
        make_baseline("mpc")
    with pytest.raises(ValueError, match="margin"):
        make_baseline("mpc", dt=DT, margin=-0.5)
    with pytest.raises(ValueError, match="slack_penalty"):
        make_baseline("mpc", dt=DT, slack_penalty=(1.0,))
    with pytest.raises(ValueError, match="cache_size"):
        make_baseline("mpc", dt=DT, cache_size=0)
    with pytest.raises(ValueError, match="reward_weights has unknown term"):
        make_baseline("mpc", dt=DT, reward_weights={"comfort": 1.0})
    name, options = parse_baseline_spec("mpc:layout=local,prediction=worst_case,horizon=20")
    policy = make_baseline(name, dt=DT, **options)
    assert (policy.name, policy.horizon) == ("mpc_local_worst_case", 20)


def test_bad_observation_or_state_changes_nothing() -> None:
    """A non-finite entry anywhere in a batch raises before any platoon's QP is touched."""
    policy = make_baseline("mpc", dt=DT)
    obs = np.stack([hard_brake_env(order=o).reset(seed=0)[0] for o in ("ascending", "descending")]).astype(np.float64)
    policy.predict(obs)
    solves = [solver.solves for solver in policy._solvers._items.values()]
    for index, value in ((ob.GAP, np.nan), (ob.PREDECESSOR_ACCELERATION, np.inf)):
        bad = obs.copy()
        bad[1, 2, index] = value
        with pytest.raises(ValueError, match="observation must be finite"):
            policy.predict(bad)
    with pytest.raises(ValueError, match="state must be finite"):
        policy.predict(obs, np.full(obs.shape[:-1], np.nan))
    assert [solver.solves for solver in policy._solvers._items.values()] == solves


def test_missing_solver_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "osqp", None)  # what an uninstalled package looks like to import
    with pytest.raises(ImportError, match=r'pip install "platoon-gym\[mpc\]"'):
        make_baseline("mpc", dt=DT)
    with pytest.raises(ImportError, match=r'pip install "platoon-gym\[mpc\]"'):
        MpcPolicy(dt=DT)
    with pytest.raises(ImportError, match=r'pip install "platoon-gym\[mpc\]"'):
        clairvoyant_optimum(PlatoonEnv(duration=1.0), seed=0)


def test_a_weighted_energy_term_is_refused_by_the_qp():
    """The drive energy is not quadratic: the MPC and the optimum cannot optimise it, and say so."""
    from platoon_gym.optimum import episode_cost
    from platoon_gym.rollout import rollout

    with pytest.raises(ValueError, match=r"reward_weights\['energy'\] = 0.5: the QP .* quadratic terms"):
        make_baseline("mpc", dt=0.1, reward_weights={"energy": 0.5})
    traj = rollout(PlatoonEnv(), make_baseline("static_feedback"), seed=0, max_steps=5)
    with pytest.raises(ValueError, match="energy"):
        episode_cost(traj, {"energy": 1.0})
