"""The README's Zenoh security recipe (docs/zenoh/) as test material: a certificate authority and leaf certificates
made by its make-pki.sh, and its example configs written out with real paths and ports in place of the
placeholders (PKI_DIR, 127.0.0.1:7447), so the tests exercise the very files the README ships."""
import shutil
import subprocess
from pathlib import Path

from child_process import REPO

DOCS = REPO / "docs" / "zenoh"
PKI_SCRIPT = DOCS / "make-pki.sh"
PKI_DIR = "PKI_DIR"              # the examples' placeholder for the folder make-pki.sh wrote
ENDPOINT = "127.0.0.1:7447"      # the examples' placeholder address


def example_configs() -> list[Path]:
    """Every example config the recipe ships."""
    return sorted(DOCS.glob("*.json5"))


def why_no_pki() -> str | None:
    """Why make-pki.sh cannot run here (None when it can)."""
    for tool in ("sh", "openssl"):
        if shutil.which(tool) is None:
            return f"needs `{tool}`"
    return None


def make_pki(folder: Path, san: str | None = None) -> Path:
    """Run make-pki.sh into `folder` (CA, decoder and encoder certificates); returns the folder."""
    r = subprocess.run(["sh", str(PKI_SCRIPT), str(folder), *([san] if san else [])], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    return folder


def write_example(name: str, out: Path, pki: Path, port: int | None = None, edits=()) -> Path:
    """docs/zenoh/NAME written to `out`: first each (old, new) of `edits` (e.g. another password), then
    PKI_DIR -> `pki` and the placeholder endpoint -> 127.0.0.1:`port`. A text that is not in the file is an
    AssertionError (the example changed under the test)."""
    text = (DOCS / name).read_text()
    pairs = [*edits, (PKI_DIR, str(pki))] + ([(ENDPOINT, f"127.0.0.1:{port}")] if port is not None else [])
    for old, new in pairs:
        assert old in text, f"{old!r} not in {name}"
        text = text.replace(old, new)
    out.write_text(text)
    return out
