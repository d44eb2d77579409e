"""Pose tracks: velocities from the last poses, the heading unwrapped through ±π."""

from __future__ import annotations

import math

import pytest

from nsblab.vision.fusion import MarkerView, PoseTrack, advance_view


def test_pose_track_velocity_and_unwrap():
    track = PoseTrack(frames=3, max_gap_s=0.5)
    assert track.velocity() == (0.0, 0.0, 0.0) and not track.known
    omega = 1.5  # rad/s, turning through +π
    for k in range(5):
        t = 0.07 * k
        track.update(
            t, 0.1 + 0.15 * t, 0.2 - 0.05 * t, math.remainder(3.0 + omega * t, 2 * math.pi)
        )
    vx, vy, w = track.velocity()
    assert track.known
    assert (vx, vy, w) == pytest.approx((0.15, -0.05, omega), abs=1e-9)


def test_a_jump_or_a_gap_starts_a_new_track():
    track = PoseTrack(frames=3, max_gap_s=0.2)
    track.update(0.0, 0.0, 0.0)
    track.update(0.07, 0.01, 0.0)
    assert track.known
    track.update(0.14, 0.5, 0.0)  # 49 cm in 70 ms: another marker, not motion
    assert not track.known
    track.update(0.5, 0.5, 0.0)  # a gap
    assert not track.known


def test_advance_view_moves_along_the_velocity():
    view = MarkerView(1, "left", 0.5, 0.5, math.pi - 0.01, 100.0, 1.0)
    moved = advance_view(view, (0.15, 0.0, 1.0), 0.035)
    assert (moved.x, moved.y) == pytest.approx((0.5 + 0.15 * 0.035, 0.5))
    assert moved.theta == pytest.approx(-math.pi + 0.025)  # wrapped


def test_a_sample_or_a_view_without_a_stamp_changes_nothing():
    track = PoseTrack(frames=3)
    track.update(0.0, 0.0, 0.0)
    track.update(0.07, 0.01, 0.0)
    track.update(float("nan"), 5.0, 5.0)
    assert track.velocity() == pytest.approx((0.01 / 0.07, 0.0, 0.0))
    view = MarkerView(1, "left", 0.5, 0.5, 0.0, 100.0, 1.0)
    assert advance_view(view, (0.1, 0.1, 0.1), float("nan")) == view
