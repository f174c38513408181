"""Strangers on the network (issue 17): TLS, mutual TLS, and user-password authentication with access control,
all through `--zenoh-config` with the README's recipe (docs/zenoh/: make-pki.sh's CA and leaf certificates,
the example configs with real paths and ports). The decoder listens on tls/127.0.0.1, encoders connect, all
real processes: the right encoder's stream arrives whole, strangers get nothing through and nobody crashes."""
import json
import re
import subprocess
import time

import pytest
import zenoh

from child_process import REPO, ChildProcess, PY
from protocol.session import CONNECT_RETRY, FRAME_QUEUE, config_from_file, free_tcp_endpoint
from zenoh_examples import PKI_SCRIPT, example_configs, make_pki, why_no_pki, write_example

pytestmark = pytest.mark.skipif(why_no_pki() is not None, reason=str(why_no_pki()))

SESSION = "demo"                       # the examples' session (the ACL names its keys)
FRAMES, SIZE = 30, 128                 # a short synthetic clip (the first 0.2 s go to enrolment)
PASSWORD = "change-this-password"      # the password acl-encoder.json5 ships with
USERS = f"encoder:{PASSWORD}\nguest:guest-password\n"
STRANGER_WAIT = "2"                    # seconds a stranger waits for a subscriber (a TLS link is up in < 0.1 s)

OURS, THEIRS = "OURS", "THEIRS"      # the two CAs' folders (the pki fixture), as a stranger's table entry names them
# case: (the decoder's example, the right encoder's example, {stranger: (its example, whose PKI_DIR, its edits)})
STRANGERS = {
    "tls": ("tls-decoder.json5", "tls-encoder.json5", {
        "other-ca": ("tls-encoder.json5", THEIRS, []),                             # trusts another CA
    }),
    "mutual-tls": ("mtls-decoder.json5", "mtls-encoder.json5", {
        "no-certificate": ("tls-encoder.json5", OURS, []),
        "other-ca-certificate": ("mtls-encoder.json5", OURS,                       # trusts ours, shows theirs
                                 [("PKI_DIR/encoder.", f"{THEIRS}/encoder.")]),
    }),
    "access-control": ("acl-decoder.json5", "acl-encoder.json5", {
        "wrong-password": ("acl-encoder.json5", OURS, [(PASSWORD, "guessed")]),
        "guest": ("acl-encoder.json5", OURS, [('user: "encoder"', 'user: "guest"'),  # logged in, no policy
                                              (PASSWORD, "guest-password")]),
        "no-credentials": ("tls-encoder.json5", OURS, []),
    }),
}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """(ours, theirs): two certificate authorities, each with its decoder and encoder certificates; ours also
    holds the decoder's password dictionary."""
    root = tmp_path_factory.mktemp("pki")
    ours, theirs = make_pki(root / "ours"), make_pki(root / "theirs")
    (ours / "users.txt").write_text(USERS)
    return ours, theirs


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """(video, truth): a short synthetic talking head (demo.synthetic, Sec. VIII) and its parameters."""
    from demo.synth_cli import write_video
    from synthetic_material import synthetic_sequence
    frames, truth = synthetic_sequence(FRAMES, SIZE, 0)
    folder = tmp_path_factory.mktemp("clip")
    write_video(str(folder / "video.avi"), frames, truth.fps, SIZE)
    truth.save(str(folder / "truth.npz"))
    return folder / "video.avi", folder / "truth.npz"


def free_port() -> int:
    return int(free_tcp_endpoint().rsplit(":", 1)[1])


def encoder(config, clip, log, wait: str) -> ChildProcess:
    """`python -m encoder send` tracking the clip (initialised from its truth) through `config`."""
    video, truth = clip
    return ChildProcess(["-m", "encoder", "send", str(video), "--session", SESSION, "--zenoh-config", str(config),
                         "--init-from", str(truth), "--enrol-seconds", "0.2", "--wait-for-decoder", wait], log)


def sent_frames(proc: ChildProcess) -> int:
    """The frame count of the encoder's closing summary ('sent N frames in ...')."""
    found = re.findall(r"sent (\d+) frames", proc.text())
    assert found, proc.text()
    return int(found[-1])


def encoder_among_strangers(tmp_path, clip, pki, case: str) -> tuple[dict, int]:
    """STRANGERS[case]: a decoder listening through its example; the right encoder and the strangers all run
    their clip against it at the same time. Returns (the decoder's report, frames the encoder sent), after
    checking that every process exited 0 and that the decoder followed one session, the right encoder's."""
    ours, theirs = pki
    port = free_port()
    decoder_example, encoder_example, strangers = STRANGERS[case]
    report = tmp_path / "decoder.json"
    procs = []
    try:
        dec = ChildProcess(["-m", "decoder", "--session", SESSION, "--zenoh-config",
                            str(write_example(decoder_example, tmp_path / "decoder.json5", ours, port)),
                            "--report", str(report)], tmp_path / "decoder.log")
        procs.append(dec)
        dec.wait_for("waiting for session", 30)
        right = encoder(write_example(encoder_example, tmp_path / "encoder.json5", ours, port), clip,
                        tmp_path / "encoder.log", "20")
        procs.append(right)
        others = {}
        for name, (example, whose, edits) in strangers.items():
            edits = [(old, new.replace(THEIRS, str(theirs))) for old, new in edits]
            config = write_example(example, tmp_path / f"{name}.json5", {OURS: ours, THEIRS: theirs}[whose], port,
                                   edits)
            others[name] = encoder(config, clip, tmp_path / f"{name}.log", STRANGER_WAIT)
            procs.append(others[name])
        for name, proc in others.items():
            assert proc.wait(90) == 0, (name, proc.text())
            assert sent_frames(proc) > 0, (name, proc.text())      # it ran its clip to the end, to nobody
        assert right.wait(90) == 0, right.text()
        dec.wait_for("the encoder left", 15)
        dec.p.terminate()                                             # the report is written on SIGTERM
        assert dec.wait(30) == 0, dec.text()
        epoch = re.search(r"epoch ([0-9a-f]{8})", right.text()).group(1)
        assert dec.text().count("following encoder epoch") == 1 and f"epoch {epoch}" in dec.text(), dec.text()
        return json.loads(report.read_text()), sent_frames(right)
    finally:
        for p in procs:
            p.close()


# ------------------------------------------------------------------------------------------------- the recipe

def test_every_example_config_parses_with_real_paths_and_names_existing_files(pki, tmp_path):
    ours, _ = pki
    names = [p.name for p in example_configs()]
    assert names == ["acl-decoder.json5", "acl-encoder.json5", "mtls-decoder.json5", "mtls-encoder.json5",
                     "tls-decoder.json5", "tls-encoder.json5"]
    readme = (REPO / "README.md").read_text()
    for name in names:
        assert f"docs/zenoh/{name}" in readme, name
        path = write_example(name, tmp_path / name, ours, free_port())
        zenoh.Config.from_file(str(path))                   # Zenoh's own parser (unknown keys are errors)
        c = config_from_file(str(path))                     # ... and the programs' (the named files exist)
        assert json.loads(c.get_json("scouting/multicast/enabled")) is False, name
        side = "listen" if "decoder" in name else "connect"
        assert json.loads(c.get_json(f"{side}/endpoints"))[0].startswith("tls/127.0.0.1:"), name
        tls = json.loads(c.get_json("transport/link/tls"))
        assert (tls["enable_mtls"] is True) == name.startswith("mtls"), name
        if side == "connect":       # the encoders keep the programs' own retry and frame queue
            assert json.loads(c.get_json("connect/retry")) == CONNECT_RETRY, name
            assert json.loads(c.get_json("transport/link/tx/queue/size/interactive_high")) == FRAME_QUEUE, name
            assert tls["root_ca_certificate"] == f"{ours}/ca.pem", name


def test_the_readme_shows_the_openssl_commands_that_make_pki_runs():
    readme = (REPO / "README.md").read_text()
    commands = [line.strip() for line in PKI_SCRIPT.read_text().splitlines() if line.strip().startswith("openssl")]
    assert len(commands) == 3
    for command in commands:
        assert command in readme, command


def test_a_missing_or_wrong_certificate_file_is_one_line_and_exit_2(pki, tmp_path):
    ours, _ = pki
    missing = tmp_path / "nowhere"

    def program(example, pki_dir, edits=()):
        config = write_example(example, tmp_path / f"case{len(cases)}.json5", pki_dir, free_port(), edits)
        if "encoder" in example:
            return ["-m", "encoder", "send", str(tmp_path / "any.mp4"), "--session", SESSION, "--zenoh-config", config]
        return ["-m", "decoder", "--session", SESSION, "--zenoh-config", config]

    cases = []
    cases.append((program("tls-decoder.json5", missing),
                  f"bad Zenoh config file {tmp_path}/case0.json5: transport/link/tls/listen_certificate names "
                  f"{missing}/decoder.pem: No such file or directory"))
    cases.append((program("tls-encoder.json5", missing),        # a connecting peer would retry for ever, silent
                  f"root_ca_certificate names {missing}/ca.pem: No such file or directory"))
    cases.append((program("mtls-decoder.json5", ours, [("PKI_DIR/decoder.pem", "PKI_DIR/decoder.key")]),
                  f"listen_certificate names {ours}/decoder.key, which holds no PEM certificate"))
    cases.append((program("acl-decoder.json5", ours, [("PKI_DIR/users.txt", "PKI_DIR/nobody.txt")]),
                  f"dictionary_file names {ours}/nobody.txt: No such file or directory"))
    cases.append((program("tls-decoder.json5", ours, [("PKI_DIR/decoder.key", "PKI_DIR/encoder.key")]),
                  "cannot open the Zenoh session: Cannot create a new TLS listener"))   # Zenoh's own check
    for args, needle in cases:
        r = subprocess.run([PY, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], r.stderr
        assert ".rs:" not in lines[0], lines[0]             # no Rust source locations in the line


# ------------------------------------------------------------------------------------ the stream and strangers

@pytest.mark.slow
@pytest.mark.parametrize("case", list(STRANGERS))
def test_the_right_encoder_gets_its_whole_stream_through_and_no_stranger_anything(case, pki, clip, tmp_path):
    report, sent = encoder_among_strangers(tmp_path, clip, pki, case)
    assert sent > 0
    assert report["frames_received"] == sent and report["frames_lost"] == 0, report
    assert report["frames_rendered"] == sent and report["epochs"] == 1 and report["encoder_left"] == 1, report
    assert report["rejected"] == {}, report


# ------------------------------------------------------------------------------------ in one process, quicker

def delivered(listen: zenoh.Config, connect: zenoh.Config, key: str, wait: float = 2.0) -> tuple[bool, int]:
    """A peer opened with `listen` subscribes to `key`, one opened with `connect` declares a publisher there
    and, once it knows of the subscriber (or after `wait` seconds), puts 10 samples. Returns (whether the
    publisher knew of the subscriber, how many samples arrived: within a second once it knew)."""
    got = []
    with zenoh.open(listen) as dec, zenoh.open(connect) as enc:
        sub = dec.declare_subscriber(key, lambda s: got.append(s))
        pub = enc.declare_publisher(key)
        end = time.monotonic() + wait
        while not pub.matching_status.matching and time.monotonic() < end:
            time.sleep(0.02)
        matched = pub.matching_status.matching
        for i in range(10):
            pub.put(bytes([i]))
        end = time.monotonic() + (1.0 if matched else 0.1)  # on loopback they arrive within milliseconds
        while len(got) < 10 and time.monotonic() < end:
            time.sleep(0.02)
        time.sleep(0.1)                                     # and nothing more is on its way
        sub.undeclare()
        return matched, len(got)


def test_an_encoder_talks_only_to_a_decoder_certified_by_its_ca_for_the_address_it_dials(pki, tmp_path):
    ours, theirs = pki
    elsewhere = make_pki(tmp_path / "elsewhere", san="DNS:decoder.elsewhere")   # trusted, for another name
    key = f"mbvp/{SESSION}/frames"

    def pair(decoder_pki, encoder_pki, edits=()):
        port = free_port()
        return (config_from_file(str(write_example("tls-decoder.json5", tmp_path / "d.json5", decoder_pki, port))),
                config_from_file(str(write_example("tls-encoder.json5", tmp_path / "e.json5", encoder_pki, port,
                                                   edits))))

    assert delivered(*pair(ours, ours), key) == (True, 10)
    assert delivered(*pair(theirs, ours), key) == (False, 0)          # an impostor decoder
    assert delivered(*pair(elsewhere, elsewhere), key) == (False, 0)  # the SAN does not name 127.0.0.1 ...
    no_name_check = [("root_ca_certificate:", "verify_name_on_connect: false, root_ca_certificate:")]
    assert delivered(*pair(elsewhere, elsewhere, no_name_check), key) == (True, 10)   # ... and only that


def test_access_control_drops_the_encoder_users_samples_outside_its_session(pki, tmp_path):
    """The encoder user's puts reach the decoder's side on the session the ACL names, and not on another,
    although there too its publisher knows of the subscriber (the samples are sent and dropped on arrival)."""
    ours, _ = pki

    def configs():
        port = free_port()
        return (config_from_file(str(write_example("acl-decoder.json5", tmp_path / "d.json5", ours, port))),
                config_from_file(str(write_example("acl-encoder.json5", tmp_path / "e.json5", ours, port))))

    assert delivered(*configs(), f"mbvp/{SESSION}/frames") == (True, 10)
    assert delivered(*configs(), "mbvp/other/frames") == (True, 0)
