"""A small cv2-drawn scene set in the training folder format (development and smoke tests).

Not the renderer: planar benches under a random homography, module quads with frames and a
cell grid, noisy ground, neighbouring rows. The shipped weights are trained on
``inspector dataset make train`` (sitl renderer); this set lets the training loop be
exercised without it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _homography(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Plane (metres, x along the row, y down the slope) -> image px, a random oblique view."""
    scale = rng.uniform(40, 110)  # px per metre at the row centre
    cx, cy = rng.uniform(0.35, 0.65) * w, rng.uniform(0.35, 0.6) * h
    rot = np.radians(rng.uniform(-12, 12))
    a = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]]) * scale
    a[:, 1] *= rng.uniform(0.5, 1.0)  # foreshortening of the slope direction
    persp = rng.uniform(-0.03, 0.03, size=2)
    return np.array([[a[0, 0], a[0, 1], cx], [a[1, 0], a[1, 1], cy], [persp[0], persp[1], 1.0]])


def _warp(hm: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ hm.T
    return p[:, :2] / p[:, 2:3]


def draw_scene(rng: np.random.Generator, w: int = 1920, h: int = 1080) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One scene: (image BGR uint8, instance ids uint16, row-area mask uint8)."""
    ground = rng.uniform(60, 150, size=3)
    img = np.clip(ground + rng.normal(0, 18, (h // 8, w // 8, 1)), 0, 255).astype(np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    img = np.clip(img.astype(np.int16) + rng.integers(-12, 12, (h, w, 1)), 0, 255).astype(np.uint8)
    ids = np.zeros((h, w), np.uint16)
    rows = np.zeros((h, w), np.uint8)
    hm = _homography(rng, w, h)
    portrait = rng.random() < 0.6
    mw, mh = (1.0, 1.7) if portrait else (1.7, 1.0)
    lines = int(rng.choice([2, 2, 3, 4, 5]))
    gap = rng.uniform(0.02, 0.05)
    dark = rng.random() < 0.5
    base = np.array([90, 40, 25]) if dark else np.array([150, 110, 80])
    frame_col = tuple(int(v) for v in rng.uniform(170, 240, 3))
    pitch_m = lines * (mh + gap) + rng.uniform(2.5, 5)
    next_id = 1
    for row_k in (-1, 0, 1):
        y0 = row_k * pitch_m - lines * (mh + gap) / 2
        x = -rng.uniform(20, 40)
        while x < 40:
            cols = int(rng.integers(8, 25))
            for line in range(lines):
                for col in range(cols):
                    u0, v0 = x + col * (mw + gap), y0 + line * (mh + gap)
                    q = _warp(hm, np.array([[u0, v0], [u0 + mw, v0], [u0 + mw, v0 + mh], [u0, v0 + mh]]))
                    if not (np.all(np.isfinite(q)) and np.all(np.abs(q) < 4 * max(w, h))):
                        continue
                    qi = np.round(q).astype(np.int32)
                    col_bgr = tuple(int(c) for c in np.clip(base * rng.uniform(0.85, 1.15), 0, 255))
                    cv2.fillConvexPoly(img, qi, frame_col)
                    inner = q.mean(0) + (q - q.mean(0)) * 0.93
                    cv2.fillConvexPoly(img, np.round(inner).astype(np.int32), col_bgr)
                    for t in np.linspace(0, 1, 7)[1:-1]:  # cell grid
                        a, b = inner[0] + (inner[3] - inner[0]) * t, inner[1] + (inner[2] - inner[1]) * t
                        cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)),
                                 tuple(int(c * 1.3) for c in col_bgr), 1)
                    cv2.fillConvexPoly(ids, qi, int(next_id))
                    next_id += 1
            if row_k == 0:
                outline = _warp(hm, np.array([[x, y0], [x + cols * (mw + gap), y0],
                                              [x + cols * (mw + gap), y0 + lines * (mh + gap)],
                                              [x, y0 + lines * (mh + gap)]]))
                if np.all(np.isfinite(outline)) and np.all(np.abs(outline) < 4 * max(w, h)):
                    cv2.fillConvexPoly(rows, np.round(outline).astype(np.int32), 255)
            x += cols * (mw + gap) + rng.uniform(0.5, 2.0)
    if rng.random() < 0.4:  # a glare blob
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        glare = np.zeros((h, w), np.float32)
        cv2.circle(glare, c, int(rng.uniform(30, 120)), 1.0, -1)
        glare = cv2.GaussianBlur(glare, (0, 0), 25)
        img = np.clip(img + glare[..., None] * rng.uniform(80, 200), 0, 255).astype(np.uint8)
    return img, ids, rows


def make_synthetic_set(out: str | Path, n: int, seed: int = 0, wh: tuple[int, int] = (1920, 1080)) -> Path:
    """Write `n` scenes in the training folder format."""
    out = Path(out)
    for d in ("images", "masks", "rows"):
        (out / d).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    with open(out / "index.csv", "w") as f:
        f.write("file,source\n")
        for i in range(n):
            img, ids, rows = draw_scene(rng, *wh)
            name = f"{i:06d}.png"
            cv2.imwrite(str(out / "images" / name), img)
            cv2.imwrite(str(out / "masks" / name), ids)
            cv2.imwrite(str(out / "rows" / name), rows)
            f.write(f"images/{name},synthetic-cv2\n")
    return out
