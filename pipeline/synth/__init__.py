"""Synthetic strip renderer: scanned aerial film strips with exact ground truth.

>>> from pipeline.synth import render_case, load_truth, CASES, StripCase
>>> case_dir = render_case("nominal", out_dir, seed=0, n_photos=3)   # doctest: +SKIP
>>> truth = load_truth(case_dir)                                       # doctest: +SKIP

See docs/renderer.md.
"""

from pipeline.synth.cases import CASES, StripCase, make_case
from pipeline.synth.render import render_case, render_strip
from pipeline.synth.truth import Truth, load_truth

__all__ = ["render_case", "render_strip", "load_truth", "CASES", "StripCase", "Truth", "make_case"]
