"""Brute-force nearest neighbours of feature descriptors, shared by the stages that match
SIFT features (the tie points' coarse step and overlap tries, the reference's scan-to-
orthophoto matching); each stage applies its own ratio test to the distances."""

from __future__ import annotations

import cv2
import numpy as np


def nearest_two_l2(des_a: np.ndarray, des_b: np.ndarray,
                   rows: int = 1024) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each row of ``des_a``'s nearest and second-nearest row of ``des_b`` by L2 distance:
    ``(nearest index, nearest distance, second distance)``, the distances float32.

    The search is one float32 matrix product per block of ``rows`` (``|b|^2 - 2 a.b +
    |a|^2``) through OpenCV's ``gemm`` (numpy's OpenBLAS with its default threads took
    2.5 x the CPU of one thread here, its second thread spinning on a loaded machine).
    For whole-number descriptors (OpenCV's SIFT gives whole numbers, as uint8 or as
    float32) it is exactly OpenCV's ``BFMatcher(NORM_L2)``: every product, partial sum
    and difference is a whole number below ``2 * 128 * 255**2 < 2**24``, which float32
    holds exactly in any order of summation, and both take the correctly rounded float32
    square root. A tie for the nearest gives equal distances (the index a tie picks does
    not matter to a ratio test, which it fails). Needs at least two rows in ``des_b``.
    """
    a, b = np.asarray(des_a, np.float32), np.asarray(des_b, np.float32)
    bb = np.einsum("ij,ij->i", b, b)
    nearest, dist1, dist2 = [], [], []
    for i0 in range(0, len(a), rows):
        blk = a[i0:i0 + rows]
        d2 = cv2.gemm(blk, b, -2.0, None, 0.0, flags=cv2.GEMM_2_T)
        d2 += bb[None, :]
        r = np.arange(len(blk))
        first = np.argmin(d2, axis=1)
        v1 = d2[r, first]
        d2[r, first] = np.inf
        v2 = d2.min(axis=1)
        aa = np.einsum("ij,ij->i", blk, blk)
        nearest.append(first)
        dist1.append(np.sqrt(np.maximum(v1 + aa, 0.0)))   # 0 floor: rounding on non-whole input
        dist2.append(np.sqrt(np.maximum(v2 + aa, 0.0)))
    if not nearest:
        return np.zeros(0, int), np.zeros(0, np.float32), np.zeros(0, np.float32)
    return np.concatenate(nearest).astype(int), np.concatenate(dist1), np.concatenate(dist2)
