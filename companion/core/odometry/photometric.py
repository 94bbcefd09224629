"""Does the fitted motion explain the image? A photometric check of a keyframe -> frame fit. Pure.

Points tracked by KLT (or matched) can agree on a motion that the images do not show: on a frame
without the keyframe's content (sensor noise, a lens cap, another place) LK stays near its
guesses, and guesses are consistent with each other, so the robust fit passes them as motion (in
issue 13 noise frames were "tracked" and sent 8 m off). The check: the current view warped back
into the keyframe by the fit, both reduced ``scale`` times (which averages the sensor noise out
and keeps the ground's pattern), and their normalised cross-correlation over the pixels both
views cover. A true fit of a textured ground correlates well above 0.5; unrelated images near 0.

The KLT tracker's frames are reduced by :func:`pyramid_reduce` (two cv2.pyrDown, the first of
which the KLT coarse pass makes anyway: ~0.03 ms instead of an INTER_AREA resize's ~0.2 ms);
that is a Gaussian rather than a block average, so its NCC differs slightly from the
INTER_AREA one (both views are reduced the same way). The pyrDown blur reaches ~1.5 reduced
pixels into the black outside the view where a block reaches 1, so the pixels along each view's
edge, which the 3 x 3 erosion kept, are darkened: the VO passes ``border_px = 2`` for these views,
which leaves them out. Without it the darkened rims correlated between any two views with the
same border (a keyframe of noise and a frame of noise: NCC 0.29-0.40, passing a threshold of
0.3) and pulled true fits down (the rendered long route at 100 m: median 0.91 against 0.96 with
INTER_AREA, true frames in turns down to 0.46, lost at the 0.5 threshold and re-initialised
~2 m off; notes/s8/route.md).
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["view_ncc", "reduce", "pyramid_reduce"]

_K3 = np.ones((3, 3), np.uint8)


def reduce(image: np.ndarray, scale: int = 4) -> np.ndarray:
    """``image`` (h, w) uint8 averaged over ``scale`` x ``scale`` blocks (cv2 INTER_AREA): what
    :func:`view_ncc` compares (a keyframe's can be made once and passed as ``kf_small``)."""
    h, w = image.shape[:2]
    return cv2.resize(image, (max(1, w // scale), max(1, h // scale)), interpolation=cv2.INTER_AREA)


def pyramid_reduce(image: np.ndarray, half: np.ndarray | None = None) -> np.ndarray:
    """``image`` (h, w) uint8 reduced 4 times by two cv2.pyrDown (Gaussian 5 x 5, every other
    pixel; ``half``: cv2.pyrDown(image) if already made): the reduction of the KLT path's views
    for :func:`view_ncc` (pass both views' as ``kf_small`` and ``small``, scale 4)."""
    return cv2.pyrDown(cv2.pyrDown(image) if half is None else half)


def _trim(img: np.ndarray, px: int) -> np.ndarray:
    """``img`` with the pixels within ``px`` of its invalid (0) region set to 0."""
    # a pixel's (2 px + 1)^2 minimum is > 0 iff no invalid pixel is within px of it (outside
    # the image does not count: borderValue 255)
    m = cv2.erode(img, np.ones((2 * px + 1, 2 * px + 1), np.uint8), borderType=cv2.BORDER_CONSTANT,
                  borderValue=255)
    return cv2.bitwise_and(img, cv2.threshold(m, 0, 255, cv2.THRESH_BINARY)[1])


def view_ncc(kf_image: np.ndarray, image: np.ndarray, H: np.ndarray, scale: int = 4,
             kf_small: np.ndarray | None = None, small: np.ndarray | None = None,
             border_px: int = 0) -> float:
    """NCC of ``kf_image`` and ``image`` (both (h, w) uint8 views, 0 = outside the view) after
    mapping ``image`` into the keyframe by ``H`` (3, 3: keyframe pixel -> image pixel), at
    1/``scale`` resolution; NaN when fewer than 100 pixels overlap or the overlap is flat.
    ``kf_small``, ``small``: ``kf_image``, ``image`` already reduced ``scale`` times (by
    :func:`reduce` if not given; :func:`pyramid_reduce` for scale 4 is the cheap alternative --
    reduce both views the same way). ``border_px``: first drop (set to 0) the reduced views'
    pixels within this many pixels of their invalid region (2 for :func:`pyramid_reduce`'d
    views, whose blur darkened that rim)."""
    a = reduce(kf_image, scale) if kf_small is None else kf_small
    sh, sw = a.shape
    b = reduce(image, scale) if small is None else small
    if border_px > 0:
        # reduced views whose blur reached into the black outside (pyramid_reduce: ~1.5 px):
        # those darkened rims are left out, else they correlate between any two views with
        # the same border (noise on noise: 0.3-0.4) and lower a true fit's NCC
        a, b = _trim(a, border_px), _trim(b, border_px)
    # S^-1 H S with S = diag(scale, scale, 1): the same map between the reduced views
    Hs = np.array(H, np.float64)
    Hs[:2, 2] /= scale
    Hs[2, :2] *= scale
    bw = cv2.warpPerspective(b, Hs, (sw, sh), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if _ncc_sums is not None:
        # the masked sums in one numba pass (integers summed exactly, the means as cv2.mean
        # forms them: the same value as the cv2 path below)
        s = np.zeros(6)
        _ncc_sums(np.ascontiguousarray(a), bw, s)
        n = int(s[0])
        if n < 100:
            return float("nan")
        r = 1.0 / n
        mx, my = s[1] * r, s[2] * r
        sxy = s[3] * r - mx * my
        sxx = s[4] * r - mx * mx
        syy = s[5] * r - my * my
        den = float(np.sqrt(max(sxx, 0.0) * max(syy, 0.0)))
        return float(sxy / den) if den > 1e-9 else float("nan")
    valid = cv2.erode(cv2.min(a, bw), _K3)          # both views cover the 3 x 3 around it
    n = cv2.countNonZero(valid)
    if n < 100:
        return float("nan")
    x = a.astype(np.float32)
    y = bw.astype(np.float32)
    mx, my = cv2.mean(x, valid)[0], cv2.mean(y, valid)[0]
    sxy = cv2.mean(cv2.multiply(x, y), valid)[0] - mx * my
    sxx = cv2.mean(cv2.multiply(x, x), valid)[0] - mx * mx
    syy = cv2.mean(cv2.multiply(y, y), valid)[0] - my * my
    den = float(np.sqrt(max(sxx, 0.0) * max(syy, 0.0)))
    return float(sxy / den) if den > 1e-9 else float("nan")


def _ncc_sums_py(a, b, out):
    """Over the pixels where min(a, b) and its 3 x 3 neighbours (those inside the image: the
    border of cv2.erode's default) are all > 0: out = [count, sum a, sum b, sum ab, sum aa,
    sum bb] (numba kernel of :func:`view_ncc`; the erosion separable, rows then columns)."""
    h, w = a.shape
    row = np.zeros((h, w), np.uint8)          # min(a, b) > 0 on the row's 3 neighbours
    for y in range(h):
        prev = 0
        cur = 1 if (a[y, 0] != 0 and b[y, 0] != 0) else 0
        for x in range(w):
            nxt = 1 if (x + 1 < w and a[y, x + 1] != 0 and b[y, x + 1] != 0) else 0
            if x + 1 >= w:
                nxt = 1                       # outside the image: does not erode
            if x == 0:
                prev = 1
            row[y, x] = prev & cur & nxt
            prev, cur = cur, nxt
    n = sa = sb = sab = saa = sbb = 0
    for y in range(h):
        y0, y1 = max(y - 1, 0), min(y + 1, h - 1)
        for x in range(w):
            if row[y0, x] & row[y, x] & row[y1, x]:
                u = np.int64(a[y, x])
                v = np.int64(b[y, x])
                n += 1
                sa += u
                sb += v
                sab += u * v
                saa += u * u
                sbb += v * v
    out[0], out[1], out[2], out[3], out[4], out[5] = n, sa, sb, sab, saa, sbb


try:  # numba is a core dependency; the cv2 path only keeps imports working without it
    from numba import njit as _njit
    _ncc_sums = _njit(cache=True, nogil=True)(_ncc_sums_py)
except ImportError:  # pragma: no cover
    _ncc_sums = None
