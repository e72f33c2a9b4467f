"""The numbers of a ``walknet report`` study, pooled: one row per condition (mean over seeds),
the markdown table, the findings in words, and the choice of tracking mode (``--mode auto``).

Pure functions over the run documents of :mod:`apps.report` (each the JSON of ``walknet track``
plus the condition's name); nothing here runs a simulation.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

ASSIST_FREE = ("balance", "pd")   # in order of preference for --mode auto
METRICS = ("foot_slide_cm_s", "skate_ratio", "penetration_cm", "penetration_max_cm",
           "floating_cm", "contact_fraction")
TRACKING = ("mpjpe_cm", "falls_per_minute", "survival_s", "assist_share", "assist_force_n")


def _mean(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def pooled_falls_per_minute(runs: Sequence[dict]) -> float:
    """Falls per minute over runs laid end to end (physics.metrics.falls_per_minute)."""
    from physics import metrics

    times, offset = [], 0.0
    for r in runs:
        times += [offset + t for t in r["physics"]["fall_times_s"]]
        offset += r["duration_s"]
    return metrics.falls_per_minute(times, offset)


def aggregate(name: str, kind: str, runs: Sequence[dict], extra: dict | None = None) -> dict:
    """One summary row: the mean over ``runs`` of every metric, falls pooled."""
    row = {"name": name, "kind": kind, "runs": len(runs),
           "seconds": float(sum(r["duration_s"] for r in runs)),
           "kinematic": {k: _mean(r["kinematic"][k] for r in runs) for k in METRICS},
           "physics": {k: _mean(r["physics"][k] for r in runs) for k in METRICS + TRACKING}}
    row["physics"]["falls"] = int(sum(r["physics"]["falls"] for r in runs))
    row["physics"]["falls_per_minute"] = pooled_falls_per_minute(runs)
    k, p = row["kinematic"]["foot_slide_cm_s"], row["physics"]["foot_slide_cm_s"]
    row["slide_change_pct"] = (100.0 * (p - k) / k) if (k and p is not None) else None
    row["slide_cut"] = (p < k) if (k is not None and p is not None) else None
    if any("generator_reseeds" in r for r in runs):
        row["generator_reseeds"] = int(sum(r.get("generator_reseeds", 0) for r in runs))
    row["timing"] = {"realtime_factor": _mean(r["timing"]["realtime_factor"] for r in runs)}
    row.update(extra or {})
    return row


def _fmt(v, digits=1, unit="") -> str:
    return "n/a" if v is None else f"{v:.{digits}f}{unit}"


def summary_table(rows: Sequence[dict]) -> str:
    """The summary as a Markdown table (also the HTML table's content)."""
    head = ["condition", "slide kin (cm/s)", "slide phys (cm/s)", "change", "skate kin",
            "skate phys", "penetr. kin/phys (cm)", "floating kin/phys (cm)", "MPJPE (cm)",
            "falls (/min)", "assist (% mg)", "RTF"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table_cells(rows):
        lines.append("| " + " | ".join(r) + " |")
    return "\n".join(lines)


def table_cells(rows: Sequence[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        k, p = r["kinematic"], r["physics"]
        out.append([
            r["name"], _fmt(k["foot_slide_cm_s"]), _fmt(p["foot_slide_cm_s"]),
            _fmt(r["slide_change_pct"], 0, "%") if r["slide_change_pct"] is None
            else f"{r['slide_change_pct']:+.0f}%",
            _fmt(k["skate_ratio"], 3), _fmt(p["skate_ratio"], 3),
            f"{_fmt(k['penetration_cm'], 2)} / {_fmt(p['penetration_cm'], 2)}",
            f"{_fmt(k['floating_cm'])} / {_fmt(p['floating_cm'])}",
            _fmt(p["mpjpe_cm"]), f"{p['falls']} ({p['falls_per_minute']:.1f})",
            _fmt(100 * p["assist_share"], 0), _fmt(r["timing"]["realtime_factor"]),
        ])
    return out


def summarise(rows: Sequence[dict], mode: dict) -> list[str]:
    """The report's findings in sentences, every claim with its numbers."""
    gen = [r for r in rows if r["kind"] == "generated"]
    rec = [r for r in rows if r["kind"] == "recorded"]
    lines = [mode["statement"]]
    measured = [r for r in gen if r["slide_cut"] is not None]
    cut = [r for r in measured if r["slide_cut"]]
    if measured:
        ch = sorted(measured, key=lambda r: r["slide_change_pct"])
        k = _mean(r["kinematic"]["foot_slide_cm_s"] for r in measured)
        p = _mean(r["physics"]["foot_slide_cm_s"] for r in measured)
        verdict = ("cut foot sliding in every generated condition" if len(cut) == len(gen)
                   else f"cut foot sliding in {len(cut)} of {len(gen)} generated conditions")
        lines.append(
            f"Physics tracking {verdict}: on average from {k:.1f} to {p:.1f} cm/s "
            f"({100 * (p - k) / k:+.0f}%), from {ch[0]['slide_change_pct']:+.0f}% "
            f"({ch[0]['name']}) to {ch[-1]['slide_change_pct']:+.0f}% ({ch[-1]['name']}).")
        worse = [r for r in measured if not r["slide_cut"]]
        if worse:
            lines.append("It did not cut sliding in: " + "; ".join(
                f"{r['name']} ({r['kinematic']['foot_slide_cm_s']:.1f} -> "
                f"{r['physics']['foot_slide_cm_s']:.1f} cm/s)" for r in worse) + ".")
        ks = _mean(r["kinematic"]["skate_ratio"] for r in measured)
        ps = _mean(r["physics"]["skate_ratio"] for r in measured)
        lines.append(f"Skate ratio (frames with a foot skating): {ks:.3f} kinematic, {ps:.3f} "
                     f"physics on average.")
        kc = _mean(r["kinematic"]["contact_fraction"] for r in measured)
        pc = _mean(r["physics"]["contact_fraction"] for r in measured)
        lines.append(f"Sliding is measured on feet in contact (within 5 cm of the floor): "
                     f"{100 * kc:.0f}% of foot-frames kinematic, {100 * pc:.0f}% physics"
                     + (", so part of the cut is feet that no longer touch the floor."
                        if pc < 0.5 * kc else "."))
    for side in ("kinematic", "physics"):
        missing = [r["name"] for r in gen if r[side]["foot_slide_cm_s"] is None]
        if missing:
            lines.append(f"No foot came within 5 cm of the floor in the {side} output, so it has "
                         "no sliding speed, in: " + ", ".join(missing) + ".")
    reseeded = [r for r in gen if r.get("generator_reseeds")]
    if reseeded:
        lines.append("The generator left the data and was re-seeded (a jump in the walk) in: "
                     + "; ".join(f"{r['name']} {_times(r['generator_reseeds'])}" for r in reseeded)
                     + ".")
    for r in rec:
        k, p = r["kinematic"]["foot_slide_cm_s"], r["physics"]["foot_slide_cm_s"]
        takes = f"{r['runs']} take" + ("s" if r["runs"] != 1 else "")
        lines.append(f"Reference, {r['name']} ({takes}, {r['seconds']:.0f} s): real "
                     f"mocap slides {_fmt(k)} cm/s, tracked {_fmt(p)} cm/s"
                     + (f" ({r['slide_change_pct']:+.0f}%)." if r["slide_change_pct"] is not None
                        else "."))
    fell = [r for r in rows if r["physics"]["falls"]]
    if fell:
        lines.append(f"Falls in {len(fell)} of {len(rows)} rows: " + "; ".join(
            f"{r['name']} {r['physics']['falls']} ({r['physics']['falls_per_minute']:.1f}/min)"
            for r in fell) + ".")
    else:
        lines.append(f"No falls in any of the {len(rows)} rows "
                     f"({sum(r['seconds'] for r in rows):.0f} simulated seconds).")
    shares = [(r["physics"]["assist_share"], r["name"]) for r in rows]
    if max(s for s, _ in shares) > 0:
        lo, hi = min(shares), max(shares)
        lines.append(f"The assist held {100 * _mean(s for s, _ in shares):.0f}% of the body's "
                     f"weight on average (mean |root force| / m g), from {100 * lo[0]:.0f}% "
                     f"({lo[1]}) to {100 * hi[0]:.0f}% ({hi[1]}).")
    else:
        lines.append("No assist: the humanoid moved on joint torques alone.")
    err = [(r["physics"]["mpjpe_cm"], r["name"]) for r in rows]
    lines.append(f"Tracking error (MPJPE) {min(err)[0]:.1f} to {max(err)[0]:.1f} cm; "
                 f"{max(err)[1]} the largest.")
    return lines


def _times(n: int) -> str:
    return "once" if n == 1 else f"{n} times"


def choose_mode(requested: str, probes: Sequence[dict]) -> dict:
    """The mode to use and why. ``probes``: run documents of the assist-free modes on the same
    walks (see the module docstring); the first of ASSIST_FREE with no fall wins."""
    if requested != "auto":
        return {"requested": requested, "used": requested, "probes": [],
                "statement": f"Tracking mode: {requested} (as requested)."}
    evidence, used = [], "assist"
    for m in ASSIST_FREE:
        runs = [p for p in probes if p["mode"] == m]
        if not runs:
            continue
        falls = sum(r["physics"]["falls"] for r in runs)
        evidence.append(f"{m} fell {_times(falls)} in {sum(r['duration_s'] for r in runs):.0f} s")
        if falls == 0:
            used = m
            break
    where = " and ".join(dict.fromkeys(p["name"] for p in probes)) or "nothing"
    checked = f"on {where}, " + ", ".join(evidence) if evidence else "no assist-free mode exists"
    if used != "assist":
        statement = f"Tracking mode: {used}, assist-free (auto: {checked})."
    else:
        statement = ("Tracking mode: assist, a residual root wrench that helps hold the figure "
                     f"up, since no assist-free mode kept it standing (auto: {checked}); the "
                     "physics rows are those of an assisted body (see the assist share).")
    return {"requested": requested, "used": used, "probes": list(probes),
            "statement": statement}
