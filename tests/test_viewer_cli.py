"""``walknet view`` from the command line: headless output, one-line errors, the real window under
Xvfb where Xvfb is installed."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import imageio.v2 as imageio
import pytest
import torch
from _model_helpers import train_tiny

from apps.cli import main


@pytest.fixture(scope="module")
def checkpoint_path(tmp_path_factory):
    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("viewer-cli") / "tiny.safetensors"
    train_tiny(path)
    return path


def test_without_a_display_view_says_so_in_one_line(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "no display" in err and "--headless" in err


def test_headless_writes_the_video_and_screenshot(checkpoint_path, tmp_path, capsys):
    script = tmp_path / "demo.json"
    script.write_text(json.dumps({"format": "walknet-timeline/1",
                                  "events": [{"t": 0.2, "set": {"valence": 3, "arousal": 3}}]}))
    video, shot = tmp_path / "out.mp4", tmp_path / "out.png"
    rc = main(["view", "--headless", "--seconds", "0.5", "--checkpoint", str(checkpoint_path),
               "--size", "128x96", "--script", str(script), "--record", str(video),
               "--screenshot", str(shot), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "15 frames" in out and "fps" in out
    assert sum(1 for _ in imageio.get_reader(video)) == 15
    image = imageio.imread(shot)
    assert image.shape == (96, 128, 3) and image.std() > 5


@pytest.mark.parametrize("args, message", [
    (["--headless"], "--headless needs --seconds"),
    (["--headless", "--seconds", "-1"], "--seconds must be positive"),
    (["--headless", "--seconds", "1", "--size", "big"], "--size must look like"),
    (["--headless", "--seconds", "1", "--record", "/no/such/dir/x.mp4"], "does not exist"),
    (["--headless", "--seconds", "1", "--checkpoint", "/no/such/model.safetensors"], "no model at"),
    (["--headless", "--seconds", "1", "--crowd", "0"], "--crowd must be at least 1"),
    (["--headless", "--seconds", "1", "--balance", "--pd"], "pick one"),
])
def test_bad_options_fail_in_one_line(args, message, capsys, checkpoint_path):
    if "--checkpoint" not in args:
        args = args + ["--checkpoint", str(checkpoint_path)]
    assert main(["view"] + args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_bad_timeline_names_the_event(checkpoint_path, tmp_path, capsys):
    script = tmp_path / "bad.json"
    script.write_text(json.dumps({"format": "walknet-timeline/1",
                                  "events": [{"t": 1, "set": {"arousal": 9}}]}))
    rc = main(["view", "--headless", "--seconds", "1", "--checkpoint", str(checkpoint_path),
               "--script", str(script)])
    assert rc == 2
    assert "event 0 (t=1 s)" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("Xvfb") is None,
                    reason="Xvfb is not installed (apt-get install xvfb) so the real window "
                           "cannot be opened here")
def test_the_window_opens_walks_and_saves_a_screenshot(checkpoint_path, tmp_path):
    # -displayfd: Xvfb picks a free display number and writes it to us once it is ready.
    read, write = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", "800x600x24",
                             "-nolisten", "tcp"], pass_fds=(write,),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    try:
        with os.fdopen(read) as f:
            display = ":" + f.readline().strip()
        assert display != ":", "Xvfb did not start"
        shot = tmp_path / "window.png"
        env = dict(os.environ, DISPLAY=display)
        run = subprocess.run([sys.executable, "-m", "apps.cli", "view", "--checkpoint",
                              str(checkpoint_path), "--size", "640x480", "--seconds", "2",
                              "--screenshot", str(shot)], env=env, capture_output=True, text=True,
                             timeout=120)
        assert run.returncode == 0, run.stderr
        assert "fps" in run.stdout and "simulated" in run.stdout
        image = imageio.imread(shot)
        assert image.shape == (480, 640, 3)
        # The panel is in the top-left corner and the character somewhere in the rest.
        assert image[20:300, 20:300].std() > 20 and image[:, 330:].std() > 5
    finally:
        xvfb.terminate()
        xvfb.wait(timeout=10)
