"""Geometry of the edge method (paper, appendix B): lines, clustering, Gaussian sphere, graph.

Pure functions on homogeneous image lines ``l = (a, b, c)`` with ``a*u + b*v + c = 0`` and
``a^2 + b^2 = 1`` (so ``|l . (u, v, 1)|`` is the point-line distance in pixels). All pixels
here are *rectified* (undistorted) pixels of the working image; the camera matrix is the one
of that image. :mod:`inspector.vision.edge` runs the image stages and calls these.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# --------------------------------------------------------------------------- lines
def lines_from_hough(rho_theta: np.ndarray) -> np.ndarray:
    """OpenCV Hough ``(rho, theta)`` rows -> normalised homogeneous lines (N, 3).

    OpenCV's line is ``u cos(theta) + v sin(theta) = rho``.
    """
    rt = np.asarray(rho_theta, float)
    rt = rt.reshape(-1, rt.shape[-1])  # HoughLines (N, 1, 2); WithAccumulator (N, 3)
    rho, th = rt[:, 0], rt[:, 1]
    return np.stack([np.cos(th), np.sin(th), -rho], axis=1)


def normalize_lines(lines: np.ndarray) -> np.ndarray:
    """Scale lines (N, 3) so that a^2 + b^2 = 1."""
    l = np.asarray(lines, float).reshape(-1, 3)
    n = np.hypot(l[:, 0], l[:, 1])
    if np.any(n < 1e-12):
        raise ValueError("a line with a = b = 0 (the line at infinity) has no image border points")
    return l / n[:, None]


def line_through(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Normalised line through two image points (u, v) [px]."""
    return normalize_lines(np.cross([p[0], p[1], 1.0], [q[0], q[1], 1.0]))[0]


def border_points(lines: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersections l0, l1 of each line with the image border rectangle.

    The border is the rectangle of pixel centres ``[0, W-1] x [0, H-1]``.

    Returns
    -------
    p0, p1 : (N, 2) the two border points of each line [px] (NaN where it misses the image)
    ok : (N,) bool, the line crosses the image
    """
    return border_points_many(normalize_lines(lines), width, height)


def refine_lines(lines: np.ndarray, pts_px: np.ndarray, band_px: float,
                 extents: np.ndarray | None = None, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares refit of each line to the edge pixels within ``band_px`` of it.

    Both flanks of a bright module frame band fall inside the band, so the refit converges to
    the band's centre line, i.e. the boundary between two modules, below the Hough
    quantisation.

    Parameters
    ----------
    lines : (N, 3) lines; pts_px : (M, 2) edge pixels [px]
    extents : optional (N, 2, 2) segment endpoints; only pixels projecting onto the segment
        (with a margin of band_px) are used
    Returns
    -------
    lines : (N, 3) refined (unchanged where fewer than 5 pixels support a line)
    n_support : (N,) number of pixels used
    """
    l = normalize_lines(lines).copy()
    pts = np.asarray(pts_px, float).reshape(-1, 2)
    count = np.zeros(len(l), int)
    if len(pts) == 0 or len(l) == 0:
        return l, count
    # candidate pixels of every line at once: within 2 bands of the line (and on its segment)
    d_all = np.abs(pts @ l[:, :2].T + l[:, 2])  # (M, N)
    near = d_all < 2.0 * band_px
    if extents is not None:
        e = np.asarray(extents, float).reshape(-1, 2, 2)
        dvec = e[:, 1] - e[:, 0]
        n2 = np.maximum((dvec * dvec).sum(axis=1), 1e-12)
        t = ((pts[:, None, :] - e[None, :, 0]) * dvec[None]).sum(axis=2) / n2  # (M, N)
        m = band_px / np.sqrt(n2)
        near &= (t >= -m) & (t <= 1 + m)
    for i in range(len(l)):
        cand = pts[near[:, i]]
        for _ in range(iterations):
            sel = cand[np.abs(cand @ l[i, :2] + l[i, 2]) < band_px]
            if len(sel) < 5:
                break
            c = sel.mean(axis=0)
            _, _, vt = np.linalg.svd(sel - c, full_matrices=False)
            nrm = vt[1]
            if nrm @ l[i, :2] < 0:
                nrm = -nrm
            l[i] = [nrm[0], nrm[1], -float(nrm @ c)]
            count[i] = len(sel)
    return l, count


def border_points_many(lines: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`border_points` without the per-line loop (vectorised; same results).

    Returns p0, p1 (N, 2) and ok (N,), like :func:`border_points`.
    """
    l = np.asarray(lines, float).reshape(-1, 3)
    n = len(l)
    if n == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, bool)
    xmax, ymax = float(width - 1), float(height - 1)
    a, b, c = l[:, 0], l[:, 1], l[:, 2]
    cand = np.full((n, 4, 2), np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, x in enumerate((0.0, xmax)):
            cand[:, k, 0], cand[:, k, 1] = x, np.where(np.abs(b) > 1e-12, -(a * x + c) / b, np.nan)
        for k, y in enumerate((0.0, ymax)):
            cand[:, 2 + k, 0], cand[:, 2 + k, 1] = np.where(np.abs(a) > 1e-12, -(b * y + c) / a, np.nan), y
    eps = 1e-6
    inside = (np.isfinite(cand).all(axis=2) & (cand[..., 0] >= -eps) & (cand[..., 0] <= xmax + eps)
              & (cand[..., 1] >= -eps) & (cand[..., 1] <= ymax + eps))
    cz = np.where(inside[..., None], cand, np.nan)
    d = np.linalg.norm(cz[:, :, None] - cz[:, None], axis=3)  # (N, 4, 4), NaN for outside points
    d = np.where(np.isfinite(d), d, -1.0)
    flat = np.argmax(d.reshape(n, 16), axis=1)
    j, k = flat // 4, flat % 4
    best = d.reshape(n, 16)[np.arange(n), flat]
    ok = best >= 1e-9
    p0 = np.where(ok[:, None], cand[np.arange(n), j], np.nan)
    p1 = np.where(ok[:, None], cand[np.arange(n), k], np.nan)
    return p0, p1, ok


def sample_segments(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every <= 1 px on many segments at once.

    Segment i gets ``ceil(|p1 - p0|) + 1`` samples from p0 to p1 (both included), as
    ``np.linspace`` would.

    Returns
    -------
    idx : (S,) segment index of each sample; pts : (S, 2) sample points [px];
    start : (N + 1,) offsets of each segment's samples in idx/pts
    """
    p0 = np.asarray(p0, float).reshape(-1, 2)
    p1 = np.asarray(p1, float).reshape(-1, 2)
    seg = p1 - p0
    cnt = np.ceil(np.hypot(seg[:, 0], seg[:, 1])).astype(np.int64) + 1
    start = np.concatenate([[0], np.cumsum(cnt)])
    idx = np.repeat(np.arange(len(p0)), cnt)
    k = np.arange(start[-1]) - start[idx]
    t = k / np.maximum(cnt[idx] - 1, 1)
    return idx, p0[idx] + t[:, None] * seg[idx], start


def refine_lines_raster(lines: np.ndarray, edge_map: np.ndarray, band_px: float,
                        extents: np.ndarray | None = None, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_lines` on an edge image: the pixels are gathered by walking along each line.

    At every 1 px step along the line (its image crossing, or its segment extended by band_px)
    the edge pixels at perpendicular offsets -band..band are collected; the line is refitted
    (TLS) to them. Cost grows with the line length, not with the number of edge pixels. All
    lines are processed together (one gather per iteration, per-line moments by bincount);
    a line with fewer than 5 pixels keeps its last fit and is not refitted again.
    """
    l = normalize_lines(lines).copy()
    h, w = edge_map.shape
    n = len(l)
    count = np.zeros(n, int)
    if n == 0:
        return l, count
    offs = np.arange(-np.ceil(band_px), np.ceil(band_px) + 1)
    active = np.ones(n, bool)
    ext = None if extents is None else np.asarray(extents, float).reshape(-1, 2, 2)
    pad = 2 * int(np.ceil(band_px)) + 2
    padded = np.zeros((h + 2 * pad, w + 2 * pad), bool)
    padded[pad:pad + h, pad:pad + w] = edge_map > 0
    padded = padded.ravel()
    wp = w + 2 * pad
    for _ in range(iterations):
        if ext is not None:
            p0, p1 = ext[:, 0].copy(), ext[:, 1].copy()
            d = p1 - p0
            ln = np.hypot(d[:, 0], d[:, 1])
            active &= ln >= 1e-9
            d = d / np.maximum(ln, 1e-9)[:, None]
            nrm = l[:, :2]
            p0 = p0 - ((p0 * nrm).sum(1) + l[:, 2])[:, None] * nrm - band_px * d
            p1 = p1 - ((p1 * nrm).sum(1) + l[:, 2])[:, None] * nrm + band_px * d
        else:
            p0, p1, ok = border_points_many(l, w, h)
            active &= ok
        ids = np.flatnonzero(active)
        if len(ids) == 0:
            break
        sidx, base, _ = sample_segments(p0[ids], p1[ids])
        li = ids[sidx]
        # lattice points (S, K) looked up in the zero-padded map: no inside test on S x K points
        # (base points are clipped into the padding, where every lookup is a miss)
        bx = np.clip(base[:, 0:1], -pad / 2, w - 1 + pad / 2)
        by = np.clip(base[:, 1:2], -pad / 2, h - 1 + pad / 2)
        u = np.rint(bx + offs[None, :] * l[li, 0:1]).astype(np.int64) + pad
        v = np.rint(by + offs[None, :] * l[li, 1:2]).astype(np.int64) + pad
        flat = (v * wp + u).ravel()
        hidx = np.flatnonzero(padded[flat])
        fh = flat[hidx]
        uh, vh = fh % wp - pad, fh // wp - pad
        lh = li[hidx // len(offs)]
        near = np.abs(uh * l[lh, 0] + vh * l[lh, 1] + l[lh, 2]) < band_px
        key = np.unique((lh[near] * h + vh[near]) * w + uh[near])  # each edge pixel once per line
        li, pix = key // (w * h), key % (w * h)
        x, y = (pix % w).astype(float), (pix // w).astype(float)
        cnt = np.bincount(li, minlength=n).astype(float)
        fit = active & (cnt >= 5)
        active &= fit
        if not fit.any():
            break
        c = np.maximum(cnt, 1.0)
        mx, my = np.bincount(li, x, n) / c, np.bincount(li, y, n) / c
        dx, dy = x - mx[li], y - my[li]
        sxx, syy, sxy = np.bincount(li, dx * dx, n), np.bincount(li, dy * dy, n), np.bincount(li, dx * dy, n)
        phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of the largest spread
        nx, ny = -np.sin(phi), np.cos(phi)
        flip = nx * l[:, 0] + ny * l[:, 1] < 0
        nx, ny = np.where(flip, -nx, nx), np.where(flip, -ny, ny)
        new = np.column_stack([nx, ny, -(nx * mx + ny * my)])
        l[fit] = new[fit]
        count[fit] = cnt[fit].astype(int)
    return l, count


def border_points_1(line, width: int, height: int):
    """:func:`border_points` of one line (plain floats, fast): (p0, p1) arrays or None."""
    a, b, c = float(line[0]), float(line[1]), float(line[2])
    xmax, ymax = float(width - 1), float(height - 1)
    pts = []
    eps = 1e-6
    if abs(b) > 1e-12:
        for x in (0.0, xmax):
            y = -(a * x + c) / b
            if -eps <= y <= ymax + eps:
                pts.append((x, y))
    if abs(a) > 1e-12:
        for y in (0.0, ymax):
            x = -(b * y + c) / a
            if -eps <= x <= xmax + eps:
                pts.append((x, y))
    if len(pts) < 2:
        return None
    best, pair = -1.0, None
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            d = (pts[i][0] - pts[j][0]) ** 2 + (pts[i][1] - pts[j][1]) ** 2
            if d > best:
                best, pair = d, (pts[i], pts[j])
    if best < 1e-18:
        return None
    return np.array(pair[0]), np.array(pair[1])


def hausdorff_line_distance(lines: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pairwise Hausdorff distance of lines inside the image (paper, eq. B.1) [px].

    ``H(L, K) = max(d(l0, K), d(l1, K), d(k0, L), d(k1, L))`` where ``l0, l1`` (``k0, k1``)
    are the intersections of L (K) with the image border and ``d`` is the point-line distance.

    Parameters
    ----------
    lines : (N, 3) homogeneous lines; each must cross the image
    width, height : image size [px]

    Returns
    -------
    (N, N) symmetric matrix with a zero diagonal [px]
    """
    l = normalize_lines(lines)
    p0, p1, ok = border_points(l, width, height)
    if not ok.all():
        raise ValueError(f"lines {np.flatnonzero(~ok).tolist()} do not cross the {width}x{height} image")
    h0 = np.column_stack([p0, np.ones(len(l))])
    h1 = np.column_stack([p1, np.ones(len(l))])
    d0 = np.abs(h0 @ l.T)  # d0[i, j] = d(p0_i, L_j)
    d1 = np.abs(h1 @ l.T)
    d = np.maximum(np.maximum(d0, d1), np.maximum(d0.T, d1.T))
    np.fill_diagonal(d, 0.0)
    return d


def segment_gaps(extents: np.ndarray) -> np.ndarray:
    """Pairwise gap between segments along their common direction [px] (0 when they overlap).

    extents : (N, 2, 2) segment endpoints of near-parallel segments
    """
    e = np.asarray(extents, float).reshape(-1, 2, 2)
    dirs = e[:, 1] - e[:, 0]
    ref = dirs[np.argmax(np.linalg.norm(dirs, axis=1))]
    d = (dirs * np.where(dirs @ ref < 0, -1.0, 1.0)[:, None]).sum(axis=0)  # sign-aligned sum
    d = d / max(np.linalg.norm(d), 1e-12)
    t = e @ d  # (N, 2)
    lo, hi = t.min(axis=1), t.max(axis=1)
    return np.maximum(0.0, np.maximum(lo[:, None], lo[None]) - np.minimum(hi[:, None], hi[None]))


def hausdorff_segment_distance(lines: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """Eq. B.1 with the segments' own end points as border points [px].

    ``H(L, K) = max(d(l0, K), d(l1, K), d(k0, L), d(k1, L))`` where l0, l1 (k0, k1) are the end
    points of segment L (K). Used for the short family, whose lines only exist across a bench:
    measured at the image border, a 1 deg difference between two 40 px fragments of one column
    edge would count as 8 px.
    """
    l = normalize_lines(lines)
    e = np.asarray(extents, float).reshape(-1, 2, 2)
    h0 = np.column_stack([e[:, 0], np.ones(len(l))])
    h1 = np.column_stack([e[:, 1], np.ones(len(l))])
    d0 = np.abs(h0 @ l.T)
    d1 = np.abs(h1 @ l.T)
    d = np.maximum(np.maximum(d0, d1), np.maximum(d0.T, d1.T))
    np.fill_diagonal(d, 0.0)
    return d


def _group_first(labels: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Per label (0..L-1 present), the index of the member with the largest key (first on ties)."""
    order = np.lexsort((-key, labels))
    first = np.ones(len(order), bool)
    first[1:] = labels[order][1:] != labels[order][:-1]
    out = np.zeros(labels.max() + 1, int)
    out[labels[order][first]] = order[first]
    return out


def _split_by_gaps(labels: np.ndarray, extents: np.ndarray, max_gap_px: float) -> np.ndarray:
    """Split each cluster into chains of segments whose gaps along the line are <= max_gap_px.

    Along the direction of the cluster's longest segment, segments sorted by their start
    begin a new chain where they start more than max_gap_px beyond the reach of the ones
    before. Chains are numbered by cluster, then along the line.
    """
    labels = np.asarray(labels)
    if len(labels) == 0:
        return labels.copy()
    _, lab = np.unique(labels, return_inverse=True)
    dirs = extents[:, 1] - extents[:, 0]
    ln = np.hypot(dirs[:, 0], dirs[:, 1])
    ref = dirs[_group_first(lab, ln)]
    ref = ref / np.maximum(np.hypot(ref[:, 0], ref[:, 1]), 1e-12)[:, None]
    t = (extents * ref[lab][:, None, :]).sum(axis=2)  # (N, 2)
    lo, hi = t.min(axis=1), t.max(axis=1)
    order = np.lexsort((lo, lab))
    lab_o, lo_o, hi_o = lab[order], lo[order], hi[order]
    span = float(np.max(np.abs(t))) * 4.0 + 4.0 * max_gap_px + 1.0
    reach = np.maximum.accumulate(hi_o + lab_o * span) - lab_o * span  # running max per cluster
    new = np.ones(len(order), bool)
    new[1:] = (lab_o[1:] != lab_o[:-1]) | (lo_o[1:] > reach[:-1] + max_gap_px)
    out = np.empty_like(labels)
    out[order] = np.cumsum(new) - 1
    return out


def _cut_linkage(z: np.ndarray, n: int, max_distance: float) -> np.ndarray:
    """Flat clusters of a linkage matrix cut at a distance (``fcluster(criterion="distance")``).

    With a monotonic linkage (complete linkage is), the clusters are the unions made by the
    merges of height <= max_distance; labels are numbered 0.. in order of each cluster's
    smallest member.
    """
    parent = np.arange(2 * n - 1)
    for k in range(n - 1):
        if z[k, 2] > max_distance:
            break  # merges are sorted by height
        parent[int(z[k, 0])] = parent[int(z[k, 1])] = n + k
    root = parent.copy()
    while True:  # path compression, all at once
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    _, labels = np.unique(root[:n], return_inverse=True)
    first = np.full(labels.max() + 1, n)
    np.minimum.at(first, labels, np.arange(n))
    rank = np.argsort(np.argsort(first))
    return rank[labels]


def cluster_lines(lines: np.ndarray, weights: np.ndarray, width: int, height: int,
                  max_distance_px: float, extents: np.ndarray | None = None,
                  max_gap_px: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agglomerative clustering of lines with the Hausdorff distance, cut at a threshold.

    scipy's hierarchical clustering (complete linkage: every pair inside a cluster is closer
    than the threshold) stops merging when the inter-cluster distance reaches
    ``max_distance_px``. Each cluster is represented by the weighted vector mean of its
    members' line vectors (signs aligned first). With ``extents`` (segments of the short
    family) the distance uses the segment end points (:func:`hausdorff_segment_distance`) and
    segments further apart along their direction than ``max_gap_px`` are never merged: nearly
    collinear column edges of two different rows stay separate lines.

    Returns
    -------
    mean_lines : (M, 3) normalised representative lines
    cluster_weight : (M,) summed weights of the members
    labels : (N,) cluster index of every input line
    """
    from scipy.cluster.hierarchy import linkage
    from scipy.spatial.distance import squareform

    l = normalize_lines(lines)
    w = np.asarray(weights, float).reshape(-1)
    if len(l) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, int)
    if len(l) == 1:
        return l.copy(), w.copy(), np.zeros(1, int)
    d = hausdorff_line_distance(l, width, height) if extents is None else hausdorff_segment_distance(l, extents)
    z = linkage(squareform(d, checks=False), method="complete")
    labels = _cut_linkage(z, len(l), max_distance_px)
    if extents is not None:
        labels = _split_by_gaps(labels, np.asarray(extents, float).reshape(-1, 2, 2), max_gap_px)
    m = labels.max() + 1
    ref = l[_group_first(labels, w)]  # each cluster's heaviest member sets the sign
    members = l * np.sign((l[:, :2] * ref[labels, :2]).sum(axis=1))[:, None]
    out = np.zeros((m, 3))
    np.add.at(out, labels, members * w[:, None])
    cw = np.bincount(labels, w, m)
    return normalize_lines(out), cw, labels


# --------------------------------------------------------------------------- Gaussian sphere
def great_circle_normals(lines: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Image lines -> unit normals of their great circles on the Gaussian sphere.

    A ray through pixel x is ``d = K^-1 x``; x lies on l iff ``l^T K K^-1 x = (K^T l)^T d = 0``,
    so the plane through the projection centre and the line has normal ``K^T l``.
    """
    n = np.asarray(lines, float).reshape(-1, 3) @ np.asarray(k, float)  # rows: (K^T l)^T
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def vanishing_direction(normals: np.ndarray, weights: np.ndarray | None = None,
                        orthogonal_to: np.ndarray | None = None) -> np.ndarray:
    """Least-squares common point of great circles: unit v minimising sum w_i (n_i . v)^2.

    With ``orthogonal_to = u`` the solution is restricted to the great circle perpendicular to
    u (the vanishing direction of a family perpendicular in 3D to the family of u).
    """
    n = np.asarray(normals, float).reshape(-1, 3)
    w = np.ones(len(n)) if weights is None else np.asarray(weights, float)
    if orthogonal_to is None:
        m = (n * w[:, None]).T @ n
        _, vecs = np.linalg.eigh(m)
        v = vecs[:, 0]
    else:
        u = np.asarray(orthogonal_to, float) / np.linalg.norm(orthogonal_to)
        e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        p = n @ np.column_stack([e1, e2])  # (N, 2)
        _, vecs = np.linalg.eigh((p * w[:, None]).T @ p)
        v = vecs[0, 0] * e1 + vecs[1, 0] * e2
    v = v / np.linalg.norm(v)
    return v if v[2] >= 0 else -v


def robust_vanishing_direction(normals: np.ndarray, weights: np.ndarray, tol_rad: float,
                               orthogonal_to: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vanishing direction of a line family with outliers (exhaustive consensus, then refit).

    Hypotheses are the intersections of great-circle pairs (``n_i x n_j``), or, with
    ``orthogonal_to = u``, the single-line hypotheses ``u x n_i`` that are perpendicular to u.
    Inliers: lines whose great circle passes within ``tol_rad`` of v (``|n . v| < sin tol``).
    The hypothesis with the largest inlier weight is refitted on its inliers.

    Returns
    -------
    v : (3,) unit vanishing direction (z >= 0)
    inliers : (N,) bool
    """
    n = np.asarray(normals, float).reshape(-1, 3)
    w = np.asarray(weights, float).reshape(-1)
    if len(n) == 0:
        raise ValueError("no lines to estimate a vanishing direction from")
    s = np.sin(tol_rad)
    top = np.argsort(-w)[:40]
    if orthogonal_to is None:
        if len(n) == 1:
            return np.array([0.0, 0.0, 1.0]), np.ones(1, bool)
        i, j = np.triu_indices(len(top), 1)
        hyp = np.cross(n[top[i]], n[top[j]])
    else:
        hyp = np.cross(np.asarray(orthogonal_to, float), n[top])
    norm = np.linalg.norm(hyp, axis=1)
    hyp = hyp[norm > 1e-9] / norm[norm > 1e-9, None]
    if len(hyp) == 0:
        hyp = np.array([np.cross(orthogonal_to, [0.0, 0.0, 1.0]) if orthogonal_to is not None else [0, 0, 1.0]])
        hyp /= np.linalg.norm(hyp, axis=1, keepdims=True)
    score = (np.abs(n @ hyp.T) < s).T.astype(float) @ w
    best = hyp[np.argmax(score)]
    inl = np.abs(n @ best) < s
    for _ in range(2):
        v = vanishing_direction(n[inl], w[inl], orthogonal_to) if inl.sum() >= (1 if orthogonal_to is not None else 2) else best
        inl = np.abs(n @ v) < s
    return v, inl


def _rot(delta: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = float(np.linalg.norm(delta))
    if th < 1e-15:
        return np.eye(3)
    k = delta / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def orthogonal_vanishing_directions(n_long: np.ndarray, w_long: np.ndarray, n_short: np.ndarray,
                                    w_short: np.ndarray, tol_rad: float, perp_tol_rad: float,
                                    iterations: int = 4):
    """Vanishing directions of two line families that are perpendicular in 3D.

    1. Each family's direction is found on its own (:func:`robust_vanishing_direction`).
    2. Perpendicularity check: if the two free directions are further than ``perp_tol_rad``
       from perpendicular, the short family has no perpendicular support (all rejected).
    3. Joint refinement: ``v_long = R e1``, ``v_short = R e2`` with one rotation R, Gauss-Newton
       on the weighted residuals ``n_i . v`` of the inliers of both families. Near-parallel
       image lines (vanishing point far outside the image) fix their direction poorly; the
       joint fit lets the better-conditioned family carry the other.

    Returns
    -------
    v_long, v_short : (3,) unit, exactly perpendicular (v_short NaN if rejected)
    in_long, in_short : (N,), (M,) bool inliers
    perp_error_rad : deviation of the free estimates from perpendicularity
    """
    s = np.sin(tol_rad)
    vl, in_l = robust_vanishing_direction(n_long, w_long, tol_rad)
    if len(n_short) == 0:
        return vl, np.full(3, np.nan), in_l, np.zeros(0, bool), np.nan
    if len(n_short) >= 2:
        vs_free, in_s = robust_vanishing_direction(n_short, w_short, tol_rad)
        perp_err = abs(np.pi / 2 - np.arccos(np.clip(abs(float(vl @ vs_free)), 0.0, 1.0)))
    else:
        vs_free, in_s, perp_err = None, np.ones(1, bool), 0.0
    if perp_err > perp_tol_rad:
        # maybe the free short estimate is ill-conditioned: try the constrained one
        vs_c, in_c = robust_vanishing_direction(n_short, w_short, tol_rad, orthogonal_to=vl)
        if (w_short[in_c].sum() < 0.5 * w_short[in_s].sum()) or in_c.sum() < 2:
            return vl, np.full(3, np.nan), in_l, np.zeros(len(n_short), bool), perp_err
        vs_free, in_s = vs_c, in_c
    if vs_free is None:
        vs_free, in_s = robust_vanishing_direction(n_short, w_short, tol_rad, orthogonal_to=vl)
    # initial rotation from the orthogonalised pair (split the correction evenly)
    e1 = vl / np.linalg.norm(vl)
    e2 = vs_free - (vs_free @ e1) * e1
    e2 /= np.linalg.norm(e2)
    r = np.column_stack([e1, e2, np.cross(e1, e2)])
    for _ in range(iterations):
        a, b = r[:, 0], r[:, 1]
        in_l = np.abs(n_long @ a) < s
        in_s = np.abs(n_short @ b) < s
        if in_l.sum() + in_s.sum() < 3:
            break
        nl, ns = n_long[in_l], n_short[in_s]
        res = np.concatenate([nl @ a, ns @ b])
        jac = np.vstack([np.cross(a, nl), np.cross(b, ns)])  # d(n.v)/d delta = (v x n) . delta
        w = np.concatenate([w_long[in_l], w_short[in_s]])
        jw = jac * w[:, None]
        h = jw.T @ jac + 1e-9 * np.eye(3)
        delta = -np.linalg.solve(h, jw.T @ res)
        r = _rot(delta) @ r
    a, b = r[:, 0], r[:, 1]
    in_l = np.abs(n_long @ a) < s
    in_s = np.abs(n_short @ b) < s
    a = a if a[2] >= 0 else -a
    b = b if b[2] >= 0 else -b
    return a, b, in_l, in_s, perp_err


def angle_between_directions_deg(u: np.ndarray, v: np.ndarray) -> float:
    """Angle between two undirected 3D directions [deg] in [0, 90]."""
    c = abs(float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))))
    return float(np.degrees(np.arccos(np.clip(c, 0.0, 1.0))))


# --------------------------------------------------------------------------- graph
@dataclass(frozen=True, slots=True)
class LineGraph:
    """G(V, E) of the paper: vertices at long x short line intersections, edges between
    consecutive vertices on one line that are supported by image edges.

    vertices_px : (M, 2) rectified working pixels
    vertex_lines : (M, 2) (long line index, short line index), indices into the sorted lines
    edges : (K, 2) vertex index pairs (i < j)
    edge_support : (K,) fraction of the segment covered by edge pixels [0..1]
    """

    vertices_px: np.ndarray
    vertex_lines: np.ndarray
    edges: np.ndarray
    edge_support: np.ndarray

    def adjacency(self) -> list[set[int]]:
        adj: list[set[int]] = [set() for _ in range(len(self.vertices_px))]
        for a, b in self.edges:
            adj[int(a)].add(int(b))
            adj[int(b)].add(int(a))
        return adj


def _line_runs(lines: np.ndarray, supported: np.ndarray, max_gap_px: float):
    """Supported runs of every line sampled at 1 px across the image (all lines at once).

    Each line is sampled like ``np.linspace(p0, p1, ceil(|p1 - p0|) + 1)`` between its border
    points; supported samples (``supported[v, u]``) separated by gaps <= max_gap_px form runs.

    Returns
    -------
    pts : (S, 2) samples; start : (N + 1,) offsets of each line's samples; ok : (N,) line
    crosses the image; run_line, run_a, run_b, run_n : (R,) line, first and last local sample
    index and number of supported samples of each run (ordered by line, then along it)
    """
    h, w = supported.shape
    p0, p1, ok = border_points_many(np.asarray(lines, float).reshape(-1, 3), w, h)
    p0, p1 = np.where(ok[:, None], p0, 0.0), np.where(ok[:, None], p1, 0.0)
    seg = p1 - p0
    cnt = np.where(ok, np.ceil(np.hypot(seg[:, 0], seg[:, 1])).astype(np.int64) + 1, 0)
    start = np.concatenate([[0], np.cumsum(cnt)])
    li = np.repeat(np.arange(len(p0)), cnt)
    k = np.arange(start[-1]) - start[li]
    t = k / np.maximum(cnt[li] - 1, 1)
    pts = p0[li] + t[:, None] * seg[li]
    u = np.clip(np.rint(pts[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(pts[:, 1]).astype(np.int64), 0, h - 1)
    idx = np.flatnonzero(supported[v, u])
    s_line, s_k = li[idx], k[idx]
    new = np.ones(len(idx), bool)
    if len(idx) > 1:
        new[1:] = (s_line[1:] != s_line[:-1]) | (np.diff(s_k) > max_gap_px)
    first = np.flatnonzero(new)
    last = np.concatenate([first[1:] - 1, [len(idx) - 1]]) if len(first) else first
    return pts, start, ok, s_line[first], s_k[first], s_k[last], last - first + 1


def support_extents(lines: np.ndarray, extents: np.ndarray, supported: np.ndarray,
                    max_gap_px: float) -> np.ndarray:
    """Grow each segment along its line over the edge-supported runs that touch it.

    The line is sampled at 1 px across the image; supported samples (``supported[v, u]``)
    separated by gaps <= max_gap_px form runs; the new extent is the union of the segment and
    of the runs that overlap it (Hough segments often cover only part of a column edge).

    Parameters
    ----------
    lines : (N, 3); extents : (N, 2, 2) segment endpoints; supported : (H, W) bool
    """
    out = np.asarray(extents, float).reshape(-1, 2, 2).copy()
    if len(out) == 0:
        return out
    pts, start, ok, r_line, r_a, r_b, _ = _line_runs(lines, supported, max_gap_px)
    n = start[1:] - start[:-1]
    p0 = pts[np.minimum(start[:-1], max(len(pts) - 1, 0))] if len(pts) else np.zeros((len(out), 2))
    p1 = pts[np.maximum(start[1:] - 1, 0)] if len(pts) else np.zeros((len(out), 2))
    d = p1 - p0
    ln2 = np.maximum((d * d).sum(axis=1), 1e-18)
    te = ((out - p0[:, None]) * d[:, None]).sum(axis=2) / ln2[:, None] * (n - 1)[:, None]  # sample index of the ends
    lo, hi = te.min(axis=1), te.max(axis=1)
    has = np.zeros(len(out), bool)
    has[r_line] = True
    touch = (r_b >= lo[r_line] - max_gap_px) & (r_a <= hi[r_line] + max_gap_px)
    new_lo, new_hi = lo.copy(), hi.copy()
    np.minimum.at(new_lo, r_line[touch], r_a[touch].astype(float))
    np.maximum.at(new_hi, r_line[touch], r_b[touch].astype(float))
    upd = np.flatnonzero(ok & has)
    for i_lo, arr in ((0, new_lo), (1, new_hi)):
        j = np.clip(np.round(arr[upd]), 0, n[upd] - 1).astype(np.int64)
        out[upd, i_lo] = pts[start[upd] + j]
    return out


def support_runs(lines: np.ndarray, supported: np.ndarray, max_gap_px: float,
                 min_length_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split infinite lines into the segments where edge pixels support them.

    Each line is sampled at 1 px across the image; supported samples separated by gaps
    <= max_gap_px form a run; runs shorter than min_length_px are dropped. A long line through
    two benches that are not collinear (terrain, per-bench mounting) becomes one segment per
    bench, which are then refitted separately.

    Returns
    -------
    parent : (K,) index of the line each run belongs to
    extents : (K, 2, 2) run end points [px]
    support : (K,) number of supported samples of each run
    """
    if len(lines) == 0:
        return np.zeros(0, int), np.zeros((0, 2, 2)), np.zeros(0)
    pts, start, _, r_line, r_a, r_b, r_n = _line_runs(lines, supported, max_gap_px)
    keep = r_b - r_a + 1 >= min_length_px
    r_line, r_a, r_b, r_n = r_line[keep], r_a[keep], r_b[keep], r_n[keep]
    ext = np.stack([pts[start[r_line] + r_a], pts[start[r_line] + r_b]], axis=1).reshape(-1, 2, 2)
    return r_line.astype(int), ext.astype(float), r_n.astype(float)


def intersect(l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """Homogeneous intersections of line arrays (broadcast) -> (..., 2) points (inf if parallel)."""
    x = np.cross(l1, l2)
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[..., :2] / x[..., 2:3]


def segment_support(dist_px: np.ndarray, p: np.ndarray, q: np.ndarray, near_px: float) -> float:
    """Fraction of samples (1 px apart) on segment p-q whose edge distance is <= near_px."""
    n = max(int(np.ceil(np.linalg.norm(q - p))), 2)
    t = np.linspace(0.0, 1.0, n)
    pts = p[None] + t[:, None] * (q - p)[None]
    u = np.clip(np.rint(pts[:, 0]).astype(int), 0, dist_px.shape[1] - 1)
    v = np.clip(np.rint(pts[:, 1]).astype(int), 0, dist_px.shape[0] - 1)
    return float(np.mean(dist_px[v, u] <= near_px))


def _consecutive_alive(alive_mask: np.ndarray, t: np.ndarray):
    """Consecutive alive entries along each row of (alive_mask, t) by t: (row, col_a, col_b)."""
    order = np.argsort(np.where(alive_mask, t, np.inf), axis=1, kind="stable")
    al = np.take_along_axis(alive_mask, order, axis=1)
    valid = al[:, :-1] & al[:, 1:]
    r, k = np.nonzero(valid)
    return r, order[r, k], order[r, k + 1]


def build_line_graph(long_lines: np.ndarray, short_lines: np.ndarray, dist_px: np.ndarray,
                     near_px: float, min_support: float, margin_px: float = 1.0,
                     max_rounds: int = 4, short_extents: np.ndarray | None = None,
                     extent_margin_px: float = 8.0, short_weights: np.ndarray | None = None,
                     min_separation_px: float = 3.0, long_extents: np.ndarray | None = None,
                     long_weights: np.ndarray | None = None,
                     dist_short_px: np.ndarray | None = None) -> LineGraph:
    """Vertices at the long x short intersections, edges between consecutive supported ones.

    ``dist_px`` is the distance transform of the edge map (distance to the nearest edge pixel).
    A candidate vertex is kept only if it is a corner: it has a supported edge on its long line
    *and* on its short line; removing a vertex reconnects its neighbours on the line, so the
    edges are recomputed until nothing changes (a short line of another row crossing a module
    edge must not split that edge).

    Parameters
    ----------
    long_lines, short_lines : (A, 3), (B, 3) lines of the two families (any order)
    dist_px : (H, W) float distance to the nearest edge pixel [px]; with ``dist_short_px``
        it is used for the long lines' edges only and dist_short_px for the short lines'
        (family-specific evidence: edge pixels of the matching gradient direction)
    near_px : a sample is supported when its edge distance is <= near_px [px]
    min_support : minimum supported fraction of a graph edge [0..1]
    short_extents : optional (B, 2, 2) segment endpoints of the short lines: a vertex must lie
        within ``extent_margin_px`` of its short line's segment (a column edge belongs to
        one row; its infinite line must not cut other rows' modules)
    short_weights, min_separation_px : of two vertices on one long line closer than
        min_separation_px (two short lines found for one column edge), only the one on the
        heavier short line is kept
    """
    h, w = dist_px.shape
    la, lb = len(long_lines), len(short_lines)
    if la == 0 or lb == 0:
        return LineGraph(np.zeros((0, 2)), np.zeros((0, 2), int), np.zeros((0, 2), int), np.zeros(0))
    pts = intersect(long_lines[:, None, :], short_lines[None, :, :])  # (A, B, 2)
    alive = (
        np.isfinite(pts).all(axis=2)
        & (pts[..., 0] >= margin_px) & (pts[..., 0] <= w - 1 - margin_px)
        & (pts[..., 1] >= margin_px) & (pts[..., 1] <= h - 1 - margin_px)
    )
    # parameter of each vertex along its long line (direction (-b, a)) and short line
    t_long = pts[..., 0] * (-long_lines[:, None, 1]) + pts[..., 1] * long_lines[:, None, 0]
    t_short = pts[..., 0] * (-short_lines[None, :, 1]) + pts[..., 1] * short_lines[None, :, 0]
    if short_extents is not None:
        ext = np.asarray(short_extents, float).reshape(-1, 2, 2)
        te = ext[..., 0] * (-short_lines[:, None, 1]) + ext[..., 1] * short_lines[:, None, 0]  # (B, 2)
        lo, hi = te.min(axis=1) - extent_margin_px, te.max(axis=1) + extent_margin_px
        alive &= (t_short >= lo[None, :]) & (t_short <= hi[None, :])
    if long_extents is not None:
        ext = np.asarray(long_extents, float).reshape(-1, 2, 2)
        te = ext[..., 0] * (-long_lines[:, None, 1]) + ext[..., 1] * long_lines[:, None, 0]  # (A, 2)
        lo, hi = te.min(axis=1) - extent_margin_px, te.max(axis=1) + extent_margin_px
        alive &= (t_long >= lo[:, None]) & (t_long <= hi[:, None])
    if short_weights is not None and min_separation_px > 0:
        wts = np.asarray(short_weights, float)
        i, j0, j1 = _consecutive_alive(alive, t_long)
        close = np.abs(t_long[i, j1] - t_long[i, j0]) < min_separation_px
        for a, b0, b1 in zip(i[close], j0[close], j1[close]):  # in order: a kill affects the next pair
            if alive[a, b0] and alive[a, b1]:
                alive[a, b0 if wts[b0] < wts[b1] else b1] = False
    if long_weights is not None and min_separation_px > 0:
        wtl = np.asarray(long_weights, float)
        j, i0, i1 = _consecutive_alive(alive.T, t_short.T)
        close = np.abs(t_short[i1, j] - t_short[i0, j]) < min_separation_px
        for b, a0, a1 in zip(j[close], i0[close], i1[close]):
            if alive[a0, b] and alive[a1, b]:
                alive[a0 if wtl[a0] < wtl[a1] else a1, b] = False
    ok_px = dist_px <= near_px
    ok_short_px = ok_px if dist_short_px is None else dist_short_px <= near_px

    # cumulative support along every whole line, sampled at 1 px of its parameter t (all lines
    # at once: one gather, one cumsum; line k's samples start at offset start[k])
    def profiles(lines: np.ndarray, ok_map: np.ndarray):
        p0, p1, ok = border_points_many(lines, w, h)
        d = np.column_stack([-lines[:, 1], lines[:, 0]])
        ta, tb = (p0 * d).sum(axis=1), (p1 * d).sum(axis=1)
        t_lo = np.where(ok, np.floor(np.minimum(ta, tb)), 0.0)
        n_s = np.where(ok, (np.ceil(np.maximum(ta, tb)) - t_lo).astype(np.int64) + 1, 0)
        start = np.concatenate([[0], np.cumsum(n_s)])
        li = np.repeat(np.arange(len(lines)), n_s)
        ts = t_lo[li] + (np.arange(start[-1]) - start[li])
        foot = -lines[:, 2:3] * lines[:, :2]  # the point of each line closest to the origin
        q = foot[li] + ts[:, None] * d[li]
        u = np.clip(np.rint(q[:, 0]).astype(np.int64), 0, w - 1)
        v = np.clip(np.rint(q[:, 1]).astype(np.int64), 0, h - 1)
        cs = np.concatenate([[0], np.cumsum(ok_map[v, u])])
        return t_lo, n_s, start, cs, ok

    prof_long = profiles(long_lines, ok_px)
    prof_short = profiles(short_lines, ok_short_px)

    def support_many(prof, line_idx: np.ndarray, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
        t_lo, n_s, start, cs, ok = prof
        a = np.rint(ta - t_lo[line_idx]).astype(np.int64)
        b = np.rint(tb - t_lo[line_idx]).astype(np.int64)
        i0 = np.maximum(np.minimum(a, b), 0)
        i1 = np.minimum(np.maximum(a, b), n_s[line_idx] - 1)
        good = ok[line_idx] & (i1 > i0)
        s0 = start[line_idx]
        num = cs[np.where(good, s0 + i1 + 1, 0)] - cs[np.where(good, s0 + i0, 0)]
        return np.where(good, num / np.maximum(i1 + 1 - i0, 1), 0.0)

    def edges_of(alive_mask: np.ndarray):
        """Supported edges: (A endpoints (E, 2), B endpoints (E, 2), support (E,)), long first."""
        i, j0, j1 = _consecutive_alive(alive_mask, t_long)
        s_l = support_many(prof_long, i, t_long[i, j0], t_long[i, j1])
        j, i0, i1 = _consecutive_alive(alive_mask.T, t_short.T)
        s_s = support_many(prof_short, j, t_short[i0, j], t_short[i1, j])
        kl, ks = s_l >= min_support, s_s >= min_support
        a = np.concatenate([np.column_stack([i[kl], j0[kl]]), np.column_stack([i0[ks], j[ks]])])
        b = np.concatenate([np.column_stack([i[kl], j1[kl]]), np.column_stack([i1[ks], j[ks]])])
        is_long = np.concatenate([np.ones(kl.sum(), bool), np.zeros(ks.sum(), bool)])
        return a.astype(int), b.astype(int), np.concatenate([s_l[kl], s_s[ks]]), is_long

    for _ in range(max_rounds):
        ea, eb, es, el = edges_of(alive)
        on_long = np.zeros_like(alive)
        on_short = np.zeros_like(alive)
        on_long[ea[el, 0], ea[el, 1]] = on_long[eb[el, 0], eb[el, 1]] = True
        on_short[ea[~el, 0], ea[~el, 1]] = on_short[eb[~el, 0], eb[~el, 1]] = True
        new_alive = alive & on_long & on_short
        if np.array_equal(new_alive, alive):
            break
        alive = new_alive
    else:
        ea, eb, es, el = edges_of(alive)
    ids = -np.ones((la, lb), int)
    vl = np.argwhere(alive)
    ids[vl[:, 0], vl[:, 1]] = np.arange(len(vl))
    ia, ib = ids[ea[:, 0], ea[:, 1]], ids[eb[:, 0], eb[:, 1]]
    keep = (ia >= 0) & (ib >= 0)
    edges_arr = np.column_stack([np.minimum(ia, ib), np.maximum(ia, ib)])[keep].reshape(-1, 2)
    sup = es[keep].astype(float)
    return LineGraph(pts[vl[:, 0], vl[:, 1]].reshape(-1, 2), vl.astype(int), edges_arr, sup)


def simple_4_cycles(adjacency: list[set[int]]) -> list[tuple[int, int, int, int]]:
    """All simple cycles of exactly four vertices, each once, as (a, b, c, d) in cycle order.

    Every cycle a-b-c-d-a is reported once, starting at its smallest vertex a with b < d.
    """
    out = []
    n = len(adjacency)
    for a in range(n):
        nb = sorted(x for x in adjacency[a] if x > a)
        for ib, b in enumerate(nb):
            for d in nb[ib + 1:]:
                for c in adjacency[b] & adjacency[d]:
                    if c > a and c != b and c != d:
                        out.append((a, b, c, d))
    return out


def logical_coordinates(cells: list[tuple[int, int, int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """(line, column) of modules from their adjacency, per connected component.

    Parameters
    ----------
    cells : per module (long_top, short_left, long_bottom, short_right) line indices, where the
        long lines are sorted top to bottom and the short lines left to right

    Two modules sharing a short-line edge (same long pair, short_right == short_left') are
    column neighbours; two sharing a long-line edge (same short pair, long_bottom == long_top')
    are line neighbours. Coordinates are propagated by breadth-first search and shifted so
    that each component starts at (0, 0) at its top-left.

    Returns
    -------
    rc : (N, 2) int (line, column); component : (N,) int component id (largest first)
    """
    n = len(cells)
    by_left = {(lt, lb, sl): k for k, (lt, sl, lb, sr) in enumerate(cells)}
    by_right = {(lt, lb, sr): k for k, (lt, sl, lb, sr) in enumerate(cells)}
    by_top = {(sl, sr, lt): k for k, (lt, sl, lb, sr) in enumerate(cells)}
    by_bottom = {(sl, sr, lb): k for k, (lt, sl, lb, sr) in enumerate(cells)}
    rc = np.zeros((n, 2), int)
    comp = -np.ones(n, int)
    ncomp = 0
    for start in range(n):
        if comp[start] >= 0:
            continue
        comp[start] = ncomp
        queue = [start]
        while queue:
            k = queue.pop()
            lt, sl, lb, sr = cells[k]
            neigh = ((by_left.get((lt, lb, sr)), 0, 1), (by_right.get((lt, lb, sl)), 0, -1),
                     (by_top.get((sl, sr, lb)), 1, 0), (by_bottom.get((sl, sr, lt)), -1, 0))
            for k2, dr, dc in neigh:
                if k2 is not None and comp[k2] < 0:
                    comp[k2] = ncomp
                    rc[k2] = rc[k] + (dr, dc)
                    queue.append(k2)
        ncomp += 1
    if n == 0:
        return rc, comp
    sizes = np.bincount(comp, minlength=ncomp)
    order = np.argsort(-sizes, kind="stable")
    relabel = np.empty(ncomp, int)
    relabel[order] = np.arange(ncomp)
    comp = relabel[comp]
    for c in range(ncomp):
        m = comp == c
        rc[m] -= rc[m].min(axis=0)
    return rc, comp
