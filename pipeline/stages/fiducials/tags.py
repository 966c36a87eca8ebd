"""The pixel size a scan file declares in its resolution tags."""

from __future__ import annotations

from pathlib import Path


_DEFAULT_DPI = (72.0, 96.0)


def file_pixel_size_um(path: Path) -> tuple[tuple[float, float], str] | None:
    """The pixel size a scan file declares, ``((um_col, um_row), description)``, or None.

    TIFF ``XResolution``/``YResolution`` with ``ResolutionUnit`` inch or cm; JPEG
    JFIF density (units dots per inch or cm); PNG ``pHYs`` (pixels per metre). Tags
    that give an aspect ratio only are None; 72 and 96 dpi, which software writes
    when it knows nothing, are returned with ``'(a software default)'`` in the text.
    """
    path = Path(path)
    try:
        suffix = path.suffix.lower()
        if suffix in (".tif", ".tiff"):
            per_unit, unit = _tiff_resolution(path)
        elif suffix in (".jpg", ".jpeg"):
            per_unit, unit = _jfif_density(path)
        elif suffix == ".png":
            per_unit, unit = _png_phys(path)
        else:
            return None
    except (OSError, ValueError, KeyError, IndexError):
        return None
    if per_unit is None or unit not in ("inch", "cm", "m") or min(per_unit) <= 0:
        return None
    mm = {"inch": 25.4, "cm": 10.0, "m": 1000.0}[unit]
    um = (1e3 * mm / per_unit[0], 1e3 * mm / per_unit[1])
    dpi = [25.4 / (u * 1e-3) for u in um]
    text = f"{per_unit[0]:g} x {per_unit[1]:g} per {unit}"
    if all(any(abs(d - k) < 0.5 for k in _DEFAULT_DPI) for d in dpi):
        text += " (a software default)"
    return um, text


def _tiff_resolution(path: Path):
    import tifffile
    with tifffile.TiffFile(path) as tif:
        tags = tif.pages[0].tags
        if "XResolution" not in tags or "YResolution" not in tags:
            return None, None
        def value(tag):
            v = tags[tag].value
            return v[0] / v[1] if isinstance(v, tuple) else float(v)
        unit = int(tags["ResolutionUnit"].value) if "ResolutionUnit" in tags else 2
        return (value("XResolution"), value("YResolution")), {2: "inch", 3: "cm"}.get(unit)


def _jfif_density(path: Path):
    with open(path, "rb") as fh:
        head = fh.read(64 * 1024)
    at = head.find(b"JFIF\x00")
    if head[:2] != b"\xff\xd8" or at < 0 or at + 12 > len(head):
        return None, None
    unit = head[at + 7]
    x = int.from_bytes(head[at + 8:at + 10], "big")
    y = int.from_bytes(head[at + 10:at + 12], "big")
    return (float(x), float(y)), {1: "inch", 2: "cm"}.get(unit)


def _png_phys(path: Path):
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89PNG\r\n\x1a\n":
            return None, None
        while True:
            head = fh.read(8)
            if len(head) < 8:
                return None, None
            n, kind = int.from_bytes(head[:4], "big"), head[4:]
            if kind == b"pHYs":
                d = fh.read(9)
                return (float(int.from_bytes(d[:4], "big")), float(int.from_bytes(d[4:8], "big"))), \
                    ("m" if d[8] == 1 else None)
            if kind in (b"IDAT", b"IEND"):
                return None, None
            fh.seek(n + 4, 1)
