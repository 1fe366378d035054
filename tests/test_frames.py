"""The world-to-prediction frame recovered from paired points."""
import numpy as np

from fsn_plugin.protocol.frames import fit_frame


def test_a_known_rotation_and_shift_is_recovered_and_inverted():
    rng = np.random.default_rng(0)
    world = rng.normal(size=(20, 2)) * 10 + np.array([3000.0, -1500.0])
    angle = 2.1
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    frame = world @ rotation.T + np.array([-3.0, 7.0])
    frame[4] = np.nan  # an unobserved step is ignored
    fitted = fit_frame(world, frame)
    assert np.allclose(fitted.rotation, rotation) and np.allclose(fitted.to_frame(world[:3]), frame[:3])
    assert np.allclose(fitted.to_world(frame[:3]), world[:3])


def test_a_mirror_image_is_not_fitted_by_a_reflection():
    world = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 2.0]])
    fitted = fit_frame(world, world * np.array([1.0, -1.0]))
    assert np.isclose(np.linalg.det(fitted.rotation), 1.0)


def test_a_standing_agent_gives_no_frame():
    still = np.zeros((20, 2)) + 5.0
    assert fit_frame(still, still) is None
    assert fit_frame(np.full((3, 2), np.nan), np.zeros((3, 2))) is None


def test_points_are_matched_by_their_distance_to_an_anchor_only_where_unambiguous():
    from fsn_plugin.protocol.frames import matched_by_distance

    anchor = np.array([1.0, 1.0])
    world = np.array([[10.0, 1.0], [1.0, 6.0], [6.0, 1.0], [2.0, 3.0], [np.nan, np.nan]])  # 9, 5, 5, sqrt 5 m
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    frame = (world[[3, 0, 1, 2]] - anchor) @ rotation.T  # shuffled, moved and turned: the anchor at (0, 0)
    pairs = matched_by_distance(frame, np.zeros(2), world, anchor)
    assert sorted(pairs) == [(0, 3), (1, 0)]  # the two points 5 m away cannot be told apart: left out
