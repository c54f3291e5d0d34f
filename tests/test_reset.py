"""The reset in one compiled call (platoon_gym.reset_kernel.reset_rows) against the reset
group by group, with its draws in Python between the compiled calls: the same blocks, the
same generators' states after, the same steps."""

import pickle

import numpy as np
import pytest

import platoon_gym
from platoon_gym import reset_kernel
from platoon_gym.config import make_task_config
from platoon_gym.task import PlatoonTask

HETEROGENEOUS = platoon_gym.ENV_IDS["PlatoonGym/Heterogeneous-v1"]
THESIS = platoon_gym.ENV_IDS["PlatoonGym/Thesis-v1"]
DEGRADED = dict(v2v_delay=0.2, v2v_loss=0.3, v2v_loss_model="gilbert_elliott", v2v_burst_length=5.0,
                sensor_noise={"gap": 0.05, "relative_speed": 0.05, "speed": 0.05, "acceleration": 0.05})
#: configs whose resets draw only in compiled code (TaskConfig.draws_only_compiled)
CASES = {
    "heterogeneous": HETEROGENEOUS,
    "thesis, nothing drawn": THESIS,
    "links that delay and lose, noisy sensors (streams seeded)": {**HETEROGENEOUS, **DEGRADED},
    "drawn per truck, sorted descending": {
        **HETEROGENEOUS, "order": "descending", "n_trucks": 6, "h": None, "u_max": None,
        "randomize": {"tau": (0.4, 1.2), "h": (0.3, 0.9), "u_max": (1.0, 2.0)}},
    "drawn, ascending among the followers": {**HETEROGENEOUS, "order": "ascending", "order_scope": "followers"},
    "a fixed ego": {**HETEROGENEOUS, "control": "ego", "ego": 2},
    "a random ego": platoon_gym.ENV_IDS["PlatoonGym/HeterogeneousEgo-v1"],
    "a random ego, degraded": {**platoon_gym.ENV_IDS["PlatoonGym/ThesisEgo-v1"], **DEGRADED, "n_trucks": 7},
    "a random ego of one follower (nothing to draw)": {**platoon_gym.ENV_IDS["PlatoonGym/ThesisEgo-v1"], "n_trucks": 2},
}
#: every array of the batch and the task a reset writes
BLOCKS = ("state", "memory", "messages", "trucks", "platoon", "counters", "leader", "permutation", "has_params",
          "w_table", "w_count", "switch_times")
TASK_ARRAYS = ("flags", "scores", "controlled", "last_obs", "follower_obs")


def _arrays(task: PlatoonTask) -> dict[str, np.ndarray]:
    return {**{name: getattr(task.batch, name) for name in BLOCKS},
            **{name: getattr(task, name) for name in TASK_ARRAYS}}


@pytest.mark.parametrize("kwargs", CASES.values(), ids=CASES.keys())
def test_the_reset_in_one_compiled_call_equals_the_reset_group_by_group(kwargs, monkeypatch):
    config = make_task_config(**kwargs)
    assert config.draws_only_compiled
    n = reset_kernel.PARALLEL_RESETS + 2  # the first reset is threaded, the others are not
    compiled, grouped = PlatoonTask(config, n), PlatoonTask(config, n)
    monkeypatch.setattr(grouped, "_compiled_reset_disturbance", lambda groups, rows: None)  # group by group
    calls = []
    one_call = reset_kernel.reset_rows
    monkeypatch.setattr(reset_kernel, "reset_rows", lambda *a: calls.append((len(a[0]), a[14])) or one_call(*a))
    rngs = {id(task): [np.random.default_rng(100 + k) for k in range(n)] for task in (compiled, grouped)}
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, (50, n, compiled.n_controlled))
    for round_, rows in enumerate((list(range(n))[::-1], [4, 1], [2], [5, 0, 3], list(range(1, n, 2)))):
        rows = np.array(rows)
        for task in (compiled, grouped):
            task.reset_rows(rows, [rngs[id(task)][r] for r in rows])
        for name, a in _arrays(grouped).items():
            np.testing.assert_array_equal(_arrays(compiled)[name], a, err_msg=f"{name} after reset {round_}")
        for r in range(n):
            assert rngs[id(compiled)][r].bit_generator.state == rngs[id(grouped)][r].bit_generator.state
        for k in range(10):  # the rows step as they would from the other reset
            for task in (compiled, grouped):
                task.advance(actions[10 * round_ + k])
            np.testing.assert_array_equal(compiled.last_obs, grouped.last_obs)
            np.testing.assert_array_equal(compiled.scores, grouped.scores)
    # every reset of `compiled` took the one call, on numba's threads from PARALLEL_RESETS rows
    assert calls == [(n, True), (2, False), (1, False), (3, False), (n // 2, n // 2 >= reset_kernel.PARALLEL_RESETS)]


@pytest.mark.parametrize("kwargs", [CASES["a random ego, degraded"], CASES["drawn per truck, sorted descending"]])
def test_rows_that_share_a_generator_draw_in_turn_in_a_threaded_reset(kwargs, monkeypatch):
    """Rows that share a generator draw from it in turn in the threaded reset too: parameters
    row after row, then egos, then stream seeds, as the reset group by group draws them (a
    reset that drew on several threads would interleave them: the draws stay on one)."""
    config = make_task_config(**kwargs)
    n = reset_kernel.PARALLEL_RESETS + 3
    compiled, grouped = PlatoonTask(config, n), PlatoonTask(config, n)
    monkeypatch.setattr(grouped, "_compiled_reset_disturbance", lambda groups, rows: None)
    calls = []
    one_call = reset_kernel.reset_rows
    monkeypatch.setattr(reset_kernel, "reset_rows", lambda *a: calls.append(a[14]) or one_call(*a))
    shared = {id(task): np.random.default_rng(7) for task in (compiled, grouped)}
    mixed = {id(task): [np.random.default_rng(8 + k % 2) for k in range(n)] for task in (compiled, grouped)}
    for rngs in (shared, mixed):  # one generator for all rows; two, each for every other row
        for task in (compiled, grouped):
            given = rngs[id(task)]
            task.reset_rows(np.arange(n), given if isinstance(given, list) else [given] * n)
        for name, a in _arrays(grouped).items():
            np.testing.assert_array_equal(_arrays(compiled)[name], a, err_msg=name)
        ours, theirs = (rngs[id(task)] for task in (compiled, grouped))
        for a, b in zip(*(r if isinstance(r, list) else [r] for r in (ours, theirs))):
            assert a.bit_generator.state == b.bit_generator.state
    assert calls == [True, True]


def test_a_reset_that_draws_in_python_goes_group_by_group(monkeypatch):
    """A scenario that draws from the generator, initial spacing errors: numpy's own draws,
    between the parameters' and the stream's, keep the reset group by group."""
    calls = []
    one_call = reset_kernel.reset_rows
    monkeypatch.setattr(reset_kernel, "reset_rows", lambda *a: calls.append(1) or one_call(*a))
    drawing = {**HETEROGENEOUS, "scenario": "random", "scenario_params": None}
    for kwargs in (drawing, {**HETEROGENEOUS, "initial_spacing_error_std": 0.5}):
        task = PlatoonTask(make_task_config(**kwargs), 2)
        task.reset_rows(np.array([0, 1]), [np.random.default_rng(k) for k in range(2)])
    assert calls == []
    task = PlatoonTask(make_task_config(**HETEROGENEOUS), 2)
    task.reset_rows(np.array([0, 1]), [np.random.default_rng(k) for k in range(2)],
                    options=[None, {"scenario": "random", "scenario_params": {}}])  # two groups
    assert calls == []
    task.reset_rows(np.array([0, 1]), None)
    assert calls == [1]


def test_rows_of_one_config_without_options_reset_as_one_group():
    """_groups tells choices apart by identity: each config's rows share one choice, so a
    batch of two configs resets in two groups, not one per row."""
    configs = [make_task_config(**HETEROGENEOUS), make_task_config(**{**HETEROGENEOUS, "duration": 10.0})]
    task = PlatoonTask(configs[0], 6, row_configs=[configs[k % 2] for k in range(6)])
    groups = task._groups(np.arange(6), None)
    assert [(cfg is configs[0], members.tolist()) for cfg, _, members in groups] == [(True, [0, 2, 4]),
                                                                                      (False, [1, 3, 5])]
    copy = pickle.loads(pickle.dumps(task))  # the choices are rebuilt for the copy's configs
    assert [members.tolist() for _, _, members in copy._groups(np.arange(6), [None] * 6)] == [[0, 2, 4], [1, 3, 5]]
