"""``walknet track`` and ``walknet build-models`` from the command line, on generated takes."""
from __future__ import annotations

import json

import pytest

from apps.cli import main
from physics.mjcf import build_humanoid, load_humanoid
from walknet.bvh import read_bvh, write_bvh
from walknet.synthetic import make_walk

from _model_helpers import train_tiny

CONTACT = ("foot_slide_cm_s", "skate_ratio", "penetration_cm")


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    path = tmp_path_factory.mktemp("track") / "walk.bvh"
    write_bvh(path, make_walk(seconds=2.5, turn_rate=0.3, seed=1))
    return path


def run_json(args, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    assert main(["track", *args, "--json", str(out), "--no-progress"]) == 0
    assert "tracked" in capsys.readouterr().out
    return json.loads(out.read_text())


def test_track_with_assist_writes_kinematic_and_physics_metrics_side_by_side(take, tmp_path,
                                                                          capsys):
    bvh = tmp_path / "tracked.bvh"
    doc = run_json([str(take), "--assist", "--out", str(bvh)], tmp_path, capsys)
    assert doc["mode"] == "assist"
    assert doc["realtime_factor"] > 0 and doc["frames"] == 75
    for key in CONTACT:
        assert key in doc["kinematic"] and key in doc["physics"]
    phys = doc["physics"]
    assert phys["falls"] == 0 and phys["survival_s"] == pytest.approx(doc["duration_s"])
    assert phys["mpjpe_cm"] < 3.0
    assert 0.0 < phys["assist_share"] < 1.0
    assert doc["swing_clearance_m"] == 0.032 and 0.0 <= doc["swing_lifted_fraction"] <= 1.0
    tracked = read_bvh(bvh)
    assert tracked.num_frames == 75 and tracked.skeleton.names == read_bvh(take).skeleton.names


def test_track_without_assist_reports_pd_its_falls_and_no_assist(take, tmp_path, capsys):
    doc = run_json([str(take), "--seconds", "2"], tmp_path, capsys)
    assert doc["mode"] == "pd" and doc["frames"] == 61
    phys = doc["physics"]
    assert phys["assist_share"] == 0.0
    assert phys["falls"] == len(phys["fall_times_s"]) == len(phys["fall_reasons"]) >= 1
    assert phys["survival_s"] == pytest.approx(phys["fall_times_s"][0])


def test_the_swing_clearance_repair_can_be_turned_off(take, tmp_path, capsys):
    doc = run_json([str(take), "--assist", "--seconds", "1", "--swing-clearance", "0"], tmp_path,
                   capsys)
    assert doc["swing_clearance_m"] == 0.0 and doc["swing_lifted_fraction"] == 0.0


def test_balance_reports_the_repair_it_applied_and_each_part_can_be_turned_off(take, tmp_path,
                                                                             capsys):
    out = tmp_path / "metrics.json"
    assert main(["track", str(take), "--balance", "--seconds", "1", "--json", str(out),
                 "--no-progress"]) == 0
    assert "capture point" in capsys.readouterr().out      # the balance margin, summarised
    doc = json.loads(out.read_text())
    assert doc["mode"] == "balance" and doc["repair"]["plant_feet"] is True
    assert doc["balance_solver"]["solves"] > 0
    assert doc["balance_solver"]["capture_error_cm"]["p95"] >= 0.0
    assert 0.0 <= doc["balance_solver"]["steps_at_limit_fraction"] <= 1.0
    assert doc["repair"]["com_shift"] is True
    doc = run_json([str(take), "--balance", "--seconds", "1", "--no-plant-feet"], tmp_path, capsys)
    assert doc["repair"]["plant_feet"] is False and doc["repair"]["com_shift"] is True
    doc = run_json([str(take), "--balance", "--seconds", "1", "--no-com-shift"], tmp_path, capsys)
    assert doc["repair"]["com_shift"] is False and doc["repair"]["plant_feet"] is True
    assert doc["anchored"] is True and doc["path_repair"]["max_cm"] >= 0.0
    assert doc["path_follow"]["max_cm"] >= 0.0
    assert doc["physics"]["mpjpe_unfollowed_cm"] >= 0.0
    assert doc["physics"]["mpjpe_root_relative_cm"] >= 0.0
    support = doc["reference_support"]
    assert support["planted_frames"] > 0 and 0.0 <= support["on_sole_edge_fraction"] <= 1.0
    assert support["cop_outside_cm"] >= 0.0
    doc = run_json([str(take), "--balance", "--seconds", "1", "--no-anchor"], tmp_path, capsys)
    assert doc["anchored"] is False and doc["path_repair"]["max_cm"] == 0.0
    assert doc["repair"]["pose_smoothing_s"] == 0.0
    doc = run_json([str(take), "--balance", "--seconds", "1", "--pose-smoothing", "0.067"],
                   tmp_path, capsys)
    assert doc["repair"]["pose_smoothing_s"] == pytest.approx(0.067)


def test_pd_and_assist_follow_the_path_as_given(take, tmp_path, capsys):
    doc = run_json([str(take), "--assist", "--seconds", "1"], tmp_path, capsys)
    assert doc["anchored"] is False
    assert doc["path_repair"] == {"speed_cm_s": 0.0, "max_cm": 0.0, "vertical_mean_cm": 0.0}
    assert doc["reference_support"] is None     # no repaired reference outside balance mode


def test_track_a_live_generator(tmp_path, capsys):
    ckpt = tmp_path / "tiny.safetensors"
    train_tiny(ckpt, epochs=1)
    shape = make_walk(seconds=3.0)
    model = tmp_path / "synthetic.xml"
    model.write_text(build_humanoid(shape.skeleton, reference=shape))
    doc = run_json(["--generate", "--seconds", "1", "--checkpoint", str(ckpt),
                    "--model", str(model), "--assist", "--valence", "3", "--foot-lock"],
                   tmp_path, capsys)
    assert doc["mode"] == "assist" and doc["frames"] == 31
    assert doc["source"].startswith("generator:")
    assert doc["generator"]["foot_lock"] is True
    # In balance mode a live stream is planted frame by frame, but gets no foot lock nor
    # centre-of-mass re-planning (they would need the future), and the report says so.
    doc = run_json(["--generate", "--seconds", "0.5", "--checkpoint", str(ckpt),
                    "--model", str(model), "--balance"], tmp_path, capsys)
    assert doc["repair"]["plant_feet"] is True and doc["repair"]["foot_lock"] is False
    assert doc["repair"]["com_shift"] is False
    # The generator runs two frames ahead of the figure, so the controller sees them coming.
    assert doc["stream_lookahead"] == 2 and doc["frames"] == 16
    assert doc["generated"] == "live stream"
    # Generated whole first, the walk is tracked as a take: the whole-take repairs apply.
    doc = run_json(["--generate", "--whole", "--seconds", "0.5", "--checkpoint", str(ckpt),
                    "--model", str(model), "--balance"], tmp_path, capsys)
    assert doc["generated"] == "whole walk" and doc["frames"] == 16
    assert doc["repair"]["plant_feet"] is True and doc["repair"]["com_shift"] is True
    assert "stream_lookahead" not in doc and doc["generator"]["foot_lock"] is False


@pytest.mark.parametrize("args, message", [
    (["missing.bvh", "--json", "x.json"], "no such file"),
    (["--generate", "--json", "x.json"], "--generate needs --seconds"),
    (["WALK", "--generate", "--seconds", "1", "--json", "x.json"], "either MOTION or --generate"),
    (["WALK"], "nothing to write"),
    (["WALK", "--json", "x.json", "--seconds", "-1"], "--seconds must be positive"),
    (["WALK", "--json", "x.json", "--model", "nope.xml"], "no MJCF file"),
    (["WALK", "--json", "x.json", "--swing-clearance", "-1"], "swing_clearance must be >= 0"),
    (["WALK", "--json", "x.json", "--no-plant-feet"], "give --balance"),
    (["WALK", "--json", "x.json", "--no-com-shift"], "give --balance"),
    (["WALK", "--json", "x.json", "--no-anchor"], "give --balance"),
    (["WALK", "--json", "x.json", "--pose-smoothing", "0.1"], "give --balance"),
    (["WALK", "--json", "x.json", "--balance", "--pose-smoothing", "-1"], "0 or more seconds"),
    (["--generate", "--seconds", "1", "--json", "x.json", "--lookahead", "-1"],
     "--lookahead must be"),
    (["WALK", "--json", "x.json", "--whole"], "give --generate"),
])
def test_track_refuses_bad_requests_in_one_line(take, tmp_path, capsys, args, message):
    args = [str(take) if a == "WALK" else str(tmp_path / a) if a.endswith((".json", ".xml", ".bvh"))
            else a for a in args]
    assert main(["track", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_build_models_regenerates_both_models_from_a_corpus_folder(tmp_path, capsys):
    data = tmp_path / "data"
    (data / "bandai").mkdir(parents=True)
    (data / "moda").mkdir()
    for i, kw in enumerate([dict(), dict(turn_rate=0.5), dict(speed=2.0)]):
        write_bvh(data / "bandai" / f"dataset-1_walk_normal_00{i}.bvh", make_walk(seconds=2.0,
                                                                                 seed=i, **kw))
    # MoDa's take is in inches; an inch-scaled synthetic take stands in for it.
    walk = make_walk(seconds=2.0, seed=7)
    walk.skeleton.scale = 0.0254
    write_bvh(data / "moda" / "take.bvh", walk)
    out = tmp_path / "models"
    assert main(["build-models", "--data", str(data), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "bandai.xml" in printed and "moda.xml" in printed
    bandai = load_humanoid(out / "bandai.xml")
    moda = load_humanoid(out / "moda.xml")
    assert bandai.total_mass == pytest.approx(73.0, abs=1e-4)
    assert moda.total_mass == pytest.approx(61.9, abs=1e-4)
    assert "walknet build-models" in (out / "bandai.xml").read_text()


def test_build_models_without_a_corpus_says_where_it_looked(tmp_path, capsys):
    assert main(["build-models", "--data", str(tmp_path / "nowhere")]) == 2
    assert "no corpus folder" in capsys.readouterr().err
