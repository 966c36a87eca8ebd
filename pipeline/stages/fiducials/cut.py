"""Picture areas of a scan cut through the picture: one side of the format off the scan's edge.

An archive's scanner bed smaller than the print, or a crop, cuts the picture: a mark near
that side is cut off, and :func:`.frame.picture_areas` sees only three of the picture's
four sides. The three still tell the area: the pair on one axis gives the scale (prints:
x and y within about 1 %), the single side on the other axis its place, so the marks on
the scan are predicted and found as on a whole frame, and the cut one is named missing
(the scan is then ``unverified``, never failed while a redundant fit remains).
"""

from __future__ import annotations

import numpy as np

__all__ = ["cut_areas", "CUT_OFF_FRACTION"]

CUT_OFF_FRACTION = 0.1    # a cut side lies at most this share of the picture beyond the scan's edge (marks ~9 mm inside)


def cut_areas(col_sides, row_sides, shape, fmt: np.ndarray, k: int, min_span: float) -> list:
    """Picture areas one of whose sides is off the scan (a scan cut through the picture): a
    pair of sides on one axis gives the scale, one side on the other axis of the same
    polarity the place; the side it implies must lie beyond the scan's edge (else it would
    have been seen). Half as strong as the weaker side: told by three sides, not four.

    ``col_sides``/``row_sides``: :func:`.frame._sides` of the overview's projections;
    ``shape`` the overview's; ``k`` its reduction; ``min_span`` as :func:`.frame._pairs`.
    Returns ``(centre_px, px_per_mm, strength, column sides, row sides)`` per area
    (full-resolution pixels; the sides in overview pixels).
    """
    out = []
    for axis, (pairs_sides, single_sides) in enumerate(((col_sides, row_sides), (row_sides, col_sides))):
        n_other = shape[0] if axis == 0 else shape[1]
        for i, (a, va) in enumerate(pairs_sides):
            for b, vb in pairs_sides[i + 1:]:
                (lo, vlo), (hi, vhi) = sorted([(a, va), (b, vb)])
                if hi - lo < min_span or vlo * vhi >= 0:
                    continue
                for fa, fo in {(fmt[0], fmt[1]), (fmt[1], fmt[0])}:
                    span = (hi - lo) * fo / fa        # the other axis's span at this scale (overview px)
                    off = CUT_OFF_FRACTION * span
                    for s, vs in single_sides:
                        if vs * vlo > 0 and n_other + 1 < s + span < n_other + 1 + off:   # the second side off the scan
                            o0, o1 = s, s + span
                        elif vs * vhi > 0 and -1 - off < s - span < -1:                 # the first side off the scan
                            o0, o1 = s - span, s
                        else:
                            continue
                        mid_a, mid_o = 0.5 * (lo + hi + 1) * k - 0.5, 0.5 * (o0 + o1 + 1) * k - 0.5
                        scale = (hi - lo) * k / fa
                        centre = (mid_a, mid_o) if axis == 0 else (mid_o, mid_a)
                        pair, one = (lo, hi), (round(o0), round(o1))
                        out.append((centre, (scale, scale), 0.5 * min(abs(vlo), abs(vhi), abs(vs)),
                                    *((pair, one) if axis == 0 else (one, pair))))
    return out
