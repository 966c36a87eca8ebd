"""radtri: analytical radial triangulation of scanned aerial film strips.

A digital version of B. Hallert's analytical radial triangulation (1957): fiducial
marks and interior orientation, sub-pixel tie points, y-parallaxes and the tilts
phi and omega, tilt correction, and the radial intersection, strip formation and
ground-control adjustment with full error propagation.
"""

__version__ = "0.1.0"
