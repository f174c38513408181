"""Benchmark of the world in front of the camera (issue 17 item 3): the whole encoder (tracking, coding,
analysis-by-synthesis: paper Fig. 1) with the person away half of the time - its frame time against the
40 ms budget - and the tracker on demo.synthetic_world's other scenes (a stranger in view, a hand over the
mouth, a lasting change of the light), plus franck.mp4 with the person cut out half of the time.

`run(quick, progress)` returns the figures (progress: demo.benchmarks.progress, a step per scene);
`markdown(result)` formats them.
"""
from __future__ import annotations

import os

import numpy as np

from demo.benchmarks.progress import Steps
from encoder.tracker import AamTracker, TrackerConfig

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRANCK = os.path.join(ROOT, "..", "shared", "data", "franck.mp4")
BUDGET_MS = 40.0                 # issue 17: encoder frame time p99 with the person away half of the time
STEADY_AFTER_S = 1.5             # frames timed from here on (the enrolment's one-time learning excluded)


def _percentiles(ms) -> dict:
    ms = np.asarray(ms, float)
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max()),
            "frames": int(ms.size)}


def encode_timed(frames, size, fps) -> tuple[list, object]:
    """Every frame through the Encoder (default config: tracking, coding, analysis-by-synthesis); the reports
    in source order and the encoder's tracker."""
    from encoder import Encoder

    reports = []
    with Encoder(size, fps) as encoder:
        for frame in frames:
            reports += encoder.process(frame).frames
        reports += encoder.flush().frames
        tracker = encoder.tracker
    return sorted(reports, key=lambda r: r.source_index), tracker


def absent_figures(frames, size, fps, present) -> dict:
    """Encoder frame time (encode() called -> analysis done) with the person away, steady state; detections."""
    reports, tracker = encode_timed(frames, size, fps)
    start = int(STEADY_AFTER_S * fps)
    ms = np.array([r.total_ms for r in reports])[start:]
    away = ~np.asarray(present, bool)[start:]
    lost = np.array([r.lost or r.params is None for r in reports])
    back = [int(i) + 1 for i in np.flatnonzero(np.diff(np.asarray(present, int)) == 1)]
    delays = [int(np.argmax(~lost[k:])) if (~lost[k:]).any() else None for k in back]
    return {"frames": len(reports), "away_fraction": float(away.mean()), "ms": _percentiles(ms),
            "ms_away": _percentiles(ms[away]), "ms_present": _percentiles(ms[~away]),
            "budget_ms": BUDGET_MS, "ok": bool(np.percentile(ms, 99) <= BUDGET_MS),
            "detections": tracker.schedule.looks, "frames_not_looked_at": tracker.schedule.skipped,
            "resumed_after_frames": delays, "enrolments": 1 if tracker.final else 0}


def track_scene(w, relight=True):
    tracker = AamTracker(TrackerConfig(relight=relight), w.truth.image_size, w.truth.fps)
    results = [tracker.track(f) for f in w.frames]
    return tracker, results


def two_faces(w) -> dict:
    _, results = track_scene(w)
    error, height = w.centre_error([r.vertices for r in results])
    est = np.array([r.vertices.mean(0) for r in results])
    on = np.array([not r.lost and not r.enrolling for r in results])
    counted = w.visible & ~np.array([r.enrolling for r in results])
    back = w.returns()[0]
    on_stranger = on & (np.linalg.norm(est - w.stranger_vertices.mean(1), axis=1) < 0.2 * height)
    return {"visible_frames": int(counted.sum()), "on_person": int((on & counted & (error < 0.05 * height)).sum()),
            "on_stranger": int(on_stranger.sum()),
            "reacquired_after_frames": int(np.argmax(on[back:])) if on[back:].any() else None}


def occlusion(w) -> dict:
    _, results = track_scene(w)
    error, height = w.centre_error([r.vertices for r in results])
    est = np.array([r.params.vector() for r in results])
    hand = w.occluded
    held = hand & np.array([not r.lost for r in results])
    first, after = np.flatnonzero(hand)[0], np.flatnonzero(hand)[-1] + 1
    e = np.array([r.error for r in results])
    au = np.abs(est[:, 6:] - w.truth.params[:, 6:]).mean(1)
    return {"hand_frames": int(hand.sum()), "held": int(held.sum()), "lost": int((hand & ~held).sum()),
            "aus_held": int(sum(r.held for r in results)), "e_before": float(np.median(e[25:first])),
            "e_after": float(np.median(e[after + 5:])), "au_error_before": float(au[25:first].mean()),
            "au_error_under_hand": float(au[hand].mean()), "au_error_after": float(au[after + 5:].mean()),
            "max_centre_error_pct": float(100 * (error[held] / height[held]).max()) if held.any() else None,
            "max_rotation_error_rad": float(np.abs(est[held, :3] - w.truth.params[held, :3]).max()) if held.any()
            else None, "lost_after": int(sum(r.lost for r in results[after:]))}


def lighting(w) -> dict:
    from encoder import Encoder
    from encoder.codec import EncoderConfig

    t = np.arange(len(w.frames)) / w.truth.fps
    before, late = (t >= 1.0) & (t < 2.0), t >= 4.5
    out = {}
    for relight in (True, False):
        config = EncoderConfig(tracker=TrackerConfig(relight=relight), relight_refresh=relight)
        reports = []
        with Encoder(w.truth.image_size, w.truth.fps, config) as encoder:
            for frame in w.frames:
                reports += encoder.process(frame).frames
            reports += encoder.flush().frames
            refreshes = list(encoder.refreshes)
        reports.sort(key=lambda r: r.source_index)
        e = np.array([r.error for r in reports])
        psnr = np.array([r.psnr_db for r in reports])
        out["relight" if relight else "enrolled_model_kept"] = {
            "e_before": float(np.median(e[before])), "e_after": float(np.median(e[late])),
            "psnr_before_db": float(np.median(psnr[before])), "psnr_after_db": float(np.median(psnr[late])),
            "texture_refreshes": refreshes, "relit_frames": [r.source_index for r in reports if r.relit]}
    return out


def franck_absent(limit: int) -> dict | None:
    """franck.mp4's first `limit` frames with the middle half replaced by the room without him
    (demo.synthetic_world.without_person); None when the video is not there."""
    from demo.synthetic_world import without_person
    from encoder.sources import open_source

    if not os.path.exists(FRANCK):
        return None
    with open_source(FRANCK) as source:
        frames = [f for _, f in zip(range(limit), source)]
        size, fps = source.size, source.fps
    present = np.ones(len(frames), bool)
    present[len(frames) // 4: 3 * len(frames) // 4] = False
    return absent_figures(without_person(frames, ~present), size, fps, present)


def franck_hand_and_light(limit: int = 300) -> dict | None:
    """franck.mp4's first `limit` frames with a hand over the mouth for a second (4-5 s, where the tracker put
    the mouth on the clean video), and with the lasting light change from 4 s: how the fits compare with the
    clean video's; None when the video is not there."""
    from common.candide import default_model
    from demo.synthetic_world import hand, relit
    from encoder.sources import open_source

    if not os.path.exists(FRANCK):
        return None
    with open_source(FRANCK) as source:
        frames = [f for _, f in zip(range(limit), source)]
        size, fps = source.size, source.fps

    def track(material, relight=True):
        tracker = AamTracker(TrackerConfig(relight=relight), size, fps)
        return [tracker.track(f) for f in material]

    clean = track(frames)
    used = default_model().used_vertices()
    covered = (np.arange(len(frames)) >= 4 * fps) & (np.arange(len(frames)) < 5 * fps)
    results = track([hand(f.copy(), clean[i].vertices, used) if covered[i] else f for i, f in enumerate(frames)])
    height = np.array([np.ptp(r.vertices[used, 1]) for r in clean])
    off = np.linalg.norm(np.array([r.vertices.mean(0) for r in results]) -
                         np.array([r.vertices.mean(0) for r in clean]), axis=1) / height
    lost = np.array([r.lost for r in results])
    held = covered & ~lost
    out = {"hand": {"frames": int(covered.sum()), "held": int(held.sum()), "lost": int((covered & lost).sum()),
                    "max_off_centre_pct": float(100 * off[held].max()) if held.any() else None,
                    "lost_after": int(lost[~covered & (np.arange(len(frames)) >= 5 * fps)].sum())}}
    late = np.arange(len(frames)) >= 7 * fps
    e_clean = np.array([r.error for r in clean])
    for relight in (True, False):
        lit = track(relit(frames, 4.0, fps), relight)
        out["light_relight" if relight else "light_enrolled_model_kept"] = {
            "e_clean_after": float(np.median(e_clean[late])),
            "e_after": float(np.median([r.error for r in np.array(lit, object)[late]])),
            "relit_frames": [i for i, r in enumerate(lit) if r.relit], "lost": int(sum(r.lost for r in lit))}
    return out


def run(quick: bool = False, progress=None) -> dict:
    from demo.synthetic_world import make_world

    scenes = ["absent"] if quick else ["absent", "two-faces", "occlusion", "lighting"]
    steps = Steps(progress, len(scenes) + (0 if quick else 2))
    result: dict = {"quick": quick}
    for name in scenes:
        w = make_world(name, frames=200 if quick else None)
        if name == "absent":
            result["absent"] = absent_figures(w.frames, w.truth.image_size, w.truth.fps, w.present)
        else:
            result[name.replace("-", "_")] = {"two-faces": two_faces, "occlusion": occlusion,
                                              "lighting": lighting}[name](w)
        steps.step()
    if not quick:
        result["franck_absent"] = franck_absent(600) or {"skipped": f"{FRANCK} is not there"}
        steps.step()
        result["franck"] = franck_hand_and_light() or {"skipped": f"{FRANCK} is not there"}
        steps.step()
    return result


def markdown(result: dict) -> str:
    lines = ["### world (issue 17 item 3: the world in front of the camera)", ""]
    a = result.get("absent")
    if a:
        lines += ["| person away | frames | away | encoder ms p50 / p99 (p99 away / present) | budget p99 | detections / "
                  "lost frames without one | resumed after (frames) |", "|---|---|---|---|---|---|---|"]
        rows = [("synthetic", a), ("franck.mp4", result.get("franck_absent"))]
        for name, x in rows:
            if not x or "skipped" in x:
                continue
            lines.append(f"| {name} | {x['frames']} | {100 * x['away_fraction']:.0f} % | {x['ms']['p50']:.2f} / "
                         f"{x['ms']['p99']:.2f} ({x['ms_away']['p99']:.2f} / {x['ms_present']['p99']:.2f}) | "
                         f"<= {x['budget_ms']:.0f} {'ok' if x['ok'] else 'MISSED'} | {x['detections']} / "
                         f"{x['frames_not_looked_at']} | {x['resumed_after_frames']} |")
        lines.append("")
    if "two_faces" in result:
        t = result["two_faces"]
        lines.append(f"Two faces: on the person in {t['on_person']} of {t['visible_frames']} frames in view, on the "
                     f"stranger in {t['on_stranger']}; re-acquired {t['reacquired_after_frames']} frames after the "
                     "return, past the larger stranger.")
    if "occlusion" in result:
        o = result["occlusion"]
        lines.append(f"Hand over the mouth: {o['hand_frames']} frames, {o['held']} held ({o['aus_held']} with the AUs "
                     f"held), {o['lost']} flagged lost; held fits at most {o['max_centre_error_pct']:.1f} % of the "
                     f"face height off centre and {o['max_rotation_error_rad']:.3f} rad off; {o['lost_after']} lost "
                     f"after; e {o['e_before']:.4f} before, {o['e_after']:.4f} after; mean AU error "
                     f"{o['au_error_before']:.3f} before, {o['au_error_under_hand']:.3f} under the hand, "
                     f"{o['au_error_after']:.3f} after.")
    if "lighting" in result:
        for key, x in result["lighting"].items():
            lines.append(f"Lighting ({key.replace('_', ' ')}): tracker e {x['e_before']:.4f} before, "
                         f"{x['e_after']:.4f} after; analysis-by-synthesis PSNR {x['psnr_before_db']:.2f} -> "
                         f"{x['psnr_after_db']:.2f} dB; texture refreshes {x['texture_refreshes']}.")
    f = result.get("franck")
    if isinstance(f, dict) and "hand" in f:
        h = f["hand"]
        lines.append(f"franck.mp4, hand over the mouth: {h['frames']} frames, {h['held']} held, {h['lost']} lost; "
                     f"held fits at most {h['max_off_centre_pct']:.1f} % of the face height from the clean video's; "
                     f"{h['lost_after']} lost after.")
        for key in ("light_relight", "light_enrolled_model_kept"):
            x = f[key]
            lines.append(f"franck.mp4, light change ({key[6:].replace('_', ' ')}): tracker e {x['e_after']:.4f} "
                         f"after (clean video {x['e_clean_after']:.4f}); relearnt at {x['relit_frames']}, "
                         f"{x['lost']} lost.")
    if isinstance(result.get("franck_absent"), dict) and "skipped" in result["franck_absent"]:
        lines.append(f"franck.mp4: skipped ({result['franck_absent']['skipped']}).")
    return "\n".join(lines)
