"""Saddle-point candidates of a chessboard image: local maxima of ``-det(Hessian)`` of the smoothed
image, their polarity and edge directions; bilinear sampling."""
from __future__ import annotations

import os

import cv2
import numpy as np

from ..images import read_image, to_gray


def _as_float_gray(image):
    if isinstance(image, (str, os.PathLike)):
        return read_image(image, dtype="float")
    return to_gray(image, "float")


def _as_u8(g):
    """8-bit copy for OpenCV's detectors; a low-contrast image (e.g. 12-bit data) is stretched."""
    lo, hi = np.percentile(g, (0.5, 99.5))
    if hi - lo < 64:
        g = (g - lo) * (255.0 / max(hi - lo, 1e-6))
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)


def _bilinear(img, p):
    """Bilinear samples of ``img`` at points ``p`` (..., 2) = (x, y); NaN outside the image."""
    H, W = img.shape
    x = p[..., 0]
    y = p[..., 1]
    with np.errstate(invalid="ignore"):
        ok = (x >= 0) & (y >= 0) & (x < W - 1) & (y < H - 1)
    x = np.where(ok, x, 0.0)
    y = np.where(ok, y, 0.0)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    i00 = y0.astype(np.intp) * W + x0.astype(np.intp)
    flat = img.ravel()
    v00 = flat[i00]
    v01 = flat[i00 + 1]
    v10 = flat[i00 + W]
    v11 = flat[i00 + W + 1]
    top = v00 + (v01 - v00) * fx
    bot = v10 + (v11 - v10) * fx
    return np.where(ok, top + (bot - top) * fy, np.nan)


def _saddle_candidates(g, sigma, n_expected, upsample=1):
    """Local maxima of the saddle response ``-det(H)`` of the smoothed image.

    Returns positions (M, 2) in original pixels, the Hessians (M, 3) = (Ixx, Ixy, Iyy) and the
    responses (M,)."""
    if upsample > 1:
        g = cv2.resize(g, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_CUBIC)
    elif upsample < 1:
        g = cv2.resize(g, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_AREA)
    G = cv2.GaussianBlur(g, (0, 0), sigma)
    Ixx = cv2.Sobel(G, cv2.CV_32F, 2, 0, ksize=3)
    Iyy = cv2.Sobel(G, cv2.CV_32F, 0, 2, ksize=3)
    Ixy = cv2.Sobel(G, cv2.CV_32F, 1, 1, ksize=3)
    S = cv2.subtract(cv2.multiply(Ixy, Ixy), cv2.multiply(Ixx, Iyy))
    dil = cv2.dilate(S, np.ones((3, 3), np.uint8))
    m = cv2.bitwise_and(cv2.compare(S, dil, cv2.CMP_GE), cv2.compare(S, 0, cv2.CMP_GT))
    m[:1] = m[-1:] = 0
    m[:, :1] = m[:, -1:] = 0
    nz = cv2.findNonZero(m)  # row by row, as np.nonzero
    if nz is None:
        return None
    nz = nz.reshape(-1, 2)  # (x, y) pairs; (M, 1, 2) in OpenCV 4, (M, 2) in 5
    xs, ys = nz[:, 0].astype(np.intp), nz[:, 1].astype(np.intp)
    vals = S[ys, xs]
    if vals.size < 9:
        return None
    k = min(vals.size, max(n_expected, 9))
    ref = np.median(np.partition(vals, vals.size - k)[vals.size - k:])
    keep = vals > 0.04 * ref
    ys, xs, vals = ys[keep], xs[keep], vals[keep].astype(np.float64)
    c = S[ys, xs]
    le, ri = S[ys, xs - 1], S[ys, xs + 1]
    up, dn = S[ys - 1, xs], S[ys + 1, xs]
    dx = 0.5 * (ri - le)
    dy = 0.5 * (dn - up)
    dxx = ri + le - 2 * c
    dyy = up + dn - 2 * c
    dxy = 0.25 * (S[ys + 1, xs + 1] - S[ys + 1, xs - 1] - S[ys - 1, xs + 1] + S[ys - 1, xs - 1])
    det = dxx * dyy - dxy * dxy
    ok = (det > 0) & (dxx < 0)
    sdet = np.where(ok, det, 1.0)
    ox = np.clip(np.where(ok, -(dyy * dx - dxy * dy) / sdet, 0.0), -0.5, 0.5)
    oy = np.clip(np.where(ok, -(dxx * dy - dxy * dx) / sdet, 0.0), -0.5, 0.5)
    P = np.column_stack([xs + ox, ys + oy]).astype(np.float64)
    if upsample != 1:
        P = (P + 0.5) / upsample - 0.5
    H = np.column_stack([Ixx[ys, xs], Ixy[ys, xs], Iyy[ys, xs]]).astype(np.float64)
    return P, H, vals


def _polarity(Ha, Hb):
    """Frobenius product of two Hessians (N, 3): negative for colour-inverted saddles."""
    return Ha[..., 0] * Hb[..., 0] + 2 * Ha[..., 1] * Hb[..., 1] + Ha[..., 2] * Hb[..., 2]


def _unit_hessians(H):
    """Hessians scaled so that ``_polarity`` of two of them is the cosine of their angle."""
    return H / np.sqrt(_polarity(H, H) + 1e-30)[:, None]


def _edge_dirs(H):
    """The two zero directions (asymptotes) of the saddle quadratic forms (N, 3): ~ the edges."""
    a, b, c = H[:, 0], H[:, 1], H[:, 2]
    dif = np.sqrt(((a - c) / 2) ** 2 + b ** 2)
    l1 = (a + c) / 2 + dif
    l2 = (a + c) / 2 - dif
    th = 0.5 * np.arctan2(2 * b, a - c)
    e1 = np.stack([np.cos(th), np.sin(th)], 1)
    e2 = np.stack([-np.sin(th), np.cos(th)], 1)
    phi = np.arctan(np.sqrt(np.clip(l1, 1e-12, None) / np.clip(-l2, 1e-12, None)))
    return (e1 * np.cos(phi)[:, None] + e2 * np.sin(phi)[:, None],
            e1 * np.cos(phi)[:, None] - e2 * np.sin(phi)[:, None])
