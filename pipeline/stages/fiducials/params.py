"""The settings of stage 1: one frozen dataclass, each setting with why it has its value.

Scan-independent: in overview pixels, mm or fractions. The designs searched without a
hint are rows of :data:`.designs.DESIGNS`, not settings; the frame search's own settings
are :data:`.frame.PARAMS`, the designs of their own :mod:`.faint` and :mod:`.pinhole`.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Params", "PARAMS"]


@dataclass(frozen=True)
class Params:
    """The global search's, the fit's and the verdict's settings (:data:`PARAMS`)."""

    # -- where and at what scale the pattern is searched
    # the mark pattern spans at least this much of the scan
    min_span_fraction: float = 0.5
    # nominal orientation +- 10 degrees, with a margin
    max_rotation_deg: float = 12.0
    # ratio between template scales at the coarse level
    scale_step: float = 1.2
    # at a known scale, the overview level as for marks this much smaller (>= 10 px)
    area_mark_margin: float = 0.6
    # at the frame search's marks: their scale is known to this factor ...
    frame_scale_slack: float = 1.03
    # ... and the marks lie within this of them (a U notch's apex 2 mm off its body)
    frame_window_mm: float = 3.0

    # -- coarse candidates and their consensus
    # correlation of a candidate
    min_coarse_score: float = 0.35
    # per pattern search, after non-maximum suppression
    max_candidates: int = 120
    # per mark and scale, where that mark can lie
    per_mark_candidates: int = 12
    # point-symmetric marks: a frame corner or an edge is not one
    min_candidate_symmetry: float = 0.3
    # how far a mark may lie from where the certificate puts it: calibrated positions
    # first, then nominal ones (off by up to ~0.5 mm)
    tolerances_mm: tuple[float, ...] = (0.7, 2.0)

    # -- marks at full resolution
    # correlation of a mark at full resolution
    min_fine_score: float = 0.5
    # ... where the consensus has placed a candidate already
    min_fine_score_identified: float = 0.3
    # point-symmetry score of a fitted mark
    min_symmetry: float = 0.5
    # a template this point-symmetric is centred by symmetry
    min_template_symmetry: float = 0.8
    # correlation of a notch's edge model with its window, to trust it
    min_notch_fit: float = 0.9

    # -- which design the marks are
    # fewer distinct marks than this fraction: other designs are tried too
    enough_distinct: float = 0.75
    # marks this much smaller than the default searched too (no clear answer)
    no_hint_size_factors: tuple[float, ...] = (0.5,)
    # a design's template fits the marks this much better: it is theirs
    design_score_margin: float = 0.1
    # marks of the smaller-size search fit the certificate this well (affine, mm)
    second_chance_max_rms_mm: float = 0.1
    # designs whose marks lie further apart (mark sizes) found different things
    rival_reach: float = 2.0
    # two designs that both fit the marks centre them this far apart (px): a doubt
    design_disagreement_px: float = 1.0
    # a notch's half angle or radius this far off the others': not one of them
    notch_shape_tolerance: float = 0.15
    # ... or, for small notches, this many px over their size
    notch_shape_tolerance_px: float = 2.0
    # ... its edges' blur this many times the others' (or less)
    notch_blur_ratio: float = 1.5
    # ... or it points this far off the others' common turn
    notch_turn_tolerance_deg: float = 3.0

    # -- the fit
    # fewer marks found than this: wrong camera file, or no marks
    min_found_fraction: float = 0.6
    # a mark predicted worse than this by the others is rejected
    reject_px: float = 3.0
    # residuals above this (and max_rms_um) make a fit not credible
    max_rms_px: float = 3.0
    # nominal certificate positions: the renderer scatters them N(0, 0.5 mm)
    max_rms_um: float = 1500.0
    # residuals beyond the layout's own errors above this: a doubt
    warn_rms_px: float = 1.0
    # |size_col / size_row - 1| of a credible scan
    max_pixel_anisotropy: float = 0.03

    # -- the verdict
    # a whole-frame scan is at most this much larger than the format ...
    max_extent_format: float = 1.5
    # ... and covers at least this much of it
    min_extent_format: float = 0.9
    # the format's corners may lie this far (of the format) off the scan
    format_slack: float = 0.03
    # pixel size from the marks vs. the file's resolution tag
    max_tag_disagreement: float = 0.03
    # 18r: a fit with no redundancy (three marks, affine) is refused where two of three witnesses
    # contradict it (verdict.unchecked_fit_rule): the file's tag (max_tag_disagreement; the true
    # three-mark fits of the 220 real-frame variants 0-1.6 % off it), the picture area's border it
    # was found in: its scale off by more than this (true fits 0-2.8 %, 0ae1abdc skew1's first
    # askew area; 18o's three scene spots +3.6 %, the global search's on 0cec8b13 +38-40 %) ...
    max_unchecked_area_disagreement: float = 0.03
    # ... and the fit's shape: x and y scales apart by more than this (paper prints 0.4-1.2 %, up
    # to ~1.6 %; 0cec8b13's true crosses on its nominal layout 2.4 %: a witness can be wrong) ...
    max_unchecked_anisotropy: float = 0.02
    # ... or its film axes more than this off square (degrees; film and paper stretch along their
    # own axes, so a print askew stays square: true fits 0.02-0.12, 0cec8b13's 0.32; scene spots
    # taken for marks 0.01-0.58)
    max_unchecked_shear_deg: float = 0.25
    # correlation of a mark's window with its best look-alike
    min_look_alike: float = 0.5
    # ... and by how much more than with the scene's best window
    min_distinct: float = 0.1
    # 18l: a mark below min_look_alike still counts towards the look-alike rule's quorum
    # (named in a doubt, so the scan is at most unverified) when it beats the scene's best
    # window (a maximum over n_scene_windows places) by this much: faint crosses correlate
    # 0.40-0.58 with the others' mean, 0.17-0.21 with the scene (0fe0563c); scene spots
    # taken for marks are within 0.1 of the scene (crops, wrong cameras)
    min_margin_weak: float = 0.25
    # ... and correlate with the marks at least this much
    min_look_alike_weak: float = 0.35
    # places of the scan a mark's window is compared with
    n_scene_windows: int = 64
    # big marks are compared on a pyramid level where they span this (or up to 2x)
    look_alike_mark_px: float = 24.0

    @property
    def nominal_tolerance_mm(self) -> float:
        """The loosest tolerance: nominal certificate positions."""
        return self.tolerances_mm[-1]


PARAMS = Params()
"""The settings stage 1 runs with."""
