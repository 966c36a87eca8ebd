"""Real whole frames transformed with their truth: turned, resampled, recoloured, re-encoded, cut.

The seven development frames (``../shared/realdata/canberra``, the images extracted by
``../shared/tools/realframes.py``) are one scan each of their archive. An archive next
door scans the same film another way: turned on the scanner, at another resolution,
in colour or 16 bit, as TIFF or PNG, as the negative, cut at the scanner's edge or on
a wider bed. Each :class:`Variant` here is such a transform, applied to the decoded
frame, with the mark labels moved *exactly* as the pixels move (pixel-centre
convention: the centre of the top-left pixel at ``(0, 0)``), so the stage's answer on
the variant has a known truth.

* turns by quarters (``numpy.rot90``): exact. Where the camera file does not say where
  the data strip is, a layout the turn maps onto itself (four corner marks, four
  mid-side marks) cannot tell the turn: the answer must carry the ids *of where the
  marks sit on the screen* (``screen`` ids), nominal with a warning. With
  ``data_strip`` told (the ``+strip`` variants: the side the original scan shows it on),
  it may carry the film's ids with the turn (``film`` ids), or the screen ids with the
  warning that the nominal orientation was assumed;
* resampling to another pixel size (OpenCV's area average down, bicubic up): a pixel
  centre ``c`` goes to ``(c + 0.5) s - 0.5`` per axis, ``s`` the ratio of the sizes
  (OpenCV's own mapping); the resolution tag is written right, or left out;
* a print lying askew (a turn by a few degrees, ``cv2.warpAffine`` about the centre,
  pixel centres at integers): the labels by the same matrix;
* crops and margins: a shift;
* colour, bit depth, polarity, JPEG quality, noise and blur: the labels do not move.

:func:`make_variant` writes the variant file (cached under a folder keyed by
:data:`VERSION`) and returns a :class:`Made` with the camera file and the expected
marks; :func:`judge` compares a stage-1 answer with it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["VERSION", "Variant", "VARIANTS", "Made", "Judged", "frame_stems", "load_frame", "make_variant",
           "judge", "variants_for", "LABELS_DIR", "FRAMES_DIR"]

VERSION = "realvariants-1"
LABELS_DIR = Path(os.environ.get("RADTRI_REALDATA", Path(__file__).resolve().parents[3] / "shared" / "realdata")) \
    / "canberra"
FRAMES_DIR = Path(os.environ.get("RADTRI_REALFRAMES", "/tmp/radtri-realframes")) / "canberra"

# Where each frame shows its data strip, as read off the frame (the label files' 'what'):
# the side of the photo frame as the original scan is read (screen side = photo side).
DATA_STRIP_SIDE = {"08320661": "left", "0ae1abdc": "right", "0b4cb981": "right", "0b50b18e": "bottom",
                   "0cec8b13": "right", "0fe0563c": "left", "5bdd5cf4": "right"}
BED_DN = 236.0                   # a scanner bed's white (the 0ae1abdc frame's: 230-240)
CUT_SKEW_DEG = 1.0               # a print askew by this much: one corner mark lower than the other
CUT_KEEP_MM = 2.0                # the next mark keeps this much picture below it


@dataclass(frozen=True)
class Variant:
    """One transform of a real frame.

    ``kind`` names the transform, ``value`` its size (degrees, um, quality, sigma...),
    ``fmt`` the file written (``jpg``, ``png``, ``tif``), ``tag`` whether the file's
    resolution tag is written, ``strip`` whether the camera file says where the data
    strip is; ``keeps_resolution``: the pixels keep their size (the 0.3 px bound),
    else 0.5 px.
    """

    name: str
    kind: str
    value: float = 0.0
    fmt: str = "png"
    tag: bool = True
    strip: bool = False

    @property
    def keeps_resolution(self) -> bool:
        return self.kind != "resample"


VARIANTS = (
    Variant("turn90", "turn", 1), Variant("turn180", "turn", 2), Variant("turn270", "turn", 3),
    Variant("strip", "turn", 0, strip=True), Variant("turn90+strip", "turn", 1, strip=True),
    Variant("turn180+strip", "turn", 2, strip=True), Variant("turn270+strip", "turn", 3, strip=True),
    Variant("85um", "resample", 85.0, "jpg"), Variant("100um", "resample", 100.0, "jpg"),
    Variant("127um", "resample", 127.0, "jpg"), Variant("100um-notag", "resample", 100.0, "jpg", tag=False),
    Variant("127um-notag", "resample", 127.0, "jpg", tag=False),
    Variant("notag", "copy", 0, "png", tag=False),
    Variant("cast", "cast", 0, "jpg"), Variant("sepia", "sepia", 0, "jpg"), Variant("rgba", "rgba", 0, "png"),
    Variant("grey-png", "grey", 0, "png"), Variant("tiff16", "tiff16", 0, "tif"),
    Variant("tiff16-gamma", "tiff16gamma", 0, "tif"), Variant("tiff16-rgb", "tiff16rgb", 0, "tif"),
    Variant("jpeg-q20", "jpeg", 20, "jpg"), Variant("negative", "negative", 0, "png"),
    Variant("negative16", "negative16", 0, "tif"),
    Variant("skew1", "skew", 1.0), Variant("skew2", "skew", 2.0), Variant("skew5", "skew", 5.0),
    Variant("skew-8", "skew", -8.0), Variant("cut-half", "skewcut", 0.0),
    Variant("cut-off", "skewcut", 1.0),
    Variant("margin30", "margin", 30.0), Variant("noise6", "noise", 6.0), Variant("blur1", "blur", 1.0),
    Variant("noise4+blur0.7", "noiseblur", 0.7),
)
BY_NAME = {v.name: v for v in VARIANTS}


@dataclass
class Made:
    """A variant written, with its truth.

    ``marks``: the expected ``{id: (col, row)}`` under the ids the answer must carry
    (``screen`` ids: where the marks sit on this scan); ``film_marks``: under the film's
    ids (the original scan's), where a told data strip may re-identify them;
    ``turn_k``: quarter turns counter-clockwise applied; ``cut``: ids of marks cut off
    the scan (they must not be ``ok``, and the scan then ``unverified`` naming them);
    ``unlabelled``: ids the labels leave out (not visible on the print);
    ``scale``: the new pixel's size over the original's (per axis).
    """

    stem: str
    variant: Variant
    path: Path
    camera: dict
    marks: dict
    film_marks: dict
    turn_k: int = 0
    cut: tuple = ()
    unlabelled: tuple = ()
    scale: tuple = (1.0, 1.0)
    note: str = ""

    @property
    def tolerance_px(self) -> float:
        return 0.3 if self.variant.keeps_resolution else 0.5


def frame_stems() -> list[str]:
    """The development frames whose labels and image are both present."""
    if not LABELS_DIR.is_dir():
        return []
    out = []
    for p in sorted(LABELS_DIR.glob("*.json")):
        label = json.loads(p.read_text())
        if (FRAMES_DIR / label["frame"]).is_file():
            out.append(p.stem)
    return out


def load_frame(stem: str) -> tuple[dict, np.ndarray, tuple[float, float]]:
    """``(label, RGB uint8 image, the file's pixel size in um)`` of a development frame."""
    import cv2

    from pipeline.scan import open_scan

    label = json.loads((LABELS_DIR / f"{stem}.json").read_text())
    path = FRAMES_DIR / label["frame"]
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"{path}: cannot be read")
    tag = open_scan(path).file_pixel_size_um
    um = tag[0] if tag is not None else (127.0, 127.0)
    return label, np.ascontiguousarray(img[:, :, ::-1]), um


def variants_for(stem: str, native_um: float) -> list[Variant]:
    """The variants that make sense for a frame: resampling only to a pixel size at least
    10 % away from its own (within 63-130 um)."""
    out = []
    for v in VARIANTS:
        if v.kind == "resample" and abs(v.value / native_um - 1) < 0.1:
            continue
        out.append(v)
    return out


# ------------------------------------------------------------------ the layout's ids under a turn
def _turned_ids(camera: dict, k: int) -> dict:
    """``{id: id of the place the turn by k quarters counter-clockwise puts it}``."""
    ids = list(camera["fiducials_mm"])
    xy = np.array([camera["fiducials_mm"][i] for i in ids], float)
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k % 4]
    turned = xy @ np.array([[c, -s], [s, c]], float).T
    out = {}
    for i, p in zip(ids, turned):
        d = np.abs(xy - p).max(axis=1)
        j = int(d.argmin())
        if d[j] > 1.0:
            raise ValueError(f"the layout is not symmetric under a turn by {90 * k} degrees")
        out[i] = ids[j]
    return out


# ------------------------------------------------------------------ pixel transforms
def _rot90(img: np.ndarray, pts: np.ndarray, k: int):
    """``numpy.rot90`` (counter-clockwise on the screen) of the image and of points (col, row)."""
    out = np.ascontiguousarray(np.rot90(img, k))
    p = np.asarray(pts, float).copy()
    h, w = img.shape[:2]
    for _ in range(k % 4):
        p = np.column_stack([p[:, 1], (w - 1) - p[:, 0]])
        h, w = w, h
    return out, p


def _resample(img: np.ndarray, pts: np.ndarray, factor: float):
    """The image with pixels ``factor`` times as large (fewer pixels for factor > 1)."""
    import cv2

    h, w = img.shape[:2]
    nw, nh = int(round(w / factor)), int(round(h / factor))
    interp = cv2.INTER_AREA if factor > 1 else cv2.INTER_CUBIC
    out = cv2.resize(img, (nw, nh), interpolation=interp)
    s = np.array([nw / w, nh / h])
    return out, (np.asarray(pts, float) + 0.5) * s - 0.5, (1 / s[0], 1 / s[1])


def _skew(img: np.ndarray, pts: np.ndarray, deg: float):
    """The image turned by ``deg`` counter-clockwise on the screen about its centre, on a
    canvas large enough to hold it all (the corners on the scanner bed's white)."""
    import cv2

    h, w = img.shape[:2]
    a = math.radians(deg)
    nw = int(math.ceil(w * abs(math.cos(a)) + h * abs(math.sin(a))))
    nh = int(math.ceil(w * abs(math.sin(a)) + h * abs(math.cos(a))))
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), deg, 1.0)
    M[0, 2] += (nw - w) / 2
    M[1, 2] += (nh - h) / 2
    out = cv2.warpAffine(img, M, (nw, nh), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(BED_DN,) * 3)
    p = np.asarray(pts, float)
    return out, p @ M[:, :2].T + M[:, 2]


def _grey(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)


def _write(path: Path, img: np.ndarray, fmt: str, dpi: tuple | None, quality: int = 92) -> None:
    """The image written as ``fmt`` with the resolution tag ``dpi`` (None: no tag)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    if fmt == "tif":
        import tifffile

        kw = {} if dpi is None else dict(resolution=(float(dpi[0]), float(dpi[1])), resolutionunit="INCH")
        tifffile.imwrite(tmp, img, photometric="rgb" if img.ndim == 3 else "minisblack", **kw)
    else:
        from PIL import Image

        im = Image.fromarray(img)
        kw = {} if dpi is None else dict(dpi=(float(dpi[0]), float(dpi[1])))
        if fmt == "jpg":
            im.save(tmp, format="JPEG", quality=quality, **kw)
        else:
            im.save(tmp, format="PNG", compress_level=1, **kw)
    os.replace(tmp, path)


# ------------------------------------------------------------------ one variant
def make_variant(stem: str, variant: Variant | str, cache: Path | None = None, frame=None) -> Made:
    """Write ``variant`` of the development frame ``stem`` (once, cached) and return it with
    its truth. ``frame``: :func:`load_frame`'s result when the caller has it."""
    v = BY_NAME[variant] if isinstance(variant, str) else variant
    cache = Path(cache or os.environ.get("RADTRI_TEST_CACHE", "/tmp/radtri-cache")) / VERSION / stem
    path = cache / f"{v.name}.{v.fmt}"
    meta = path.with_suffix(path.suffix + ".json")
    if path.is_file() and meta.is_file():
        d = json.loads(meta.read_text())
        return Made(stem, v, path, d["camera"], {k: tuple(p) for k, p in d["marks"].items()},
                    {k: tuple(p) for k, p in d["film_marks"].items()}, d["turn_k"], tuple(d["cut"]),
                    tuple(d["unlabelled"]), tuple(d["scale"]), d["note"])
    label, img, native_um = frame if frame is not None else load_frame(stem)
    camera = dict(label["camera"])
    ids = list(label["marks"])
    pts = np.array([label["marks"][i] for i in ids], float)
    unlabelled = tuple(i for i in camera["fiducials_mm"] if i not in label["marks"])
    dpi = (25.4e3 / native_um[0], 25.4e3 / native_um[1])
    scale, turn_k, cut, note, quality = (1.0, 1.0), 0, (), "", 92
    rng = np.random.default_rng(int(stem[:8], 16) % 2 ** 32)
    screen_of = {i: i for i in camera["fiducials_mm"]}
    if v.kind == "turn":
        turn_k = int(v.value) % 4
        img, pts = _rot90(img, pts, turn_k)
        dpi = dpi if turn_k % 2 == 0 else dpi[::-1]
        screen_of = _turned_ids(camera, turn_k)
        if v.strip:
            camera["data_strip"] = DATA_STRIP_SIDE[stem]
    elif v.kind == "resample":
        factor = v.value / float(np.mean(native_um))
        img, pts, scale = _resample(img, pts, factor)
        dpi = (dpi[0] / scale[0], dpi[1] / scale[1])
        note = f"{native_um[0]:.1f} -> {v.value:.0f} um"
    elif v.kind == "skew":
        img, pts = _skew(img, pts, v.value)
    elif v.kind == "skewcut":
        # the scan's bottom edge through the lowest mark (cut-half), or v.value mm above its
        # centre (cut-off), the next lowest keeping CUT_KEEP_MM of picture below it: where the
        # lowest mark is not alone (corner marks), the print lies CUT_SKEW_DEG askew first
        px_per_mm = 1e3 / float(np.mean(native_um))
        order = np.argsort(pts[:, 1])
        deg = 0.0
        if pts[order[-2], 1] > pts[order[-1], 1] - (v.value + CUT_KEEP_MM) * px_per_mm:
            # turned so that the lower of the two goes further down (counter-clockwise raises the right)
            deg = -CUT_SKEW_DEG if pts[order[-1], 0] > pts[order[-2], 0] else CUT_SKEW_DEG
            img, pts = _skew(img, pts, deg)
            order = np.argsort(pts[:, 1])
        low = int(order[-1])
        edge = int(math.floor(pts[low, 1] - v.value * px_per_mm)) + 1
        if pts[order[-2], 1] > edge - CUT_KEEP_MM * px_per_mm:
            raise ValueError(f"{stem}: no crop cuts one mark alone")
        img = img[:edge]
        cut = (ids[low],)
        note = (f"skewed {deg:g} deg, " if deg else "") + f"bottom edge {edge - 0.5 - pts[low, 1]:+.1f} px from mark {ids[low]}"
        scale = (1.0, 1.0)
        pts = np.delete(pts, low, axis=0)
        ids = [i for j, i in enumerate(ids) if j != low]
    elif v.kind == "margin":
        pad = int(round(v.value * 1e3 / float(np.mean(native_um))))
        h, w = img.shape[:2]
        bed = np.clip(rng.normal(BED_DN, 2.0, (h + 2 * pad, w + 2 * pad, 1)), 0, 255).astype(np.uint8)
        out = np.repeat(bed, 3, axis=2)
        out[pad:pad + h, pad:pad + w] = img
        img, pts = out, pts + pad
    elif v.kind == "cast":
        img = np.clip(img.astype(np.float32) * np.array([1.05, 0.88, 0.62], np.float32) + [10, 4, 0], 0, 255)
        img = img.astype(np.uint8)
    elif v.kind == "sepia":
        g = _grey(img)[:, :, None] / 255.0
        img = np.clip(255 * g * np.array([1.0, 0.83, 0.60]) + np.array([18, 10, 0]) * (1 - g), 0, 255).astype(np.uint8)
    elif v.kind == "rgba":
        alpha = np.full(img.shape[:2] + (1,), 255, np.uint8)
        img = np.concatenate([img, alpha], axis=2)
    elif v.kind == "grey":
        img = np.clip(np.round(_grey(img)), 0, 255).astype(np.uint8)
    elif v.kind == "tiff16":
        img = (np.clip(np.round(_grey(img)), 0, 255).astype(np.uint16) * 257)
    elif v.kind == "tiff16gamma":
        g = _grey(img) / 255.0
        img = np.round(3000 + 58000 * g ** 0.7).astype(np.uint16)
    elif v.kind == "tiff16rgb":
        img = img.astype(np.uint16) * 257
    elif v.kind == "jpeg":
        quality = int(v.value)
    elif v.kind == "negative":
        img = 255 - img
    elif v.kind == "negative16":
        img = (65535 - np.clip(np.round(_grey(img)), 0, 255).astype(np.uint16) * 257).astype(np.uint16)
    elif v.kind in ("noise", "blur", "noiseblur"):
        import cv2

        f = img.astype(np.float32)
        sigma_blur = v.value if v.kind in ("blur", "noiseblur") else 0.0
        sigma_noise = v.value if v.kind == "noise" else (4.0 if v.kind == "noiseblur" else 0.0)
        if sigma_blur:
            f = cv2.GaussianBlur(f, (0, 0), sigma_blur)
        if sigma_noise:
            f = f + rng.normal(0.0, sigma_noise, f.shape[:2] + (1,)).astype(np.float32)
        img = np.clip(np.round(f), 0, 255).astype(np.uint8)
    elif v.kind != "copy":
        raise ValueError(f"unknown variant kind {v.kind!r}")
    film = {i: (float(p[0]), float(p[1])) for i, p in zip(ids, pts)}
    marks = {screen_of[i]: p for i, p in film.items()}
    unlabelled = tuple(screen_of[i] for i in unlabelled)
    cut = tuple(screen_of[i] for i in cut)
    _write(path, img, v.fmt, dpi if v.tag else None, quality)
    meta.write_text(json.dumps(dict(camera=camera, marks=marks, film_marks=film, turn_k=turn_k, cut=cut,
                                    unlabelled=unlabelled, scale=scale, note=note)))
    return Made(stem, v, path, camera, marks, film, turn_k, cut, unlabelled, scale, note)


# ------------------------------------------------------------------ judging an answer
@dataclass
class Judged:
    """A stage-1 answer against a variant's truth.

    ``ids``: which ids the answer carries (``screen``, ``film`` or ``-`` where it failed);
    ``found``/``labelled``; ``worst_px``: the largest error of a labelled mark found
    (inf where one was not found); ``problems``: what breaks the rules (empty: it holds).
    """

    verdict: str
    ids: str
    found: int
    labelled: int
    worst_px: float
    problems: list = field(default_factory=list)
    reason: str = ""


def _errors(io, marks: dict) -> dict:
    got = {m.id: m for m in io.marks}
    out = {}
    for fid, (c, r) in marks.items():
        m = got.get(fid)
        out[fid] = math.hypot(m.col_px - c, m.row_px - r) if m is not None and m.status == "ok" else math.inf
    return out


def judge(made: Made, io, error: str | None = None) -> Judged:
    """The rules a variant's answer must keep: never ``failed``; every labelled mark within
    the tolerance (0.3 px at the original resolution, 0.5 px resampled); never ``ok`` with a
    mark more than 1 px off; a mark cut off not ``ok``, the scan then ``unverified`` naming
    it; a turn the scan cannot tell read nominal with a warning, never with ids it guessed."""
    n = len(made.marks)
    if io is None:
        # a refusal is allowed only where no redundant fit remains (fewer than 3 marks on the scan)
        problems = [] if n < 3 else [f"failed: {error}"]
        return Judged("failed", "-", 0, n, math.inf, problems, error or "")
    problems = []
    screen = _errors(io, made.marks)
    film = _errors(io, made.film_marks)
    warned = any("nominal orientation assumed" in w for w in io.warnings)
    turned_right = made.turn_k and io.turn_deg % 360 == 90 * made.turn_k
    if made.turn_k and made.camera.get("data_strip") and turned_right and max(film.values()) < max(screen.values()):
        ids, errs = "film", film
    else:
        ids, errs = "screen", screen
        if io.turn_deg % 360:
            problems.append(f"turn_deg {io.turn_deg:g} but the ids are the screen's")
        if made.turn_k and not warned:
            problems.append("read nominal without the warning that the nominal orientation was assumed")
    worst = max(errs.values()) if errs else 0.0
    found = sum(math.isfinite(e) for e in errs.values())
    if worst > made.tolerance_px:
        bad = {k: round(e, 3) for k, e in errs.items() if e > made.tolerance_px}
        problems.append(f"marks off by more than {made.tolerance_px} px: {bad}")
    if io.status == "ok":
        if worst > 1.0:
            problems.append("ok with a mark more than 1 px off")
        if made.cut:
            problems.append(f"ok with mark(s) {', '.join(made.cut)} cut off")
    got = {m.id: m for m in io.marks}
    for fid in made.cut:
        m = got.get(fid)
        if m is not None and m.status == "ok":
            problems.append(f"mark {fid} (cut off the scan) reported ok at ({m.col_px:.1f}, {m.row_px:.1f})")
        elif not any(f"mark {fid}" in d for d in io.doubts):
            problems.append(f"mark {fid} cut off but not named in the doubts")
    for fid in made.unlabelled:
        m = got.get(fid)
        if m is not None and m.status != "ok" and not any(f"mark {fid}" in d for d in io.doubts):
            problems.append(f"mark {fid} (not labelled) missing but not named in the doubts")
    return Judged(io.status, ids, found, n, worst, problems)
