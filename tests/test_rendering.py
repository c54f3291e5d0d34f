"""Tests of platoon_gym.rendering: frames, colour coding, determinism, videos."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

import platoon_gym  # registers the ids
from platoon_gym import rendering
from platoon_gym.rendering import (COLLISION, HEIGHT, MARGIN, NON_FINITE, ROAD, SATURATED, TRUCK_BOTTOM, TRUCK_TOP,
                                   WIDTH, PlatoonRenderer, saturated_trucks)

THESIS = "PlatoonGym/Thesis-v1"


def frames_of(actions: list[np.ndarray], seed: int = 0, env_id: str = THESIS, **kwargs) -> list[np.ndarray]:
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    env.reset(seed=seed)
    frames = [env.render()]
    for action in actions:
        env.step(action)
        frames.append(env.render())
    env.close()
    return frames


def count(frame: np.ndarray, colour: tuple[int, int, int]) -> int:
    return int(np.count_nonzero(np.all(frame == np.array(colour, dtype=np.uint8), axis=-1)))


def test_rgb_array_frame_shape_dtype_and_content():
    frames = frames_of([np.zeros(3)] * 5)
    for frame in frames:
        assert isinstance(frame, np.ndarray) and frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
        assert frame.min() < frame.max()  # not a constant image
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5
    assert not np.array_equal(frames[0], frames[-1])  # time, speeds and the road marks moved


def test_saturated_truck_turns_red():
    calm = frames_of([np.zeros(3)] * 3)[-1]
    assert count(calm, SATURATED) == 0
    # 5.0 is 5 x u_max = 25 m/s^2 demanded of truck 2: saturates at 5 m/s^2
    pushed = frames_of([np.zeros(3)] * 2 + [np.array([5.0, 0.0, 0.0])])[-1]
    red = np.all(pushed == np.array(SATURATED, dtype=np.uint8), axis=-1)
    assert red.sum() > 500  # a truck body, not a stray pixel
    columns = np.flatnonzero(red.any(axis=0))
    assert columns.max() - columns.min() < WIDTH / 3  # one truck (of four), not the platoon
    both = frames_of([np.array([5.0, 0.0, -5.0])])[-1]
    assert count(both, SATURATED) > 1.8 * red.sum()


def test_saturation_rule_leader_compares_with_command_plus_disturbance():
    w = -1.0
    unsaturated = saturated_trucks(np.array([0.3, 1.0]), np.array([0.3 + w, 1.0]), w)
    assert unsaturated.tolist() == [False, False]  # the disturbance alone is not saturation
    clipped = saturated_trucks(np.array([0.3, 7.0]), np.array([-0.5, 5.0]), w)
    assert clipped.tolist() == [True, True]


def test_closed_gap_is_highlighted():
    env = gym.make(THESIS, render_mode="rgb_array")
    env.reset(seed=0)
    assert count(env.render(), COLLISION) == 0
    terminated = False
    for _ in range(100):  # truck 2 accelerates at 5 m/s^2 into the braking leader
        _, _, terminated, truncated, info = env.step(np.array([1.0, 0.0, 0.0]))
        if terminated or truncated:
            break
    assert terminated and info["gap"][1] <= 0.0
    frame = env.render()
    assert count(frame, COLLISION) > 50
    env.close()


def test_frames_are_deterministic_for_the_same_seed_and_actions():
    actions = [np.random.default_rng(1).uniform(-1, 1, 3) for _ in range(20)]
    kwargs = dict(env_id="PlatoonGym/Heterogeneous-v1")
    first, second = frames_of(actions, seed=7, **kwargs), frames_of(actions, seed=7, **kwargs)
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    other = frames_of(actions, seed=8, **kwargs)  # other taus, so other motion
    assert not all(np.array_equal(a, b) for a, b in zip(first, other))


def test_animated_gif_of_50_steps(tmp_path):
    from PIL import Image

    frames = frames_of([np.full(3, 0.2)] * 49)
    assert len(frames) == 50
    path = tmp_path / "platoon.gif"
    images = [Image.fromarray(frame) for frame in frames]  # as train/report.py writes its GIFs
    images[0].save(path, save_all=True, append_images=images[1:], duration=100, loop=0)
    assert path.stat().st_size > 1000
    with Image.open(path) as gif:
        assert gif.n_frames == 50 and gif.size == (WIDTH, HEIGHT)


def test_record_video_writes_an_episode(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = gym.make(THESIS, render_mode="rgb_array", duration=2.0)
    folder = tmp_path / "videos"
    env = RecordVideo(env, video_folder=str(folder), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.zeros(3))
        done = terminated or truncated
    env.close()
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the DISPLAY check is for Linux")
def test_human_mode_without_display_says_so(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = gym.make(THESIS, render_mode="human")
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="display.*rgb_array"):
        env.render()
    env.close()


def test_missing_pillow_raises_dependency_not_installed(monkeypatch):
    for name in ("PIL", "PIL.Image", "PIL.ImageDraw", "PIL.ImageFont"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(gym.error.DependencyNotInstalled, match="pip install pillow"):
        PlatoonRenderer("rgb_array")
    with pytest.raises(ValueError, match="render_mode"):
        rendering.PlatoonRenderer("ansi")


@pytest.mark.parametrize("env_id", sorted(platoon_gym.ENV_IDS))
def test_gymnasium_render_checker_accepts_rgb_array(env_id):
    from gymnasium.utils.passive_env_checker import env_render_passive_checker

    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env_render_passive_checker(env.unwrapped)
    assert frame.shape == (HEIGHT, WIDTH, 3)
    env.close()


# --- any platoon size, any state ------------------------------------------------------------


def truck_columns(frame: np.ndarray) -> np.ndarray:
    """Per pixel column, whether something other than road is drawn at truck-body height
    (above the wheels, below the cab's roof line: one run of columns per visible truck)."""
    body = frame[TRUCK_TOP + 8 : TRUCK_BOTTOM - 5]
    return np.any(np.any(body != np.array(ROAD, dtype=np.uint8), axis=-1), axis=0)


def runs(columns: np.ndarray) -> int:
    return int(np.count_nonzero(np.diff(columns.astype(np.int8)) == 1) + columns[0])


@pytest.mark.parametrize("n_trucks", [2, 20, 60, 200])
def test_every_truck_of_a_large_platoon_is_drawn_apart(n_trucks):
    """gym.make(THESIS, n_trucks=60, render_mode="rgb_array").render() raised
    "x1 must be greater than or equal to x0" in Pillow (truck glyphs under a pixel)."""
    frames = frames_of([np.zeros(n_trucks - 1)] * 3, n_trucks=n_trucks)
    for frame in frames:
        assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
        assert runs(truck_columns(frame)) == n_trucks  # each truck its own glyph, none left out
        assert count(frame, NON_FINITE) == 0


def test_a_1000_truck_platoon_fills_the_view():
    frame = frames_of([np.zeros(999)] * 2, n_trucks=1000)[-1]
    assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
    columns = np.flatnonzero(truck_columns(frame))
    # fitted: the band of trucks runs from one margin to the other (rear at MARGIN, leader's front at WIDTH - MARGIN)
    assert abs(columns.min() - MARGIN) <= 1 and abs(columns.max() - (WIDTH - MARGIN)) <= 2
    assert columns.size > 0.95 * (WIDTH - 2 * MARGIN)


def test_a_saturated_truck_of_a_large_platoon_is_still_red():
    action = np.zeros(199)
    action[100] = 5.0
    frame = frames_of([action], n_trucks=200)[-1]
    red_columns = np.flatnonzero(np.all(frame == np.array(SATURATED, dtype=np.uint8), axis=-1).any(axis=0))
    assert 1 <= red_columns.size <= 6  # one narrow glyph
    assert runs(truck_columns(frame)) == 200


def state_of(env: gym.Env):
    return env.unwrapped.task.batch  # what the renderer reads: batch.position, .speed, .u_applied, ...


@pytest.mark.parametrize(
    "field,value,index,drawn",
    [
        ("position", np.inf, 2, 3),
        ("position", -np.inf, 0, 3),
        ("position", np.nan, 1, 3),
        ("position", np.nan, slice(None), 0),
        ("speed", np.nan, slice(None), 4),
        ("u_applied", np.inf, 1, 4),
        ("u_commanded", -np.inf, 3, 4),
    ],
)
def test_a_non_finite_state_gives_a_marked_frame(field, value, index, drawn):
    env = gym.make(THESIS, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(3))
    state_of(env).field(field)[0, index] = value
    frame = env.render()
    assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
    assert count(frame, NON_FINITE) > 100  # the "non-finite state" note
    assert runs(truck_columns(frame)) == drawn  # what is finite is drawn
    env.close()


def test_a_wholly_non_finite_state_and_disturbance_still_render():
    env = gym.make(THESIS, render_mode="rgb_array")
    env.reset(seed=0)
    batch = state_of(env)
    for value in (np.nan, np.inf, -np.inf):
        batch.state[...] = value
        batch.platoon[...] = value
        frame = env.render()
        assert frame.shape == (HEIGHT, WIDTH, 3) and frame.dtype == np.uint8
        assert count(frame, NON_FINITE) > 100 and runs(truck_columns(frame)) == 0


@pytest.mark.parametrize(
    "positions", [[1.7e308, 0.0, -1.7e308, 5.0], [1.79e308, 1.78e308, 1.7e308, 1.6e308], [1e300] * 4]
)
def test_huge_finite_positions_render_without_the_note(positions):
    env = gym.make(THESIS, render_mode="rgb_array")
    env.reset(seed=0)
    state_of(env).position[0] = positions
    frame = env.render()
    assert frame.shape == (HEIGHT, WIDTH, 3) and count(frame, NON_FINITE) == 0
    assert truck_columns(frame).any()


def test_vector_env_renders_a_non_finite_row():
    envs = gym.make_vec(THESIS, num_envs=2, vectorization_mode="vector_entry_point", render_mode="rgb_array",
                        n_trucks=60)  # fmt: skip
    envs.reset(seed=0)
    envs.unwrapped.task.batch.position[1, 5] = np.nan
    frames = envs.render()
    assert [f.shape for f in frames] == [(HEIGHT, WIDTH, 3)] * 2
    assert count(frames[0], NON_FINITE) == 0 and count(frames[1], NON_FINITE) > 100
    assert runs(truck_columns(frames[0])) == 60 and runs(truck_columns(frames[1])) == 59
    envs.close()
