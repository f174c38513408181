"""The Candide-3 wireframe face model: `.wfm` loader and the shape of Eq. (2) and (5).

Paper Sec. IV and IV.A-B (Ahlberg 2001, Candide-3). The model file shipped in `common/data/` is the
official Candide-3.1.6 by J. Ahlberg, Image Coding Group, Linkoping University, unchanged; the one thing this
project adds to its mesh, the triangles that close the mouth opening (`MOUTH_TRIANGLES`), is defined here.
"""
from __future__ import annotations

import functools
import hashlib
import os
import re
from dataclasses import dataclass, field

import numpy as np

MODEL_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "candide3.wfm")

FAPU_TAGS = ("MNS", "MW", "ENS", "ES", "IRISD")
# The eyeballs: the corners of the two pupil squares, 67/68/71/72 in the face's left eye (model x > 0) and
# 69/70/73/74 in its right; every triangle that uses one of them lies inside an eye opening (file faces
# 156-183: the squares and the ring from them to the lid contour).
EYEBALL_VERTICES = tuple(range(67, 75))
# The inner lip contour, image left to right: upper 89-82-87-81-88 and lower 89-84-40-83-88 (the corners 89
# and 88 shared). Each upper vertex coincides with the lower one below it (82/84, 87/40, 81/83) while the
# mouth is closed: two of the 11 coinciding vertex pairs of the model, kept apart so the mouth can open.
INNER_LIP_UPPER = (89, 82, 87, 81, 88)
INNER_LIP_LOWER = (89, 84, 40, 83, 88)
# Candide-3 leaves a hole between the inner lip contours, so a drawn face shows the background (black) where
# the mouth opens, and the tracker never sees the pixels between the lips (paper Sec. IX). These six triangles
# (an addition of this project, not part of J. Ahlberg's file) span that hole: each holds one upper/lower
# pair above (82/84, 87/40, 81/83) and a neighbour on the contour, so all six have zero area while the mouth
# is closed and none turns over while each lower inner-lip vertex stays below its upper partner (a fold-free
# mouth, `common.landmark_fit.fold_free`). Wound like most of the file's faces (clockwise in x right, y up).
MOUTH_TRIANGLES = ((89, 82, 84), (82, 87, 84), (84, 87, 40), (40, 87, 83), (87, 81, 83), (81, 88, 83))
N_CANDIDE3_VERTICES = 113           # the vertex numbering the constants above belong to

_SECTION = re.compile(r"#\s*(VERTEX LIST|FACE LIST|ANIMATION UNITS LIST|SHAPE UNITS LIST|GLOBAL MOTION)")


class ModelError(ValueError):
    """The model file is missing or does not follow the `.wfm` layout."""


def unit_name(comment: str) -> str:
    """Contract name of a unit from its `.wfm` comment: lower-cased, without its `AUVn`/`FAP n` tag and the
    parenthesised AU numbers, every run of other characters turned into `_` (`# AUV11 Jaw drop (AU26/27)`
    -> `jaw_drop`, `# Eyes, width` -> `eyes_width`)."""
    name = re.sub(r"\(.*?\)", "", comment.lstrip("#").strip())
    name = re.sub(r"^(AUV\d+|FAP\s*\d+)\s*", "", name.strip())
    return re.sub(r"[^a-z0-9]+", "_", name.strip().lower()).strip("_")


@dataclass(frozen=True)
class Unit:
    """One animation or shape unit: a displacement per vertex (113, 3), accumulated over its lines."""

    name: str
    comment: str
    displacement: np.ndarray
    fapu: str | None = None      # MPEG-4 FAP unit tag of a FAP unit (MNS, MW, ENS, ES, IRISD), else None
    fap_number: int | None = None  # MPEG-4 FAP number of a FAP unit, else None
    auv_number: int | None = None  # Candide AUV number of an action unit vector, else None


@dataclass(frozen=True, eq=False)
class Candide:
    """The Candide-3 model: standard shape s-bar, triangles, animation modes A and shape modes S (Eq. 2).

    `triangles` is the mesh as the project draws and warps it: the file's 184 faces (`file_triangles`) and
    then `MOUTH_TRIANGLES`. `interior` flags the triangles inside the head's openings (the eyeballs' and the
    mouth's), which the standard texture space layers behind the skin (common.texture_space)."""

    vertices: np.ndarray              # (113, 3) standard shape s-bar in model units
    triangles: np.ndarray             # (190, 3) vertex indices: the file's 184, then the mouth's 6
    animation_units: tuple[Unit, ...]  # the 65 columns of A: 11 AUVs then 54 MPEG-4 FAP units
    shape_units: tuple[Unit, ...]      # the 14 columns of S
    global_motion: np.ndarray         # (3, 3) rotation, scale, translation rows of the file
    checksum: str                     # sha256 of the file bytes, the model id sent in `info`
    version: str = "Candide-3.1.6"
    file_triangle_count: int | None = None   # leading rows of `triangles` that are the file's (None: all)
    interior: np.ndarray = field(default=None, init=False, repr=False)   # (T,) bool, set from `triangles`
    _au_index: dict = field(default=None, repr=False)
    _su_index: dict = field(default=None, repr=False)

    def __post_init__(self):
        if self.file_triangle_count is None:
            object.__setattr__(self, "file_triangle_count", len(self.triangles))
        tri = np.asarray(self.triangles)
        interior = np.isin(tri, EYEBALL_VERTICES).any(1) | np.isin(tri, INNER_LIP_UPPER + INNER_LIP_LOWER).all(1)
        object.__setattr__(self, "interior", interior)
        object.__setattr__(self, "_au_index", {u.name: i for i, u in enumerate(self.animation_units)})
        object.__setattr__(self, "_su_index", {u.name: i for i, u in enumerate(self.shape_units)})
        object.__setattr__(self, "_au_modes", np.stack([u.displacement for u in self.animation_units]))
        object.__setattr__(self, "_su_modes", np.stack([u.displacement for u in self.shape_units]))
        for a in (self.vertices, self.triangles, self.interior, self._au_modes, self._su_modes):
            a.setflags(write=False)

    # ---- names -------------------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def file_triangles(self) -> np.ndarray:
        """The `.wfm` file's own faces (184 for Candide-3.1.6), without the project's mouth triangles."""
        return self.triangles[:self.file_triangle_count]

    @property
    def au_names(self) -> list[str]:
        return [u.name for u in self.animation_units]

    @property
    def su_names(self) -> list[str]:
        return [u.name for u in self.shape_units]

    def au(self, name: str) -> Unit:
        try:
            return self.animation_units[self._au_index[name]]
        except KeyError:
            raise KeyError(f"no animation unit {name!r} in {self.version}") from None

    def su(self, name: str) -> Unit:
        try:
            return self.shape_units[self._su_index[name]]
        except KeyError:
            raise KeyError(f"no shape unit {name!r} in {self.version}") from None

    def au_modes(self, names) -> np.ndarray:
        """Columns of A for `names`, as an (n, 113, 3) array."""
        return self._au_modes[[self._au_index[n] for n in names]] if len(names) else np.zeros((0, 113, 3))

    def su_modes(self, names) -> np.ndarray:
        """Columns of S for `names`, as an (n, 113, 3) array."""
        return self._su_modes[[self._su_index[n] for n in names]] if len(names) else np.zeros((0, 113, 3))

    # ---- geometry ----------------------------------------------------------------------------------
    def shape(self, au_names=(), alpha=(), su_names=(), sigma=()) -> np.ndarray:
        """Eq. (2): s0 = s-bar + S sigma + A alpha, as (113, 3) model coordinates."""
        s = self.vertices.copy()
        if len(su_names):
            s += np.tensordot(np.asarray(sigma, float), self.su_modes(su_names), axes=1)
        if len(au_names):
            s += np.tensordot(np.asarray(alpha, float), self.au_modes(au_names), axes=1)
        return s

    def used_vertices(self) -> np.ndarray:
        """Indices of the vertices that belong to at least one triangle (4, 35-39, 41-43 do not)."""
        return np.unique(self.triangles)

    # ---- MPEG-4 -----------------------------------------------------------------------------------
    @functools.cached_property
    def fapu(self) -> dict[str, float]:
        """MPEG-4 FAP units of the neutral model in model units: 1/1024 of the feature distances of
        ISO/IEC 14496-2 (ES0 pupils 3.5-3.6, ENS0 eyes to nose 9.15, MNS0 nose 9.15 to mouth 2.2, MW0 lip
        corners 8.3-8.4, IRISD0 upper to lower eyelid); the angle unit AU is 1e-5 rad."""
        v = self.vertices
        # pupil centres (ffp 3.5, 3.6): the mean of each eyeball's four vertices, the ones FAP 23/24 move
        left_eye = v[self._fap_vertices(23)].mean(0)
        right_eye = v[self._fap_vertices(24)].mean(0)
        es = abs(left_eye[0] - right_eye[0])
        nose = v[6]                       # ffp 9.15, the bottom middle of the nose
        ens = abs(0.5 * (left_eye[1] + right_eye[1]) - nose[1])
        mns = abs(nose[1] - v[self._fap_vertices(4)][0, 1])  # ffp 2.2, the vertex FAP 4 moves
        mw = abs(v[31, 0] - v[64, 0])      # outer lip corners, ffp 8.3 and 8.4
        # IRISD: upper to lower eyelid of the neutral eye (the vertices FAP 19 and FAP 21 move first)
        irisd = abs(v[self._fap_vertices(19)[0], 1] - v[self._fap_vertices(21)[0], 1])
        return {"ES": es / 1024, "ENS": ens / 1024, "MNS": mns / 1024, "MW": mw / 1024,
                "IRISD": irisd / 1024, "AU": 1e-5}

    def _fap_vertices(self, number: int) -> np.ndarray:
        for u in self.animation_units:
            if u.fap_number == number:
                return np.flatnonzero(np.abs(u.displacement).sum(1) > 0)
        raise KeyError(f"no FAP {number} in {self.version}")


def _parse_units(lines: list[str], start: int, n_vertices: int, kind: str) -> tuple[Unit, ...]:
    """Read `count` units after the section header at `start`: comment line(s), then a vertex count, then
    that many `index dx dy dz` lines. Displacements of repeated vertex lines accumulate."""
    j = start + 1
    while not lines[j].strip():
        j += 1
    count = int(lines[j].split()[0])
    j += 1
    units = []
    while len(units) < count:
        if j >= len(lines):
            raise ModelError(f"{kind}: file ends after {len(units)} of {count} units")
        line = lines[j].strip()
        if not line.startswith("#") or len(line) < 2:
            j += 1
            continue
        comment = line.lstrip("#").strip()
        fapu = None
        k = j + 1
        while k < len(lines) and (not lines[k].strip() or lines[k].strip().startswith("#")):
            tag = lines[k].strip().lstrip("#").strip()
            if tag in FAPU_TAGS:
                fapu = tag
            k += 1
        n = int(lines[k].split()[0])
        disp = np.zeros((n_vertices, 3))
        for q in range(n):
            parts = lines[k + 1 + q].split()
            disp[int(parts[0])] += [float(x) for x in parts[1:4]]  # accumulate, never overwrite
        fap = re.match(r"FAP\s*(\d+)", comment)
        auv = re.match(r"AUV(\d+)", comment)
        units.append(Unit(unit_name(comment), comment, disp, fapu,
                          int(fap.group(1)) if fap else None, int(auv.group(1)) if auv else None))
        j = k + 1 + n
    return tuple(units)


def load_candide(path: str | os.PathLike | None = None) -> Candide:
    """Parse a Candide-3 `.wfm` file (every section: vertices, faces, animation units with their FAPU
    tags, shape units, global motion). Raises ModelError with the reason when it cannot."""
    path = os.fspath(path or MODEL_PATH)
    try:
        raw = open(path, "rb").read()
    except OSError as e:
        raise ModelError(f"cannot read model file {path}: {e.strerror}") from None
    lines = raw.decode("latin-1").splitlines()
    sections = {}
    for i, line in enumerate(lines):
        m = _SECTION.match(line)
        if m:
            sections[m.group(1)] = i
    missing = {"VERTEX LIST", "FACE LIST", "ANIMATION UNITS LIST", "SHAPE UNITS LIST"} - sections.keys()
    if missing:
        raise ModelError(f"{path} is not a .wfm file: no {', '.join(sorted(missing))} section")
    try:
        def block(name):
            j = sections[name] + 1
            while not lines[j].strip():
                j += 1
            n = int(lines[j].split()[0])
            return [lines[j + 1 + k].split() for k in range(n)]

        vertices = np.array(block("VERTEX LIST"), float)
        faces = np.array(block("FACE LIST"), np.int32).reshape(-1, 3)
        aus = _parse_units(lines, sections["ANIMATION UNITS LIST"], len(vertices), "animation units")
        sus = _parse_units(lines, sections["SHAPE UNITS LIST"], len(vertices), "shape units")
        if "GLOBAL MOTION" in sections:
            j = sections["GLOBAL MOTION"] + 1
            rows = [ln.split() for ln in lines[j:j + 4] if ln.strip()][:3]
            global_motion = np.array(rows, float)
        else:
            global_motion = np.array([[0, 0, 0], [1, 1, 1], [0, 0, 0]], float)
    except (ValueError, IndexError) as e:
        raise ModelError(f"{path}: malformed .wfm ({e})") from None
    version = next((ln.lstrip("#").strip() for ln in lines[:3] if "Candide" in ln), "Candide-3")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ModelError(f"{path}: a face names a vertex outside 0..{len(vertices) - 1}")
    # the mouth triangles belong to Candide-3's vertex numbering: added to a file that has it
    added = np.array(MOUTH_TRIANGLES, np.int32) if len(vertices) == N_CANDIDE3_VERTICES else np.zeros((0, 3), np.int32)
    return Candide(vertices, np.vstack([faces, added]), aus, sus, global_motion, hashlib.sha256(raw).hexdigest(),
                   version, len(faces))


@functools.lru_cache(maxsize=4)
def _cached(path: str) -> Candide:
    return load_candide(path)


def default_model() -> Candide:
    """The shipped Candide-3.1.6 model, parsed once per process."""
    return _cached(MODEL_PATH)
