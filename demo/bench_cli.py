"""`python -m demo bench [--out DIR] [--quick] [--only S,...] [--quiet]`: every measurement of the project in
one go, written to DIR/bench.json and DIR/bench.md beside the paper's figures (Tables I-II, Sec. VII-VIII).

Each section is a module demo/benchmarks/<name>.py with `run(quick) -> dict` and `markdown(result) -> str`;
a module that does not exist yet is reported "not built", one that raises has its error recorded, and the
other sections still run. A section whose run takes `progress` gets one (demo.benchmarks.progress:
progress(done, total) after each of its steps), which moves its bar on stderr, with an ETA; --quiet: no bars.
"""
from __future__ import annotations

import datetime
import importlib
import inspect
import json
import math
import os
import platform
import sys
import time
import traceback

from common.cli import ArgumentParser, InputError

SECTIONS = ("foundation", "landmarks", "protocol", "tracker", "transport", "loopback", "codecs", "baseline",
            "scaling", "world")
PACKAGE = "demo.benchmarks"
DEFAULT_OUT = "bench-out"


# ---- the machine --------------------------------------------------------------------------------
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2 ** 20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _version(module: str) -> str | None:
    try:
        return str(getattr(importlib.import_module(module), "__version__", "unknown"))
    except Exception:
        return None


def _gl_renderer() -> str:
    try:
        from common.renderer import context
        info = context().info
        return f"{info.get('GL_RENDERER', '?')} (OpenGL {info.get('GL_VERSION', '?')})"
    except Exception as exc:      # RendererError without EGL: say so, the other figures still stand
        return f"unavailable: {' '.join(str(exc).split())[:200]}"


def machine() -> dict:
    """What the figures were measured on."""
    return {"cpu": _cpu_model(), "cores": os.cpu_count(), "memory_gib": _memory_gib(),
            "platform": platform.platform(), "python": platform.python_version(),
            "numpy": _version("numpy"), "opencv": _version("cv2"), "moderngl": _version("moderngl"),
            "av": _version("av"), "gl_renderer": _gl_renderer()}


def speed_reference_ms(runs: int = 9) -> float:
    """This machine's speed at the moment, for comparing figures measured at different times on a shared
    host (a virtual machine's speed drifts by tens of percent over a day): the median time of a fixed
    single-threaded workload (sorting 200 000 floats, then 300 000 interpreted additions), in ms; lower is
    faster."""
    import numpy as np
    data = np.random.default_rng(0).random(200_000)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        np.sort(data)
        total = 0
        for i in range(300_000):
            total += i
        times.append((time.perf_counter() - t) * 1e3)
    return float(sorted(times)[len(times) // 2])


# ---- JSON hygiene -------------------------------------------------------------------------------
def clean(value, path: str = "", nonfinite: list | None = None):
    """A JSON-safe copy: numpy scalars and arrays to Python, tuples to lists, non-finite floats to None
    (their paths appended to `nonfinite`), other objects to their str()."""
    import numpy as np
    if isinstance(value, dict):
        return {str(k): clean(v, f"{path}.{k}" if path else str(k), nonfinite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v, f"{path}[{i}]", nonfinite) for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return clean(value.tolist(), path, nonfinite)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isfinite(v):
            return v
        if nonfinite is not None:
            nonfinite.append(path)
        return None
    if value is None or isinstance(value, str):
        return value
    return str(value)


# ---- running the sections -----------------------------------------------------------------------
def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}"[:500] if text else type(exc).__name__


def _import(name: str, package: str = PACKAGE):
    """The section's module; None when it does not exist (yet)."""
    module = f"{package}.{name}"
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name in (module, package):
            return None
        raise


def _loopback_report(result) -> dict:
    """{clip name: loopback report} from the loopback section's result: the report itself (the embedded
    synthetic default) or a dict of reports under keys naming the input ('franck...' for franck.mp4; the
    first other one is the synthetic default). A report has psnr_db {mean, ...} and a numeric bitrate_bps
    (ARCHITECTURE.md's report keys)."""
    def is_report(d):
        return (isinstance(d, dict) and isinstance(d.get("psnr_db"), dict) and "mean" in d["psnr_db"]
                and isinstance(d.get("bitrate_bps"), (int, float)) and not isinstance(d.get("bitrate_bps"), bool))

    if not isinstance(result, dict):
        return {}
    if is_report(result):
        return {"synthetic": result}
    out = {}
    for key, value in result.items():
        if is_report(value):
            clip = "franck" if "franck" in str(key).lower() else "synthetic"
            out.setdefault(clip, value)
    return out


def _codec_inputs(results: dict) -> dict:
    """Our figures for the codec comparison from the loopback (face PSNR; the coded stream: parameters, texture and
    scene refreshes, the one-time messages over 60 s); {} when the loopback did not run, so codecs measures its
    own."""
    from demo.benchmarks.codecs import AMORTISE_S
    ours = {}
    for clip, report in _loopback_report(results.get("loopback")).items():
        try:
            psnr = float(report["psnr_db"]["mean"])
            setup = (report.get("texture_bytes", 0) + report.get("scene_bytes", 0)        # the one-time pictures
                     + report.get("appearance_bytes", 0))                              # and appearance models
            bps = float(report["bitrate_bps"]) + 8.0 * float(setup) / AMORTISE_S
            refreshes_bps = float(report.get("refresh_bitrate_bps", 0.0))   # the texture and scene refreshes
            if isinstance(report.get("coded_stream_bps"), (int, float)):   # all of it, the setup over 60 s
                bps = float(report["coded_stream_bps"])
        except (KeyError, TypeError, ValueError):
            continue
        if math.isfinite(psnr) and math.isfinite(bps) and bps > 0:
            entry = {"psnr_db": psnr, "bitrate_bps": bps, "parameters_bps": float(report["bitrate_bps"]),
                     "refreshes_bps": refreshes_bps, "setup_bytes": int(report.get("setup_bytes", 0)),
                     "texture_bytes": int(report.get("texture_bytes", 0)),
                     "scene_bytes": int(report.get("scene_bytes", 0)),
                     "appearance_bytes": int(report.get("appearance_bytes", 0)),
                     "source": "demo loopback (face PSNR, bitrate; SSIM from the codec bench's own estimate)"}
            if isinstance(report.get("ssim"), (int, float)) and math.isfinite(report["ssim"]):
                entry["ssim"] = float(report["ssim"])
                entry["source"] = "demo loopback (face PSNR and SSIM, coded parameters + texture)"
            frame = report.get("frame_psnr_db", {})
            if isinstance(frame, dict) and isinstance(frame.get("mean"), (int, float)):
                entry["frame_psnr_db"] = float(frame["mean"])            # the whole picture (issue 16)
                entry["frame_ssim"] = float(report.get("frame_ssim", math.nan))
            if isinstance(report.get("socket_bitrate_amortised_bps"), (int, float)):
                # counted at the socket, the setup (texture, scene) over 60 s like each codec's key frame
                entry["socket_bitrate_bps"] = float(report["socket_bitrate_amortised_bps"])
                entry["socket_source"] = "demo loopback: every byte on the connection in steady state + the setup over 60 s"
            elif isinstance(report.get("socket_bitrate_steady_bps"), (int, float)):
                entry["socket_bitrate_bps"] = float(report["socket_bitrate_steady_bps"])   # counted at the socket
            ours[clip] = entry
    return {"ours": ours} if ours else {}


def takes_progress(run) -> bool:
    """Whether a section's `run` accepts a `progress` argument (by name, or through **kwargs)."""
    try:
        parameters = inspect.signature(run).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "progress" or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


class SectionBar:
    """One section's tqdm bar on stderr, `label` in front, moved by the section's progress(done, total);
    the ETA is the remaining steps at the section's mean rate so far. A section that reports no steps keeps
    a bar without a total until it is done."""

    def __init__(self, label: str):
        from tqdm import tqdm
        tqdm.monitor_interval = 0      # no monitor thread
        self.t = tqdm(total=None, desc=label, unit="step", file=sys.stderr, dynamic_ncols=True, leave=False,
                      smoothing=0)

    def __call__(self, done: int, total: int) -> None:
        if (total or None) != self.t.total:
            self.t.total = total or None
        if done <= self.t.n or done >= (total or 0):    # nothing new, or the last step: drawn whatever the interval
            self.t.n = done
            self.t.refresh()
        else:
            self.t.update(done - self.t.n)

    def close(self) -> None:
        self.t.close()


def run_section(name: str, quick: bool, results: dict, package: str = PACKAGE, progress=None) -> dict:
    """Run one section; its bench.json entry: status ok / not built / error, wall time, result or error.
    A successful result is also put in `results` (later sections read earlier ones: codecs the loopback).
    `progress(done, total)` goes to the section's run when it takes one (takes_progress)."""
    t0 = time.perf_counter()
    entry: dict = {}
    try:
        module = _import(name, package)
        if module is None:
            entry = {"status": "not built", "reason": f"{package}.{name} does not exist yet"}
        else:
            kwargs = _codec_inputs(results) if name == "codecs" else {}
            if progress is not None and takes_progress(module.run):
                kwargs["progress"] = progress
            result = module.run(quick, **kwargs)
            if not isinstance(result, dict):
                raise TypeError(f"{name}.run returned {type(result).__name__}, not a dict")
            entry = {"status": "ok", "result": result}
            results[name] = result
    except KeyboardInterrupt:
        raise
    except BaseException as exc:          # any failure of one section (SystemExit included) is recorded
        entry = {"status": "error", "error": _one_line(exc),
                 "traceback": traceback.format_exc(limit=-4).splitlines()[-12:]}
    entry["wall_s"] = time.perf_counter() - t0
    return entry


def section_markdown(name: str, entry: dict, package: str = PACKAGE) -> str:
    if entry["status"] == "not built":
        return f"### {name}\n\nnot built ({entry['reason']})."
    if entry["status"] == "error":
        return f"### {name}\n\nerror: `{entry['error']}`"
    try:
        text = _import(name, package).markdown(entry["result"])
    except Exception as exc:
        text = f"### {name}\n\n(markdown failed: `{_one_line(exc)}`; the figures are in bench.json)"
    if entry.get("nonfinite"):
        text += f"\n\nNon-finite values (null in bench.json): {', '.join(entry['nonfinite'][:10])}"
    return text


def write_outputs(out: str, doc: dict) -> None:
    with open(os.path.join(out, "bench.json"), "w") as fh:
        json.dump(doc, fh, indent=1, allow_nan=False)
        fh.write("\n")
    m = doc["machine"]
    lines = ["# Benchmarks", "",
             f"Date: {doc['date']}{' (quick run)' if doc['quick'] else ''}. Machine: {m['cpu']}, {m['cores']} cores, "
             f"{m['memory_gib']} GiB; Python {m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']}, "
             f"moderngl {m['moderngl']}, PyAV {m['av']}; GL: {m['gl_renderer']}.", "",
             _speed_line(doc.get("speed_reference_ms") or {}), "",
             "| section | status | wall s |", "|---|---|---|"]
    for name, entry in doc["sections"].items():
        status = entry["status"] if entry["status"] != "error" else f"error: {entry['error'][:80]}"
        lines.append(f"| {name} | {status} | {entry['wall_s']:.1f} |")
    lines.append("")
    for name, entry in doc["sections"].items():
        lines += [section_markdown(name, entry), ""]
    with open(os.path.join(out, "bench.md"), "w") as fh:
        fh.write("\n".join(lines))


def _speed_line(ref: dict) -> str:
    start, end = ref.get("start"), ref.get("end")
    text = f"Machine speed reference (`speed_reference_ms`, lower is faster): {start:.1f} ms at the start" \
        if isinstance(start, (int, float)) else "Machine speed reference: not measured"
    if isinstance(end, (int, float)):
        text += f", {end:.1f} ms at the end"
    return text + " (a fixed single-threaded workload, to compare runs made at different hours)."


def _check_writable(out: str) -> None:
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".bench-write-test")
        with open(probe, "w") as fh:
            fh.write("")
        os.remove(probe)
    except OSError as exc:
        raise InputError(f"cannot write to --out {out}: {exc.strerror or exc}") from None


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="python -m demo bench",
                       description="Measure everything (tracker, protocol, transport, loopback, codecs, "
                                   "baseline, scaling, world) and write DIR/bench.json and DIR/bench.md.")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output folder (default {DEFAULT_OUT}/)")
    p.add_argument("--quick", action="store_true", help="the reduced set CI runs (about 2 minutes)")
    p.add_argument("--only", metavar="SECTION[,SECTION]",
                   help=f"run only these sections, of: {', '.join(SECTIONS)}")
    p.add_argument("--strict", action="store_true", help="exit status 1 when a section raised an error")
    p.add_argument("--quiet", action="store_true", help="no progress bars or per-section lines on stderr")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    sections = SECTIONS
    if args.only:
        wanted = [s.strip() for s in args.only.split(",") if s.strip()]
        unknown = [s for s in wanted if s not in SECTIONS]
        if unknown or not wanted:
            raise InputError(f"--only: unknown section {', '.join(unknown) or '(none given)'}; "
                             f"choose from {', '.join(SECTIONS)}")
        sections = tuple(s for s in SECTIONS if s in wanted)
    _check_writable(args.out)
    doc = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "quick": bool(args.quick),
           "machine": machine(), "sections": {}, "wall_s": 0.0,
           "speed_reference_ms": {"start": speed_reference_ms(), "end": None}}
    results: dict = {}
    t0 = time.perf_counter()
    for k, name in enumerate(sections, 1):
        label = f"bench [{k}/{len(sections)}] {name}"
        bar = None if args.quiet else SectionBar(label)
        try:
            entry = run_section(name, args.quick, results, progress=bar)
        finally:
            if bar is not None:
                bar.close()
        nonfinite: list = []
        entry = clean(entry, name, nonfinite)
        if nonfinite:
            entry["nonfinite"] = nonfinite
        doc["sections"][name] = entry
        doc["wall_s"] = time.perf_counter() - t0
        doc["speed_reference_ms"]["end"] = speed_reference_ms() if k == len(sections) else None
        detail = {"ok": "done", "not built": "not built"}.get(entry["status"], f"error: {entry.get('error')}")
        if not args.quiet:
            sys.stderr.write(f"{label}: {detail} ({entry['wall_s']:.1f} s)\n")
        write_outputs(args.out, doc)          # after every section: an interrupted run keeps what it had
    errors = [n for n, e in doc["sections"].items() if e["status"] == "error"]
    sys.stderr.write(f"bench: {len(sections)} sections in {doc['wall_s']:.0f} s"
                     + (f", errors in {', '.join(errors)}" if errors else "")
                     + f"; wrote {os.path.join(args.out, 'bench.json')} and bench.md\n")
    return 1 if errors and args.strict else 0
