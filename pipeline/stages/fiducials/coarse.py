"""The coarse search on an overview: candidates by correlation, then the consensus with the certificate."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.camera import Camera
from pipeline.geometry import fit_transform
from pipeline.scan import Scan
from pipeline.stages.marks import _fill_nan, highpass, match_template

from .designs import _DIHEDRAL, Design, _coarse_templates, _highpass_px
from .notches import edge_notches
from .params import PARAMS


@dataclass(frozen=True)
class Candidates:
    """Coarse candidates: overview positions, scores (a correlation, or an edge notch's relative
    depth), the scale (overview px per mm) of the template that found each (NaN: no template),
    and the direction an oriented one opens in, outwards (NaN: unoriented)."""

    col: np.ndarray
    row: np.ndarray
    score: np.ndarray
    scale: np.ndarray
    angle: np.ndarray

    @classmethod
    def of(cls, col, row, score, scale=np.nan, angle=np.nan) -> "Candidates":
        col, row, score = (np.asarray(v, float).reshape(-1) for v in (col, row, score))
        return cls(col, row, score, np.broadcast_to(np.asarray(scale, float), col.shape).copy(),
                   np.broadcast_to(np.asarray(angle, float), col.shape).copy())

    @classmethod
    def concat(cls, parts) -> "Candidates":
        parts = list(parts)
        if not parts:
            return cls.of([], [], [])
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)))

    def take(self, idx) -> "Candidates":
        """The candidates at ``idx`` (indices or a mask), in that order."""
        return Candidates(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))

    def best_first(self) -> "Candidates":
        return self.take(np.argsort(-self.score, kind="stable"))

    @property
    def xy(self) -> np.ndarray:
        return np.column_stack([self.col, self.row])

    def __len__(self) -> int:
        return len(self.col)


@dataclass(frozen=True)
class CoarseSolution:
    """The marks identified on an overview.

    ``mm_to_overview`` is the similarity (3 x 3) from certificate mm to overview
    pixels fitted on the identified candidates; ``found`` maps mark ids to their
    candidate's overview position ``(col, row)``.
    """

    level: int
    design: Design              # whose candidates they are
    mm_to_overview: np.ndarray
    found: dict
    orientation: str = "nominal"
    score: float = 0.0          # summed correlation of the identified candidates
    tolerance_mm: float = PARAMS.nominal_tolerance_mm   # of the consensus: certificate vs. scan

    @property
    def px_per_mm(self) -> float:
        """Full-resolution scale implied by the similarity."""
        return float(math.hypot(*self.mm_to_overview[:2, 0])) * 2 ** self.level


def _overview(scan: Scan, level: int, cache: dict | None = None) -> np.ndarray:
    """The scan's overview at ``level`` (the whole scan at level 0); with ``cache``, each
    level is made once per plan, a coarser one from a finer one already made."""
    key = ("overview", level)
    if cache is not None and key in cache:
        return cache[key]
    finer = [key[1] for key in (cache or {}) if isinstance(key, tuple) and key[0] == "overview" and key[1] < level]
    if level == 0:
        ov = scan.read_window(0, 0, scan.shape[0], scan.shape[1])
    elif finer:
        base = cache[("overview", max(finer))]
        f = 2 ** (level - max(finer))
        rows, cols = scan.shape[0] // 2 ** level, scan.shape[1] // 2 ** level
        ov = base[:rows * f, :cols * f].reshape(rows, f, cols, f).mean(axis=(1, 3), dtype=np.float64) \
            .astype(np.float32)
    else:
        ov = scan.overview(level, band_rows=max(2 ** level, 512))
    if cache is not None:
        cache[key] = ov
    return ov


def _mark_size_mm(camera: Camera) -> float:
    if camera.mark_size_mm:
        return float(camera.mark_size_mm)
    return 0.013 * float(max(camera.format_mm))   # 3 mm on a 230 mm format


def _max_px_per_mm(scan: Scan, camera: Camera, mark_mm: float) -> float:
    """The largest scale at which the certificate's marks (turned by up to 12 degrees) fit the scan."""
    xy = camera.fiducials_mm
    best = 0.0
    for deg in (-PARAMS.max_rotation_deg, 0.0, PARAMS.max_rotation_deg):
        a = math.radians(deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        q = xy @ R.T
        span = np.ptp(q, axis=0) + mark_mm
        best = max(best, min(scan.shape[1] / max(span[0], mark_mm), scan.shape[0] / max(span[1], mark_mm)))
    return best


def _overview_level(scan: Scan, mark_px_min: float) -> int:
    """The coarsest overview where the smallest possible mark still spans about 6 pixels."""
    level = 0
    while mark_px_min / 2 ** (level + 1) >= 6.0 and max(scan.shape) / 2 ** (level + 1) >= 256:
        level += 1
    return level


class _Buffers:
    """Memory handed out again once given back (18s): the correlations of one :func:`_prefetch`,
    scale after scale, need arrays of about the overview's size each, and each new one of tens
    of megabytes is new memory to the process (page faults: on a 2,000 px overview about half
    of a :class:`_Correlation`'s set-up). :meth:`take` returns a C-contiguous array of the
    shape asked for, the start of a free block of that type at least as large (the smallest
    such), or a new one (5 % larger: the next scale's template, a few pixels larger, makes
    the integral images a little larger; a free block too small for anything asked is let go,
    so that no more blocks are held than are in use at once). The numbers are the same: every
    array is written whole before it is read."""

    def __init__(self):
        self._free: dict = {}       # dtype -> free 1-D blocks
        self._lent: dict = {}       # id(array handed out) -> (its block, the array)

    def take(self, shape, dtype) -> np.ndarray:
        dtype, n = np.dtype(dtype), int(np.prod(shape))
        free = self._free.setdefault(dtype.str, [])
        fits = [i for i, b in enumerate(free) if b.size >= n]
        if fits:
            block = free.pop(min(fits, key=lambda i: free[i].size))
        else:
            if free:
                free.pop(max(range(len(free)), key=lambda i: free[i].size))
            block = np.empty(int(n * 1.05) + 64, dtype)
        out = block[:n].reshape(shape)
        self._lent[id(out)] = (block, out)
        return out

    def give(self, *arrays) -> None:
        for a in arrays:
            lent = self._lent.pop(id(a), None)
            if lent is not None:             # (an array OpenCV made anew is not kept)
                self._free[lent[0].dtype.str].append(lent[0])


class _Correlation:
    """``cv2.matchTemplate(image, tpl, TM_CCOEFF_NORMED)`` (as :func:`pipeline.stages.marks.match_template`
    calls it: the image's border repeated, either polarity) for many templates of one shape on
    one image, the window statistics shared.

    OpenCV's normalised correlation is its plain cross-correlation (``TM_CCORR``) followed by
    a normalisation (``common_matchTemplate``) that takes three quarters of its time: the
    image's integral images and, per position, its window's sum and sum of squares. Those
    depend on the template's shape only, so the designs of one scale share them here. Per
    template, the cross-correlation is OpenCV's own; the normalisation is OpenCV's, step by
    step in float64, and so are the numbers (tested bit for bit), but computed exactly only
    where the score can reach :attr:`Params.min_coarse_score`: a float32 approximation
    (its error bounded below, a thousandth) picks those places, and every other place scores
    0, which changes no peak above the threshold (:meth:`peaks`).
    """

    _FLAT = 10 * float(np.finfo(np.float32).eps)    # OpenCV's "avoid rounding errors" limit
    _TRUST = 1e3    # float32 terms up to this many times the denominator: error below 1e-3

    def __init__(self, image: np.ndarray, shape: tuple[int, int], buffers: _Buffers | None = None):
        h, w = shape
        self.buffers = buffers = _Buffers() if buffers is None else buffers
        img = _fill_nan(np.asarray(image, np.float32))      # as match_template
        self.shape = (h, w)
        H, W = img.shape
        self.padded = cv2.copyMakeBorder(img, h // 2, h - 1 - h // 2, w // 2, w - 1 - w // 2, cv2.BORDER_REPLICATE,
                                         dst=buffers.take((H + h - 1, W + w - 1), np.float32))
        S, SQ = cv2.integral2(self.padded, sum=buffers.take((H + h, W + w), np.float64),
                              sqsum=buffers.take((H + h, W + w), np.float64), sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F)
        # OpenCV's order of operations: t = p0 - p1 - p2 + p3; diff2 = max(sum2 - t * t / area, 0)
        # (in place, the same operations: fewer arrays of the overview's size made)
        t = np.subtract(S[:H, :W], S[:H, w:w + W], out=buffers.take((H, W), np.float64))
        t -= S[h:h + H, :W]
        t += S[h:h + H, w:w + W]
        buffers.give(S)
        del S                                          # (memory: one integral image less at a time)
        q = np.subtract(SQ[:H, :W], SQ[:H, w:w + W], out=buffers.take((H, W), np.float64))
        q -= SQ[h:h + H, :W]
        q += SQ[h:h + H, w:w + W]
        buffers.give(SQ)
        del SQ
        self.inv_area = 1.0 / (h * w)
        diff2 = np.multiply(t, t, out=buffers.take((H, W), np.float64))
        diff2 *= self.inv_area
        np.subtract(q, diff2, out=diff2)
        np.maximum(diff2, 0, out=diff2)
        q *= self._FLAT
        flat = np.less_equal(diff2, np.minimum(q, 0.5, out=q), out=buffers.take((H, W), np.bool_))
        buffers.give(q)
        del q
        root = np.sqrt(diff2, out=diff2)
        root[flat] = 0.0                               # a flat window: no match (OpenCV: 0)
        self.t, self.root = t, root
        self.t32 = buffers.take((H, W), np.float32)
        np.copyto(self.t32, t, casting="same_kind")            # (t.astype(np.float32))
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            self.inv_root32 = buffers.take((H, W), np.float32)
            np.copyto(self.inv_root32, root, casting="same_kind")
            np.divide(np.float32(1.0), self.inv_root32, out=self.inv_root32)   # (the float32 approximation's only)
            self.inv_root32[flat] = 0.0
            # the window mean's term of the numerator against the denominator (times |template mean|)
            self.mean_term = np.abs(self.t32, out=buffers.take((H, W), np.float32))
            self.mean_term *= self.inv_root32
        buffers.give(flat)
        finite = np.isfinite(self.mean_term)
        self.mean_term_finite = bool(finite.all())
        self.mean_term_max = float(self.mean_term.max() if self.mean_term_finite else
                                   (self.mean_term[finite].max() if finite.any() else 0.0))

    def release(self) -> None:
        """Give the arrays of the overview's size back to the buffers (the correlation is not
        asked again)."""
        self.buffers.give(self.padded, self.t, self.root, self.t32, self.inv_root32, self.mean_term)
        self.padded = self.t = self.root = self.t32 = self.inv_root32 = self.mean_term = None

    def peaks(self, tpl_hp: np.ndarray) -> Candidates:
        """:func:`_candidates`' answer: the local maxima of ``|ncc|`` at least
        :attr:`Params.min_coarse_score`, best first (at most ``4 * max_candidates``).

        Exact where it counts: ``a`` is ``|ncc|`` times the template's norm in float32. Its
        error is below 1.2e-7 times (the score plus ``|template mean| * mean_term / norm``),
        so where that ratio stays below :attr:`_TRUST` the error is below 1e-3, and a place whose
        ``a`` says below the threshold less 0.005 cannot reach it; every other place (NaN or
        infinite included) is computed as OpenCV does. A place below the threshold changes
        no peak at least the threshold (a dilation's maximum is the peak's own value or above
        the threshold), so it scores 0."""
        tpl = np.asarray(tpl_hp, np.float32)
        assert tpl.shape == self.shape
        if np.ptp(tpl) == 0:                           # match_template: no template, no match
            return Candidates.of([], [], [])
        mean, sdv = cv2.meanStdDev(tpl)
        m, norm = float(mean[0, 0]), float(sdv[0, 0]) ** 2
        if norm < np.finfo(float).eps:                 # OpenCV: every place scores 1
            return _peaks(np.ones(self.t.shape, np.float32), tpl.shape[0])
        norm = math.sqrt(norm) / math.sqrt(self.inv_area)
        buffers, shape = self.buffers, self.t.shape
        # OpenCV's numerator, as is
        cc = cv2.matchTemplate(self.padded, tpl, cv2.TM_CCORR, result=buffers.take(shape, np.float32))
        with np.errstate(invalid="ignore", over="ignore"):    # inf * 0 where a window is all but flat
            a = np.multiply(self.t32, np.float32(m), out=buffers.take(shape, np.float32))
            np.subtract(cc, a, out=a)
            np.abs(a, out=a)
            a *= self.inv_root32
            exact = np.less(a, np.float32((PARAMS.min_coarse_score - 0.005) * norm),
                            out=buffers.take(shape, np.bool_))
            np.logical_not(exact, out=exact)
            if not self.mean_term_finite or abs(m) * self.mean_term_max > 0.5 * self._TRUST * norm:
                np.multiply(self.mean_term, np.float32(abs(m)), out=a)
                exact |= ~(a <= np.float32(0.5 * self._TRUST * norm))
        idx = np.flatnonzero(exact)
        buffers.give(a, exact)
        n = cc.ravel()[idx].astype(np.float64) - self.t.ravel()[idx] * m
        T = self.root.ravel()[idx] * norm
        with np.errstate(invalid="ignore", divide="ignore"):
            v = np.where(np.abs(n) < T, n / np.where(T > 0, T, 1.0), np.where(np.abs(n) < T * 1.125, np.sign(n), 0.0))
        v = np.abs(v.astype(np.float32))
        v[~np.isfinite(v)] = 0.0
        size = max(3, tpl.shape[0] // 2) | 1
        rows, cols = np.divmod(idx, cc.shape[1])
        if len(idx) > 1024:     # many: the dilation of the whole map, as _peaks
            score = np.zeros(cc.shape, np.float32)
            score.ravel()[idx] = v
            peak = (v >= cv2.dilate(score, np.ones((size, size), np.uint8)).ravel()[idx]) & \
                (v >= PARAMS.min_coarse_score)
        else:                   # few: each against the others within the dilation's square
            h = size // 2
            near = (np.abs(rows[:, None] - rows[None, :]) <= h) & (np.abs(cols[:, None] - cols[None, :]) <= h)
            peak = ~(near & (v[None, :] > v[:, None])).any(axis=1) & (v >= PARAMS.min_coarse_score)
        buffers.give(cc)
        r, c, s = rows[peak], cols[peak], v[peak]
        order = np.argsort(-s)[:4 * PARAMS.max_candidates]
        return Candidates.of(c[order], r[order], s[order])


def _peaks(score: np.ndarray, tpl_rows: int) -> Candidates:
    """Local maxima of a correlation at least :attr:`Params.min_coarse_score`, best first."""
    size = max(3, tpl_rows // 2) | 1
    peak = (score >= cv2.dilate(score, np.ones((size, size), np.uint8))) & (score >= PARAMS.min_coarse_score)
    r, c = np.nonzero(peak)
    s = score[r, c]
    order = np.argsort(-s)[:4 * PARAMS.max_candidates]   # scene detail can outscore a faint mark
    return Candidates.of(c[order], r[order], s[order])


def _candidates(ov_hp: np.ndarray, tpl_hp: np.ndarray) -> Candidates:
    """Local maxima of the correlation of the high-passed overview ``ov_hp`` with the
    high-passed template ``tpl_hp``, best first (:func:`match_template`'s score, the
    reference :class:`_Correlation` is tested against)."""
    return _peaks(match_template(ov_hp, tpl_hp), tpl_hp.shape[0])


def _window_candidates(windows, tpl: np.ndarray, hp_px: float, answers: dict | None = None,
                       correlations: dict | None = None, buffers: _Buffers | None = None) -> Candidates:
    """:func:`_candidates` in each window ``((col0, row0), high-passed image, region)``, in
    overview pixels; a window's candidates only inside its region (its margin holds the
    filters' reach, where a window's border would make peaks of its own).

    ``answers`` (a dict kept with the windows): the answers already made, by template;
    ``correlations`` (a dict kept while the templates of one shape are asked, :func:`_prefetch`):
    each window's :class:`_Correlation` of that shape; ``buffers``: the arrays they reuse."""
    tpl_hp = highpass(tpl, hp_px)     # once, not per window
    key = (tpl_hp.shape, tpl_hp.tobytes())
    if answers is not None and key in answers:
        return answers[key]
    out = []
    for k, ((c0, r0), img, region) in enumerate(windows):
        if img.shape[0] < tpl.shape[0] or img.shape[1] < tpl.shape[1]:
            continue
        corr = correlations.get((k, tpl_hp.shape)) if correlations is not None else None
        if corr is None:
            corr = _Correlation(img, tpl_hp.shape, buffers)
            if correlations is not None:
                correlations[(k, tpl_hp.shape)] = corr
        c = corr.peaks(tpl_hp)
        c = dataclasses.replace(c, col=c.col + c0, row=c.row + r0)
        if region is not None:
            (a0, a1), (b0, b1) = region
            c = c.take((c.col >= a0) & (c.col <= a1) & (c.row >= b0) & (c.row <= b1))
        out.append(c)
    found = Candidates.concat(out).best_first()
    if answers is not None:
        answers[key] = found
    return found


def _first_of_clusters(points: np.ndarray, reach: float) -> np.ndarray:
    """Indices of points, each farther than ``reach`` from every earlier one kept."""
    keep: list[int] = []
    for i, p in enumerate(points):
        if all(np.hypot(*(p - points[j])) > reach for j in keep):
            keep.append(i)
    return np.array(keep, int)


def _area_windows(ov: np.ndarray, q: np.ndarray, at_ov: np.ndarray, scales: tuple[float, float], size_px: float,
                  hp_px: float, window_mm: float):
    """Per place ``q`` (mm, pixel frame) a mark can have about the pattern's centre ``at_ov``
    at a scale within ``scales`` (overview px per mm): ``((col0, row0), high-passed window,
    region)``. The region reaches ``window_mm`` and the scales' spread about the place; the
    window adds the template's and the high-pass's reach."""
    s_lo, s_hi = scales
    s = math.sqrt(s_lo * s_hi)
    margin = int(math.ceil(0.9 * size_px + 3 * hp_px)) + 2
    H, W = ov.shape
    out = []
    for p in q:
        reach = window_mm * s + (math.sqrt(s_hi / s_lo) - 1.0) * s * float(np.hypot(*p))
        cc, rr = at_ov + s * p
        region = ((cc - reach, cc + reach), (rr - reach, rr + reach))
        c0, c1 = max(0, int(math.floor(cc - reach)) - margin), min(W, int(math.ceil(cc + reach)) + margin + 1)
        r0, r1 = max(0, int(math.floor(rr - reach)) - margin), min(H, int(math.ceil(rr + reach)) + margin + 1)
        if c1 - c0 < 8 or r1 - r0 < 8:
            out.append(((c0, r0), np.zeros((0, 0), np.float32), None))
            continue
        out.append(((c0, r0), highpass(ov[r0:r1, c0:c1], hp_px), region))
    return out


def _scales(s_lo: float, s_hi: float) -> np.ndarray:
    """The template scales (overview px per mm) searched from ``s_lo`` to ``s_hi``."""
    n_scales = max(1, int(math.ceil(math.log(s_hi / s_lo) / math.log(PARAMS.scale_step))) + 1)
    return np.geomspace(s_lo, s_hi, n_scales)


def _search_setup(ov, camera, design, mark_mm, s_lo, s_hi, level, at_ov, cache):
    """What :func:`_coarse` correlates a template design's templates with: ``(scales, high-pass
    scale, the places q (mm, pixel frame) a mark can have, the windows, the dict of answers
    kept with them)``."""
    scales = _scales(s_lo, s_hi)
    hp_px = _highpass_px(mark_mm * math.sqrt(s_lo * s_hi), design)
    xy = camera.fiducials_mm
    q0 = np.column_stack([xy[:, 0], -xy[:, 1]])
    # Where the marks can lie if the scan is as it should be, or turned or mirrored.
    q = np.unique(np.round(np.vstack([q0 @ G.T for G in _DIHEDRAL.values()]), 6), axis=0)
    if at_ov is not None:   # one window for places within a millimetre (certificates scatter about nominal)
        q = q[_first_of_clusters(q, 1.0)]
    # The high-passed overview (or its windows) depends on the high-pass scale, not on the
    # design: made once per plan for all designs of one scale (``ov`` is the plan's overview
    # of ``level``).
    key = ("high-passed", level, hp_px, None if at_ov is None else
           (tuple(np.round(np.asarray(at_ov[0], float), 9)), at_ov[1], s_lo, s_hi, mark_mm))
    windows = None if cache is None else cache.get(key)
    if windows is None:
        if at_ov is None:
            windows = [((0, 0), highpass(ov, hp_px), None)]
        else:
            windows = _area_windows(ov, q, at_ov[0], (s_lo, s_hi), mark_mm * s_hi, hp_px, at_ov[1])
        if cache is not None:
            cache[key] = windows
    answers = None if cache is None else cache.setdefault(("correlation answers",) + key, {})
    return scales, hp_px, q, windows, answers


def _prefetch(ov: np.ndarray, camera: Camera, designs, mark_mm: float, s_lo: float, s_hi: float, level: int,
              at_ov: tuple | None, cache: dict | None) -> None:
    """The correlation candidates of every template design's templates at every scale, made
    scale by scale so that the designs of one template shape share each window's statistics
    (:class:`_Correlation`), and kept in ``cache`` where :func:`_coarse` finds them: the same
    answers, sooner. Only one shape's statistics are held at a time (on the 11,500 px scan's
    level-3 overview about 50 MB)."""
    if cache is None:
        return
    template = [d for d in designs if d.candidates == "template" and d.mark != "template"]
    setups = [(d, _search_setup(ov, camera, d, mark_mm, s_lo, s_hi, level, at_ov, cache)) for d in template]
    buffers = _Buffers()     # 18s: the arrays of one scale's correlations reused by the next scale's
    for i in range(len(_scales(s_lo, s_hi))):
        groups: dict = {}    # the designs of one high-pass scale share the windows
        for d, (scales, hp_px, _, windows, answers) in setups:
            groups.setdefault(id(windows), []).append((d, scales[i], hp_px, windows, answers))
        for members in groups.values():
            correlations: dict = {}
            for d, s, hp_px, windows, answers in members:
                for tpl, _ in _coarse_templates(d, camera, mark_mm * s):
                    _window_candidates(windows, tpl, hp_px, answers, correlations, buffers)
            for corr in correlations.values():
                corr.release()
            correlations.clear()


def _coarse(ov: np.ndarray, camera: Camera, design: Design, mark_mm: float, s_lo: float, s_hi: float,
            level: int, at_ov: tuple | None = None, cache: dict | None = None):
    """Candidates at every plausible scale, then the consensus with the certificate.

    With ``at_ov`` (``(the pattern's centre on the overview, window half size in mm)``;
    ``s_lo..s_hi`` its scale) the candidates are searched only in windows about the places
    the marks have about that centre, nominal, turned or mirrored (:func:`_area_windows`).

    ``cache`` (the plan's dict of the scan's overviews, keyed by level): the high-passed
    overview or windows are kept there, the same for every design of one high-pass scale.

    Returns the nominal-orientation solution (or None) and the best solution per
    orientation (for the turned/mirrored check).
    """
    if design.candidates == "edge profile":
        notches = edge_notches(ov, mark_mm * s_lo, mark_mm * s_hi)
        cand = Candidates.of([n.col_px for n in notches], [n.row_px for n in notches], [n.score for n in notches],
                             angle=[n.outward_rad for n in notches])
        if len(cand) < 2:
            return None, {n: None for n in _DIHEDRAL}
        return _consensus_all(cand, camera, s_lo, s_hi, mark_mm, level, design)
    scales, hp_px, q, windows, answers = _search_setup(ov, camera, design, mark_mm, s_lo, s_hi, level, at_ov, cache)
    pool = []
    for s in scales:
        size_px = mark_mm * s
        found = []
        for tpl, outward in _coarse_templates(design, camera, size_px):
            c = _window_candidates(windows, tpl, hp_px, answers)
            angle = math.atan2(outward[1], outward[0]) if outward is not None else np.nan
            found.append(Candidates.of(c.col, c.row, c.score, s, angle))
        c = _nms(Candidates.concat(found), radius=0.4 * size_px)   # per orientation
        if design.symmetric:
            sym = _patch_symmetries(ov, c.col, c.row, 0.55 * size_px)
            c = c.take(sym >= PARAMS.min_candidate_symmetry) if len(c) else c
        # The best few where each mark can lie at this scale (the whole pattern inside the scan).
        if at_ov is None:   # the same for every design at this scale: made once (18n)
            args = (q, s, ov.shape, size_px, PARAMS.nominal_tolerance_mm * s + 3)
            key = ("mark regions", q.tobytes(), q.shape) + args[1:]
            regions = cache.get(key) if cache is not None else None
            if regions is None:
                regions = _mark_regions(*args)
                if cache is not None:
                    cache[key] = regions
        else:
            regions = [w[2] for w in windows]
        for k, region in enumerate(regions):
            if region is None:
                continue
            (c0, c1), (r0, r1) = region
            sel = (c.col >= c0) & (c.col <= c1) & (c.row >= r0) & (c.row <= r1)
            if design.oriented:
                mark_angle = math.atan2(q[k, 1], q[k, 0])
                sel &= np.abs(np.angle(np.exp(1j * (c.angle - mark_angle)))) <= math.radians(30.0)
            pool.append(c.take(np.nonzero(sel)[0][:PARAMS.per_mark_candidates]))
    pool = [p for p in pool if len(p)]
    if not pool:
        return None, {name: None for name in _DIHEDRAL}
    cand = _nms(Candidates.concat(pool), radius=0.3 * mark_mm * s_lo)
    cand = cand.take(np.arange(min(len(cand), PARAMS.max_candidates)))
    return _consensus_all(cand, camera, s_lo, s_hi, mark_mm, level, design)


def _consensus_all(cand, camera, s_lo, s_hi, mark_mm, level, design):
    """The consensus in every orientation, with the tight tolerance unless the loose one finds more."""
    best = None
    xy = camera.fiducials_mm
    q = np.column_stack([xy[:, 0], -xy[:, 1]])
    def maps_onto_itself(G):   # within a millimetre: certificates scatter about the nominal pattern
        d = np.abs((q @ G.T)[:, None, :] - q[None, :, :]).max(axis=2)
        return bool(np.all(d.min(axis=1) < 1.0))

    for tol_mm in PARAMS.tolerances_mm:
        per = {"nominal": _consensus(cand, camera, _DIHEDRAL["nominal"], s_lo, s_hi, mark_mm, level,
                                     design, "nominal", tol_mm)}
        for name, G in _DIHEDRAL.items():
            if name == "nominal":
                continue
            # A turn or mirroring that maps the pattern onto itself finds what the nominal one does.
            per[name] = per["nominal"] if maps_onto_itself(G) else \
                _consensus(cand, camera, G, s_lo, s_hi, mark_mm, level, design, name, tol_mm)
        n = len(per["nominal"].found) if per["nominal"] is not None else 0
        if best is None or n > best[0]:
            best = (n, per)
        if n == len(camera.fiducial_ids):
            break
    return best[1]["nominal"], best[1]


def _mark_regions(q: np.ndarray, s: float, shape: tuple[int, int], size_px: float, margin: float):
    """Per mark, the rectangle ``((col0, col1), (row0, row1))`` where it can lie at scale ``s``.

    The whole pattern (``q``: certificate positions in the pixel frame, mm), turned
    by up to the largest rotation, must lie inside the image; None where it cannot.
    """
    out = []
    H, W = shape
    boxes = [[] for _ in range(len(q))]
    for deg in (-PARAMS.max_rotation_deg, 0.0, PARAMS.max_rotation_deg):
        a = math.radians(deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        P = s * q @ R.T
        lo, hi = P.min(axis=0) - size_px / 2, P.max(axis=0) + size_px / 2
        c_lo, c_hi = -lo, np.array([W - 1.0, H - 1.0]) - hi   # range of the pattern's origin
        if np.any(c_lo > c_hi + 2 * margin):
            continue
        for k in range(len(q)):
            boxes[k].append((c_lo + P[k] - margin, c_hi + P[k] + margin))
    for b in boxes:
        if not b:
            out.append(None)
            continue
        lo = np.min([v[0] for v in b], axis=0)
        hi = np.max([v[1] for v in b], axis=0)
        out.append(((lo[0], hi[0]), (lo[1], hi[1])))
    return out


def _patch_symmetries(ov: np.ndarray, cols: np.ndarray, rows: np.ndarray, radius: float) -> np.ndarray:
    """Correlation of each candidate's patch with itself turned by 180 degrees (1 for a
    cross, -1 for an edge), the best of the centres within half a pixel of ``(col, row)``
    (a turn about a pixel or about a pixel corner: a candidate's integer position may be half
    a pixel off, a whole line width for the thin lines of a small mark); 0 off the overview
    or beside NaN. One array pass: the coarse search asks it of thousands of candidates."""
    out = np.zeros(len(cols))
    h = max(2, int(round(radius)))
    c = np.round(np.asarray(cols, float)).astype(int)
    r = np.round(np.asarray(rows, float)).astype(int)
    inside = (r - h - 1 >= 0) & (c - h - 1 >= 0) & (r + h + 1 < ov.shape[0]) & (c + h + 1 < ov.shape[1])
    if not inside.any():
        return out
    off = np.arange(-h - 1, h + 2)
    for idx in np.array_split(np.nonzero(inside)[0], max(1, int(inside.sum()) // 128)):
        out[idx] = _symmetry_block(ov, r[idx], c[idx], off, h)
    return out


def _symmetry_block(ov, r, c, off, h) -> np.ndarray:
    """The symmetry scores of candidates at integer ``(r, c)``, all inside ``ov``."""
    big = ov[(r[:, None, None] + off[None, :, None]), (c[:, None, None] + off[None, None, :])].astype(np.float64)
    finite = np.isfinite(big).all(axis=(1, 2))
    n = 2 * h + 1
    best = np.full(len(r), -1.0)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r0, c0 = 1 + min(dr, 0), 1 + min(dc, 0)
            p = big[:, r0:r0 + n + abs(dr), c0:c0 + n + abs(dc)]
            a = p - p.mean(axis=(1, 2), keepdims=True)
            b = a[:, ::-1, ::-1]
            den = np.sqrt((a * a).sum(axis=(1, 2)) * (b * b).sum(axis=(1, 2)))
            with np.errstate(invalid="ignore", divide="ignore"):
                v = np.where(den > 0, (a * b).sum(axis=(1, 2)) / np.where(den > 0, den, 1.0), -1.0)
            best = np.maximum(best, v)
    return np.where(finite & (best > -1.0), best, 0.0)


def _nms(c: Candidates, radius: float) -> Candidates:
    """Keep the best candidate within ``radius`` of each other (sorted by score, best first).

    Oriented candidates (notches) only suppress others of their orientation.
    Greedy in the order of the scores, the neighbours from a k-d tree: a candidate is
    dropped when a better one that was kept lies within ``radius``.
    """
    if len(c) == 0:
        return c
    c = c.best_first()
    angle = np.nan_to_num(c.angle, nan=99.0)
    keep = np.zeros(len(c), bool)
    for a in np.unique(angle):
        idx = np.nonzero(angle == a)[0]          # ascending: best first
        pairs = cKDTree(c.xy[idx]).query_pairs(radius, output_type="ndarray")
        gone = np.zeros(len(idx), bool)
        if len(pairs):
            pairs = np.sort(pairs, axis=1)
            pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
            starts = np.searchsorted(pairs[:, 0], np.arange(len(idx) + 1))
            for i in range(len(idx)):
                if not gone[i]:
                    gone[pairs[starts[i]:starts[i + 1], 1]] = True
        keep[idx[~gone]] = True
    return c.take(keep)


def _consensus(cand: Candidates, camera: Camera, G: np.ndarray, s_lo: float, s_hi: float,
               mark_mm: float, level: int, design: Design, name: str,
               tol_mm: float = PARAMS.nominal_tolerance_mm) -> CoarseSolution | None:
    """Similarity hypotheses from pairs of candidates and pairs of marks; the best-supported wins.

    Complex numbers stand for 2-D points: ``z_px = m * q + t`` with ``q`` the
    certificate position in the pixel frame (``x``, ``-y``), turned by ``G``.
    """
    if len(cand) < 2:
        return None
    xy = camera.fiducials_mm
    qv = np.column_stack([xy[:, 0], -xy[:, 1]]) @ G.T
    q = qv[:, 0] + 1j * qv[:, 1]
    z = cand.col + 1j * cand.row
    M, K = len(q), len(z)
    # Mark pairs a < b only: (b, a) on candidates (j, i) is the same similarity as (a, b) on
    # (i, j) (the same scale, turn and shift), so half the hypotheses were twins.
    a, b = np.nonzero(np.triu(np.ones((M, M), dtype=bool), 1))
    i, j = np.nonzero(~np.eye(K, dtype=bool))
    # All (mark pair) x (candidate pair) hypotheses.
    dq = (q[b] - q[a])[:, None]
    m = (z[j] - z[i])[None, :] / dq
    mag = np.abs(m)
    ang = np.degrees(np.abs(np.angle(m)))
    # Candidates found with a template much smaller or larger than the hypothesis' scale are unlikely.
    scale = cand.scale
    ratio = np.nan_to_num(np.maximum(scale[i], scale[j]) / np.minimum(scale[i], scale[j]), nan=1.0)[None, :]
    # ... and so is a candidate found at a scale far from the hypothesis' own.
    with np.errstate(invalid="ignore"):
        near = ((np.abs(np.log(mag / scale[i][None, :])) <= math.log(1.45)) | np.isnan(scale[i])[None, :]) & \
            ((np.abs(np.log(mag / scale[j][None, :])) <= math.log(1.45)) | np.isnan(scale[j])[None, :])
    ok = (mag >= s_lo / 1.1) & (mag <= s_hi * 1.1) & (ang <= PARAMS.max_rotation_deg) & (ratio <= 1.6) & near
    ha, hc = np.nonzero(ok)
    if len(ha) == 0:
        return None
    mm_ = m[ha, hc]
    t = z[i[hc]] - mm_ * q[a[ha]]
    # Tolerance: nominal positions (0.6 mm), film shrinkage and scan scale differences, 3 px.
    tol = np.maximum(3.0, np.abs(mm_) * (tol_mm + 0.004 * np.abs(q).max()))
    # Oriented marks (notches): a candidate found pointing one way cannot be a mark pointing another.
    mark_angle = np.angle(q)
    diff = np.abs(np.angle(np.exp(1j * (mark_angle[:, None] - cand.angle[None, :]))))
    incompatible = np.where(np.isnan(cand.angle[None, :]), False, diff > math.radians(30.0))
    best = None
    # Unoriented candidates: the nearest one to each predicted mark from a k-d tree; oriented
    # ones (notches) through the whole (H, M, K) distance array, masked by orientation.
    tree = cKDTree(cand.xy) if not incompatible.any() else None
    chunk = 1024 if tree is None else 16384   # hypotheses at a time: bounds the arrays
    for s0 in range(0, len(mm_), chunk):
        sl = slice(s0, s0 + chunk)
        pred = mm_[sl, None] * q[None, :] + t[sl, None]            # (H, M)
        if tree is None:
            d = np.abs(pred[:, :, None] - z[None, None, :])         # (H, M, K)
            d[:, incompatible] = np.inf
            nearest = d.argmin(axis=2)
            dmin = np.take_along_axis(d, nearest[:, :, None], axis=2)[:, :, 0]
        else:
            dmin, nearest = tree.query(np.column_stack([pred.real.ravel(), pred.imag.ravel()]))
            dmin, nearest = dmin.reshape(pred.shape), nearest.reshape(pred.shape)
        inl = dmin <= tol[sl, None]
        n_in = inl.sum(axis=1)
        # Rank: most marks found, then closest fit (relative to the tolerance), then scores.
        n_safe = np.maximum(n_in, 1)
        quality = n_in - 0.5 * np.where(inl, dmin / tol[sl, None], 0).sum(axis=1) / n_safe \
            + np.where(inl, cand.score[nearest], 0).sum(axis=1) / n_safe
        h = int(np.argmax(quality))
        if best is None or quality[h] > best[0]:
            best = (float(quality[h]), s0 + h, nearest[h], inl[h])
    _, h, nearest, inl = best
    if inl.sum() < 2:
        return None
    # Each candidate may stand for one mark only.
    used = nearest[inl]
    if len(set(used.tolist())) < len(used):
        inl = inl.copy()
        seen = set()
        for k in np.nonzero(inl)[0]:
            if nearest[k] in seen:
                inl[k] = False
            seen.add(nearest[k])
    ids = [camera.fiducial_ids[k] for k in np.nonzero(inl)[0]]
    src = qv[inl]
    dst = cand.xy[nearest[inl]]
    H = fit_transform(src, dst, "similarity").matrix if len(ids) >= 2 else None
    # Express as mm -> overview px (undo the pixel-frame flip and G).
    T = np.eye(3)
    T[:2, :2] = G @ np.diag([1.0, -1.0])
    Hmm = H @ T
    found = {fid: (float(dst[n, 0]), float(dst[n, 1])) for n, fid in enumerate(ids)}
    return CoarseSolution(level=level, design=design, mm_to_overview=Hmm, found=found,
                          orientation=name,
                          score=float(cand.score[nearest[inl]].sum()), tolerance_mm=tol_mm)
