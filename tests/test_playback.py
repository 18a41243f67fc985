"""`invaders replay --show`: the playback loop, driven by posted key events."""

import numpy as np
import pygame

from collector.playback import Playback
from collector.recording import Recording
from collector.replay import EpisodeFrames

from .play_driver import Driver, key


def test_pause_step_speed_and_episode_keys(recording_path):
    seen = {}

    def note(name):
        def action(p):
            seen[name] = (p.frame, p.paused, p.speed, p.episode.index)

        return action

    with Recording(recording_path) as rec:
        driver = Driver(
            (lambda p: p.frame == 20, [key(pygame.K_SPACE)]),  # pause at frame 20
            (lambda p: p.shown == 40, note("paused")),
            (lambda p: p.shown == 41, [key(pygame.K_RIGHT)]),  # step one frame
            (lambda p: p.shown == 43, note("stepped")),
            (lambda p: p.shown == 44, [key(pygame.K_4), key(pygame.K_SPACE)]),
            (lambda p: p.shown == 60, note("running")),
            (lambda p: p.shown == 61, [key(pygame.K_n)]),
            (lambda p: p.shown == 63, note("next")),
            (lambda p: p.shown == 64, [key(pygame.K_ESCAPE)]),
        )
        Playback(rec, fps=None, on_tick=driver).run()
    assert seen["paused"] == (20, True, 1.0, 0)  # a paused playback holds its frame
    assert seen["stepped"] == (21, True, 1.0, 0)  # Right steps exactly one frame
    assert seen["running"][1:] == (False, 8.0, 0) and seen["running"][0] == 21 + 16
    assert seen["next"][3] == 1 and seen["next"][0] <= 2  # N: the next episode from its start


def test_each_right_press_steps_one_frame_and_the_pause_covers_nothing(recording_path):
    """Three Right presses arriving together step three frames, each one drawn; the paused
    game area is the recorded frame itself, score digits included."""
    seen = {}

    def check_game_area(p):
        game = pygame.surfarray.array3d(pygame.display.get_surface())[:640].transpose(1, 0, 2)
        want = np.repeat(np.repeat(p.episode.frames[p.frame], 4, axis=0), 4, axis=1)
        seen["covered"] = int((game != want).any(axis=2).sum())
        seen["panel"] = p._panel(np.zeros(p.episode.length, np.int64))[0][0]

    with Recording(recording_path) as rec:
        driver = Driver(
            (lambda p: p.frame == 20, [key(pygame.K_SPACE)]),
            (lambda p: p.paused and p.shown == 30, check_game_area),
            (lambda p: p.shown == 31, [key(pygame.K_RIGHT)] * 3),
            (lambda p: p.shown == 32, lambda p: seen.setdefault("first", p.frame)),
            (lambda p: p.shown == 40, lambda p: seen.setdefault("after", p.frame)),
            (lambda p: p.shown == 41, [key(pygame.K_ESCAPE)]),
        )
        Playback(rec, fps=None, on_tick=driver).run()
    assert seen["covered"] == 0 and seen["panel"] == "REPLAY   PAUSED"
    assert seen["first"] == 21  # one frame per loop iteration, so each step is seen ...
    assert seen["after"] == 23  # ... and none of the three presses is lost


def test_next_and_previous_say_why_they_did_nothing(tmp_path, recording_path):
    from collector.env import EnvConfig
    from collector.scripted import record_scripted

    one = tmp_path / "one.h5"
    record_scripted("random", str(one), episodes=1, seed=1, config=EnvConfig(max_episode_frames=60))
    notes = []

    def note(p):
        notes.append((p.episode_pos, p.note))

    for path in (one, recording_path):
        with Recording(path) as rec:
            driver = Driver(
                (lambda p: p.shown == 2, [key(pygame.K_b)]),
                (lambda p: p.shown == 3, note),
                (lambda p: p.shown == 4, [key(pygame.K_n), key(pygame.K_n)]),
                (lambda p: p.shown == 5, note),
                (lambda p: p.shown == 6, [key(pygame.K_ESCAPE)]),
            )
            Playback(rec, fps=None, on_tick=driver).run()
    assert notes == [
        (0, "This file has only one episode"),
        (0, "This file has only one episode"),
        (0, "No previous episode (1 of 2)"),
        (1, "No next episode (2 of 2)"),
    ]


def test_a_no_frames_recording_is_shown_by_re_simulation(recording_path, noframes_path):
    with Recording(recording_path) as with_frames, Recording(noframes_path) as without:
        shown = EpisodeFrames(without[1])
        stored = with_frames[1].frames
        for i in (0, 1, 2, 100, 50, 51, 699):  # forward, backward (re-simulates), to the end
            np.testing.assert_array_equal(shown[i], stored[i])
        shown.close()
