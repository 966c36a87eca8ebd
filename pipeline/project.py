"""The scan folder and the results folder (OpenSfM's ``DataSet``).

Everything that touches a path goes through this module: reading and validating
the inputs of a project folder (``camera.json``, the scans, ``control.csv``,
``measurements.csv``, an ``--order`` file), atomic writes into the results folder,
and the per-stage cache that makes a rerun do only what changed.

Input is untrusted. Only plain files directly inside the scan folder are read: a
scan name in ``measurements.csv`` or in an order file that points anywhere else
(``../x.tif``, an absolute path, a symbolic link leading out of the folder) is
refused with a message naming the file and the line. Problems that concern one
row or one scan are collected as :class:`Problem` items, so the batch goes on with
the rest; problems that leave nothing to do (no readable certificate, no scans)
raise :class:`ProjectError`.

Hand measurements
-----------------
A row of ``measurements.csv`` without ``sigma_px`` gets
:data:`DEFAULT_MEASUREMENT_SIGMA_PX` = 0.5 px. Why: a target pointed with the mouse
at 1:1 zoom is quantised to whole pixels, a uniform error of 1/sqrt(12) = 0.29 px
per coordinate, and identifying the centre of a target or a natural point on film
adds about as much again; 0.5 px is the usual allowance for careful on-screen
pointing. Sub-pixel measurements from a tool (a centroid, a least-squares match)
are better and should carry their own ``sigma_px``.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import functools
import hashlib
import io
import json
import logging
import math
import os
import re
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from pipeline.camera import Camera, CameraError, camera_from_dict, load_camera
from pipeline.scan import SCAN_SUFFIXES
from pipeline.types import ControlPoint, GeoRaster, Observations

log = logging.getLogger("radtri")

__all__ = [
    "DEFAULT_MEASUREMENT_SIGMA_PX",
    "RESERVED_ID_PREFIXES",
    "Problem",
    "ProjectError",
    "Measurement",
    "Project",
    "load_project",
    "natural_key",
    "load_block",
    "strip_folders",
    "list_scans",
    "read_order",
    "read_control",
    "read_measurements",
    "measurements_to_observations",
    "is_project_folder",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "remove_stale_temporaries",
    "results_folder_lock",
    "Cache",
    "CacheEntryError",
    "encode_entry",
    "decode_entry",
    "scan_fingerprint",
    "import_closure",
    "modules_imported_by",
    "library_versions",
    "code_version",
    "digest",
    "read_geotiff",
    "read_geotiff_overview",
    "geotiff_size",
    "geotiff_tags",
]

DEFAULT_MEASUREMENT_SIGMA_PX = 0.5
"""Standard error (px) of a hand measurement without ``sigma_px``; see the module notes."""

RESERVED_ID_PREFIXES = ("pp:", "nadir:")
"""Point ids the pipeline makes itself (see :mod:`pipeline.types`); refused in the input."""


class ProjectError(ValueError):
    """A project folder that cannot be processed at all; the message names the file."""


@dataclass(frozen=True)
class Problem:
    """One problem of the input or of one unit of work, for the report.

    ``stage`` is ``'input'`` or a stage name; ``item`` names the file and line, the
    scan or the pair (``'measurements.csv:7'``, ``'003.tif'``, ``'002.tif-003.tif'``).
    """

    stage: str
    item: str
    reason: str

    def to_dict(self) -> dict:
        return {"stage": self.stage, "item": self.item, "reason": self.reason}

    def __str__(self) -> str:
        return f"{self.stage}: {self.item}: {self.reason}"


@dataclass(frozen=True)
class Measurement:
    """One row of ``measurements.csv``."""

    image: str
    id: str
    col_px: float
    row_px: float
    sigma_px: float
    line: int


@dataclass
class Project:
    """A validated scan folder: the certificate, the strip, control and measurements.

    ``problems`` holds every row or file that was refused (each with file and
    line); the rest of the project is usable.
    """

    scans_dir: Path
    camera: Camera
    images: tuple[str, ...]
    control: tuple[ControlPoint, ...] = ()
    measurements: tuple[Measurement, ...] = ()
    problems: list[Problem] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    strips: tuple[tuple[str, ...], ...] = ()   # a block: the images of each strip (``STRIP/SCAN``)
    flying_height_m: float | None = None       # camera.json's optional ``flying_height_m``
    strip_cameras: dict[str, Camera] = field(default_factory=dict)  # a block: strip folder -> its own camera

    def camera_of(self, name: str) -> Camera:
        """The camera of image ``name``: its strip folder's own ``camera.json`` where
        the folder holds one, else the project's (the block's top-level one)."""
        if self.strip_cameras:
            own = self.strip_cameras.get(name.split("/", 1)[0])
            if own is not None:
                return own
        return self.camera

    def cameras(self) -> list[tuple[Camera, tuple[str, ...]]]:
        """Each camera of the project with the images it applies to, in image order
        (one entry for a strip or a one-camera block)."""
        out: dict[int, tuple[Camera, list[str]]] = {}
        for name in self.images:
            cam = self.camera_of(name)
            out.setdefault(id(cam), (cam, []))[1].append(name)
        return [(cam, tuple(names)) for cam, names in out.values()] or [(self.camera, ())]

    @property
    def is_block(self) -> bool:
        """A block of several strips (``radtri run --block``)."""
        return len(self.strips) > 1

    def strip_of(self, name: str) -> int:
        """Index of the strip that holds image ``name`` (0 for a strip project)."""
        return next((k for k, s in enumerate(self.strips) if name in s), 0)

    def scan_path(self, name: str) -> Path:
        """Path of scan ``name``; only names of the validated strip are accepted."""
        if name not in self.images:
            raise ProjectError(f"{name!r}: not a scan of {self.scans_dir}")
        return self.scans_dir / name

    def control_by_id(self) -> dict[str, ControlPoint]:
        return {c.id: c for c in self.control}


# ------------------------------------------------------------------ names and paths
def natural_key(name: str) -> list:
    """Sort key that orders ``2.tif`` before ``10.tif`` (digits compare as numbers)."""
    return [(0, int(t), t) if t.isdigit() else (1, 0, t.lower())
            for t in re.split(r"(\d+)", name) if t]


def _inside(folder: Path, name: str) -> str | None:
    """Why ``name`` is not a plain file name inside ``folder``, or None when it is."""
    if not name or name in (".", ".."):
        return "empty name"
    if "/" in name or "\\" in name or name.startswith("~") or "\x00" in name:
        return "refused: a path, not a file name inside the scan folder"
    target = (folder / name).resolve()
    if target.parent != folder.resolve():
        return "refused: points outside the scan folder"
    return None


def list_scans(scans_dir: Path) -> tuple[list[str], list[Problem]]:
    """Scan files of the folder in natural order; links leading out are refused."""
    names, problems = [], []
    for p in scans_dir.iterdir():
        if p.suffix.lower() not in SCAN_SUFFIXES or p.name.startswith("."):
            continue
        why = _inside(scans_dir, p.name)
        if why is None and not p.is_file():
            why = "not a regular file"
        if why:
            problems.append(Problem("input", p.name, why))
        else:
            names.append(p.name)
    return sorted(names, key=natural_key), problems


def read_order(path: Path, scans_dir: Path, available: Iterable[str]) -> tuple[list[str], list[Problem]]:
    """Strip order from an order file: one scan name a line, ``#`` comments allowed.

    Names must be scans of the folder; others are refused with file and line.
    """
    available = set(available)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProjectError(f"{path}: cannot be read ({exc})") from None
    order, problems, seen = [], [], set()
    for n, raw in enumerate(text.splitlines(), start=1):
        name = raw.split("#", 1)[0].strip()
        if not name:
            continue
        where = f"{Path(path).name}:{n}"
        why = _inside(scans_dir, name)
        if why is None and name not in available:
            why = f"is no scan in {scans_dir.name}/"
        elif why is None and name in seen:
            why = "is listed twice"
        if why:
            problems.append(Problem("input", where, f"{name!r} {why}"))
            continue
        seen.add(name)
        order.append(name)
    return order, problems


def _float(text: str, what: str, where: str, problems: list[Problem], allow_empty=False):
    s = (text or "").strip()
    if not s:
        if allow_empty:
            return None
        problems.append(Problem("input", where, f"{what} is empty"))
        return math.nan
    try:
        v = float(s)
    except ValueError:
        problems.append(Problem("input", where, f"{what} is not a number: {s!r}"))
        return math.nan
    if not math.isfinite(v):
        problems.append(Problem("input", where, f"{what} is not a finite number: {s!r}"))
        return math.nan
    return v


def _csv_rows(path: Path, want: list[str], optional: list[str] = ()):
    """Rows of a CSV file as (line number, dict); checks the header."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProjectError(f"{path}: cannot be read ({exc})") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise ProjectError(f"{path}: empty (the header {','.join(want)} is required)") from None
    if header[:len(want)] != want:
        raise ProjectError(f"{path}:1: header {','.join(header)!r} must start with {','.join(want)}")
    rows = []
    for row in reader:
        if not any(c.strip() for c in row):
            continue
        rows.append((reader.line_num, dict(zip(header, row)), len(row) - len(header)))
    return rows


def read_control(path: Path) -> tuple[list[ControlPoint], list[Problem]]:
    """Read ``control.csv`` (``id,X,Y,Z,role``; ``Z`` may be empty).

    A row with a bad number or role is refused with file and line; an id given
    twice is refused in every row that gives it (which of them is right cannot be
    known), and the rest is used.
    """
    points, lines, problems = [], {}, []
    for line, row, extra in _csv_rows(path, ["id", "X", "Y", "Z", "role"]):
        where = f"{path.name}:{line}"
        before = len(problems)
        pid = (row.get("id") or "").strip()
        if not pid:
            problems.append(Problem("input", where, "id is empty"))
        elif pid.startswith(RESERVED_ID_PREFIXES):
            problems.append(Problem("input", where, f"id {pid!r} uses a reserved prefix "
                                                    f"({', '.join(RESERVED_ID_PREFIXES)})"))
        X = _float(row.get("X"), "X", where, problems)
        Y = _float(row.get("Y"), "Y", where, problems)
        Z = _float(row.get("Z"), "Z", where, problems, allow_empty=True)
        role = (row.get("role") or "").strip().lower()
        if role not in ("control", "check"):
            problems.append(Problem("input", where, f"role must be 'control' or 'check', got {role!r}"))
        if len(problems) > before:
            continue
        lines.setdefault(pid, []).append(line)
        points.append(ControlPoint(pid, X, Y, Z, role))
    dup = {pid for pid, ls in lines.items() if len(ls) > 1}
    for pid in sorted(dup):
        problems.append(Problem("input", f"{path.name}:{','.join(map(str, lines[pid]))}",
                                f"id {pid!r} given {len(lines[pid])} times; all its rows refused"))
    return [p for p in points if p.id not in dup], problems


def read_measurements(path: Path, scans_dir: Path, images: Iterable[str]) -> tuple[list[Measurement], list[Problem]]:
    """Read ``measurements.csv`` (``image,id,col,row[,sigma_px]``).

    ``image`` must name a scan of the folder (a path such as ``../x.tif`` is
    refused); the same point measured twice in one scan is refused in both rows.
    A row without ``sigma_px`` gets :data:`DEFAULT_MEASUREMENT_SIGMA_PX`.
    """
    images = set(images)
    out, problems, lines = [], [], {}
    for line, row, extra in _csv_rows(path, ["image", "id", "col", "row"]):
        where = f"{path.name}:{line}"
        before = len(problems)
        image = (row.get("image") or "").strip()
        # a validated image (a block's ``STRIP/SCAN`` included) needs no path check
        why = None if image in images else _inside(scans_dir, image)
        if why is None and image not in images:
            why = "is no scan of the folder"
        if why:
            problems.append(Problem("input", where, f"image {image!r} {why}"))
        pid = (row.get("id") or "").strip()
        if not pid:
            problems.append(Problem("input", where, "id is empty"))
        elif pid.startswith(RESERVED_ID_PREFIXES):
            problems.append(Problem("input", where, f"id {pid!r} uses a reserved prefix"))
        col = _float(row.get("col"), "col", where, problems)
        rw = _float(row.get("row"), "row", where, problems)
        sigma = _float(row.get("sigma_px"), "sigma_px", where, problems, allow_empty=True)
        if sigma is None:
            sigma = DEFAULT_MEASUREMENT_SIGMA_PX
        elif math.isfinite(sigma) and sigma <= 0:
            problems.append(Problem("input", where, f"sigma_px must be positive, got {sigma}"))
        if len(problems) > before:
            continue
        lines.setdefault((image, pid), []).append(line)
        out.append(Measurement(image, pid, col, rw, sigma, line))
    dup = {k for k, ls in lines.items() if len(ls) > 1}
    for k in sorted(dup):
        problems.append(Problem("input", f"{path.name}:{','.join(map(str, lines[k]))}",
                                f"point {k[1]!r} measured {len(lines[k])} times in {k[0]!r}; "
                                "all these rows refused"))
    return [m for m in out if (m.image, m.id) not in dup], problems


def measurements_to_observations(measurements: Iterable[Measurement],
                                 images: tuple[str, ...]) -> Observations:
    """The measurements in the scans of ``images`` as :class:`Observations`."""
    index = {n: i for i, n in enumerate(images)}
    ms = [m for m in measurements if m.image in index]
    sig2 = np.array([m.sigma_px ** 2 for m in ms], dtype=float)
    cov = np.zeros((len(ms), 2, 2))
    cov[:, 0, 0] = sig2
    cov[:, 1, 1] = sig2
    return Observations(
        images=tuple(images),
        point_id=np.array([m.id for m in ms], dtype=object).astype(str) if ms else np.zeros(0, dtype="<U1"),
        image_index=np.array([index[m.image] for m in ms], dtype=int),
        px=np.array([[m.col_px, m.row_px] for m in ms], dtype=float).reshape(-1, 2),
        cov_px=cov)


def is_project_folder(path: Path) -> bool:
    return (Path(path) / "camera.json").is_file()


def load_project(scans_dir: str | Path, order_file: str | Path | None = None,
                 min_scans: int = 2) -> Project:
    """Read and validate a scan folder.

    Raises
    ------
    ProjectError
        When the folder, its certificate or its scans leave nothing to process.
        (A :class:`~pipeline.camera.CameraError` is turned into a ProjectError
        carrying its message, which names every wrong field.)
    """
    scans_dir = Path(scans_dir)
    if not scans_dir.is_dir():
        raise ProjectError(f"{scans_dir}: no such folder")
    try:
        camera, height_m = _read_camera(scans_dir / "camera.json")
    except CameraError as exc:
        raise ProjectError(str(exc)) from None
    names, problems = list_scans(scans_dir)
    if camera.mark_template is not None:
        # The mark's template image named in camera.json is not a scan of the strip.
        names = [n for n in names if (scans_dir / n).resolve() != Path(camera.mark_template).resolve()]
    if order_file is not None:
        names, more = read_order(Path(order_file), scans_dir, names)
        problems += more
    if len(names) < min_scans:
        need = "a strip needs at least two" if min_scans >= 2 else "at least one is needed"
        hint = ("; it holds strip folders: run it with --block to adjust them as one block"
                if not names and len(strip_folders(scans_dir)) >= 2 else "")
        raise ProjectError(f"{scans_dir}: {len(names)} scan(s) to process; {need} "
                           f"({', '.join(SCAN_SUFFIXES)} files){hint}")
    project = Project(scans_dir, camera, tuple(names), problems=problems, flying_height_m=height_m)
    _read_points(project, names)
    return project


def _read_camera(path: Path) -> tuple[Camera, float | None]:
    """camera.json, read once: the :class:`Camera` and the file's optional
    ``flying_height_m`` (the scale of a project without control), which is the
    project's, not the certificate's."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return load_camera(path), None      # raises, naming the file and what is wrong
    camera = camera_from_dict(data, source=str(path), base_dir=Path(path).parent)
    value = data.get("flying_height_m")
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0
    return camera, float(value) if ok else None


def _read_points(project: Project, names) -> None:
    """control.csv and measurements.csv of the project's folder, where present."""
    scans_dir = project.scans_dir
    cpath, mpath = scans_dir / "control.csv", scans_dir / "measurements.csv"
    if cpath.is_file():
        control, more = read_control(cpath)
        project.control = tuple(control)
        project.problems += more
    if mpath.is_file():
        ms, more = read_measurements(mpath, scans_dir, names)
        project.problems += more
        known = {c.id for c in project.control}
        strays = sorted({m.id for m in ms} - known)
        if strays and project.control:
            project.warnings.append(f"measurements.csv: ids not in control.csv, used as tie points: "
                                    f"{', '.join(strays[:10])}{' ...' if len(strays) > 10 else ''}")
        project.measurements = tuple(ms)


def strip_folders(block_dir: Path) -> list[Path]:
    """The strip folders of a block: sub-folders holding scans, in natural order."""
    return sorted((p for p in Path(block_dir).iterdir()
                   if p.is_dir() and not p.name.startswith(".") and list_scans(p)[0]),
                  key=lambda p: natural_key(p.name))


def load_block(block_dir: str | Path, min_scans: int = 2) -> Project:
    """Read and validate a block (the contract's "Input: a block of several strips").

    The strips are the sub-folders with scans, in natural sort order; the images
    are named ``STRIP/SCAN``. ``camera.json`` at the top is the block's camera; a
    strip folder may hold its own, which then applies to that strip's scans (a
    strip flown with another camera, or another certificate of the same type;
    ``Project.strip_cameras``, ``Project.camera_of``). Without a top-level file the
    first strip folder's camera.json that can be read is the block's (a warning
    names the strips that take it). A strip folder's camera.json that cannot be
    read is a problem of that strip, which is left out of the block (the message
    names the file and what is wrong). ``control.csv`` and ``measurements.csv``
    (``image`` = ``STRIP/SCAN``) are the block's.

    Raises
    ------
    ProjectError
        No such folder, no camera at all, an unreadable top-level camera.json,
        fewer than two strips left.
    """
    block_dir = Path(block_dir)
    if not block_dir.is_dir():
        raise ProjectError(f"{block_dir}: no such folder")
    folders = strip_folders(block_dir)
    top = block_dir / "camera.json"
    if not top.is_file() and not any((f / "camera.json").is_file() for f in folders):
        raise ProjectError(f"{block_dir}: no camera.json (at the top of the block or in a strip folder)")
    camera = height_m = None
    if top.is_file():
        try:
            camera, height_m = _read_camera(top)
        except CameraError as exc:
            raise ProjectError(str(exc)) from None
    else:   # no top-level file: the first strip folder's that can be read is the block's camera
        for f in folders:
            camera, height_m, why = _strip_camera(f, None)
            if camera is not None:
                break
    strips, problems, own_cameras, borrowed = [], [], {}, []
    for f in folders:
        names, more = list_scans(f)
        problems += [Problem(p.stage, f"{f.name}/{p.item}", p.reason) for p in more]
        if len(names) < min_scans:
            problems.append(Problem("input", f.name, f"{len(names)} scan(s): a strip needs at least {min_scans}; "
                                                     "left out of the block"))
            continue
        own, own_height_m, why = _strip_camera(f, camera)
        if why:
            problems.append(Problem("input", f.name, f"{why}; the strip is left out of the block"))
            continue
        if own is not None:
            own_cameras[f.name] = own
        elif not top.is_file():
            borrowed.append(f.name)
        names = [n for n in names if own is None or own.mark_template is None
                 or (f / n).resolve() != Path(own.mark_template).resolve()]
        strips.append(tuple(f"{f.name}/{n}" for n in names))
    if len(strips) < 2:
        left_out = "; ".join(f"{q.item}: {q.reason}" for q in problems if q.item in {f.name for f in folders})
        raise ProjectError(f"{block_dir}: {len(strips)} strip folder(s) with scans; a block needs at "
                           "least two (without --block a folder of strip folders is a batch of strips)"
                           + (f"; left out: {left_out}" if left_out else ""))
    images = tuple(n for s in strips for n in s)
    # a strip's file that holds the block's camera is the block's camera, not one of its own
    own_cameras = {k: c for k, c in own_cameras.items() if c is not camera and c.to_dict() != camera.to_dict()}
    project = Project(block_dir, camera, images, problems=problems, strips=tuple(strips),
                      flying_height_m=height_m, strip_cameras=own_cameras)
    if borrowed:
        project.warnings.append(f"no camera.json at the top of the block: strip(s) {', '.join(borrowed)} "
                                f"without their own take the block's camera {camera.name!r} (the first strip "
                                "folder's camera.json)")
    _read_points(project, images)
    return project


def _strip_camera(folder: Path, block_camera: Camera | None) -> tuple[Camera | None, float | None, str]:
    """A strip folder's own camera (None: it has none, the block's applies), its file's
    ``flying_height_m``, and why the strip has no usable camera ('' when it has
    one): its camera.json cannot be read (the message names the file and what is
    wrong), or there is neither that file nor a top-level one."""
    path = folder / "camera.json"
    if not path.is_file():
        return None, None, "" if block_camera is not None else (
            f"{path}: no camera.json in the strip folder nor at the top of the block")
    try:
        return (*_read_camera(path), "")
    except CameraError as exc:
        return None, None, str(exc)


# ------------------------------------------------------------------ atomic writes
_UMASK = os.umask(0o022)
os.umask(_UMASK)
def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one.

    Written to a temporary file in the same folder, flushed to disk, then
    renamed over the target (``os.replace`` is atomic within one file system).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)      # mkstemp makes 0600; results are shared like any file
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


TEMPORARY_PATTERN = re.compile(r"^\..+\.[A-Za-z0-9_]{6,}\.tmp$")
"""Names :func:`atomic_write_bytes` gives its temporary files (``.<name>.<random>.tmp``)."""


def remove_stale_temporaries(out_dir: str | Path) -> list[Path]:
    """Delete the temporary files a killed run left in ``out_dir`` (a write cut
    off before its rename); call it while holding :func:`results_folder_lock`."""
    removed = []
    for p in Path(out_dir).rglob(".*.tmp"):
        if p.is_file() and TEMPORARY_PATTERN.match(p.name):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


class results_folder_lock:
    """Exclusive use of a results folder for one run (``OUT/.radtri.lock``).

    The lock is the operating system's (``flock``), so a run killed with -9 or a
    power loss leaves no stale lock; a second run on the same folder at the same
    time is refused with a :class:`ProjectError`.
    """

    def __init__(self, out_dir: str | Path):
        self.path = Path(out_dir) / ".radtri.lock"
        self._fh = None

    def __enter__(self):
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a+")
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._fh.close()
            self._fh = None
            raise ProjectError(f"{self.path.parent}: in use by another radtri run "
                               "(one run per results folder at a time)") from None
        return self

    def __exit__(self, *exc) -> None:
        if self._fh is not None:
            self._fh.close()          # closing releases the lock
            self._fh = None


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(obj: Any) -> Any:
    """Turn numpy values, tuples, paths and dataclass-like dicts into JSON values.

    Non-finite floats become ``None`` (JSON has no NaN; a missing figure is null).
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (str, type(None))):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    return str(obj)


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    text = json.dumps(jsonable(obj), indent=1, allow_nan=False, ensure_ascii=False)
    return atomic_write_text(path, text + "\n")


# ------------------------------------------------------------------ the cache
def digest(obj: Any) -> str:
    """A stable hex digest of a JSON-able object (dict order does not matter)."""
    text = json.dumps(jsonable(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def scan_fingerprint(path: Path) -> dict:
    """What identifies a scan's content cheaply: name, size and modification time.

    A scan replaced or edited gets a new size or mtime; reading a 450 MB scan
    to hash it on every run would cost more than most stages.
    """
    st = os.stat(path)
    return {"name": path.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns}


@functools.lru_cache(maxsize=None)
def _package_dir(top: str) -> Path | None:
    import importlib.util

    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith("__init__.py"):
        return None
    return Path(spec.origin).parent


def _module_file(name: str) -> str | None:
    """The source file of module ``name`` of a package, found without importing
    it (importing a stage would load torch just to compute a key)."""
    top, *rest = name.split(".")
    base = _package_dir(top)
    if base is None or not all(part.isidentifier() for part in rest):
        return None
    for path in (base.joinpath(*rest).with_suffix(".py") if rest else None,
                 base.joinpath(*rest, "__init__.py")):
        if path is not None and path.is_file():
            return str(path)
    return None


def _imported_names(tree: ast.AST, package: str) -> set[str]:
    """Every module an AST imports (at the top or inside functions), absolute names."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node.module or "", node.level, package)
            names.add(base)
            # ``from pipeline.stages import tilt`` imports the module pipeline.stages.tilt
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


# CPython 3.11's parser is not safe to run from two threads at once (strips are
# driven by threads on a cluster): parse one source at a time.
_AST_LOCK = threading.RLock()


def modules_imported_by(source: str, package: str = "pipeline") -> tuple[str, ...]:
    """Every module the Python ``source`` imports (relative imports resolved in ``package``)."""
    with _AST_LOCK:
        return tuple(sorted(_imported_names(ast.parse(source), package)))


@functools.lru_cache(maxsize=None)
def _module_imports(name: str) -> tuple[str, ...]:
    path = _module_file(name)
    if path is None:
        return ()
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    # The imports are read from the module's bytecode: its up-to-date cache file where
    # Python wrote one (what the interpreter itself runs), else compiled here (the
    # same parser without building Python AST objects: 3x faster than ast.parse and
    # a walk, which took 0.4-0.8 s of every run's start).
    source = Path(path).read_bytes()
    code = _cached_bytecode(path)
    if code is None:
        with _AST_LOCK:
            code = compile(source, path, "exec", dont_inherit=True)
    found = _bytecode_imports(code, package)
    if found is None:                           # an import the scan does not know: parse
        with _AST_LOCK:
            found = _imported_names(ast.parse(source, filename=path), package)
    return tuple(sorted(found))


def _absolute(base: str, level: int, package: str) -> str:
    if not level:
        return base
    parts = package.split(".")
    parts = parts[:len(parts) - level + 1]
    return ".".join(parts + ([base] if base else []))


def _cached_bytecode(path: str):
    """The code object in the ``__pycache__`` file of ``path`` when that file is valid
    for the source as the import system checks it (magic number, the source's mtime
    and size; hash-based files are left out), else None."""
    import importlib.util
    import marshal

    try:
        data = Path(importlib.util.cache_from_source(path)).read_bytes()
        st = os.stat(path)
    except (OSError, NotImplementedError, ValueError):
        return None
    if (len(data) < 16 or data[:4] != importlib.util.MAGIC_NUMBER or data[4:8] != bytes(4)
            or int.from_bytes(data[8:12], "little") != (int(st.st_mtime) & 0xFFFFFFFF)
            or int.from_bytes(data[12:16], "little") != (st.st_size & 0xFFFFFFFF)):
        return None
    try:
        return marshal.loads(data[16:])
    except (EOFError, ValueError, TypeError):
        return None


def _bytecode_imports(code, package: str) -> set[str] | None:
    """The modules :func:`_imported_names` finds, from a module's code object: every
    ``IMPORT_NAME`` of every code object in it (imports inside functions included),
    with the level and from-list its two ``LOAD_CONST`` give. None where an import
    has another form (another Python's bytecode): the caller parses the source."""
    import dis

    import_name, load_const = dis.opmap["IMPORT_NAME"], dis.opmap["LOAD_CONST"]
    skip = {dis.opmap.get("CACHE", -1), dis.opmap["EXTENDED_ARG"]}
    names = set()
    codes = [code]
    while codes:
        code = codes.pop()
        codes += [c for c in code.co_consts if hasattr(c, "co_code")]
        if import_name not in code.co_code[::2]:
            continue
        ops = [(i.opcode, i.arg) for i in dis.get_instructions(code) if i.opcode not in skip]
        for k, (op, arg) in enumerate(ops):
            if op != import_name:
                continue
            if k < 2 or ops[k - 1][0] != load_const or ops[k - 2][0] != load_const:
                return None
            level, fromlist = code.co_consts[ops[k - 2][1]], code.co_consts[ops[k - 1][1]]
            if not isinstance(level, int) or not isinstance(fromlist, (tuple, type(None))):
                return None
            base = _absolute(code.co_names[arg], level, package)
            names.add(base)
            names.update(f"{base}.{a}" for a in (fromlist or ()))
    return names


def import_closure(roots: Iterable[str], prefix: str = "pipeline") -> tuple[str, ...]:
    """The project modules (names under ``prefix``) that ``roots`` import, directly
    or through each other, found by reading their source (nothing is executed).

    A package counts with each of its modules (its ``__init__`` runs on import).
    """
    todo, seen = list(roots), set()
    while todo:
        name = todo.pop()
        if name in seen or not (name == prefix or name.startswith(prefix + ".")):
            continue
        if _module_file(name) is None:          # ``from pkg import function``: not a module
            continue
        seen.add(name)
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        todo += list(_module_imports(name))
    return tuple(sorted(seen))


# The libraries whose versions shape the numbers (distribution names; the first
# one installed of each group counts).
LIBRARIES = {
    "numpy": ("numpy",),
    "scipy": ("scipy",),
    "opencv": ("opencv-contrib-python-headless", "opencv-python-headless",
               "opencv-contrib-python", "opencv-python"),
    "torch": ("torch",),
    "kornia": ("kornia",),
    "scikit-image": ("scikit-image",),
    "tifffile": ("tifffile",),
}


@functools.lru_cache(maxsize=None)
def library_versions() -> dict[str, str]:
    """Installed version of each library of :data:`LIBRARIES` (``'absent'`` if none)."""
    from importlib import metadata

    out = {}
    for lib, dists in LIBRARIES.items():
        out[lib] = "absent"
        for dist in dists:
            try:
                out[lib] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    return out


def code_version(*modules: str, extra: str = "", prefix: str = "pipeline") -> str:
    """Digest of everything code-side a cached result depends on: the source of
    the named modules and of every project module they import (their import
    closure), the versions of the numerical libraries, and ``extra`` (e.g. the
    source of the calling function). Modules that cannot be found count as absent."""
    h = hashlib.sha256()
    for name in sorted(set(modules) | set(import_closure(modules, prefix))):
        path = _module_file(name)
        h.update(name.encode() + b"\0")
        h.update(Path(path).read_bytes() if path else b"absent")
    h.update(json.dumps(library_versions(), sort_keys=True).encode())
    h.update(extra.encode())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------ cache entries
CACHE_FORMAT = "radtri-cache-2"
"""Version of the entry layout; an entry of another layout is ignored."""


class CacheEntryError(ValueError):
    """A cache entry that cannot be used (damaged, foreign, of another layout)."""


def _encode(obj: Any, arrays: dict[str, np.ndarray]) -> Any:
    """``obj`` as a JSON tree; its arrays go into ``arrays`` (saved as .npz).

    Floats stay floats (JSON text of a Python float reads back bit for bit);
    dataclasses of the project are stored by field with their class name.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, float)) and type(obj) in (int, float):
        return obj
    if isinstance(obj, (np.ndarray, np.generic)):
        arr = np.asarray(obj)
        if arr.dtype == object:
            if not all(isinstance(v, str) for v in arr.ravel()):
                raise TypeError("an object array of non-strings cannot be cached")
            arr = arr.astype(str)
        name = f"a{len(arrays)}"
        arrays[name] = arr
        return {"$array": name, "scalar": isinstance(obj, np.generic)}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        cls = type(obj)
        return {"$dataclass": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: _encode(getattr(obj, f.name), arrays)
                           for f in dataclasses.fields(obj)}}
    if isinstance(obj, tuple):
        return {"$tuple": [_encode(v, arrays) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, arrays) for v in obj]
    if isinstance(obj, dict):
        return {"$dict": [[_encode(k, arrays), _encode(v, arrays)] for k, v in obj.items()]}
    if isinstance(obj, Path):
        return {"$path": str(obj)}
    raise TypeError(f"a {type(obj).__name__} cannot be cached")


def _dataclass_type(name: str) -> type:
    """A dataclass of the project by its name; anything else is refused (an entry
    names no code to run: only field values of our own plain dataclasses)."""
    module, _, qual = name.partition(":")
    if not (module == "pipeline" or module.startswith("pipeline.")) or _module_file(module) is None:
        raise CacheEntryError(f"names a class outside the project: {name!r}")
    import importlib

    obj: Any = importlib.import_module(module)
    for part in qual.split("."):
        obj = getattr(obj, part, None)
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise CacheEntryError(f"{name!r} is no dataclass of the project")
    return obj


def _decode(tree: Any, arrays) -> Any:
    if isinstance(tree, list):
        return [_decode(v, arrays) for v in tree]
    if not isinstance(tree, dict):
        return tree
    if "$array" in tree:
        arr = arrays[tree["$array"]]
        return arr[()] if tree.get("scalar") else arr
    if "$tuple" in tree:
        return tuple(_decode(v, arrays) for v in tree["$tuple"])
    if "$dict" in tree:
        return {_decode(k, arrays): _decode(v, arrays) for k, v in tree["$dict"]}
    if "$path" in tree:
        return Path(tree["$path"])
    if "$dataclass" in tree:
        cls = _dataclass_type(tree["$dataclass"])
        values = {k: _decode(v, arrays) for k, v in tree["fields"].items()}
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if set(values) != set(fields):
            raise CacheEntryError(f"fields of {tree['$dataclass']} differ from the code's")
        obj = cls(**{k: v for k, v in values.items() if fields[k].init})
        for k, v in values.items():
            if not fields[k].init:
                object.__setattr__(obj, k, v)
        return obj
    raise CacheEntryError(f"unknown node {sorted(tree)[:3]}")


def _checksum(meta: dict, tree: Any, arrays: dict[str, np.ndarray]) -> str:
    """Digest of an entry's content: an entry edited by hand (or damaged where the
    zip format does not notice) no longer matches it and is recomputed."""
    h = hashlib.sha256(json.dumps([meta, tree], sort_keys=True, allow_nan=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def encode_entry(meta: dict, value: Any) -> bytes:
    """One cache entry as the bytes of an .npz file: the arrays, and the rest as
    JSON text in the member ``entry`` (no pickles: reading runs no code)."""
    arrays: dict[str, np.ndarray] = {}
    tree = _encode(value, arrays)
    meta = {**meta, "checksum": _checksum(meta, tree, arrays)}
    text = json.dumps({**meta, "value": tree}, sort_keys=True, allow_nan=True)
    arrays["entry"] = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def decode_entry(data: bytes | Path) -> tuple[dict, Any]:
    """``(meta, value)`` of an entry made by :func:`encode_entry`.

    Raises
    ------
    CacheEntryError
        For anything that is not such an entry (never runs code from the file).
    """
    try:
        src = io.BytesIO(data) if isinstance(data, bytes) else data
        with np.load(src, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("entry").tobytes().decode("utf-8"))
        if not isinstance(meta, dict):
            raise CacheEntryError("not an entry")
        tree = meta.pop("value")
        given = meta.pop("checksum", None)
        if given != _checksum(meta, tree, arrays):
            raise CacheEntryError("checksum mismatch (edited or damaged)")
        value = _decode(tree, arrays)
    except CacheEntryError:
        raise
    except Exception as exc:  # zip, npz, JSON or field errors: all mean "not usable"
        raise CacheEntryError(f"{type(exc).__name__}: {exc}") from None
    return meta, value


class Cache:
    """Per-stage results of units of work (a scan, a pair, a global step) in
    ``OUT_DIR/cache/<stage>/<key>.npz``.

    The key is the digest of everything a result depends on (the caller builds
    it: scan fingerprints, the certificate, parameters, :func:`code_version`).
    Entries are written atomically, as .npz files read with
    ``allow_pickle=False`` whose non-array part is JSON (a cache received from
    someone else cannot run code). An entry that is damaged, of another layout,
    or made for another key (copied or renamed) is ignored with a log line, and
    the unit is recomputed.

    ``counts[stage]`` counts ``'computed'``, ``'cached'`` and ``'failed'`` units for the report.
    """

    def __init__(self, root: Path, enabled: bool = True):
        self.root = Path(root)
        self.enabled = enabled
        self.counts: dict[str, dict[str, int]] = {}

    def _path(self, stage: str, key: str) -> Path:
        return self.root / stage / f"{key}.npz"

    def has(self, stage: str, key: str) -> bool:
        """Whether there is an entry of that key (not read: :meth:`get` still checks it)."""
        return self.enabled and self._path(stage, key).is_file()

    def get(self, stage: str, key: str, need_debug: bool = False):
        """The cached entry (``entry["value"]``), or None. With ``need_debug`` an
        entry made without debug images does not count (it is recomputed so the
        images get drawn)."""
        if not self.enabled:
            return None
        p = self._path(stage, key)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.warning("cache: %s: cannot be read (%s); recomputed", p, exc)
            return None
        try:
            meta, value = decode_entry(data)
            if meta.get("format") != CACHE_FORMAT:
                raise CacheEntryError(f"layout {meta.get('format')!r}, not {CACHE_FORMAT!r}")
            if (meta.get("stage"), meta.get("key")) != (stage, key):
                raise CacheEntryError(f"made for {meta.get('stage')}/{meta.get('key')}, not this key")
        except CacheEntryError as exc:  # a damaged or foreign entry is recomputed, never trusted
            log.warning("cache: %s: ignored (%s); recomputed", p, exc)
            return None
        if need_debug and not meta.get("debug"):
            return None
        return {**meta, "value": value}

    def put(self, stage: str, key: str, value: Any, debug: bool = False, **meta) -> None:
        if not self.enabled:
            return
        try:
            data = encode_entry({"format": CACHE_FORMAT, "stage": stage, "key": key,
                                 "debug": bool(debug), **meta}, value)
        except TypeError as exc:  # a result the format cannot hold is not cached, the run goes on
            log.warning("cache: %s %s not cached: %s", stage, key, exc)
            return
        atomic_write_bytes(self._path(stage, key), data)

    def count(self, stage: str, what: str) -> None:
        c = self.counts.setdefault(stage, {"computed": 0, "cached": 0, "failed": 0})
        c[what] = c.get(what, 0) + 1


# ------------------------------------------------------------------ GeoTIFF (a modern reference)
# GeoTIFF tags (OGC GeoTIFF 1.1) and the GDAL tags every GIS writes beside them.
TAG_PIXEL_SCALE, TAG_TIEPOINT, TAG_TRANSFORMATION = 33550, 33922, 34264
TAG_GEOKEYS, TAG_GEO_DOUBLES, TAG_GEO_ASCII = 34735, 34736, 34737
TAG_GDAL_METADATA, TAG_GDAL_NODATA = 42112, 42113
KEY_MODEL_TYPE, KEY_RASTER_TYPE, KEY_PROJECTED_CRS, KEY_GEOGRAPHIC_CRS, KEY_LINEAR_UNITS = 1024, 1025, 3072, 2048, 3076
ACCURACY_ITEMS = ("ACCURACY_M", "VERTICAL_ACCURACY_M", "RMSE_Z_M", "LE68_M")
"""GDAL metadata items read as a raster's stated standard error in metres (the first present)."""


def read_geotiff(path: str | Path, window_m: tuple[float, float, float, float] | None = None,
                 margin_m: float = 0.0) -> GeoRaster:
    """Read a GeoTIFF in a projected CRS (row 0 north) into a :class:`~pipeline.types.GeoRaster`.

    Parameters
    ----------
    path : path
        A GeoTIFF (tiled or not, BigTIFF included), grey, RGB or several bands,
        with ``ModelPixelScale`` + ``ModelTiepoint`` or a ``ModelTransformation``
        without rotation, square cells, and a projected CRS given as an EPSG code
        (``ProjectedCSTypeGeoKey``).
    window_m : (xmin, xmax, ymin, ymax), optional
        Keep only the cells inside this box (plus ``margin_m``): a national
        orthophoto is read only where the strip is. Only the tiles (or strips)
        of the file that meet the box are read and decoded, so the memory is
        the window's, not the file's (a file of one single strip, or with
        separate colour planes, is decoded whole).
    margin_m : float

    Returns
    -------
    GeoRaster
        ``nodata`` from the GDAL_NODATA tag, ``accuracy_m`` from a GDAL metadata
        item (:data:`ACCURACY_ITEMS`) where the file states one.

    Raises
    ------
    ProjectError
        Naming the file: not a TIFF, no georeference, a rotated or non-square
        grid, a geographic (degrees) or unknown CRS.
    """
    def read(page, x0, y0, cell):
        rows, cols = page.shape[:2]
        r0, r1, c0, c1 = 0, rows, 0, cols
        if window_m is not None:
            xmin, xmax, ymin, ymax = window_m
            c0 = max(0, int(np.floor((xmin - margin_m - x0) / cell)))
            c1 = min(cols, int(np.ceil((xmax + margin_m - x0) / cell)) + 1)
            r0 = max(0, int(np.floor((y0 - ymax - margin_m) / cell)))
            r1 = min(rows, int(np.ceil((y0 - ymin + margin_m) / cell)) + 1)
            if c1 <= c0 or r1 <= r0:
                c0 = c1 = r0 = r1 = 0
        return _read_window(page, r0, r1, c0, c1), x0 + c0 * cell, y0 - r0 * cell, cell

    return _read_geotiff(Path(path), read)


def read_geotiff_overview(path: str | Path, factor: int) -> GeoRaster:
    """A GeoTIFF's overview: the mean of every ``factor x factor`` block of cells
    (nodata cells left out; a block with none valid is nodata), float32.

    The file is read one tile (or strip) at a time, so the memory is the
    overview's; the partial blocks at the right and bottom edges are dropped.
    The raster's cells are ``factor`` times the file's, centred on their blocks.
    """
    factor = max(1, int(factor))

    def read(page, x0, y0, cell):
        nodata = _nodata(page)
        rows, cols = page.shape[:2]
        nr, nc = rows // factor, cols // factor
        bands = page.shape[2:]
        total = np.zeros((nr, nc) + bands, np.float64)
        count = np.zeros((nr, nc) + bands, np.float64)
        for seg, ys, xs in _window_segments(page, 0, nr * factor, 0, nc * factor):
            seg = seg[:nr * factor - ys, :nc * factor - xs]
            valid = np.ones(seg.shape, bool) if not np.isfinite(nodata) else seg != nodata
            rb, cb = ys // factor, xs // factor          # segments start on block edges or inside one
            rcuts = np.r_[0, np.arange(-(ys % factor) + factor, seg.shape[0], factor)]
            ccuts = np.r_[0, np.arange(-(xs % factor) + factor, seg.shape[1], factor)]
            rcuts, ccuts = np.unique(rcuts[rcuts < seg.shape[0]]), np.unique(ccuts[ccuts < seg.shape[1]])
            for acc, v in ((total, np.where(valid, seg, 0).astype(np.float64)), (count, valid.astype(np.float64))):
                part = np.add.reduceat(np.add.reduceat(v, rcuts, axis=0), ccuts, axis=1)
                acc[rb:rb + part.shape[0], cb:cb + part.shape[1]] += part
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(count > 0, total / np.maximum(count, 1), nodata if np.isfinite(nodata) else 0.0)
        h = 0.5 * (factor - 1) * cell
        return mean.astype(np.float32), x0 + h, y0 - h, cell * factor

    return _read_geotiff(Path(path), read)


def geotiff_size(path: str | Path) -> tuple[int, int, float]:
    """``(rows, cols, cell_m)`` of a GeoTIFF, from its tags only (nothing decoded)."""
    return _read_geotiff(Path(path), lambda page, x0, y0, cell: (None,) + page.shape[:2] + (cell,),
                         values=False)


def _read_geotiff(path: Path, read, values: bool = True):
    """Open ``path``, check its georeference, and let ``read(page, x0, y0, cell)``
    give ``(values, x0, y0, cell)`` of what is kept; a GeoRaster of them."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages.first
            tags = {t.code: t.value for t in page.tags.values()}
            x0, y0, cell = _geotiff_grid(path, tags)
            crs = _geotiff_crs(path, tags)
            got = read(page, x0, y0, cell)
    except (tifffile.TiffFileError, OSError, ValueError) as exc:
        if isinstance(exc, ProjectError):
            raise
        raise ProjectError(f"{path}: cannot read as a GeoTIFF: {exc}") from None
    if not values:
        return got[1:]
    v, x0, y0, cell = got
    return GeoRaster(str(path), v, x0, y0, cell, crs, _nodata_of(tags),
                     _stated_accuracy(tags.get(TAG_GDAL_METADATA)))


def _nodata_of(tags: dict) -> float:
    raw = tags.get(TAG_GDAL_NODATA)
    if raw is not None:
        try:
            return float(str(raw).strip("\x00 "))
        except ValueError:
            pass
    return float("nan")


def _nodata(page) -> float:
    return _nodata_of({t.code: t.value for t in page.tags.values()})


def _window_segments(page, r0: int, r1: int, c0: int, c1: int):
    """The decoded segments (tiles or strips) of ``page`` that meet rows ``[r0, r1)``
    and columns ``[c0, c1)``, one at a time: ``(array, first row, first column)``,
    the array cut to the image (rows, cols[, samples])."""
    rows, cols = page.shape[:2]
    if page.planarconfig == 2 and page.samplesperpixel > 1 or len(page.shaped) != 5 or page.shaped[1] != 1:
        try:             # separate colour planes or volumes: tifffile decodes them whole
            full = page.asarray(out="memmap")
        except (ValueError, TypeError):
            full = page.asarray()
        yield np.asarray(full[r0:r1, c0:c1]), r0, c0
        return
    if page.is_tiled:
        tl, tw = page.tilelength, page.tilewidth
    else:
        tl, tw = min(page.rowsperstrip or rows, rows), cols
    ntx = -(-cols // tw)
    fh = page.parent.filehandle
    for ty in range(r0 // tl, (r1 - 1) // tl + 1):
        for tx in range(c0 // tw, (c1 - 1) // tw + 1):
            i = ty * ntx + tx
            ys, xs = ty * tl, tx * tw
            h, w = min(tl, rows - ys), min(tw, cols - xs)
            if page.databytecounts[i] == 0:
                seg = np.zeros((h, w) + tuple(page.shape[2:]), page.dtype)
            else:
                fh.seek(page.dataoffsets[i])
                seg = page.decode(fh.read(page.databytecounts[i]), i, jpegtables=page.jpegtables)[0]
                seg = seg.reshape(seg.shape[1:3] + tuple(page.shape[2:]))[:h, :w]
            yield seg, ys, xs


def _read_window(page, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    """Rows ``[r0, r1)``, columns ``[c0, c1)`` of a page: only the segments that meet
    them are read (see :func:`_window_segments`)."""
    if r1 <= r0 or c1 <= c0:
        return np.zeros((0, 0) + tuple(page.shape[2:]), page.dtype)
    out = np.empty((r1 - r0, c1 - c0) + tuple(page.shape[2:]), page.dtype)
    for seg, ys, xs in _window_segments(page, r0, r1, c0, c1):
        a0, a1 = max(r0, ys), min(r1, ys + seg.shape[0])
        b0, b1 = max(c0, xs), min(c1, xs + seg.shape[1])
        out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = seg[a0 - ys:a1 - ys, b0 - xs:b1 - xs]
    return out


def _geotiff_grid(path: Path, tags: dict) -> tuple[float, float, float]:
    """``(x0, y0, cell)``: the centre of pixel (0, 0) and the cell size, from the tags."""
    pixel_is_point = _geokeys(tags).get(KEY_RASTER_TYPE) == 2
    if TAG_TRANSFORMATION in tags:
        m = np.asarray(tags[TAG_TRANSFORMATION], float).reshape(4, 4)
        if abs(m[0, 1]) > 1e-12 * abs(m[0, 0]) or abs(m[1, 0]) > 1e-12 * abs(m[1, 1]):
            raise ProjectError(f"{path}: a rotated grid (ModelTransformation with rotation) is not supported")
        sx, sy, tx, ty = m[0, 0], -m[1, 1], m[0, 3], m[1, 3]
        i = j = 0.0
    elif TAG_PIXEL_SCALE in tags and TAG_TIEPOINT in tags:
        sx, sy = (float(v) for v in tags[TAG_PIXEL_SCALE][:2])
        i, j, _, tx, ty, _ = (float(v) for v in tags[TAG_TIEPOINT][:6])
    else:
        raise ProjectError(f"{path}: no georeference (neither ModelPixelScale + ModelTiepoint "
                           "nor ModelTransformation): not a GeoTIFF")
    if not (sx > 0 and sy > 0):
        raise ProjectError(f"{path}: the grid must have row 0 north and columns east "
                           f"(pixel scale {sx}, {sy})")
    if abs(sx - sy) > 1e-6 * sx:
        raise ProjectError(f"{path}: cells must be square, got {sx} x {sy}")
    # the tie point is the corner of pixel (i, j) (PixelIsArea) or its centre (PixelIsPoint)
    shift = 0.0 if pixel_is_point else 0.5
    return tx + (shift - i) * sx, ty - (shift - j) * sx, sx


def _geokeys(tags: dict) -> dict:
    keys = tags.get(TAG_GEOKEYS)
    if keys is None:
        return {}
    keys = [int(k) for k in keys]
    out = {}
    for n in range(keys[3]):
        key, loc, count, value = keys[4 + 4 * n: 8 + 4 * n]
        if loc == 0:
            out[key] = value
        elif loc == TAG_GEO_DOUBLES:
            out[key] = tags.get(TAG_GEO_DOUBLES, [])[value:value + count]
        elif loc == TAG_GEO_ASCII:
            out[key] = str(tags.get(TAG_GEO_ASCII, ""))[value:value + count]
    return out


def _geotiff_crs(path: Path, tags: dict) -> str:
    """The raster's projected CRS as ``'EPSG:<code>'`` (metres, checked with pyproj)."""
    import pyproj

    keys = _geokeys(tags)
    code = keys.get(KEY_PROJECTED_CRS)
    if code is None or not isinstance(code, int) or code in (0, 32767):
        if keys.get(KEY_GEOGRAPHIC_CRS) is not None and keys.get(KEY_MODEL_TYPE) == 2:
            raise ProjectError(f"{path}: a geographic CRS (degrees); the reference must be in a "
                               "projected CRS in metres (reproject it, e.g. to its UTM zone)")
        raise ProjectError(f"{path}: no projected CRS given as an EPSG code (ProjectedCSTypeGeoKey)")
    try:
        crs = pyproj.CRS.from_epsg(code)
    except pyproj.exceptions.CRSError as exc:
        raise ProjectError(f"{path}: EPSG:{code} is not a CRS pyproj knows ({exc})") from None
    if not crs.is_projected:
        raise ProjectError(f"{path}: EPSG:{code} ({crs.name}) is not a projected CRS")
    units = {a.unit_name for a in crs.axis_info}
    if not units <= {"metre", "meter"}:
        raise ProjectError(f"{path}: EPSG:{code} ({crs.name}) is not in metres ({sorted(units)})")
    return f"EPSG:{code}"


def _stated_accuracy(xml) -> float:
    if not xml:
        return float("nan")
    for item in ACCURACY_ITEMS:
        m = re.search(rf'<Item name="{item}"[^>]*>\s*([-+0-9.eE]+)\s*</Item>', str(xml))
        if m:
            return float(m.group(1))
    return float("nan")


def geotiff_tags(raster: GeoRaster) -> list[tuple]:
    """The GeoTIFF tags of ``raster`` (PixelIsArea, its EPSG code, nodata, stated
    accuracy) as tifffile ``extratags``: what :func:`read_geotiff` reads back."""
    code = int(str(raster.crs).split(":")[-1])
    h = 0.5 * raster.cell_m
    keys = [1, 1, 0, 4, KEY_MODEL_TYPE, 0, 1, 1, KEY_RASTER_TYPE, 0, 1, 1,
            KEY_PROJECTED_CRS, 0, 1, code, KEY_LINEAR_UNITS, 0, 1, 9001]
    tags = [(TAG_PIXEL_SCALE, "d", 3, (raster.cell_m, raster.cell_m, 0.0), True),
            (TAG_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, raster.x0_m - h, raster.y0_m + h, 0.0), True),
            (TAG_GEOKEYS, "H", len(keys), tuple(keys), True)]
    if np.isfinite(raster.nodata):
        tags.append((TAG_GDAL_NODATA, "s", 0, f"{raster.nodata:g}", True))
    if np.isfinite(raster.accuracy_m):
        tags.append((TAG_GDAL_METADATA, "s", 0,
                     f'<GDALMetadata><Item name="ACCURACY_M">{raster.accuracy_m:g}</Item></GDALMetadata>', True))
    return tags
