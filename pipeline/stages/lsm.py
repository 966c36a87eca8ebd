"""Batched least-squares matching (Gruen 1985) of many patches at once, with torch.

One call refines all tie points of a pair together: the patches are tensors of shape
``(N, T, T)`` (reference templates) and ``(N, S, S)`` (search windows in the other
scan), and every Gauss-Newton step is a handful of batched tensor operations
(``grid_sample`` resampling, batched normal equations ``(N, 8, 8)``,
``torch.linalg.solve``), on the CPU or on a GPU unchanged.

Model (per point)
-----------------
Template pixel at offset ``(dx, dy)`` from the template centre (col, row) corresponds
to the search-window position

    col = a0 + a1 dx + a2 dy,    row = b0 + b1 dx + b2 dy

(window-local pixels, the contract's convention: pixel centres at integers), and
the grey values obey ``g_ref(dx, dy) = r0 + r1 g_search(col, row) + e``: an affine
geometric and a linear radiometric model, 8 parameters
``theta = (a0, a1, a2, b0, b1, b2, r0, r1)``. The window is weighted by ``w(dx, dy)``
(see :func:`window_weights`) so that the centre, where the affine model is best,
dominates.

Precision
---------
Plain least squares gives ``sigma0^2 N^-1`` (``N = J^T W J``), which assumes white
noise. Film grain is spatially correlated (and the search window is resampled,
which correlates it further), so neighbouring residuals are not independent and
``sigma0^2 N^-1`` underestimates the variance about twofold. We use the sandwich
estimator for a stationary noise field instead,

    Cov(theta) = N^-1 (J^T W Sigma W J) N^-1,   Sigma = s^2 K,

where ``K`` is the normalised autocorrelation of the residuals at lags up to
``acf_radius_px`` pooled over all converged points of the batch (grain statistics
are those of the film, the same all over a scan) and ``s^2`` each point's own
weighted residual variance. ``Sigma W J`` is a 2-D convolution of the weighted
Jacobian images with ``K`` (zero outside the window, where ``W = 0``), so the
correction costs one small convolution, not an ``(n x n)`` matrix per point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.geometry import parabolic_peak_offset

__all__ = ["LSMResult", "window_weights", "ncc_search", "lsm_refine", "position_covariance",
           "to_tensor", "matched_position", "residual_autocorrelation"]

N_PARAMS = 8


@dataclass(frozen=True)
class LSMResult:
    """Result of :func:`lsm_refine` for ``N`` points (numpy arrays).

    Attributes
    ----------
    theta : ndarray, shape (N, 8)
        ``(a0, a1, a2, b0, b1, b2, r0, r1)`` in window-local pixels (radiometry on
        the normalised grey values).
    cov_theta : ndarray, shape (N, 8, 8)
        Covariance of ``theta`` (correlated-noise sandwich, see the module docstring).
    cov_theta_white : ndarray, shape (N, 8, 8)
        The plain white-noise ``sigma0^2 N^-1`` (kept for diagnostics).
    converged : ndarray of bool, shape (N,)
    iterations : ndarray of int, shape (N,)
    sigma0 : ndarray, shape (N,)
        Weighted RMS residual, in units of the template's grey-value std.
    correlation : ndarray, shape (N,)
        Weighted correlation of template and resampled search patch at the solution.
    acf_kernel : ndarray, shape (2L+1, 2L+1)
        The pooled normalised residual autocorrelation used for the covariance.
    shift_inflation : ndarray, shape (N,)
        How much freeing the affine and radiometric parameters inflates the variance
        of the shift (trace ratio, >= 1). Large on windows whose texture cannot
        separate shift from shape (a lone edge, a curve): such fits are fragile.
    """

    theta: np.ndarray
    cov_theta: np.ndarray
    cov_theta_white: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    sigma0: np.ndarray
    correlation: np.ndarray
    acf_kernel: np.ndarray
    shift_inflation: np.ndarray


def to_tensor(a: np.ndarray, device: str) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)


def window_weights(size_px: int, taper_px: float) -> np.ndarray:
    """Weights of a ``size x size`` window: flat inside, a cosine taper at the rim.

    The taper (``taper_px`` wide on each side) keeps the weighted fit smooth in the
    window position (no pixel jumps in or out abruptly as the fit moves), while the
    flat centre keeps the effective number of pixels, and hence the precision,
    high. ``taper_px = 0`` gives a flat window.
    """
    h = (size_px - 1) / 2.0
    d = np.abs(np.arange(size_px) - h)            # distance from the centre, per axis
    edge = h + 0.5 - d                              # distance inside the window edge
    if taper_px <= 0:
        w1 = np.ones(size_px)
    else:
        w1 = np.where(edge >= taper_px, 1.0, 0.5 - 0.5 * np.cos(np.pi * np.clip(edge / taper_px, 0, 1)))
    return np.outer(w1, w1)


# ------------------------------------------------------------------ coarse search
def ncc_search(templates: torch.Tensor, windows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised cross-correlation of each template over its own window.

    Parameters
    ----------
    templates : Tensor, shape (N, t, t)
    windows : Tensor, shape (N, t + 2R, t + 2R)
        Search windows already resampled into the template's geometry.

    Returns
    -------
    offset_px : Tensor, shape (N, 2)
        ``(dcol, drow)`` of the best match relative to the window centre, with a
        parabolic sub-pixel fit of the peak.
    peak : Tensor, shape (N,)
        The NCC at the integer peak.
    """
    n, t, _ = templates.shape
    size = windows.shape[-1]
    radius = (size - t) // 2
    tz = templates - templates.mean(dim=(1, 2), keepdim=True)
    tz = tz / tz.square().sum(dim=(1, 2), keepdim=True).sqrt().clamp_min(1e-12)
    k = 2 * radius + 1
    # Cross-correlation of every template with its own window by batched FFT (a
    # grouped convolution with a different kernel per point is slow on the CPU).
    box = F.avg_pool2d(windows[:, None], t, stride=1)[:, 0] * (t * t)     # window sums
    box2 = F.avg_pool2d(windows[:, None].square(), t, stride=1)[:, 0] * (t * t)
    spec = torch.fft.rfft2(windows) * torch.conj(torch.fft.rfft2(tz, s=(size, size)))
    num = torch.fft.irfft2(spec, s=(size, size))[:, :k, :k]
    var = (box2 - box.square() / (t * t)).clamp_min(1e-12)
    ncc = num / var.sqrt()
    flat = ncc.reshape(n, -1)
    peak, idx = flat.max(dim=1)
    r, c = idx // k, idx % k

    rows = torch.arange(n, device=windows.device)
    rm, rp = (r - 1).clamp(0, k - 1), (r + 1).clamp(0, k - 1)
    cm, cp = (c - 1).clamp(0, k - 1), (c + 1).clamp(0, k - 1)
    dr = parabolic_peak_offset(ncc[rows, rm, c], peak, ncc[rows, rp, c], eps=1e-9)
    dc = parabolic_peak_offset(ncc[rows, r, cm], peak, ncc[rows, r, cp], eps=1e-9)
    offset = torch.stack([c.to(ncc.dtype) + dc - radius, r.to(ncc.dtype) + dr - radius], dim=1)
    return offset, peak


# ------------------------------------------------------------------ LSM
def _sample(stack: torch.Tensor, col: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    """Bicubic samples of ``stack`` (N, C, S, S) at window pixels ``col``, ``row`` (N, T, T)."""
    s = stack.shape[-1]
    grid = torch.stack([2.0 * col / (s - 1) - 1.0, 2.0 * row / (s - 1) - 1.0], dim=-1)
    return F.grid_sample(stack, grid, mode="bicubic", padding_mode="border", align_corners=True)


def _gradients(windows: torch.Tensor) -> torch.Tensor:
    """Stack of (image, d/dcol, d/drow) by central differences, shape (N, 3, S, S)."""
    gx = torch.zeros_like(windows)
    gy = torch.zeros_like(windows)
    gx[:, :, 1:-1] = 0.5 * (windows[:, :, 2:] - windows[:, :, :-2])
    gy[:, 1:-1, :] = 0.5 * (windows[:, 2:, :] - windows[:, :-2, :])
    return torch.stack([windows, gx, gy], dim=1)


def _normalise(templates: torch.Tensor, windows: torch.Tensor):
    """Grey values to zero mean, unit std per point (radiometry then starts at r0=0, r1=1)."""
    tm = templates.mean(dim=(1, 2), keepdim=True)
    ts = templates.std(dim=(1, 2), keepdim=True).clamp_min(1e-6)
    wm = windows.mean(dim=(1, 2), keepdim=True)
    ws = windows.std(dim=(1, 2), keepdim=True).clamp_min(1e-6)
    return (templates - tm) / ts, (windows - wm) / ws


def lsm_refine(templates: torch.Tensor, windows: torch.Tensor, affine0: np.ndarray,
               weights: np.ndarray, *, max_iterations: int = 30, tol_px: float = 0.002,
               max_step_px: float = 1.0, acf_radius_px: int = 3,
               acf_kernel: np.ndarray | None = None) -> LSMResult:
    """Refine the affine + radiometric match of every template in its search window.

    Parameters
    ----------
    templates : Tensor, shape (N, T, T)
        Reference patches (grey, any scale), centred on the reference pixel.
    windows : Tensor, shape (N, S, S)
        Search windows of the other scan, float, no NaN.
    affine0 : ndarray, shape (N, 2, 3)
        Initial ``[[a0, a1, a2], [b0, b1, b2]]`` (window-local pixels per template
        offset in pixels).
    weights : ndarray, shape (T, T)
        Window weights (see :func:`window_weights`).
    max_iterations : int
        Gauss-Newton iterations at most.
    tol_px : float
        Converged when no template corner or centre moves by more than this in a step.
    max_step_px : float
        Clamp of one step's shift (keeps far-off starts from flying away).
    acf_radius_px : int
        Largest lag of the residual autocorrelation used for the covariance.
    acf_kernel : ndarray, shape (2 acf_radius_px + 1,) * 2, optional
        A known residual autocorrelation (e.g. pooled over a bigger batch of the same
        scans) instead of the one estimated from this batch; use it for batches too
        small to estimate their own.

    Returns
    -------
    LSMResult
    """
    device = templates.device
    n, t, _ = templates.shape
    h = (t - 1) / 2.0
    tmpl, win = _normalise(templates, windows)
    stack = _gradients(win)
    w = torch.as_tensor(weights, dtype=torch.float32, device=device)
    off = torch.arange(t, dtype=torch.float32, device=device) - h
    dy, dx = torch.meshgrid(off, off, indexing="ij")               # (T, T)
    ux, uy = dx / h, dy / h                                         # scaled offsets (conditioning)

    # Scaled parameters: (a0, a1 h, a2 h, b0, b1 h, b2 h, r0, r1), float64 for the solve.
    theta = torch.zeros(n, N_PARAMS, dtype=torch.float64, device=device)
    a = torch.as_tensor(affine0, dtype=torch.float64, device=device)
    theta[:, 0], theta[:, 1], theta[:, 2] = a[:, 0, 0], a[:, 0, 1] * h, a[:, 0, 2] * h
    theta[:, 3], theta[:, 4], theta[:, 5] = a[:, 1, 0], a[:, 1, 1] * h, a[:, 1, 2] * h
    theta[:, 7] = 1.0
    active = torch.ones(n, dtype=torch.bool, device=device)
    converged = torch.zeros(n, dtype=torch.bool, device=device)
    iterations = torch.zeros(n, dtype=torch.int64, device=device)
    corners = torch.tensor([[0.0, 0.0], [1, 1], [1, -1], [-1, 1], [-1, -1]],
                           dtype=torch.float64, device=device)       # scaled offsets

    for it in range(max_iterations):
        idx = torch.nonzero(active).squeeze(1)
        if idx.numel() == 0:
            break
        resid, J, _, inside = _linearise(theta[idx], stack[idx], tmpl[idx], ux, uy)
        # Normal equations accumulated in float32 (grey values are normalised, the
        # parameters scaled), solved in float64.
        Jw = (J * w).reshape(idx.numel(), N_PARAMS, -1)
        Jf = J.reshape(idx.numel(), N_PARAMS, -1)
        Nmat = (Jw @ Jf.transpose(1, 2)).double()
        rhs = (Jw @ resid.reshape(idx.numel(), -1, 1)).double()
        Nmat = Nmat + 1e-9 * torch.eye(N_PARAMS, dtype=torch.float64, device=device)
        step = torch.linalg.solve(Nmat, rhs)[..., 0]
        # Clamp the shift part of the step (far-off starts).
        shift = step[:, [0, 3]]
        scale = (max_step_px / shift.norm(dim=1).clamp_min(1e-12)).clamp(max=1.0)
        step = step * scale[:, None]
        theta[idx] = theta[idx] + step
        iterations[idx] += 1
        # Largest move of the template centre and corners in this step.
        mc = step[:, None, 0] + step[:, None, 1] * corners[:, 0] + step[:, None, 2] * corners[:, 1]
        mr = step[:, None, 3] + step[:, None, 4] * corners[:, 0] + step[:, None, 5] * corners[:, 1]
        move = torch.sqrt(mc.square() + mr.square()).amax(dim=1)
        done = (move < tol_px) & inside
        lost = ~inside | ~torch.isfinite(step).all(dim=1)
        converged[idx[done]] = True
        active[idx[done | lost]] = False
        theta[idx[lost]] = torch.where(torch.isfinite(theta[idx[lost]]), theta[idx[lost]],
                                       torch.zeros_like(theta[idx[lost]]))

    resid, J, g, inside = _linearise(theta, stack, tmpl, ux, uy)
    converged &= inside
    known = None if acf_kernel is None else torch.as_tensor(acf_kernel, dtype=torch.float32, device=device)
    cov, cov_white, sigma0, corr, kernel, vif = _covariance(resid, J, g, tmpl, w, converged,
                                                            acf_radius_px, known)
    # Unscale: theta_scaled = D theta with D = diag(1, h, h, 1, h, h, 1, 1).
    d = torch.tensor([1, h, h, 1, h, h, 1, 1], dtype=torch.float64, device=device)
    theta_u = theta / d
    cov_u = cov / (d[:, None] * d[None, :])
    cov_w = cov_white / (d[:, None] * d[None, :])
    return LSMResult(theta=theta_u.cpu().numpy(), cov_theta=cov_u.cpu().numpy(),
                     cov_theta_white=cov_w.cpu().numpy(), converged=converged.cpu().numpy(),
                     iterations=iterations.cpu().numpy(), sigma0=sigma0.cpu().numpy(),
                     correlation=corr.cpu().numpy(), acf_kernel=kernel.cpu().numpy(),
                     shift_inflation=vif.cpu().numpy())


def _linearise(theta: torch.Tensor, stack: torch.Tensor, tmpl: torch.Tensor,
               ux: torch.Tensor, uy: torch.Tensor):
    """Residuals, Jacobian images (N, 8, T, T), resampled patch and an in-window flag."""
    s = stack.shape[-1]
    f = theta.to(torch.float32)
    col = f[:, 0, None, None] + f[:, 1, None, None] * ux + f[:, 2, None, None] * uy
    row = f[:, 3, None, None] + f[:, 4, None, None] * ux + f[:, 5, None, None] * uy
    smp = _sample(stack, col, row)
    g, gx, gy = smp[:, 0], smp[:, 1], smp[:, 2]
    r0, r1 = f[:, 6, None, None], f[:, 7, None, None]
    resid = tmpl - (r0 + r1 * g)
    rgx, rgy = r1 * gx, r1 * gy
    J = torch.stack([rgx, rgx * ux, rgx * uy, rgy, rgy * ux, rgy * uy, torch.ones_like(g), g], dim=1)
    inside = (col >= 1) & (col <= s - 2) & (row >= 1) & (row <= s - 2)
    return resid, J, g, inside.all(dim=(1, 2))


def _covariance(resid, J, g, tmpl, w, converged, radius, known=None):
    """Sandwich covariance under stationary correlated noise (module docstring)."""
    n, t, _ = resid.shape
    sw = w.sum()
    n_eff = sw.square() / w.square().sum()
    ms = (w * resid.square()).sum(dim=(1, 2)) / sw
    s2 = ms * n_eff / (n_eff - N_PARAMS)                          # per-point noise variance
    sigma0 = s2.sqrt()
    kernel = residual_autocorrelation(resid, w, converged, radius) if known is None else known
    Jw = J * w                                                     # (N, 8, T, T)
    Nmat = (Jw.reshape(n, N_PARAMS, -1) @ J.reshape(n, N_PARAMS, -1).transpose(1, 2)).double()
    Nmat = Nmat + 1e-9 * torch.eye(N_PARAMS, dtype=torch.float64, device=J.device)
    Ninv = torch.linalg.inv(Nmat)
    kw = F.conv2d(Jw.reshape(n * N_PARAMS, 1, t, t), kernel[None, None],
                  padding=radius).reshape(n, N_PARAMS, -1)
    M = (Jw.reshape(n, N_PARAMS, -1) @ kw.transpose(1, 2)).double()
    M = 0.5 * (M + M.transpose(1, 2))
    s2d = s2.to(torch.float64)[:, None, None]
    cov = s2d * (Ninv @ M @ Ninv)
    # White-noise figure with the weighted sigma0 (weights as if they were 1/variance).
    cov_white = s2d * Ninv
    # Weighted correlation of template and (radiometrically adjusted) resampled patch.
    tm = (w * tmpl).sum(dim=(1, 2)) / sw
    gm = (w * g).sum(dim=(1, 2)) / sw
    a, b = tmpl - tm[:, None, None], g - gm[:, None, None]
    corr = (w * a * b).sum(dim=(1, 2)) / ((w * a * a).sum(dim=(1, 2)) * (w * b * b).sum(dim=(1, 2))).sqrt().clamp_min(1e-12)
    shift = [0, 3]
    Nss_inv = torch.linalg.inv(Nmat[:, shift][:, :, shift])
    vif = (Ninv[:, 0, 0] + Ninv[:, 3, 3]) / (Nss_inv[:, 0, 0] + Nss_inv[:, 1, 1]).clamp_min(1e-30)
    return cov, cov_white, sigma0, corr, kernel, vif


def residual_autocorrelation(resid: torch.Tensor, w: torch.Tensor, use: torch.Tensor,
                             radius: int) -> torch.Tensor:
    """Normalised autocorrelation ``K`` (2r+1, 2r+1) of the residuals, pooled over points.

    Each point's residuals are scaled to unit weighted RMS first, so that no single
    point (a poor fit, a dust speck) dominates; products are weighted by
    ``sqrt(w(x) w(x + lag))``. Lags beyond ``radius`` are taken as uncorrelated.
    With fewer than 5 usable points the white-noise kernel is returned.
    """
    t = resid.shape[-1]
    if int(use.sum()) < 5:
        k = torch.zeros(2 * radius + 1, 2 * radius + 1, dtype=torch.float32, device=resid.device)
        k[radius, radius] = 1.0
        return k
    e = resid[use]
    e = e / ((w * e.square()).sum(dim=(1, 2), keepdim=True) / w.sum()).sqrt().clamp_min(1e-12)
    sw = w.sqrt()
    size = (2 * t, 2 * t)                       # zero padding: linear, not circular, lags
    ac = torch.fft.irfft2(torch.fft.rfft2(e * sw, s=size).abs().square().sum(0), s=size)
    aw = torch.fft.irfft2(torch.fft.rfft2(sw, s=size).abs().square(), s=size)
    lags = torch.arange(-radius, radius + 1, device=resid.device) % (2 * t)
    k = (ac[lags][:, lags] / (aw[lags][:, lags].clamp_min(1e-12) * e.shape[0])).to(torch.float32)
    k = k / k[radius, radius].clamp_min(1e-12)
    # Symmetrise (the true autocorrelation is even) and keep it positive semi-definite
    # in effect: negative side lobes are estimation noise at these lags.
    k = 0.5 * (k + k.flip(0).flip(1))
    return k


def position_covariance(cov_theta: np.ndarray, offset_px: np.ndarray) -> np.ndarray:
    """Covariance (N, 2, 2) of the matched position of template offset ``(dx, dy)`` (N, 2).

    The matched position is ``(a0 + a1 dx + a2 dy, b0 + b1 dx + b2 dy)``.
    """
    n = cov_theta.shape[0]
    G = np.zeros((n, 2, N_PARAMS))
    G[:, 0, 0] = 1.0
    G[:, 0, 1], G[:, 0, 2] = offset_px[:, 0], offset_px[:, 1]
    G[:, 1, 3] = 1.0
    G[:, 1, 4], G[:, 1, 5] = offset_px[:, 0], offset_px[:, 1]
    return G @ cov_theta @ G.transpose(0, 2, 1)


def matched_position(theta: np.ndarray, offset_px: np.ndarray) -> np.ndarray:
    """Window-local position (N, 2) matched to template offset ``(dx, dy)`` (N, 2)."""
    col = theta[:, 0] + theta[:, 1] * offset_px[:, 0] + theta[:, 2] * offset_px[:, 1]
    row = theta[:, 3] + theta[:, 4] * offset_px[:, 0] + theta[:, 5] * offset_px[:, 1]
    return np.column_stack([col, row])
