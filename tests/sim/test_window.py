"""The `echodrive sim` window, headless: keys posted to pygame's event queue, real effects checked."""

import math

import numpy as np
import pygame
import pytest

from echodrive.cli import main
from echodrive.sim import UrbanEnv
from echodrive.sim.baselines import make_policy
from echodrive.sim.render import END_HOLD_FRAMES, OVERLAY_TEXT, Window


@pytest.fixture
def open_window():
    """A Window factory (no frame-rate cap); every window made is closed afterwards."""
    made = []

    def make(policy=None, seed=5):
        window = Window(UrbanEnv(), seed=seed, policy=policy, fps=0)
        pygame.event.clear()
        made.append(window)
        return window

    yield make
    for window in made:
        window.close()


def press(*keys, release=True):
    for key in keys:
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=key))
        if release:
            pygame.event.post(pygame.event.Event(pygame.KEYUP, key=key))


def steps(window) -> int:
    return int(window.env.world.steps[0])


def heading(window) -> float:
    return float(window.env.world.ego[0, 2])


@pytest.mark.parametrize("key", [pygame.K_q, pygame.K_ESCAPE])
def test_q_and_escape_quit(open_window, key):
    window = open_window()
    assert window.frame()
    press(key)
    assert not window.frame()


def test_window_close_button_quits(open_window):
    window = open_window()
    pygame.event.post(pygame.event.Event(pygame.QUIT))
    assert not window.frame()


def test_quit_key_is_seen_among_other_events_of_one_frame(open_window):
    window = open_window()
    press(pygame.K_LEFT, pygame.K_h, pygame.K_q, pygame.K_RIGHT)
    assert not window.frame()


def test_h_toggles_the_help_overlay_on_screen(open_window):
    window = open_window()

    def help_text_px() -> int:
        px = np.transpose(pygame.surfarray.array3d(window.renderer.surface), (1, 0, 2))
        return int((px[50:400, 40:760] == OVERLAY_TEXT).all(axis=2).sum())

    window.frame()
    without = help_text_px()
    press(pygame.K_h)
    window.frame()
    assert window.show_help
    assert help_text_px() > without + 500
    press(pygame.K_h)
    window.frame()
    assert not window.show_help
    assert help_text_px() < without + 100


def test_space_pauses_the_world_and_n_steps_once(open_window):
    window = open_window(policy=make_policy("stop", 0))
    window.frame()
    assert steps(window) == 1
    press(pygame.K_SPACE)
    for _ in range(5):
        window.frame()
    assert window.paused and steps(window) == 1
    press(pygame.K_n)
    window.frame()
    window.frame()
    assert steps(window) == 2
    press(pygame.K_SPACE)
    window.frame()
    assert not window.paused and steps(window) == 3


def test_a_tap_between_two_frames_steers_one_step(open_window):
    window = open_window()  # the arrow keys drive; no key is FORWARD
    window.frame()
    start = heading(window)
    press(pygame.K_LEFT)  # down and up again before the next frame
    window.frame()
    turn = window.env.scenario.turn_rate_radps * window.env.scenario.control_period_s
    assert math.isclose(heading(window) - start, turn, rel_tol=1e-6)
    window.frame()
    assert math.isclose(heading(window) - start, turn, rel_tol=1e-6)


def test_a_held_arrow_overrides_the_policy_until_released(open_window):
    window = open_window(policy=make_policy("stop", 0))
    window.frame()
    parked = window.env.world.ego[0, :2].copy()
    press(pygame.K_UP, release=False)
    window.frame()
    window.frame()
    assert steps(window) == 3
    moved = float(np.hypot(*(window.env.world.ego[0, :2] - parked)))
    assert moved > 0.4  # two FORWARD steps of 0.28 m
    pygame.event.post(pygame.event.Event(pygame.KEYUP, key=pygame.K_UP))
    window.frame()
    here = window.env.world.ego[0, :2].copy()
    window.frame()
    assert np.array_equal(window.env.world.ego[0, :2], here)


def test_r_starts_a_new_episode_with_the_next_seed(open_window):
    window = open_window(seed=5)
    for _ in range(3):
        window.frame()
    press(pygame.K_r)
    window.frame()
    assert window.seed == 6 and steps(window) == 0


def test_an_ended_episode_is_held_then_the_next_seed_starts(open_window):
    window = open_window(policy=make_policy("forward", 0), seed=5)
    for _ in range(window.env.scenario.max_steps + 1):
        window.frame()
        if window.ended_frames is not None:
            break
    assert window.ended_frames == 0
    ended_at = steps(window)
    for _ in range(END_HOLD_FRAMES - 1):
        window.frame()
        assert window.seed == 5 and steps(window) == ended_at
    window.frame()
    assert window.seed == 6 and steps(window) == 0


def test_sim_command_opens_the_window_a_policy_drives_and_q_quits(capsys):
    pygame.display.init()
    press(pygame.K_q)
    assert main(["sim", "--policy", "rule"]) == 0
    assert "rule driving" in capsys.readouterr().out
