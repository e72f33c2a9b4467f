"""The page of ``walknet report``: PNG plots (matplotlib, Agg) and a self-contained HTML file.

Input is the document and the runs of :func:`apps.report.run_study`; the runs' ``series`` (root
paths, foot traces) feed the plots. :func:`write_report` writes ``report.json``, the PNGs and
``report.html`` (the PNGs embedded as data URIs, so the page stands alone), and the page marks
``<body data-images-loaded="n/N">`` once loaded, for headless checks.
"""
from __future__ import annotations

import base64
import html
import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from apps.report_summary import table_cells



def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
    return path


KIN, PHYS = "C1", "C0"


def plot_sliding(rows, path: Path) -> Path:
    """Foot sliding and skate ratio, kinematic against physics, per row."""
    plt = _pyplot()
    n = len(rows)
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.32 * n + 1.6), sharey=True)
    y = np.arange(n)[::-1]
    names = [r["name"] for r in rows]
    for ax, key, label in ((axes[0], "foot_slide_cm_s", "foot sliding in contact (cm/s)"),
                           (axes[1], "skate_ratio", "skate ratio")):
        k = [r["kinematic"][key] or 0.0 for r in rows]
        p = [r["physics"][key] or 0.0 for r in rows]
        ax.barh(y + 0.2, k, 0.4, color=KIN, label="kinematic")
        ax.barh(y - 0.2, p, 0.4, color=PHYS, label="physics")
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, names, fontsize=8)
    axes[0].legend(fontsize=8, loc="lower right")
    fig.suptitle("Foot sliding, kinematic output against physics-tracked", fontsize=10)
    return _save(fig, path, plt)


FEET_WINDOW_S = 5.0  # seconds of each example shown, so single steps stay visible


def plot_feet(examples: Sequence[tuple[str, dict]], path: Path) -> Path:
    """Foot height and planar speed over time, kinematic against physics, one column per
    example (its first FEET_WINDOW_S seconds after a 1 s settling, or all of a shorter walk);
    contact frames (physics) shaded; speeds above 1.5 x their 99th percentile clipped."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(examples), figsize=(4.6 * len(examples), 5.2),
                             squeeze=False)
    for col, (title, run) in enumerate(examples):
        top = 0.0
        s = run["series"]
        fps = s["fps"]
        frames = len(s["kinematic"]["feet"]["left"]["height"])
        # Frames a..b-1; speed and contact of the pair (i, i+1) are drawn at frame i+1.
        a = int(round(fps * min(1.0, max(0.0, frames / fps - FEET_WINDOW_S))))
        b = min(frames, a + int(round(FEET_WINDOW_S * fps)) + 1)
        t = np.arange(frames) / fps
        for side, ls in (("left", "-"), ("right", "--")):
            for src, colour in (("kinematic", KIN), ("physics", PHYS)):
                f = s[src]["feet"][side]
                axes[0, col].plot(t[a:b], 100 * f["height"][a:b], ls, color=colour, lw=0.9,
                                  label=f"{src} {side}")
                axes[1, col].plot(t[a + 1:b], 100 * f["speed"][a:b - 1], ls, color=colour,
                                  lw=0.9)
                top = max(top, 1.5 * float(np.percentile(100 * f["speed"], 99)))
            contact = s["physics"]["feet"][side]["contact"]
            axes[1, col].fill_between(t[a + 1:b], 0, 1, where=contact[a:b - 1],
                                      transform=axes[1, col].get_xaxis_transform(),
                                      color="0.85" if side == "left" else "0.7", lw=0,
                                      alpha=0.5, step="pre")
        axes[0, col].axhline(5, color="k", lw=0.6, ls=":")
        axes[0, col].set_title(title, fontsize=9)
        axes[1, col].set_xlabel("time (s)")
        axes[1, col].set_ylim(0, top or None)
    axes[0, 0].set_ylabel("lowest foot point height (cm)")
    axes[1, 0].set_ylabel("its planar speed (cm/s)")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle("Feet over time (dotted: 5 cm contact height; shaded: physics contact, "
                 "light left, dark right)", fontsize=10)
    return _save(fig, path, plt)


def plot_paths(runs: Sequence[tuple[float, dict]], path: Path) -> Path:
    """Figure 5a: ground paths per direction, kinematic dashed and physics solid, each turned
    to start at the origin facing up the page (the subject's right to the right, as
    walknet.figures.figure_paths)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 6))
    cmap = plt.get_cmap("coolwarm")
    for d, run in runs:
        colour = "k" if d == 0 else cmap(0.5 * (d + 1))
        for src, ls in (("kinematic", "--"), ("physics", "-")):
            xz, yaw = run["series"][src]["path"]
            c, s = np.cos(yaw[0]), np.sin(yaw[0])
            rel = xz - xz[0]
            fwd = rel[:, 0] * s + rel[:, 1] * c
            left = rel[:, 0] * c - rel[:, 1] * s
            ax.plot(-left, fwd, ls, color=colour, lw=1.4,
                    label=f"D = {d:+g}" if src == "physics" else None)
    ax.plot([0], [0], "ko", ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("to the right (m)")
    ax.set_ylabel("forward (m)")
    ax.set_title("Ground paths per direction (solid: physics, dashed: kinematic)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path, plt)


def plot_tracking(rows, path: Path) -> Path:
    """MPJPE, falls per minute and assist share per row."""
    plt = _pyplot()
    n = len(rows)
    fig, axes = plt.subplots(1, 3, figsize=(12, 0.32 * n + 1.6), sharey=True)
    y = np.arange(n)[::-1]
    for ax, key, label, scale in ((axes[0], "mpjpe_cm", "MPJPE (cm)", 1.0),
                                  (axes[1], "falls_per_minute", "falls per minute", 1.0),
                                  (axes[2], "assist_share", "assist (% of body weight)", 100.0)):
        ax.barh(y, [scale * r["physics"][key] for r in rows], 0.6,
                color=["C2" if r["kind"] == "recorded" else PHYS for r in rows])
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, [r["name"] for r in rows], fontsize=8)
    fig.suptitle("Tracking per condition (green: recorded mocap)", fontsize=10)
    return _save(fig, path, plt)


def draw_plots(doc: dict, runs: Sequence[dict], out: Path) -> list[tuple[str, Path, str]]:
    """Every plot of the report: [(title, PNG path, caption)]."""
    rows = doc["rows"]
    gen = {(r["name"], r["seed"]): r for r in runs if r["kind"] == "generated"}
    seed = doc["settings"]["seeds_used"][0]
    plots = [("Foot sliding per condition", plot_sliding(rows, out / "sliding.png"),
              "Mean planar speed of foot points in contact, and the share of frames with a "
              "skating foot, for the generated conditions (mean over seeds) and the recorded "
              "takes.")]
    examples = [(f"generated: {n} (seed {seed})", gen[(n, seed)])
                for n in ("neutral walk", "run") if (n, seed) in gen]
    recorded = [r for r in runs if r["kind"] == "recorded"]
    walks = [r for r in recorded if (r.get("label") or {}).get("function") == "walk"]
    if recorded:
        example = (walks or recorded)[0]
        examples.append((f"recorded: {example['name']}", example))
    plots.append(("Feet over time", plot_feet(examples, out / "feet.png"),
                  "Height of each foot's lowest point and its planar speed, kinematic (orange) "
                  f"against physics (blue), left solid, right dashed; up to {FEET_WINDOW_S:g} s "
                  "of each walk, speeds clipped at 1.5 times their 99th percentile (a fall's "
                  "reset onto the reference is a jump)."))
    names = {c["name"]: c["descriptor"]["direction"] for c in doc["conditions"]
             if "direction" in c["groups"]}
    paths = sorted((d, gen[(n, seed)]) for n, d in names.items() if (n, seed) in gen) \
        if names else []
    if paths:
        plots.append(("Ground paths per direction (Figure 5a)",
                      plot_paths([(d, r) for d, r in paths], out / "paths.png"),
                      f"Root paths of {doc['settings']['seconds']:g} s walks at each direction, "
                      f"seed {seed}: the kinematic output and the tracked humanoid."))
    plots.append(("Tracking error, falls and assist", plot_tracking(rows, out / "tracking.png"),
                  "Global MPJPE against the placed reference, falls per minute of simulated "
                  "time, and the assist's mean root force over body weight."))
    return plots


# --------------------------------------------------------------------------------------------
# Writing


_CSS = """body{font-family:system-ui,sans-serif;max-width:1180px;margin:2em auto;padding:0 1em;
color:#222}table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;
padding:3px 7px;text-align:right}td:first-child,th:first-child{text-align:left}
tr.recorded{background:#eef7ee}figure{margin:2em 0}img{max-width:100%}figcaption{color:#555;
font-size:13px}code{background:#f3f3f3;padding:0 3px}"""

# Marks <body data-images-loaded="loaded/total"> once the page has loaded, for headless checks.
_IMAGE_CHECK = """window.addEventListener('load',function(){var a=document.images,n=0;
for(var i=0;i<a.length;i++){if(a[i].complete&&a[i].naturalWidth>0)n++;}
document.body.setAttribute('data-images-loaded',n+'/'+a.length);});"""


def render_html(doc: dict, plots: Sequence[tuple[str, Path, str]]) -> str:
    """The self-contained page: findings, summary table, plots (data URIs), settings."""
    e = html.escape
    head = ["condition", "slide kin (cm/s)", "slide phys (cm/s)", "change", "skate kin",
            "skate phys", "penetration kin / phys (cm)", "floating kin / phys (cm)",
            "MPJPE (cm)", "falls (/min)", "assist (% mg)", "real-time factor"]
    body = ["<tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>"]
    for row, cells in zip(doc["rows"], table_cells(doc["rows"])):
        cls = ' class="recorded"' if row["kind"] == "recorded" else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{e(c)}</td>" for c in cells) + "</tr>")
    figures = []
    for title, path, caption in plots:
        data = base64.b64encode(Path(path).read_bytes()).decode()
        figures.append(f'<figure><h3>{e(title)}</h3><img alt="{e(title)}" '
                       f'src="data:image/png;base64,{data}"><figcaption>{e(caption)} '
                       f'(<code>{e(Path(path).name)}</code>)</figcaption></figure>')
    s, v = doc["settings"], doc["versions"]
    settings = (f"{s['seconds']:g} s per condition, seeds {s['seeds_used']}, recorded takes "
                f"clipped to {s['take_seconds']:g} s from {s['takes_folder']}, checkpoint "
                f"{s['checkpoint']['path']} (sha256 {s['checkpoint']['sha256'][:12]}), mode "
                f"{doc['mode']['used']}; walknet {v.get('walknet')}, mujoco {v.get('mujoco')}, "
                f"torch {v.get('torch')}, numpy {v.get('numpy')}, commit {v.get('git_commit')}"
                f"{' (modified)' if v.get('git_dirty') else ''}.")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>WalkNet: kinematic against physics</title>
<style>{_CSS}</style></head>
<body>
<h1>WalkNet: foot sliding, kinematic against physics-tracked</h1>
<ul>{''.join(f'<li>{e(line)}</li>' for line in doc['summary']['lines'])}</ul>
<h2>Summary</h2>
<table>{''.join(body)}</table>
<p>Kinematic: the generator's output (or the recorded take) as given; physics: the MuJoCo humanoid
tracking it. Sliding, skating, penetration and floating are measured on joint centres with the
floor at 0 (physics.metrics); a recorded walk's toe joints sit about 4 cm above the floor, so
compare floating with the recorded rows, not with 0. Every number is in <code>report.json</code>.
</p>
<h2>Plots</h2>
{''.join(figures)}
<h2>Settings</h2>
<p>{e(settings)}</p>
<script>{_IMAGE_CHECK}</script>
</body></html>
"""


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(doc: dict, runs: Sequence[dict], out) -> dict[str, Path]:
    """Write report.json, the PNG plots and report.html into ``out``; their paths by name."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plots = draw_plots(doc, runs, out)
    doc["plots"] = [{"title": t, "file": p.name, "caption": c} for t, p, c in plots]
    _write_atomic(out / "report.json", json.dumps(doc, indent=1, allow_nan=False))
    _write_atomic(out / "report.html", render_html(doc, plots))
    return {"json": out / "report.json", "html": out / "report.html",
            **{p.stem: p for _, p, _ in plots}}
