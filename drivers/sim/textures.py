"""Procedural textures for the simulated worlds (OpenCV drawing, seeded, deterministic).

Every image here is drawn by this module — no photographs — and each one is
deliberately rich in corners, text and high-contrast edges so that ORB / SIFT /
AKAZE feature matching (the localiser) finds plenty of keypoints on them.

``texture_for(kind, seed)`` returns a BGR uint8 image. The same (kind, seed)
always gives the same pixels, so a template image rendered for an object
matches the object in the simulator. Object-class kinds are the recogniser's
classes (``water_bottle``, ``power_outlet``, ``robot``, ``trash_can``); the
other kinds dress the scene (``wall``, ``floor``, ``white_box``, ``person``,
``door``) and never carry object-class artwork, so a wall is never mistaken
for an object.

Image sizes: the renderer stretches an object texture over the whole surface
(a cylinder's circumference × height, a box face, a plate's front), so the
aspect ratio below matches the physical surface the worlds give the class.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
LETTERS = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789"
WORDS = (
    "ROBOT", "LAB", "AQUA", "PURE", "MOUNTAIN", "SPRING", "ECO", "RECYCLE", "CAUTION", "220V",
    "VISION", "NAV", "SLAM", "MAP", "DATA", "KEEP", "CLEAN", "FRESH", "CLASS", "TEST",
)


def _rng(kind: str, seed: int) -> np.random.Generator:
    # kind is folded into the seed so two kinds with the same seed differ.
    h = sum((i + 1) * ord(c) for i, c in enumerate(kind))
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, h])


def _col(rng: np.random.Generator, lo: int = 0, hi: int = 255) -> tuple[int, int, int]:
    return tuple(int(v) for v in rng.integers(lo, hi + 1, size=3))


def _word(rng: np.random.Generator, n: int | None = None) -> str:
    if n is None and rng.random() < 0.6:
        return str(rng.choice(WORDS))
    n = n or int(rng.integers(3, 7))
    return "".join(rng.choice(list(LETTERS), size=n))


def _text(img, rng, text, org, scale, color, thick=None, font=None):
    font = FONTS[int(rng.integers(len(FONTS)))] if font is None else font
    thick = thick or max(1, int(scale * 2))
    cv2.putText(img, text, org, font, scale, color, thick, cv2.LINE_AA)


def _barcode(img, rng, x, y, w, h):
    cv2.rectangle(img, (x, y), (x + w, y + h), (255, 255, 255), -1)
    cx = x + 3
    while cx < x + w - 3:
        bw = int(rng.integers(1, 4))
        if rng.random() < 0.55:
            cv2.rectangle(img, (cx, y + 3), (cx + bw - 1, y + h - 8), (0, 0, 0), -1)
        cx += bw
    _text(img, rng, "".join(rng.choice(list("0123456789"), size=8)), (x + 3, y + h - 1), 0.3, (0, 0, 0), 1,
          cv2.FONT_HERSHEY_PLAIN)


def _logo(img, rng, cx, cy, r, color):
    """An abstract logo: concentric shapes, a star or a chevron stack — corner-rich."""
    kind = int(rng.integers(3))
    if kind == 0:
        cv2.circle(img, (cx, cy), r, color, -1, cv2.LINE_AA)
        cv2.circle(img, (cx, cy), int(r * 0.65), (255, 255, 255), -1, cv2.LINE_AA)
        pts = np.array([[cx - r // 2, cy + r // 3], [cx, cy - r // 2], [cx + r // 2, cy + r // 3]], np.int32)
        cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
    elif kind == 1:
        n = int(rng.integers(5, 8))
        ang = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False) + rng.random()
        rad = np.where(np.arange(2 * n) % 2 == 0, r, r * 0.45)
        pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
        cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
        cv2.circle(img, (cx, cy), max(2, r // 5), (255, 255, 255), -1, cv2.LINE_AA)
    else:
        for i in range(3):
            yy = cy - r + i * (2 * r // 3)
            pts = np.array([[cx - r, yy + r // 3], [cx, yy], [cx + r, yy + r // 3], [cx + r, yy + r // 2],
                            [cx, yy + r // 6], [cx - r, yy + r // 2]], np.int32)
            cv2.fillPoly(img, [pts], color, cv2.LINE_AA)


def _speckle(img, rng, amount: float):
    noise = rng.normal(0.0, amount, size=img.shape[:2]).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 1.2)
    out = img.astype(np.float32) + noise[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


# --- object classes -------------------------------------------------------------------------


def _water_bottle(rng) -> np.ndarray:
    # 0.22 m circumference × 0.25 m high (r = 0.035 m)
    h, w = 512, 448
    img = np.zeros((h, w, 3), np.uint8)
    # translucent blue plastic with ribs
    base = np.array([205, 170, 120], np.float32) + rng.uniform(-15, 15, 3)
    img[:] = np.clip(base, 0, 255).astype(np.uint8)
    for y in range(0, h, 14):
        cv2.line(img, (0, y), (w, y), tuple(int(v) for v in np.clip(base - 45, 0, 255)), 2)
    # cap
    cap = _col(rng, 20, 120)
    cv2.rectangle(img, (0, 0), (w, 40), (cap[0], cap[1], 200), -1)
    for x in range(0, w, 9):
        cv2.line(img, (x, 0), (x, 40), (40, 40, 120), 1)
    # label band
    y0, y1 = 170, 390
    label_bg = (250, 250, 250)
    cv2.rectangle(img, (0, y0), (w, y1), label_bg, -1)
    brand = _col(rng, 0, 200)
    cv2.rectangle(img, (0, y0), (w, y0 + 28), brand, -1)
    cv2.rectangle(img, (0, y1 - 22), (w, y1), brand, -1)
    # waves
    xs = np.arange(0, w, 2)
    for k in range(3):
        ys = (y0 + 60 + k * 12 + 8 * np.sin(xs / 18.0 + k)).astype(np.int32)
        cv2.polylines(img, [np.stack([xs, ys], 1).astype(np.int32)], False, (200, 120, 30), 2, cv2.LINE_AA)
    _logo(img, rng, 70, y0 + 110, 40, brand)
    _text(img, rng, _word(rng), (130, y0 + 100), 1.2, (30, 30, 30), 3)
    _text(img, rng, "NATURAL WATER", (130, y0 + 140), 0.6, (60, 60, 60), 1)
    _text(img, rng, f"{int(rng.integers(3, 15)) * 50} ml", (130, y0 + 175), 0.8, brand, 2)
    _barcode(img, rng, 330, y0 + 120, 100, 70)
    _text(img, rng, _word(rng, 4), (10, y0 + 22), 0.7, (255, 255, 255), 2)
    return _speckle(img, rng, 3.0)


def _power_outlet(rng) -> np.ndarray:
    # front of a wall plate, 0.12 m wide × 0.12 m high (a double socket)
    h, w = 256, 256
    plate = 235 + int(rng.integers(-8, 8))
    img = np.full((h, w, 3), plate, np.uint8)
    cv2.rectangle(img, (4, 4), (w - 5, h - 5), (150, 150, 150), 2)
    cv2.rectangle(img, (14, 14), (w - 15, h - 15), (200, 200, 200), 1)
    for sx in (0, 1):
        cx = 70 + sx * 116
        cy = 128
        cv2.circle(img, (cx, cy), 46, (185, 185, 185), -1, cv2.LINE_AA)
        cv2.circle(img, (cx, cy), 46, (90, 90, 90), 2, cv2.LINE_AA)
        cv2.circle(img, (cx, cy), 38, (215, 215, 215), -1, cv2.LINE_AA)
        # the holes: dark, sharp-edged
        for dx in (-15, 15):
            cv2.circle(img, (cx + dx, cy), 7, (15, 15, 15), -1, cv2.LINE_AA)
        cv2.rectangle(img, (cx - 6, cy - 36), (cx + 6, cy - 28), (110, 110, 110), -1)
        cv2.rectangle(img, (cx - 6, cy + 28), (cx + 6, cy + 36), (110, 110, 110), -1)
    # screws
    for sx, sy in ((128, 30), (128, 226)):
        cv2.circle(img, (sx, sy), 8, (120, 120, 120), -1, cv2.LINE_AA)
        cv2.line(img, (sx - 6, sy), (sx + 6, sy), (40, 40, 40), 2)
    # a switch and a rating label
    cv2.rectangle(img, (100, 190), (156, 214), (90, 90, 200), -1)
    cv2.rectangle(img, (100, 190), (156, 200), (60, 60, 160), -1)
    _text(img, rng, "220V~16A", (70, 60), 0.55, (60, 60, 60), 1, cv2.FONT_HERSHEY_SIMPLEX)
    _text(img, rng, _word(rng, 3), (20, 240), 0.4, (80, 80, 80), 1, cv2.FONT_HERSHEY_SIMPLEX)
    return _speckle(img, rng, 2.0)


def _robot(rng) -> np.ndarray:
    # one face of a small robot: 0.2 m wide × 0.2 m high
    h, w = 320, 320
    body = _col(rng, 30, 90)
    img = np.full((h, w, 3), body, np.uint8)
    # chassis panels with bolts
    for (x0, y0, x1, y1) in ((10, 10, 150, 120), (170, 10, 310, 120), (10, 140, 310, 230)):
        cv2.rectangle(img, (x0, y0), (x1, y1), (200, 200, 200), 2)
        for bx, by in ((x0 + 8, y0 + 8), (x1 - 8, y0 + 8), (x0 + 8, y1 - 8), (x1 - 8, y1 - 8)):
            cv2.circle(img, (bx, by), 4, (230, 230, 230), -1, cv2.LINE_AA)
    # "eyes" / sensors
    for cx in (80, 240):
        cv2.circle(img, (cx, 65), 34, (20, 20, 20), -1, cv2.LINE_AA)
        cv2.circle(img, (cx, 65), 22, (200, 160, 40), -1, cv2.LINE_AA)
        cv2.circle(img, (cx, 65), 8, (255, 255, 255), -1, cv2.LINE_AA)
    # LED strip and a vent grille
    for i in range(10):
        c = ((0, 0, 255), (0, 255, 0), (255, 128, 0))[int(rng.integers(3))]
        cv2.rectangle(img, (25 + i * 28, 150), (40 + i * 28, 162), c, -1)
    for i in range(12):
        cv2.line(img, (30 + i * 22, 175), (30 + i * 22, 220), (15, 15, 15), 4)
    # wheels at the bottom and a name tag
    cv2.rectangle(img, (0, 240), (w, h), (25, 25, 25), -1)
    for cx in (60, 260):
        cv2.circle(img, (cx, 285), 30, (60, 60, 60), -1, cv2.LINE_AA)
        for a in range(0, 360, 45):
            p = (int(cx + 26 * np.cos(np.radians(a))), int(285 + 26 * np.sin(np.radians(a))))
            cv2.line(img, (cx, 285), p, (140, 140, 140), 2)
    cv2.rectangle(img, (110, 255), (210, 300), (240, 240, 240), -1)
    _text(img, rng, "EPOR", (118, 290), 0.9, (0, 0, 160), 2, cv2.FONT_HERSHEY_DUPLEX)
    _text(img, rng, _word(rng, 3) + "-" + str(int(rng.integers(10, 99))), (20, 135), 0.5, (255, 255, 255), 1)
    return _speckle(img, rng, 3.0)


def _trash_can(rng) -> np.ndarray:
    # 0.94 m circumference (r = 0.15 m) × 0.35 m high
    h, w = 256, 704
    body = np.array([70, 120, 60], np.float32) + rng.uniform(-25, 25, 3)
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = np.clip(body, 0, 255).astype(np.uint8)
    dark = tuple(int(v) for v in np.clip(body * 0.55, 0, 255))
    # ribs and a rim
    for x in range(0, w, 16):
        cv2.line(img, (x, 30), (x, h - 20), dark, 3)
    cv2.rectangle(img, (0, 0), (w, 26), (40, 40, 40), -1)
    cv2.rectangle(img, (0, h - 16), (w, h), (35, 35, 35), -1)
    # two printed panels (front and back), each with a recycling-style logo and text
    for k, px in enumerate((60, 410)):
        cv2.rectangle(img, (px, 50), (px + 250, 220), (235, 235, 235), -1)
        cv2.rectangle(img, (px, 50), (px + 250, 220), (20, 20, 20), 3)
        c = (40, 110, 30) if k == 0 else (30, 30, 150)
        cx, cy, r = px + 60, 130, 42
        for i in range(3):
            a0 = np.radians(i * 120 - 90)
            tri = np.array([[cx + r * np.cos(a0), cy + r * np.sin(a0)],
                            [cx + r * np.cos(a0 + 1.7), cy + r * np.sin(a0 + 1.7)],
                            [cx + 0.4 * r * np.cos(a0 + 0.9), cy + 0.4 * r * np.sin(a0 + 0.9)]], np.int32)
            cv2.fillPoly(img, [tri], c, cv2.LINE_AA)
        _text(img, rng, "RECYCLE" if k == 0 else "WASTE", (px + 112, 115), 0.75, (20, 20, 20), 2,
              cv2.FONT_HERSHEY_DUPLEX)
        _text(img, rng, _word(rng, 4), (px + 112, 160), 0.8, c, 2, cv2.FONT_HERSHEY_SIMPLEX)
        _text(img, rng, "NO " + _word(rng, 3), (px + 112, 200), 0.5, (60, 60, 60), 1, cv2.FONT_HERSHEY_SIMPLEX)
    # hazard stripes between the panels
    for x0 in (320, 670):
        for i in range(-4, 12):
            y = 40 + i * 20
            pts = np.array([[x0, y], [x0 + 30, y + 20], [x0 + 30, y + 30], [x0, y + 10]], np.int32)
            cv2.fillPoly(img, [pts], (0, 200, 240))
    # centre the RECYCLE panel: the renderer puts the texture's centre column at the can's front
    img = np.ascontiguousarray(np.roll(img, w // 2 - 185, axis=1))
    return _speckle(img, rng, 3.0)


# --- scene dressing -------------------------------------------------------------------------


def _wall(rng) -> np.ndarray:
    """4 m × 2.5 m of painted plaster with posters, notes and a skirting board."""
    h, w = 640, 1024  # 256 px per metre
    paint = np.array([215, 222, 226], np.float32) + rng.uniform(-20, 15, 3)
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = np.clip(paint, 0, 255).astype(np.uint8)
    img = _speckle(img, rng, 6.0)
    # skirting board (bottom 8 cm)
    cv2.rectangle(img, (0, h - 20), (w, h), (120, 130, 140), -1)
    cv2.line(img, (0, h - 21), (w, h - 21), (80, 90, 100), 2)
    # posters at eye/camera height: geometric charts, text blocks, grids
    n = int(rng.integers(2, 4))
    xs = np.sort(rng.choice(np.arange(40, w - 260, 20), size=n, replace=False))
    for x in xs:
        pw, ph = int(rng.integers(150, 240)), int(rng.integers(160, 260))
        y = int(rng.integers(h - 40 - ph - 200, h - 40 - ph))
        bg = _col(rng, 150, 255)
        cv2.rectangle(img, (x, y), (x + pw, y + ph), bg, -1)
        cv2.rectangle(img, (x, y), (x + pw, y + ph), (40, 40, 40), 2)
        style = int(rng.integers(3))
        if style == 0:  # bar chart
            for i in range(6):
                bh = int(rng.integers(20, ph - 60))
                cv2.rectangle(img, (x + 15 + i * (pw - 30) // 6, y + ph - 20 - bh),
                              (x + 5 + (i + 1) * (pw - 30) // 6, y + ph - 20), _col(rng, 0, 200), -1)
        elif style == 1:  # grid of squares
            for i in range(4):
                for j in range(4):
                    if rng.random() < 0.6:
                        sx, sy = x + 15 + i * (pw - 30) // 4, y + 40 + j * (ph - 55) // 4
                        cv2.rectangle(img, (sx, sy), (sx + (pw - 30) // 5, sy + (ph - 55) // 5), _col(rng, 0, 180), -1)
        else:  # circles and lines
            for _ in range(6):
                cv2.circle(img, (x + int(rng.integers(20, pw - 20)), y + int(rng.integers(40, ph - 20))),
                           int(rng.integers(6, 25)), _col(rng, 0, 200), -1, cv2.LINE_AA)
            for _ in range(4):
                cv2.line(img, (x + int(rng.integers(10, pw - 10)), y + int(rng.integers(40, ph - 10))),
                         (x + int(rng.integers(10, pw - 10)), y + int(rng.integers(40, ph - 10))),
                         _col(rng, 0, 120), 2, cv2.LINE_AA)
        _text(img, rng, _word(rng), (x + 8, y + 28), 0.7, (20, 20, 20), 2)
    # sticky notes and a light switch-less cable duct
    for _ in range(int(rng.integers(2, 6))):
        sx, sy = int(rng.integers(0, w - 40)), int(rng.integers(h - 380, h - 60))
        cv2.rectangle(img, (sx, sy), (sx + 30, sy + 30), (90, 230, 250), -1)
        cv2.line(img, (sx + 4, sy + 10), (sx + 25, sy + 10), (80, 80, 80), 1)
        cv2.line(img, (sx + 4, sy + 18), (sx + 22, sy + 18), (80, 80, 80), 1)
    yd = int(rng.integers(h - 300, h - 120))
    cv2.rectangle(img, (0, yd), (w, yd + 10), (235, 235, 235), -1)
    cv2.line(img, (0, yd + 10), (w, yd + 10), (170, 170, 170), 1)
    return img


def _floor(rng) -> np.ndarray:
    """1 m × 1 m: four 0.5 m vinyl tiles with speckle and grout lines."""
    h = w = 512
    img = np.zeros((h, w, 3), np.uint8)
    base = np.array([150, 160, 165], np.float32) + rng.uniform(-25, 25, 3)
    for i in range(2):
        for j in range(2):
            tint = np.clip(base + rng.uniform(-12, 12, 3), 0, 255)
            img[i * 256:(i + 1) * 256, j * 256:(j + 1) * 256] = tint.astype(np.uint8)
    img = _speckle(img, rng, 14.0)
    # random darker flecks give the floor features without looking like an object
    for _ in range(120):
        cv2.circle(img, (int(rng.integers(w)), int(rng.integers(h))), int(rng.integers(1, 3)),
                   tuple(int(v) for v in np.clip(base * 0.6, 0, 255)), -1)
    for k in (0, 256):
        cv2.line(img, (0, k), (w, k), (95, 100, 105), 3)
        cv2.line(img, (k, 0), (k, h), (95, 100, 105), 3)
    return img


def _white_box(rng) -> np.ndarray:
    """A white cardboard box / table side (1 m × 0.5 m): tape seams, handling marks."""
    h, w = 256, 512
    img = np.full((h, w, 3), 238, np.uint8)
    img = _speckle(img, rng, 4.0)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (200, 200, 200), 2)
    cv2.rectangle(img, (w // 2 - 20, 0), (w // 2 + 20, h), (180, 200, 215), -1)  # tape
    cv2.rectangle(img, (0, h // 2 - 12), (w, h // 2 + 12), (180, 200, 215), -1)
    for _ in range(2):
        x, y = int(rng.integers(20, w - 120)), int(rng.integers(20, h - 60))
        pts = np.array([[x, y + 30], [x + 20, y], [x + 40, y + 30], [x + 28, y + 30], [x + 28, y + 55],
                        [x + 12, y + 55], [x + 12, y + 30]], np.int32)
        cv2.fillPoly(img, [pts], (90, 90, 90), cv2.LINE_AA)
        _text(img, rng, "THIS SIDE UP", (x + 50, y + 35), 0.5, (90, 90, 90), 1, cv2.FONT_HERSHEY_SIMPLEX)
    _text(img, rng, "No." + str(int(rng.integers(100, 999))), (20, h - 20), 0.6, (120, 120, 120), 1,
          cv2.FONT_HERSHEY_SIMPLEX)
    return img


def _person(rng) -> np.ndarray:
    """Clothes around a standing person (circumference 1.26 m × 1.7 m)."""
    h, w = 340, 252
    img = np.zeros((h, w, 3), np.uint8)
    shirt, trousers = _col(rng, 30, 220), _col(rng, 20, 90)
    img[: h // 8] = (60, 90, 140)  # head/hair
    img[h // 8: h // 2] = shirt
    img[h // 2:] = trousers
    for y in range(h // 8, h // 2, 12):
        cv2.line(img, (0, y), (w, y), tuple(int(c * 0.7) for c in shirt), 3)
    cv2.rectangle(img, (0, h - 20), (w, h), (20, 20, 20), -1)  # shoes
    return _speckle(img, rng, 4.0)


def _door(rng) -> np.ndarray:
    h, w = 512, 224
    img = np.full((h, w, 3), (60, 100, 150), np.uint8)
    img = _speckle(img, rng, 8.0)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (30, 50, 80), 6)
    cv2.rectangle(img, (30, 40), (w - 30, 220), (50, 85, 130), 3)
    cv2.rectangle(img, (30, 260), (w - 30, h - 40), (50, 85, 130), 3)
    cv2.circle(img, (w - 30, 250), 8, (180, 180, 190), -1)
    return img


_KINDS = {
    "water_bottle": _water_bottle,
    "power_outlet": _power_outlet,
    "robot": _robot,
    "trash_can": _trash_can,
    "wall": _wall,
    "floor": _floor,
    "white_box": _white_box,
    "person": _person,
    "door": _door,
}

TEXTURE_KINDS = tuple(_KINDS)


@lru_cache(maxsize=64)
def _cached(kind: str, seed: int) -> np.ndarray:
    img = _KINDS[kind](_rng(kind, seed))
    img.setflags(write=False)
    return img


def texture_for(kind: str, seed: int = 0) -> np.ndarray:
    """The BGR uint8 texture of ``kind`` (see ``TEXTURE_KINDS``) drawn with ``seed``.

    Deterministic: equal arguments give equal pixels. The returned array is
    read-only and shared (copy it before drawing on it).
    """
    if kind not in _KINDS:
        raise ValueError(f"unknown texture kind {kind!r}: choose one of {', '.join(_KINDS)}")
    return _cached(kind, int(seed))
