"""Property-based tests (hypothesis) of hostile and ordinary arguments, reset
options and actions, for the single env and the vector env.

The property: building an env either raises a ValueError or TypeError whose
message names the offending argument, or the env runs 500 steps (resetting
when an episode ends) with finite observations and rewards; nothing else
escapes. Every argument is drawn from inside the range its module declares
(platoon_gym.schema, .config, .params, .rewards, .scenarios.PARAMETER_BOUNDS),
and in some examples one or two arguments from just outside it or of a wrong
type. The strategies record which, so the test knows both sides: a bad
argument must be refused by name, and a config of good arguments must run.
Derandomised, so every run (and CI) draws the same examples.
"""

from __future__ import annotations

import contextlib
import math
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

# (importing platoon_gym registers the ids)
from platoon_gym import baselines, config, params, rewards, scenarios
from platoon_gym.schema import TRUCK_PARAMETER, TRUCK_PARAMETER_NAMES, Bounds

THESIS = "PlatoonGym/Thesis-v1"
STEPS = 500
#: Data generation is quick, but each example then runs 500 steps; too_slow measures both.
SETTINGS = {"deadline": None, "derandomize": True, "suppress_health_check": [HealthCheck.too_slow]}
HUGE = [1e308, -1e308, float(np.finfo(np.float32).max), -float(np.finfo(np.float32).max), 2.6e38, -2.6e38,
        1e7, -1e7, 5e-324, 0.0]  # fmt: skip
FIELDS = ("n_trucks", *TRUCK_PARAMETER_NAMES, "randomize", "order", "order_scope", "v_ref", "leader_poles",
          "leader_saturation", "dt", "duration", "scenario", "control", "ego", "follower_baseline", "reward_weights",
          "initial_spacing_error_std", "unknown")  # fmt: skip
#: What a sub-env of the vector env may set for itself (the rest is shared by the batch).
ROW_FIELDS = tuple(f for f in FIELDS if f not in config.ROW_SHARED and f not in ("n_trucks", "randomize")) + ("shared",)


# --- values inside and outside a range --------------------------------------------------------


def inside(bounds: Bounds) -> st.SearchStrategy[float]:
    edges = [b for b, inclusive in ((bounds.low, bounds.low_inclusive), (bounds.high, bounds.high_inclusive))
             if inclusive]  # fmt: skip
    between = st.floats(bounds.low, bounds.high, exclude_min=not bounds.low_inclusive,
                        exclude_max=not bounds.high_inclusive)  # fmt: skip
    return st.one_of(between, st.sampled_from(edges)) if edges else between


def outside(bounds: Bounds) -> st.SearchStrategy:
    """Numbers just (and far) outside ``bounds``, non-finite ones, and non-numbers."""
    below = bounds.low if not bounds.low_inclusive else math.nextafter(bounds.low, -math.inf)
    above = bounds.high if not bounds.high_inclusive else math.nextafter(bounds.high, math.inf)
    return st.sampled_from([below, above, bounds.low - 1.0, 10 * bounds.high + 1.0, -1e308, 1e308, math.nan,
                            math.inf, -math.inf, "abc", True, None, [1.0]])  # fmt: skip


@st.composite
def distinct_pair(draw, bounds: Bounds) -> tuple[float, float]:
    """(low, high) inside ``bounds`` with low < high."""
    low, high = sorted(draw(st.lists(inside(bounds), min_size=2, max_size=2)))
    if low == high:
        low = bounds.low if bounds.low_inclusive else math.nextafter(bounds.low, math.inf)
        high = bounds.high if bounds.high_inclusive else math.nextafter(bounds.high, -math.inf)
    return low, high


def per_truck(name: str, n: int) -> st.SearchStrategy:
    good = inside(TRUCK_PARAMETER[name].bounds)
    return st.one_of(st.none(), good, st.lists(good, min_size=n, max_size=n), st.lists(good, min_size=n, max_size=n).map(tuple))


@st.composite
def bad_per_truck(draw, name: str, n: int):
    bounds = TRUCK_PARAMETER[name].bounds
    good = inside(bounds)
    kind = draw(st.sampled_from(["scalar", "one_element", "length", "type"]))
    if kind == "scalar":
        value = draw(outside(bounds).filter(lambda v: v is not None and v != [1.0]))
    elif kind == "one_element":
        value = draw(st.lists(good, min_size=n, max_size=n))
        value[draw(st.integers(0, n - 1))] = draw(outside(bounds).filter(lambda v: not isinstance(v, list) and v is not None))
    elif kind == "length":
        value = draw(st.lists(good, min_size=0, max_size=n + 2).filter(lambda v: len(v) != n))
    else:
        value = draw(st.sampled_from(["abc", {"x": 1.0}, [[1.0] * n], [str(1.0)] * n, np.bool_(True), b"1",
                                      [True] + [1.0] * (n - 1), [1j] * n]))  # fmt: skip
    return value, {name}


# --- scenarios, from scenarios.PARAMETER_BOUNDS ------------------------------------------------


def scenario_value(allowed) -> st.SearchStrategy:
    return st.integers(1, allowed) if isinstance(allowed, int) else inside(allowed[0])


@st.composite
def scenario_params(draw, name: str) -> dict:
    declared = scenarios.PARAMETER_BOUNDS[name]
    chosen = draw(st.sets(st.sampled_from(sorted(declared)))) if declared else set()
    out = {p: draw(scenario_value(declared[p])) for p in sorted(chosen)}
    if name == "random":  # the band is a pair: low <= high (the defaults 0.02 and 0.3 otherwise)
        low, high = out.get("low_frequency", 0.02), out.get("high_frequency", 0.3)
        out["low_frequency"], out["high_frequency"] = min(low, high), max(low, high)
    return out


@st.composite
def good_scenario(draw) -> tuple[str, dict]:
    name = draw(st.sampled_from(sorted(scenarios.SCENARIOS)))
    return name, draw(scenario_params(name))


@st.composite
def bad_scenario(draw) -> tuple[tuple[object, object], set[str]]:
    kind = draw(st.sampled_from(["name", "type", "params_type", "unknown_param", "param", "band"]))
    if kind == "name":
        return ("meteor", None), {"scenario"}
    if kind == "type":
        return (draw(st.sampled_from([3, None, ["brake"]])), None), {"scenario"}
    if kind == "params_type":
        return ("brake", draw(st.sampled_from(["abc", [1.0], 5]))), {"scenario_params"}
    if kind == "unknown_param":
        return ("brake", {"depth": 1.0, "bogus": 1.0}), {"bogus"}
    if kind == "band":
        low, high = draw(distinct_pair(scenarios.PARAMETER_BOUNDS["random"]["low_frequency"][0]))
        return ("random", {"low_frequency": high, "high_frequency": low}), {"low_frequency"}
    name = draw(st.sampled_from([n for n in sorted(scenarios.PARAMETER_BOUNDS) if scenarios.PARAMETER_BOUNDS[n]]))
    declared = scenarios.PARAMETER_BOUNDS[name]
    param = draw(st.sampled_from(sorted(declared)))
    allowed = declared[param]
    bad = (st.sampled_from([0, -1, allowed + 1, 10**7, 2.0, True, "3"]) if isinstance(allowed, int)
           else outside(allowed[0]))  # fmt: skip
    return (name, {param: draw(bad)}), {param}


# --- whole configurations -----------------------------------------------------------------------


@st.composite
def poles(draw) -> tuple:
    kind = draw(st.sampled_from(["real", "pair"]))
    stable = st.one_of(st.floats(-params.POLE_MAGNITUDE_MAX, -params.POLE_DECAY_MIN),
                       st.sampled_from([-params.POLE_MAGNITUDE_MAX, -params.POLE_DECAY_MIN]))
    if kind == "real":
        return tuple(draw(st.lists(stable, min_size=3, max_size=3)))
    r = draw(st.floats(0.2, 0.999 * params.POLE_MAGNITUDE_MAX))  # so that r cos(theta) <= -POLE_DECAY_MIN
    theta = draw(st.floats(math.pi / 2 + 0.01, math.pi))
    p = complex(r * math.cos(theta), r * math.sin(theta))
    return (draw(stable), p, p.conjugate())


BAD_POLES = [(-1.0, -1.0), (1.0, -1.0, -1.0), (-60.0, -1.0, -1.0), "abc", None, (-1, -1 + 1j, -1 + 2j),
             (math.nan, -1.0, -1.0), (0.0, -1.0, -1.0), ("a", "b", "c"), (-1e-300, -1.0, -1.0),
             (-1.0, -1e-9 + 1j, -1e-9 - 1j)]  # fmt: skip


@st.composite
def configs(draw, row: tuple[int, float, dict] | None = None) -> tuple[dict, set[str]]:
    """(PlatoonEnv arguments, the names an error must mention; empty: the config must run).

    ``row`` = (n_trucks, dt, the batch's arguments): the arguments of one sub-env of a
    vector env (per_env_kwargs), which may set anything but ROW_SHARED and randomize."""
    fields = FIELDS if row is None else ROW_FIELDS
    n_broken = draw(st.sampled_from([0, 0, 0, 1, 1, 2]))
    broken = set(draw(st.lists(st.sampled_from(fields), min_size=n_broken, max_size=n_broken, unique=True)))
    expect: set[str] = set()
    kwargs: dict = {}
    batch_randomized = set((row[2].get("randomize") or {}) if row else ())

    def bad(field: str, value, names: set[str] | None = None) -> None:
        kwargs[field] = value
        expect.update(names or {field})

    n = draw(st.integers(2, 12)) if row is None else row[0]
    if "n_trucks" in broken:
        bad("n_trucks", draw(st.sampled_from([1, 0, -3, 2.5, "4", True, 1001, None])))
    elif row is None:
        kwargs["n_trucks"] = n
    for name in TRUCK_PARAMETER_NAMES:
        if name in broken:
            if name in batch_randomized:  # a value against the batch's randomisation: which one wins?
                bad(name, draw(inside(TRUCK_PARAMETER[name].bounds)))
            else:
                bad(name, *draw(bad_per_truck(name, n)))
        elif name not in batch_randomized and draw(st.booleans()):
            kwargs[name] = draw(per_truck(name, n))
    explicit = [name for name in TRUCK_PARAMETER_NAMES if kwargs.get(name) is not None]
    drawable = [name for name in TRUCK_PARAMETER_NAMES if name not in kwargs]
    if "randomize" in broken:
        kinds = ["unknown", "reversed", "outside", "pair", "type"] + (["conflict"] if explicit else [])
        kind = draw(st.sampled_from(kinds))
        key = draw(st.sampled_from(explicit if kind == "conflict" else list(TRUCK_PARAMETER_NAMES)))
        b = TRUCK_PARAMETER[key].bounds
        value = {"unknown": {"mass": (1.0, 2.0)},
                 "reversed": {key: draw(distinct_pair(b))[::-1]},
                 "outside": {key: (draw(outside(b)), draw(inside(b)))},
                 "pair": {key: draw(st.sampled_from([(1.0,), "ab", 5, {"a": 1.0}, (1.0, 2.0, 3.0)]))},
                 "type": draw(st.sampled_from([[("tau", (0.5, 1.0))], "tau", 3])),
                 "conflict": {key: (b.low if b.low_inclusive else b.high,) * 2}}[kind]  # fmt: skip
        bad("randomize", value)
    elif row is None and drawable and draw(st.booleans()):
        keys = sorted(draw(st.sets(st.sampled_from(drawable), min_size=1)))
        pairs = {k: st.lists(inside(TRUCK_PARAMETER[k].bounds), min_size=2, max_size=2) for k in keys}
        kwargs["randomize"] = {k: tuple(sorted(draw(pairs[k]))) for k in keys}
    for field, allowed in (("order", params.ORDERS), ("order_scope", params.ORDER_SCOPES),
                           ("leader_saturation", params.LEADER_SATURATION_MODES),
                           ("control", config.CONTROL_MODES), ("follower_baseline", baselines.BASELINE_NAMES)):  # fmt: skip
        if field in broken:
            bad(field, draw(st.sampled_from(["sideways", 1, None, allowed[0].upper() + "!"])))
        elif field in fields and draw(st.booleans()):
            kwargs[field] = draw(st.sampled_from(allowed))
    for field, bounds in (("v_ref", params.V_REF_BOUNDS), ("initial_spacing_error_std", config.SPACING_STD_BOUNDS)):
        if field in broken:
            bad(field, draw(outside(bounds)))
        elif draw(st.booleans()):
            kwargs[field] = draw(inside(bounds))
    if "leader_poles" in broken:
        bad("leader_poles", draw(st.sampled_from(BAD_POLES)))
    elif draw(st.booleans()):
        kwargs["leader_poles"] = draw(poles())
    dt = draw(inside(config.DT_BOUNDS)) if row is None else row[1]
    if "dt" in broken:
        bad("dt", draw(outside(config.DT_BOUNDS)))
    elif row is None:
        kwargs["dt"] = dt
    if "duration" in broken:
        bad("duration", draw(st.one_of(outside(config.DURATION_BOUNDS), st.just(dt / 2))))
    elif row is None or draw(st.booleans()):
        kwargs["duration"] = draw(st.floats(dt, max(3 * dt, 6.0)))
    if "scenario" in broken:
        (name, values), names = draw(bad_scenario())
        kwargs["scenario"] = name
        bad("scenario_params", values, names)
    elif draw(st.booleans()):
        kwargs["scenario"], kwargs["scenario_params"] = draw(good_scenario())
    if "ego" in broken:
        bad("ego", draw(st.sampled_from([1, 0, n + 1, 2.5, True, "first", None])))
    elif draw(st.booleans()):
        kwargs["ego"] = draw(st.one_of(st.integers(2, n), st.just("random")))
    if "reward_weights" in broken:
        kind = draw(st.sampled_from(["unknown", "outside", "type"]))
        term = draw(st.sampled_from(rewards.REWARD_TERMS))
        value = {"unknown": {"speed": 1.0}, "outside": {term: draw(outside(rewards.WEIGHT_BOUNDS))},
                 "type": draw(st.sampled_from(["abc", [1.0], 2.0]))}[kind]  # fmt: skip
        bad("reward_weights", value)
    elif draw(st.booleans()):
        terms = draw(st.sets(st.sampled_from(rewards.REWARD_TERMS)))
        kwargs["reward_weights"] = {t: draw(inside(rewards.WEIGHT_BOUNDS)) for t in sorted(terms)}
    if "shared" in broken:  # a sub-env may not differ from the batch in these
        field, value = draw(st.sampled_from([("n_trucks", n + 1), ("dt", dt * 0.5 if dt > 0.002 else dt * 2),
                                             ("control", "ego" if row[2].get("control", "all") == "all" else "all")]))
        bad(field, value)
    if "unknown" in broken:
        bad("tau_max", 2.0)
    return kwargs, expect


@st.composite
def reset_options(draw) -> tuple[object, set[str]]:
    if draw(st.sampled_from([False, False, True])):
        return draw(st.sampled_from([
            ({"sceanrio": "brake"}, {"sceanrio"}), ({"scenario": "meteor"}, {"scenario"}), ("abc", {"options"}),
            ({"scenario": 5}, {"scenario"}), ({"scenario": "brake", "scenario_params": "x"}, {"scenario_params"}),
            ({"scenario": "brake", "scenario_params": {"depth": -1.0}}, {"depth"}),
            ({"scenario": "stop_and_go", "scenario_params": {"cycles": 10**7}}, {"cycles"}),
        ]))  # fmt: skip
    kind = draw(st.sampled_from(["none", "name", "full"]))
    if kind == "none":
        return None, set()
    name, values = draw(good_scenario())
    return ({"scenario": name} if kind == "name" else {"scenario": name, "scenario_params": values}), set()


FINITE = st.one_of(st.floats(-1.0, 1.0), st.sampled_from(HUGE), st.floats(allow_nan=False, allow_infinity=False))
#: a plan of actions, cycled over the 500 steps and the action space
ACTIONS = st.lists(FINITE, min_size=1, max_size=24)


# --- the property --------------------------------------------------------------------------------


def names_one_of(message: str, names: set[str]) -> bool:
    return any(re.search(rf"(?<!\w){re.escape(name)}(?!\w)", message) for name in names)


def refused(exc: BaseException, expect: set[str], what: str) -> None:
    """A refusal: the test's arguments were bad, and the message names one of them."""
    assert isinstance(exc, (ValueError, TypeError)), f"{what}: {type(exc).__name__} escaped: {exc}"
    assert expect, f"{what}: a good config was refused: {type(exc).__name__}: {exc}"
    assert names_one_of(str(exc), expect), f"{what}: the message does not name any of {sorted(expect)}: {exc}"
    event("refused")


@contextlib.contextmanager
def hostile_warnings():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="leader gains", category=UserWarning)  # documented, see task.py
        warnings.simplefilter("error", RuntimeWarning)  # an overflow in Python-level numpy is a finding
        yield


def reset_with(env, seed, options, expect) -> None:
    """Reset with ``options``: bad ones are refused by name and leave the env ready for a plain reset."""
    if expect:
        with pytest.raises((ValueError, TypeError)) as caught:
            env.reset(seed=seed, options=options)
        assert names_one_of(str(caught.value), expect), f"reset: {caught.value} names none of {sorted(expect)}"
        env.reset(seed=seed)
    else:
        env.reset(seed=seed, options=options)


@settings(max_examples=600, **SETTINGS)
@given(case=configs(), options=reset_options(), plan=ACTIONS, seed=st.integers(0, 2**32 - 1))
def test_single_env_refuses_by_name_or_runs_finite(case, options, plan, seed):
    kwargs, expect = case
    with hostile_warnings():
        try:
            env = gym.make(THESIS, **kwargs)
        except Exception as exc:  # noqa: BLE001 - the property is about which exceptions escape
            refused(exc, expect, f"gym.make(**{kwargs!r})")
            return
        assert not expect, f"gym.make accepted bad {sorted(expect)}: {kwargs!r}"
        options, options_expect = options
        reset_with(env, seed, options, options_expect)
        episode_options = None if options_expect else options
        actions = np.resize(np.asarray(plan, dtype=np.float64), (STEPS, *env.action_space.shape))
        for k in range(STEPS):
            obs, reward, terminated, truncated, _ = env.step(actions[k])
            assert np.all(np.isfinite(obs)) and math.isfinite(reward), f"step {k} of {kwargs!r}: {obs}, {reward}"
            if terminated or truncated:
                env.reset(options=episode_options)
        event("ran 500 steps")


@st.composite
def vector_cases(draw):
    """(the batch's arguments, num_envs, per_env_kwargs or None, the names an error must mention)."""
    kwargs, expect = draw(configs())
    num_envs = draw(st.integers(1, 3))
    if expect or not draw(st.booleans()):
        return kwargs, num_envs, None, expect
    n, dt = kwargs["n_trucks"], kwargs["dt"]
    rows = [draw(configs(row=(n, dt, kwargs))) for _ in range(num_envs)]
    return kwargs, num_envs, [r for r, _ in rows], set().union(*(names for _, names in rows))


@settings(max_examples=300, **SETTINGS)
@given(case=vector_cases(), options=reset_options(), plan=ACTIONS, seed=st.integers(0, 2**32 - 1))
def test_vector_env_refuses_by_name_or_runs_finite(case, options, plan, seed):
    kwargs, num_envs, per_env, expect = case
    with hostile_warnings():
        try:
            envs = gym.make_vec(THESIS, num_envs=num_envs, vectorization_mode="vector_entry_point",
                                per_env_kwargs=per_env, **kwargs)  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - the property is about which exceptions escape
            refused(exc, expect, f"gym.make_vec(num_envs={num_envs}, per_env_kwargs={per_env!r}, **{kwargs!r})")
            return
        assert not expect, f"make_vec accepted bad {sorted(expect)}: {kwargs!r}, per_env_kwargs={per_env!r}"
        options, options_expect = options
        reset_with(envs, seed, options, options_expect)
        actions = np.resize(np.asarray(plan, dtype=np.float64), (STEPS, *envs.action_space.shape))
        for k in range(STEPS):  # episodes end and start over by the autoreset (NEXT_STEP)
            obs, reward, _, _, _ = envs.step(actions[k])
            assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward)), f"step {k}: {kwargs!r}, {per_env!r}"
        event("ran 500 steps" + (" with per_env_kwargs" if per_env else ""))
        envs.close()


HOSTILE_ACTIONS = st.one_of(
    st.lists(FINITE, max_size=6).map(np.array),  # the right size or not
    st.lists(FINITE, max_size=6),
    st.lists(FINITE, min_size=1, max_size=6).map(lambda v: np.array(v, dtype=np.float32)),
    st.lists(st.one_of(FINITE, st.sampled_from([math.nan, math.inf, -math.inf])), min_size=1, max_size=6),
    st.lists(st.one_of(FINITE, st.complex_numbers(allow_nan=False, allow_infinity=False)), min_size=1, max_size=6),
    st.sampled_from(["x", None, [0.0, "a", 0.0], {"a": 1.0}, 1j, [[0.0]], [[0.0], [0.0]], math.nan, b"abc", object()]),
    FINITE,
)


@pytest.mark.parametrize("kind", ["single", "vector"])
@settings(max_examples=150, **SETTINGS)
@given(control=st.sampled_from(["all", "ego"]), n_trucks=st.integers(2, 4), action=HOSTILE_ACTIONS)
def test_a_hostile_action_is_refused_naming_it_and_changes_nothing_or_steps_finite(kind, control, n_trucks, action):
    with hostile_warnings():
        if kind == "single":
            env = gym.make(THESIS, n_trucks=n_trucks, control=control)
        else:
            env = gym.make_vec(THESIS, num_envs=2, vectorization_mode="vector_entry_point", n_trucks=n_trucks,
                               control=control)  # fmt: skip
            action = action if not isinstance(action, (list, np.ndarray)) else [action, action]
        env.reset(seed=0)
        try:
            obs, reward, *_ = env.step(action)
        except ValueError as exc:
            assert re.search(r"\bactions?\b", str(exc)), str(exc)
            info = env.step(np.zeros(env.action_space.shape))[-1]
            assert np.allclose(info["time"], env.unwrapped.dt)  # the refused action did not step
            event("refused")
            return
        values = np.asarray(action, dtype=np.float64)  # what was accepted: real, finite, the right count
        assert values.size == int(np.prod(env.action_space.shape)) and np.all(np.isfinite(values))
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(reward))
        event("stepped")


def test_the_declared_scenario_parameters_are_the_factories_own():
    """The strategies draw from scenarios.PARAMETER_BOUNDS: it must list every parameter of every scenario."""
    assert set(scenarios.PARAMETER_BOUNDS) == set(scenarios.SCENARIOS)
    for name in scenarios.SCENARIOS:
        assert set(scenarios.PARAMETER_BOUNDS[name]) == set(scenarios.scenario_parameters(name)), name
