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


def test_a_no_frames_recording_is_shown_by_re_simulation(recording_path, noframes_path):
    with Recording(recording_path) as with_frames, Recording(noframes_path) as without:
        shown = EpisodeFrames(without[1])
        stored = with_frames[1].frames
        for i in (0, 1, 2, 100, 50, 51, 699):  # forward, backward (re-simulates), to the end
            np.testing.assert_array_equal(shown[i], stored[i])
        shown.close()
