"""`walknet report`: the kinematic-against-physics study, its JSON, its page and its summary."""
from __future__ import annotations

import html
import json
import math
import re
import shutil
import subprocess


import numpy as np
import pytest
import torch

from apps import cli
from apps.report import ReportConfig, comparable, run_study, select_takes, study_grid
from apps.report_summary import aggregate, choose_mode, summarise
from _model_helpers import train_tiny
from walknet.bvh import write_bvh
from walknet.descriptor import LabelTable
from walknet.synthetic import make_walk

# Bandai-style names, so the labelling table sorts them: a walk, a run, and a side-step it
# excludes.
TAKES = {"dataset-1_walk_normal_001": dict(speed=1.2, seed=5),
         "dataset-1_run_active_001": dict(speed=2.6, seed=6),
         "dataset-1_walk-left_normal_001": dict(speed=1.0, seed=7)}
# Where a measurement may be None: sliding speed without any contact (physics.metrics) and what
# is derived from it; the repaired reference's support check outside the balance mode on a whole
# take, and its parts where the reference plants no foot. Settings, versions and labels may hold
# None as "not set" / "unknown".
MAY_BE_NONE = {"foot_slide_cm_s", "slide_change_pct", "slide_cut", "reference_support",
               "on_sole_edge_fraction", "cop_outside_cm", "cop_outside_p95_cm",
               "steps_at_limit_fraction"}
DESCRIPTIVE = ("/settings/", "/versions/", "/label/")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("report_inputs")
    takes = root / "takes"
    takes.mkdir()
    for name, kw in TAKES.items():
        write_bvh(takes / f"{name}.bvh", make_walk(seconds=2.5, **kw))
    train_tiny(root / "tiny.safetensors")
    return root / "tiny.safetensors", takes


@pytest.fixture(scope="module")
def quick(inputs, tmp_path_factory):
    """`walknet report --quick` run once through the CLI, with its worker processes."""
    checkpoint, takes = inputs
    out = tmp_path_factory.mktemp("report")
    rc = cli.main(["report", "--quick", "--out", str(out), "--checkpoint", str(checkpoint),
                   "--takes", str(takes), "--no-progress", "--jobs", "2"])
    assert rc == 0
    return out, json.loads((out / "report.json").read_text())


def _numbers(doc, path=""):
    """(path, value) for every leaf of a JSON document."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _numbers(v, f"{path}/{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _numbers(v, f"{path}[{i}]")
    else:
        yield path, doc


def assert_same_numbers(a, b, path=""):
    assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, path
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same_numbers(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_numbers(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (path, a, b)
    else:
        assert a == b, (path, a, b)


# --- the quick report, end to end ---------------------------------------------------------------


def test_quick_report_has_every_row_with_finite_numbers(quick):
    out, doc = quick
    assert doc["format"] == "walknet-report/1"
    grid = study_grid(LabelTable.default(), quick=True)
    names = [r["name"] for r in doc["rows"]]
    assert names == [c.name for c in grid] + ["recorded run", "recorded walk"]
    assert doc["mode"]["used"] in ("pd", "assist", "balance")
    for row in doc["rows"]:
        for side in ("kinematic", "physics"):
            assert {"foot_slide_cm_s", "skate_ratio", "penetration_cm",
                    "floating_cm"} <= row[side].keys()
        assert {"mpjpe_cm", "falls", "falls_per_minute", "assist_share"} <= row["physics"].keys()
        assert row["timing"]["realtime_factor"] > 0
    for cond in doc["conditions"]:
        assert [r["seed"] for r in cond["runs"]] == doc["settings"]["seeds_used"] == [0]
        for run in cond["runs"]:
            assert run["mode"] == doc["mode"]["used"]
            assert run["duration_s"] == pytest.approx(2.0)
    # The side-step is not a recorded walk: the labelling table excludes it, with its reason.
    assert [s["take"] for s in doc["recorded"]["skipped"]] == [
        "dataset-1_walk-left_normal_001.bvh"]
    assert {v for k, v in doc["versions"].items() if k in ("mujoco", "torch", "numpy")} != {None}
    checked = 0
    for path, v in _numbers(doc):
        leaf = re.split(r"[/\[]", path)[-1]
        if v is None:
            assert leaf in MAY_BE_NONE or any(d in path for d in DESCRIPTIVE), path
        elif isinstance(v, float):
            assert math.isfinite(v), path
            checked += 1
    assert checked > 200


def test_quick_report_summary_states_the_outcome_with_numbers(quick):
    _, doc = quick
    lines = doc["summary"]["lines"]
    assert lines[0].startswith("Tracking mode: ")
    verdict = next(line for line in lines if line.startswith("Physics tracking"))
    assert re.search(r"cut foot sliding in (every generated condition|\d+ of \d+ generated "
                     r"conditions): on average from [\d.]+ to [\d.]+ cm/s \([+-]\d+%\)", verdict)
    assert any(line.startswith(("Falls in", "No falls")) for line in lines)
    table = doc["summary"]["table_markdown"].splitlines()
    assert len(table) == 2 + len(doc["rows"])
    assert all(row["name"] in line for row, line in zip(doc["rows"], table[2:]))


def test_quick_report_page_is_self_contained_with_plots_beside_it(quick):
    out, doc = quick
    page = (out / "report.html").read_text()
    sources = re.findall(r'<img [^>]*src="([^"]*)"', page)
    assert len(sources) == len(doc["plots"]) >= 4
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert not re.search(r'(src|href)="(https?:|file:|//)', page)
    for plot in doc["plots"]:
        assert (out / plot["file"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for line in doc["summary"]["lines"]:
        assert html.escape(line) in page


def _chromium() -> str | None:
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)


def test_quick_report_page_loads_every_image_in_a_headless_browser(quick, tmp_path):
    browser = _chromium()
    if browser is None:
        pytest.skip("no chromium binary (Debian's chromium; .ci/run installs it)")
    out, doc = quick
    dom = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
         "--virtual-time-budget=5000", "--dump-dom", (out / "report.html").resolve().as_uri()],
        capture_output=True, text=True, timeout=60).stdout
    n = len(doc["plots"])
    assert f'data-images-loaded="{n}/{n}"' in dom


def test_the_same_study_twice_gives_the_same_numbers(quick, inputs):
    # In this process this time, not in two workers: the numbers must not depend on either.
    checkpoint, takes = inputs
    _, first = quick
    config = ReportConfig.quick_settings(jobs=1, mode=first["mode"]["requested"])
    again, _ = run_study(checkpoint, config, takes, progress=False)
    again = json.loads(json.dumps(again))
    first = {k: v for k, v in first.items() if k != "plots"}  # written with the page
    assert_same_numbers(comparable(first), comparable(again))


# --- the grid ---------------------------------------------------------------------------------


def test_grid_has_nine_zones_turns_signatures_functions_and_two_transitions():
    table = LabelTable.default()
    grid = study_grid(table)
    in_group = lambda g: [c for c in grid if g in c.groups]  # noqa: E731
    zones = {(c.before.valence, c.before.arousal) for c in in_group("zone")}
    assert zones == {(v, a) for v in (1.0, 2.0, 3.0) for a in (1.0, 2.0, 3.0)}
    assert [c.name for c in grid if not c.seen] == ["zone HV LA (unseen)"]
    assert sorted(c.before.direction for c in in_group("direction")) == [-1, -0.5, 0, 0.5, 1]
    signatures = [c.before.signature for c in in_group("signature")]
    assert [s for s in signatures if len(s) == 1] == [{n: 1.0} for n in table.signatures]
    assert [s for s in signatures if len(s) > 1] == [{"elderly": 0.5, "feminine": 0.5}]
    assert sorted(next(iter(c.before.function)) for c in in_group("function")) == ["run", "walk"]
    transitions = in_group("transition")
    assert len(transitions) == 2
    assert all(c.after is not None and c.after != c.before for c in transitions)
    # One run per distinct request: the neutral straight walk serves four groups.
    requests = [(c.before, c.after) for c in grid]
    assert all(requests.count(r) == 1 for r in requests)
    assert set(grid[0].groups) == {"zone", "direction", "signature", "function"}


def test_quick_grid_is_one_condition_of_each_kind_from_the_full_grid():
    table = LabelTable.default()
    full = {c.name: c for c in study_grid(table)}
    quick = study_grid(table, quick=True)
    assert all(full[c.name] == c for c in quick)
    assert {g for c in quick for g in c.groups} == {"zone", "direction", "signature",
                                                    "function", "transition"}
    assert any(not c.seen for c in quick) and len(quick) == 6


def test_a_transition_switches_descriptor_halfway():
    c = next(c for c in study_grid(LabelTable.default()) if c.after is not None)
    assert c.descriptor_at(49, 100) == c.before and c.descriptor_at(50, 100) == c.after


# --- choosing the recorded takes ----------------------------------------------------------------


def test_takes_are_spread_over_contents_and_excluded_ones_are_skipped_with_a_reason(tmp_path):
    names = ([f"dataset-2_walk_happy_{i:03d}" for i in range(1, 7)]
             + [f"dataset-2_run_sad_{i:03d}" for i in range(1, 4)]
             + ["dataset-1_walk-left_normal_001"])
    paths = [tmp_path / f"{n}.bvh.gz" for n in names]
    chosen, skipped = select_takes(sorted(paths), tmp_path, 4)
    assert [p.name for p, _ in chosen] == [
        "dataset-2_run_sad_001.bvh.gz", "dataset-2_run_sad_003.bvh.gz",
        "dataset-2_walk_happy_001.bvh.gz", "dataset-2_walk_happy_006.bvh.gz"]
    assert {lab.function for _, lab in chosen} == {"walk", "run"}
    assert [n for n, _ in skipped] == ["dataset-1_walk-left_normal_001.bvh.gz"]
    assert "side-step" in skipped[0][1]
    assert select_takes(sorted(paths), tmp_path, 4) == (chosen, skipped)
    two, _ = select_takes(sorted(paths), tmp_path, 2)
    assert [p.name for p, _ in two] == ["dataset-2_run_sad_001.bvh.gz",
                                        "dataset-2_walk_happy_001.bvh.gz"]


def test_a_folder_the_labelling_table_does_not_know_is_used_whole(tmp_path):
    paths = [tmp_path / "mine_a.bvh", tmp_path / "mine_b.bvh"]
    chosen, skipped = select_takes(paths, tmp_path, 5)
    assert [(p.name, lab) for p, lab in chosen] == [("mine_a.bvh", None), ("mine_b.bvh", None)]
    assert skipped == []


@pytest.mark.corpus
def test_corpus_takes_span_walks_turns_and_runs_of_both_datasets(shared_data):
    from walknet.corpus import find_takes

    chosen, skipped = select_takes(find_takes(shared_data), shared_data, 16)
    assert len(chosen) == 16
    assert {lab.content for _, lab in chosen} >= {"walk", "walk-turn-left", "walk-turn-right",
                                                   "run"}
    assert {p.parent.name for p, _ in chosen} >= {"dataset-1", "dataset-2"}
    assert not any("walk-left" in p.name or "walk-right" in p.name for p, _ in chosen)
    assert any("side-steps" in why for _, why in skipped)


# --- the summary and the mode -------------------------------------------------------------------


def _run(slide_kin, slide_phys, falls=(), assist=0.0, seconds=10.0, reseeds=None):
    kin = {"foot_slide_cm_s": slide_kin, "skate_ratio": 0.2, "penetration_cm": 0.1,
           "penetration_max_cm": 0.5, "floating_cm": 4.0, "contact_fraction": 0.6}
    phys = {**kin, "foot_slide_cm_s": slide_phys, "skate_ratio": 0.1, "mpjpe_cm": 5.0,
            "falls": len(falls), "fall_times_s": list(falls), "falls_per_minute": 0.0,
            "survival_s": seconds, "assist_share": assist, "assist_force_n": 0.0}
    run = {"kinematic": kin, "physics": phys, "duration_s": seconds,
           "timing": {"realtime_factor": 10.0}}
    if reseeds is not None:
        run["generator_reseeds"] = reseeds
    return run


ASSIST = {"statement": "Tracking mode: assist (as requested)."}


def test_summary_says_tracking_cut_sliding_everywhere_by_how_much():
    rows = [aggregate("a", "generated", [_run(20.0, 10.0), _run(20.0, 5.0)]),
            aggregate("b", "generated", [_run(40.0, 30.0)])]
    assert rows[0]["kinematic"]["foot_slide_cm_s"] == 20.0
    assert rows[0]["physics"]["foot_slide_cm_s"] == 7.5
    assert rows[0]["slide_change_pct"] == pytest.approx(-62.5)
    lines = summarise(rows, ASSIST)
    assert ("Physics tracking cut foot sliding in every generated condition: on average from "
            "30.0 to 18.8 cm/s (-38%), from -62% (a) to -25% (b).") in lines
    assert "No falls in any of the 2 rows (30 simulated seconds)." in lines
    assert ("Sliding is measured on feet in contact (within 5 cm of the floor): 60% of "
            "foot-frames kinematic, 60% physics.") in lines
    assert "No assist: the humanoid moved on joint torques alone." in lines


def test_summary_names_where_sliding_grew_where_it_fell_and_the_assist():
    rows = [aggregate("calm", "generated", [_run(20.0, 10.0, assist=0.2)]),
            aggregate("run", "generated", [_run(10.0, 15.0, falls=(3.0, 6.0), assist=0.6,
                                                reseeds=2), _run(10.0, 15.0, assist=0.6,
                                                                 reseeds=1)]),
            aggregate("recorded walk", "recorded", [_run(4.0, 5.0, assist=0.4)])]
    lines = summarise(rows, ASSIST)
    assert any(line.startswith("Physics tracking cut foot sliding in 1 of 2 generated "
                               "conditions") for line in lines)
    assert "It did not cut sliding in: run (10.0 -> 15.0 cm/s)." in lines
    assert "Falls in 1 of 3 rows: run 2 (6.0/min)." in lines
    assert ("The generator left the data and was re-seeded (a jump in the walk) in: run 3 "
            "times.") in lines
    assert any(line.startswith("The assist held 40% of the body's weight on average") and
               "from 20% (calm) to 60% (run)" in line for line in lines)
    assert any(line.startswith("Reference, recorded walk (1 take, 10 s): real mocap slides "
                               "4.0 cm/s, tracked 5.0 cm/s (+25%)") for line in lines)


def test_no_contact_is_reported_not_counted_as_a_cut():
    rows = [aggregate("floating", "generated", [_run(None, 3.0)]),
            aggregate("a", "generated", [_run(20.0, 10.0)])]
    assert rows[0]["slide_cut"] is None
    lines = summarise(rows, ASSIST)
    assert any(line.startswith("Physics tracking cut foot sliding in 1 of 2 generated "
                               "conditions: on average from 20.0 to 10.0 cm/s") for line in lines)
    assert ("No foot came within 5 cm of the floor in the kinematic output, so it has no sliding "
            "speed, in: floating.") in lines


def _probe(mode, falls, name="neutral walk"):
    r = _run(10.0, 8.0, falls=[1.0] * falls)
    return {**r, "mode": mode, "name": name}


def test_auto_mode_prefers_an_assist_free_mode_that_does_not_fall():
    ok = choose_mode("auto", [_probe("balance", 0), _probe("pd", 3)])
    assert ok["used"] == "balance" and "balance fell 0 times in 10 s" in ok["statement"]
    bad = choose_mode("auto", [_probe("balance", 2), _probe("pd", 3)])
    assert bad["used"] == "assist"
    assert "balance fell 2 times in 10 s, pd fell 3 times in 10 s" in bad["statement"]
    assert choose_mode("pd", [])["used"] == "pd"


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize("extra, message", [
    (["--seconds", "0"], "seconds must be at least 0.2 s"),
    (["--seeds", "0"], "seeds must be an integer >= 1"),
    (["--mode", "flying"], "unknown mode 'flying'"),
    (["--takes", "/no/such/folder"], "no such folder of takes"),
    (["--takes", "EMPTY"], "no .bvh or .bvh.gz takes under"),
    (["--checkpoint", "/no/such.safetensors"], "no checkpoint at /no/such.safetensors"),
])
def test_bad_settings_are_one_line_errors(extra, message, inputs, tmp_path, capsys):
    checkpoint, _ = inputs
    (tmp_path / "empty").mkdir()
    extra = [str(tmp_path / "empty") if e == "EMPTY" else e for e in extra]
    args = ["report", "--quick", "--out", str(tmp_path / "out"), "--checkpoint",
            str(checkpoint), "--no-progress", "--jobs", "1", *extra]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("walknet report: error: ") and message in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "out" / "report.json").exists()


def test_foot_traces_follow_the_metrics_contact_definition():
    from apps.report import foot_traces

    walk = make_walk(seconds=1.0)
    pos = walk.world_positions()
    traces = foot_traces(pos, walk.skeleton, walk.fps)
    from physics.metrics import contacts, foot_points

    for side, pts in foot_points(walk.skeleton).items():
        t = traces[side]
        assert np.allclose(t["height"], pos[:, pts, 1].min(axis=1))
        assert np.array_equal(t["contact"], contacts(pos[:, pts, 1]).any(axis=1))
        assert t["speed"].shape == (walk.num_frames - 1,) and (t["speed"] >= 0).all()
