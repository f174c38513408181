"""The loopback pair: a decoder process and an encoder process over Zenoh on 127.0.0.1, watched by a stats
monitor for the progress bar (the whole of Fig. 1 on one machine: encoder, channel, decoder).

The decoder listens on a free port and the encoder connects to it through a counting LinkRelay (Zenoh's TCP link,
or its UDP link; impaired when asked: `PairOptions.link`, `.impairment`); the monitor (this process) listens on a
second free port the encoder also connects to, so it sees the encoder's reports. Children run in
their own session and get SIGTERM if this process dies; `run_pair` ends whatever still runs when it returns.

CPUs (`cpu_plan`): with two or more CPUs the encoder's frame loop (its main thread: capture, tracking,
coding, analysis-by-synthesis) gets one CPU to itself; the encoder's Zenoh threads, the decoder and the
monitor share the others, as the two ends would run on two machines. Left to the scheduler, the frame loop
wakes for each frame on whichever CPU the decoder or an I/O thread has just used and finds its caches
colder; `--no-pin` leaves the placement to the scheduler.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.cli import InputError
from demo.link_relay import Impairment, LinkRelay, free_port
from protocol.keys import SessionKeys
from protocol.messages import (FramesMessage, InfoMessage, MessageKind, ProtocolError, StatsMessage,
                               decode_message)
from protocol.parameter_coder import ParameterDecoder
from protocol.session import build_config, free_tcp_endpoint, open_session

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]


# The children are started through this trampoline: on Linux it asks for SIGTERM when its parent (this
# process) dies, however it dies, then execs the real command (the request survives exec). No preexec_fn:
# this process may already run threads (Zenoh, the GL driver) and fork + Python code do not mix with them.
TRAMPOLINE = """
import os, signal, sys
try:
    import ctypes
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
except Exception:
    pass
if os.getppid() != int(os.environ.pop("MBVP_LOOPBACK_PARENT", os.getppid())):
    sys.exit(1)                                  # the parent died before the request: do not run at all
cpus = os.environ.pop("MBVP_LOOPBACK_CPUS", "")
if cpus:
    os.sched_setaffinity(0, {int(c) for c in cpus.split(",")})   # before any thread; it survives exec
os.execv(sys.executable, [sys.executable] + sys.argv[1:])
"""


class Interrupted(Exception):
    """The run was stopped (Ctrl-C, SIGTERM) before the encoder's session started: nothing to measure."""


class Child:
    """One child process, its output (stdout and stderr together) in a log file."""

    def __init__(self, name: str, args: list[str], log: Path, cpus=None):
        self.name, self.log = name, Path(log)
        self._fh = open(self.log, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1", MBVP_LOOPBACK_PARENT=str(os.getpid()))
        if cpus:
            env["MBVP_LOOPBACK_CPUS"] = ",".join(str(c) for c in sorted(cpus))
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):   # small products: threads only cost
            env.setdefault(var, "1")
        # own session: a Ctrl-C in the terminal reaches the loopback, which stops the encoder first
        self.p = subprocess.Popen([PY, "-c", TRAMPOLINE, *args], cwd=REPO, stdout=self._fh, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, env=env, start_new_session=True)

    def text(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def last_line(self) -> str:
        lines = [ln for ln in self.text().splitlines() if ln.strip()]
        return lines[-1] if lines else f"{self.name} exited without a word"

    @property
    def returncode(self):
        return self.p.poll()

    def interrupt(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)

    def close(self, grace: float = 5.0) -> None:
        """Terminate, then kill; always reaps the process and closes the log."""
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(grace)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(grace)
        self._fh.close()


class StatsMonitor:
    """Follows the encoder's reports (a third Zenoh peer, listening on its own port): those its frames messages
    carry - decoded with the session's info (protocol.parameter_coder) - and any stats message of its own; frames
    reported so far and the latest residual PSNR, for the progress bar. Never on the encoder -> decoder path."""

    def __init__(self, session: str, endpoint: str):
        self.frames = 0
        self.psnr_db = 0.0
        self._lock = threading.Lock()
        self._keys = SessionKeys.of(session)
        self._coder: ParameterDecoder | None = None
        self._asked = 0.0
        self._z = open_session(build_config(listen=[endpoint]))
        self._subs = [self._z.declare_subscriber(self._keys.key(kind), self._on_sample)
                      for kind in (MessageKind.INFO, MessageKind.FRAMES, MessageKind.STATS)]

    def _on_sample(self, sample) -> None:
        try:
            msg = decode_message(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self._lock:
            if isinstance(msg, InfoMessage):
                if self._coder is None or self._coder.info.epoch != msg.epoch:
                    self._coder = ParameterDecoder(msg)
            elif isinstance(msg, FramesMessage):
                self._on_frames(msg)
            elif isinstance(msg, StatsMessage):
                self._on_report(msg)

    def _on_frames(self, msg: FramesMessage) -> None:
        if self._coder is None:
            if time.monotonic() - self._asked > 1.0:         # joined after the info went out: ask for it
                self._asked = time.monotonic()
                threading.Thread(target=self._ask_info, daemon=True).start()
            return
        seq = self._coder.resolve(msg, time.monotonic())
        if seq is None:
            return
        try:
            self._coder.decode(msg, seq)
        except ProtocolError:
            return
        self.frames = max(self.frames, seq + msg.count)
        if self._coder.report is not None:
            self._on_report(self._coder.report)

    def _on_report(self, msg: StatsMessage) -> None:
        self.frames = max(self.frames, msg.seq + 1)
        if msg.measured:
            self.psnr_db = float(msg.psnr_mean_db)

    def _ask_info(self) -> None:
        try:
            for reply in self._z.get(self._keys.key(MessageKind.INFO), timeout=2.0):
                if reply.ok is not None:
                    self._on_sample(reply.ok)
        except Exception:                                     # a closing session: the next frames ask again
            pass

    def snapshot(self) -> tuple[int, float]:
        with self._lock:
            return self.frames, self.psnr_db

    def close(self) -> None:
        try:
            for sub in self._subs:
                sub.undeclare()
        finally:
            self._z.close()


@dataclass
class PairFiles:
    """What the pair leaves in its work folder."""

    work: Path
    sent: Path = field(init=False)          # encoder --record (parameters, residuals, timings, bytes)
    decoded: Path = field(init=False)       # decoder --record (parameters, latency per rendered frame)
    decoder_report: Path = field(init=False)
    frames: Path = field(init=False)        # decoder --frames-raw: every rendered frame's RGB bytes, lossless
    source: Path = field(init=False)        # encoder --save-source (a camera): every sent frame's source image
    link: Path = field(init=False)          # the relay's byte counts between encoder and decoder (LinkCounts)
    encoder_log: Path = field(init=False)
    decoder_log: Path = field(init=False)
    cpus: dict | None = field(init=False, default=None)   # the cpu_plan the pair ran with (None: the scheduler's)

    def __post_init__(self):
        w = Path(self.work)
        self.sent, self.decoded, self.decoder_report = w / "sent.npz", w / "decoded.npz", w / "decoder.json"
        self.frames, self.encoder_log, self.decoder_log = w / "decoded_frames.rgb", w / "encoder.log", w / "decoder.log"
        self.source = w / "source_frames.rgb"
        self.link = w / "link.json"


@dataclass
class PairOptions:
    input: str
    init_from: str | None = None
    frames: int | None = None               # frames to send (after the enrolment)
    enrol_seconds: float | None = None
    texture_refresh: bool = False
    save_source: bool = False               # the encoder keeps the source frames it sent (a camera)
    fps: float | None = None
    timeout: float | None = None            # seconds for the whole run (None: no limit, e.g. a camera)
    extra_encoder_args: tuple = ()
    pin: bool = True                        # the encoder's frame loop on a CPU of its own (cpu_plan)
    link: str = "tcp"                       # Zenoh's link between encoder and decoder: tcp or udp
    impairment: Impairment | None = None    # what the relay does to it (demo.link_relay.parse_impairment)


def cpu_plan(pin: bool = True) -> dict[str, list[int]] | None:
    """Where the pair runs: {"encoder_frame_loop": [cpu], "encoder": [...], "decoder": [...], "monitor":
    [...]} - the encoder's frame loop alone on the first CPU this process may use (`encoder send
    --frame-cpu`), the rest of the encoder (Zenoh's threads), the decoder and the stats monitor (this
    process) on the others; None (the scheduler decides) when `pin` is off or there is a single CPU."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not pin or len(cpus) < 2:
        return None
    return {"encoder_frame_loop": cpus[:1], "encoder": cpus[1:], "decoder": cpus[1:], "monitor": cpus[1:]}


def run_pair(opts: PairOptions, work: Path, progress=None, stop: threading.Event | None = None) -> PairFiles:
    """Run decoder and encoder to the end of the input (or until `stop` is set: the encoder is interrupted
    and the decoder drains). `progress(frames_reported, psnr_db)` is called about ten times a second.
    Raises InputError with the child's own line when a child fails; children never outlive this call."""
    files = PairFiles(Path(work))
    session = f"loopback-{os.getpid()}-{int(time.time() * 1000) % 100000}"
    dec_port, mon_ep = free_port(opts.link), free_tcp_endpoint()
    dec_ep = f"{opts.link}/127.0.0.1:{dec_port}"
    stop = stop or threading.Event()
    children: list[Child] = []
    monitor = None
    relay = LinkRelay(opts.link, dec_port, opts.impairment)   # counts (and impairs) every byte between the two
    files.cpus = cpu_plan(opts.pin)
    plan = files.cpus or {}
    own_cpus = os.sched_getaffinity(0) if plan else None
    try:
        if plan:
            os.sched_setaffinity(0, plan["monitor"])      # this thread, and the monitor's threads made from it
        decoder = Child("decoder", ["-m", "decoder", "--session", session, "--listen", dec_ep, "--exit-on-end",
                                    "--report", str(files.decoder_report), "--record", str(files.decoded),
                                    "--frames-raw", str(files.frames)], files.decoder_log, plan.get("decoder"))
        children.append(decoder)
        _wait_for(decoder, "waiting for session", 60.0)
        enc_args = ["-m", "encoder", "send", opts.input, "--session", session, "--connect", relay.endpoint,
                    "--connect", mon_ep, "--wait-for-decoder", "30", "--record", str(files.sent), "--linger", "0.5"]
        if opts.init_from:
            enc_args += ["--init-from", opts.init_from]
        if opts.frames:
            enc_args += ["--frames", str(int(opts.frames))]
        if opts.enrol_seconds:
            enc_args += ["--enrol-seconds", f"{opts.enrol_seconds:g}"]
        if opts.texture_refresh:
            enc_args.append("--texture-refresh")
        if opts.save_source:
            enc_args += ["--save-source", str(files.source)]
        if opts.fps:
            enc_args += ["--fps", f"{opts.fps:g}"]
        enc_args += list(opts.extra_encoder_args)
        if plan:
            enc_args += ["--frame-cpu", str(plan["encoder_frame_loop"][0])]
        encoder = Child("encoder", enc_args, files.encoder_log, plan.get("encoder"))
        children.append(encoder)
        # the encoder's connection to the monitor is retried until it listens
        monitor = StatsMonitor(session, mon_ep)
        deadline = None if opts.timeout is None else time.monotonic() + opts.timeout
        interrupted = False
        while encoder.returncode is None:
            if stop.is_set() and not interrupted:
                encoder.interrupt()
                interrupted = True
            if deadline is not None and time.monotonic() > deadline:
                raise InputError(f"the loopback did not finish within {opts.timeout:.0f} s "
                                 f"(encoder log: {files.encoder_log})")
            if decoder.returncode not in (None, 0):
                raise InputError(f"the decoder stopped early: {decoder.last_line()}")
            # a decoder that exited 0 saw the encoder's token go after its last frame: the encoder is only
            # slow to exit (a loaded machine), so it is waited for like any other encoder
            if progress is not None:
                progress(*monitor.snapshot())
            time.sleep(0.1)
        if encoder.returncode != 0:
            raise InputError(_child_error(encoder))
        end = time.monotonic() + 30.0
        while decoder.returncode is None and time.monotonic() < end:
            time.sleep(0.05)
        if progress is not None:
            progress(*monitor.snapshot())
        if decoder.returncode is None:
            decoder.interrupt()                    # it writes its report on SIGINT too
            try:
                decoder.p.wait(10)
            except subprocess.TimeoutExpired:
                pass
        if decoder.returncode not in (0, None):
            raise InputError(_child_error(decoder))
        if interrupted and not files.sent.exists():
            raise Interrupted("stopped before the encoder's session started: nothing was sent")
        for path in (files.sent, files.decoded, files.decoder_report):
            if not path.exists():
                raise InputError(f"the loopback left no {path.name}: see {files.encoder_log} and {files.decoder_log}")
        files.link.write_text(json.dumps(relay.counts().to_dict()))
        return files
    finally:
        for child in reversed(children):
            child.close()
        relay.close()
        if monitor is not None:
            monitor.close()
        if own_cpus is not None:
            os.sched_setaffinity(0, own_cpus)


def _child_error(child: Child) -> str:
    """The child's own one-line error ('python -m encoder send: error: no face ...' -> 'encoder: no face ...'),
    or its last line and where its log is when it crashed."""
    import re
    line = child.last_line()
    m = re.match(r"python -m [\w ]+: error: (.*)$", line)
    if m:
        return f"{child.name}: {m.group(1)}"
    return f"the {child.name} failed (exit {child.returncode}): {line} (log: {child.log})"


def _wait_for(child: Child, needle: str, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if needle in child.text():
            return
        if child.returncode is not None:
            raise InputError(_child_error(child))
        time.sleep(0.05)
    raise InputError(f"the {child.name} did not start within {timeout:.0f} s (log: {child.log})")
