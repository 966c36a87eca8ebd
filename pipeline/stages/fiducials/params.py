"""The detection settings of stage 1 (scan-independent; in overview pixels, mm or fractions)."""

from __future__ import annotations



from pipeline.stages.marks import (POINT_SYMMETRIC)



# Detection settings (scan-independent; in overview pixels, mm or fractions).
MIN_SPAN_FRACTION = 0.5        # the mark pattern spans at least this much of the scan
MAX_ROTATION_DEG = 12.0        # nominal orientation +- 10 degrees, with a margin
SCALE_STEP = 1.2               # ratio between template scales at the coarse level
AREA_MARK_MARGIN = 0.6         # at a known scale, the overview level as for marks this much smaller (>= 10 px)
FRAME_SCALE_SLACK = 1.03       # at the frame search's marks: their scale is known to this factor ...
FRAME_WINDOW_MM = 3.0          # ... and the marks lie within this of them (a U notch's apex 2 mm off its body)
MIN_COARSE_SCORE = 0.35        # correlation of a candidate
MAX_CANDIDATES = 120           # per pattern search, after non-maximum suppression
PER_MARK_CANDIDATES = 12       # per mark and scale, where that mark can lie
MIN_CANDIDATE_SYMMETRY = 0.3   # point-symmetric marks: a frame corner or an edge is not one
MIN_FINE_SCORE = 0.5           # correlation of a mark at full resolution
MIN_FINE_SCORE_IDENTIFIED = 0.3  # ... where the consensus has placed a candidate already
MIN_SYMMETRY = 0.5             # point-symmetry score of a fitted mark
MAX_RMS_PX = 3.0               # residuals above this (and MAX_RMS_UM) make a fit not credible
MAX_RMS_UM = 1500.0            # nominal certificate positions: the renderer scatters them N(0, 0.5 mm)
TOLERANCES_MM = (0.7, 2.0)     # how far a mark may lie from where the certificate puts it:
                               # calibrated positions first, then nominal ones (off by up to ~0.5 mm)
NOMINAL_TOLERANCE_MM = TOLERANCES_MM[-1]
MIN_FOUND_FRACTION = 0.6       # fewer marks found than this: wrong camera file, or no marks
WARN_RMS_PX = 1.0
MAX_PIXEL_ANISOTROPY = 0.03    # |size_col / size_row - 1| of a credible scan
MAX_EXTENT_FORMAT = 1.5        # a whole-frame scan is at most this much larger than the format ...
MIN_EXTENT_FORMAT = 0.9        # ... and covers at least this much of it
FORMAT_SLACK = 0.03            # the format's corners may lie this far (of the format) off the scan
MAX_TAG_DISAGREEMENT = 0.03    # pixel size from the marks vs. the file's resolution tag
MIN_LOOK_ALIKE = 0.5           # correlation of a mark's window with its best look-alike
MIN_DISTINCT = 0.1             # ... and by how much more than with the scene's best window
N_SCENE_WINDOWS = 64           # places of the scan a mark's window is compared with
LOOK_ALIKE_MARK_PX = 24.0      # big marks are compared on a pyramid level where they span this (or up to 2x)
MIN_TEMPLATE_SYMMETRY = 0.8    # a template this point-symmetric is centred by symmetry
REJECT_PX = 3.0                # a mark predicted worse than this by the others is rejected
# Without a shape hint: the point-symmetric designs, arms upright and diagonal (either polarity),
# and notches cut into the frame's edge.
NO_HINT_SHAPES = ("cross", "cross@45", "dot", "ring", "circle_cross", "circle_cross@45", "notch_edge")
NO_HINT_FALLBACK = ("notch",)  # searched too when those leave marks unfound (slower: 8 directions)
ENOUGH_DISTINCT = 0.75         # fewer distinct marks than this fraction: other designs are tried too
BLOB_DESIGNS = ("dot",)        # designs that fit any compact blob: cross-checked as notches
SYMMETRIC_NO_HINT = tuple(sh for sh in NO_HINT_SHAPES if sh.split("@")[0] in POINT_SYMMETRIC)
NO_HINT_SIZE_FACTORS = (0.5,)  # marks this much smaller than the default searched too (no clear answer)
DESIGN_SCORE_MARGIN = 0.1      # a design's template fits the marks this much better: it is theirs
SECOND_CHANCE_MAX_RMS_MM = 0.1  # marks of the smaller-size search fit the certificate this well (affine)
RIVAL_REACH = 2.0              # designs whose marks lie further apart (mark sizes) found different things
MIN_NOTCH_FIT = 0.9             # correlation of a notch's edge model with its window, to trust it
NOTCH_SHAPE_TOLERANCE = 0.15   # a notch's half angle or radius this far off the others': not one of them
NOTCH_SHAPE_TOLERANCE_PX = 2.0  # ... or, for small notches, this many px over their size
NOTCH_BLUR_RATIO = 1.5         # ... its edges' blur this many times the others' (or less)
NOTCH_TURN_TOLERANCE_DEG = 3.0  # ... or it points this far off the others' common turn
DESIGN_DISAGREEMENT_PX = 1.0   # two designs that both fit the marks centre them this far apart: a doubt
