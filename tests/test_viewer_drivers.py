"""Drivers and controls of the viewer: programs and keys that set the descriptor.

The path follower is checked on a kinematic point model (heading turns with the commanded
direction at a fixed rate), so it does not depend on any trained model; the point model's turning
convention is itself checked against the training labels (walknet.labels.direction_labels).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from apps.viewer.controls import Controls, rebalance, zone_of_key
from apps.viewer.drivers import (PathFollower, Timeline, figure_eight, heading_vector, left_angle,
                                 place_path)
from walknet.descriptor import Descriptor, LabelTable
from walknet.labels import direction_labels

FPS = 30.0
TURN_RATE = math.radians(80)  # yaw rate at direction 1: roughly what the labels' full scale means


def point_walk(follower, seconds, x=0.0, z=0.0, yaw=0.0, speed=1.3, steer=None):
    """Integrate a point that walks at ``speed`` and turns right at TURN_RATE * direction."""
    xz, yaws, dirs = [], [], []
    for i in range(int(seconds * FPS)):
        d = follower.direction(x, z, yaw) if follower is not None else steer(i)
        yaw -= TURN_RATE * d / FPS  # right turns are negative yaw (right-handed about +Y)
        x += speed * math.sin(yaw) / FPS
        z += speed * math.cos(yaw) / FPS
        xz.append((x, z))
        yaws.append(yaw)
        dirs.append(d)
    return np.array(xz), np.array(yaws), np.array(dirs)


def test_the_point_model_turns_the_way_the_training_labels_read_direction():
    xz, yaw, _ = point_walk(None, 6.0, steer=lambda i: 0.5)
    labels = direction_labels(xz, yaw, FPS)
    assert np.all(labels[: -int(FPS)] > 0.2), "direction +0.5 must read as a right turn"
    xz, yaw, _ = point_walk(None, 6.0, steer=lambda i: -0.5)
    assert np.all(direction_labels(xz, yaw, FPS)[: -int(FPS)] < -0.2)


def test_heading_and_left_angle_conventions():
    assert np.allclose(heading_vector(0.0), [0, 1])          # yaw 0 faces +Z
    assert np.allclose(heading_vector(math.pi / 2), [1, 0])  # increasing yaw turns towards +X (left)
    assert left_angle(np.array([0, 1.0]), np.array([1.0, 0])) == pytest.approx(math.pi / 2)
    assert left_angle(np.array([0, 1.0]), np.array([-1.0, 0])) == pytest.approx(-math.pi / 2)


def test_figure_eight_starts_at_the_origin_heading_forward_and_is_closed():
    p = figure_eight(width=6.0, height=3.0)
    assert np.allclose(p[0], 0.0)
    t = p[1] - p[0]
    assert abs(math.atan2(t[0], t[1])) < 1e-6  # leaves along +Z
    # A Gerono lemniscate of width 6 spans 6 m along its long axis, whatever it is turned to.
    extent = np.max(np.linalg.norm(p[:, None] - p[None], axis=-1))
    assert extent == pytest.approx(6.0, rel=0.02)
    with pytest.raises(ValueError, match="positive width"):
        figure_eight(width=0)


def test_place_path_moves_the_path_to_the_agent_and_its_heading():
    p = place_path(np.array([[0.0, 0.0], [0.0, 1.0]]), 2.0, -1.0, math.pi / 2)
    assert np.allclose(p, [[2.0, -1.0], [3.0, -1.0]])  # forward at yaw 90 degrees is +X


def test_the_follower_keeps_the_point_on_a_figure_eight_for_two_laps():
    path = place_path(figure_eight(), 1.0, 2.0, 0.7)
    f = PathFollower(path)
    xz, yaw, dirs = point_walk(f, 2.2 * f.length / 1.3, x=1.0, z=2.0, yaw=0.7)
    err = np.array([f.cross_track_error(*p) for p in xz[::5]])
    assert err.max() < 0.3, f"strayed {err.max():.2f} m from the path"
    assert f.laps >= 2
    # Both lobes are walked: it turns left and right, and the turns are those of the path.
    assert dirs.min() < -0.2 and dirs.max() > 0.2
    labels = direction_labels(xz, yaw, FPS)
    assert np.corrcoef(labels[:-30], dirs[:-30])[0, 1] > 0.8


def test_the_follower_recovers_from_a_start_off_the_path_and_facing_away():
    f = PathFollower(figure_eight())
    xz, _, _ = point_walk(f, 25.0, x=1.5, z=-1.0, yaw=math.pi)
    late = np.array([f.cross_track_error(*p) for p in xz[-150::5]])
    assert late.max() < 0.3


def test_an_open_waypoint_path_is_walked_to_its_end_then_straight():
    waypoints = np.array([[0.0, 0.0], [0.0, 4.0], [4.0, 8.0], [4.0, 12.0]])
    f = PathFollower(waypoints, closed=False)
    xz, _, dirs = point_walk(f, 20.0)
    assert f.done
    end = np.flatnonzero(np.linalg.norm(xz - waypoints[-1], axis=1) < 0.5)
    assert len(end), "never reached the last waypoint"
    assert np.all(dirs[end[0] + 2:] == 0.0)
    # Facing +Z the subject's left is +X: the second leg is a left turn, the third a right one.
    turning = np.flatnonzero(np.abs(dirs) > 0.2)
    assert dirs[turning[0]] < 0 and dirs[turning[-1]] > 0


def test_follower_rejects_bad_paths_and_states():
    with pytest.raises(ValueError, match="at least 2"):
        PathFollower(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="NaN"):
        PathFollower(np.array([[0, 0], [np.nan, 1]]))
    with pytest.raises(ValueError, match="zero length"):
        PathFollower(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="not finite"):
        PathFollower(figure_eight()).direction(0.0, math.nan, 0.0)


# --------------------------------------------------------------------------------------------
# Timeline

TABLE = LabelTable.default()


def timeline(events, **extra):
    return Timeline.from_dict({"format": "walknet-timeline/1", "events": events, **extra}, TABLE)


def test_timeline_steps_through_its_events_in_time_order():
    tl = timeline([{"t": 4.0, "set": {"signature": {"feminine": 1}}},
                   {"t": 0.0, "set": {"valence": 3, "arousal": 3}},
                   {"t": 8.0, "set": {"direction": 0.6, "function": "run"}}])
    assert tl.descriptor_at(0.0).valence == 3 and tl.descriptor_at(0.0).signature == {"neutral": 1.0}
    d = tl.descriptor_at(5.0)
    assert (d.valence, d.arousal, d.signature) == (3, 3, {"feminine": 1.0})
    d = tl.descriptor_at(100.0)
    assert d.direction == 0.6 and d.function == {"run": 1.0} and d.valence == 3
    assert tl.duration == 8.0


def test_timeline_ramps_blend_linearly_from_the_values_before():
    tl = timeline([{"t": 2.0, "set": {"arousal": 4.0, "signature": {"elderly": 1}}, "ramp": 2.0}])
    assert tl.descriptor_at(1.0).arousal == 2.0
    mid = tl.descriptor_at(3.0)
    assert mid.arousal == pytest.approx(3.0)
    assert mid.signature == pytest.approx({"neutral": 0.5, "elderly": 0.5})
    assert tl.descriptor_at(4.5).arousal == 4.0


@pytest.mark.parametrize("events, message", [
    ([{"t": 1.0, "set": {"valence": 7}}], r"event 0 \(t=1 s\): descriptor valence=7 is outside"),
    ([{"t": -1.0, "set": {"valence": 1}}], "'t' must be a number >= 0"),
    ([{"t": 0.0, "set": {"mood": 1}}], "unknown descriptor fields"),
    ([{"t": 0.0, "set": {"signature": {"pirate": 1}}}], "unknown"),
    ([{"t": 0.0}], "expected an object with 't' and 'set'"),
    ([{"t": 0.0, "set": {}}], "non-empty"),
])
def test_timeline_errors_name_the_event(events, message):
    with pytest.raises(ValueError, match=message):
        timeline(events)


def test_timeline_file_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        Timeline.load(bad, TABLE)
    with pytest.raises(FileNotFoundError, match="not found"):
        Timeline.load(tmp_path / "missing.json", TABLE)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"format": "other", "events": []}))
    with pytest.raises(ValueError, match="'format' must be"):
        Timeline.load(wrong, TABLE)


def test_timeline_paths_make_followers():
    tl = timeline([], path={"figure8": {"width": 8, "height": 4}})
    f = tl.make_follower(1.0, 1.0, 0.0)
    assert isinstance(f, PathFollower) and f.closed and np.allclose(f.path[0], [1.0, 1.0])
    tl = timeline([], path={"waypoints": [[0, 0], [0, 5]], "closed": False})
    assert not tl.make_follower(0, 0, 0).closed
    with pytest.raises(ValueError, match="exactly one of"):
        timeline([], path={"circle": {}})
    with pytest.raises(ValueError, match="at least 2"):
        timeline([], path={"waypoints": [[0, 0]]})


# --------------------------------------------------------------------------------------------
# Controls and keys


def test_rebalance_keeps_weights_summing_to_one_and_proportions():
    names = ["neutral", "feminine", "masculine"]
    w = rebalance({"neutral": 0.5, "feminine": 0.5}, names, "masculine", 0.5)
    assert w == pytest.approx({"neutral": 0.25, "feminine": 0.25, "masculine": 0.5})
    w = rebalance({"neutral": 1.0}, names, "neutral", 0.4)  # the others were zero: share equally
    assert w == pytest.approx({"neutral": 0.4, "feminine": 0.3, "masculine": 0.3})
    assert sum(rebalance(w, names, "feminine", 1.7).values()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown weight"):
        rebalance(w, names, "pirate", 0.1)


def test_number_keys_pick_zones_like_a_keypad():
    assert zone_of_key("1") == (1, 1) and zone_of_key("3") == (3, 1)
    assert zone_of_key("7") == (1, 3) and zone_of_key("9") == (3, 3)
    assert zone_of_key("0") is None and zone_of_key("a") is None
    c = Controls()
    c.handle_key("9")
    assert (c.descriptor.valence, c.descriptor.arousal) == (3, 3) and c.zone() == (3, 3)


def test_arrow_keys_steer_and_change_arousal_within_range():
    c = Controls()
    for _ in range(10):
        c.handle_key("right")
    assert c.descriptor.direction == 1.0  # clamped, never an invalid descriptor
    c.handle_key("left")
    assert c.descriptor.direction == 0.75
    c.handle_key("0")
    assert c.descriptor.direction == 0.0
    c.handle_key("up")
    assert c.descriptor.arousal == 2.25
    for _ in range(20):
        c.handle_key("down")
    assert c.descriptor.arousal == 0.0


def test_other_keys_toggle_and_request():
    c = Controls()
    assert c.handle_key("space") and c.paused
    assert c.handle_key("r") and c.reset
    assert c.handle_key("f12") and c.screenshot
    assert c.handle_key("f9") and c.recording
    assert c.handle_key("g") and not c.ghost
    assert not c.foot_lock and c.handle_key("f") and c.foot_lock
    assert not c.handle_key("q")


def test_signature_edits_keep_a_valid_descriptor():
    c = Controls()
    c.set_signature("elderly", 0.3)
    assert c.descriptor.signature == pytest.approx({"neutral": 0.7, "elderly": 0.3})
    c.set_function("run", 1.0)
    assert c.descriptor.function == {"run": 1.0}
    Descriptor(**c.descriptor.to_dict()).validated(c.table)  # no exception: still valid


def test_the_shipped_demo_timeline_loads_and_tours_the_zones():
    from pathlib import Path

    import apps.viewer

    tl = Timeline.load(Path(apps.viewer.__file__).parent / "demo.json", TABLE)
    assert tl.path is not None and tl.duration >= 20
    seen = {(round(tl.descriptor_at(t).valence), round(tl.descriptor_at(t).arousal))
            for t in np.arange(0, tl.duration, 0.5)}
    assert {(2, 2), (3, 3), (2, 1), (1, 1)} <= seen
    assert tl.descriptor_at(15.5).function == {"run": 1.0}
