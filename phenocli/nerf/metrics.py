"""Image quality: PSNR and SSIM (Wang et al. 2004: 11x11 Gaussian window, σ 1.5)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

__all__ = ["color_aligned", "psnr", "ssim"]


def psnr(a: npt.NDArray, b: npt.NDArray) -> float:
    """PSNR in dB of two images in [0, 1]."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def ssim(a: npt.NDArray, b: npt.NDArray) -> float:
    """Mean SSIM of two ``(h, w, c)`` images in [0, 1], averaged over channels."""
    import cv2

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim == 2:
        a, b = a[:, :, None], b[:, :, None]
    c1, c2 = 0.01**2, 0.03**2

    def blur(x: npt.NDArray) -> npt.NDArray:
        return cv2.GaussianBlur(x, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    vals = []
    for k in range(a.shape[2]):
        x, y = a[:, :, k], b[:, :, k]
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(m[5:-5, 5:-5].mean() if min(m.shape) > 10 else m.mean())
    return float(np.mean(vals))


def color_aligned(render: npt.NDArray, truth: npt.NDArray) -> npt.NDArray[np.float64]:
    """``render`` ``(h, w, 3)`` after the affine colour map (3x3 and an offset, least squares)
    that brings it nearest to ``truth``: a held-out photo's exposure and white balance are not
    known to the model, so its PSNR is also given after this map (as the benchmarks of
    appearance-varying captures do); what is left is the model's error, not the camera's."""
    r = np.asarray(render, np.float64).reshape(-1, 3)
    t = np.asarray(truth, np.float64)[..., :3].reshape(-1, 3)
    X = np.hstack([r, np.ones((len(r), 1))])
    M, *_ = np.linalg.lstsq(X, t, rcond=None)
    return np.clip(X @ M, 0.0, 1.0).reshape(np.shape(render))
