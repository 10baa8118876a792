"""Procedural cars: body loft, cabin, four wheels, lamps and optional extras, with their materials."""

from __future__ import annotations

import math

import numpy as np

from .mesh import _X, _Y, _Z, Part, _loft, _part, _ring_superellipse, beam, box, cylinder
from .paint import (
    _hsv,
    _jitter,
    _painter,
    _pat_cabin,
    _pat_light,
    _pat_paint,
    _pat_tire,
    _pat_trim,
    _random_bright,
    _seed,
)

# --------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------

_CAR_PAINTS = (
    ((0.93, 0.93, 0.92), 0.18), ((0.06, 0.06, 0.07), 0.14), ((0.70, 0.71, 0.73), 0.14),
    ((0.38, 0.39, 0.41), 0.10), ((0.62, 0.05, 0.06), 0.09), ((0.08, 0.20, 0.52), 0.09),
    ((0.10, 0.28, 0.18), 0.04), ((0.85, 0.65, 0.08), 0.04), ((0.85, 0.35, 0.05), 0.04),
)


def _car_paint(rng) -> tuple[float, float, float]:
    weights = np.array([w for _, w in _CAR_PAINTS])
    if rng.random() < 1.0 - weights.sum():
        return _hsv(rng.random(), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.85))
    k = int(rng.choice(len(_CAR_PAINTS), p=weights / weights.sum()))
    return _jitter(rng, _CAR_PAINTS[k][0], 0.08)


# --------------------------------------------------------------------------
# Cars
# --------------------------------------------------------------------------

# Per style: ranges (lo, hi) in metres or fractions of the length from the front.
_CAR_STYLES = {
    "sedan": dict(L=(4.3, 5.1), W=(1.70, 1.90), clear=(0.13, 0.19), h=(0.55, 0.70), ch=(0.38, 0.48),
                  s0=(0.28, 0.36), ws=(0.12, 0.18), roof=(0.18, 0.28), rear=(0.10, 0.16),
                  nose=(0.50, 0.70), tail=(0.85, 1.0), wr=(0.30, 0.36), p=(2.8, 4.0)),
    "hatchback": dict(L=(3.6, 4.4), W=(1.60, 1.80), clear=(0.13, 0.18), h=(0.55, 0.70), ch=(0.42, 0.52),
                      s0=(0.25, 0.33), ws=(0.12, 0.18), roof=(0.30, 0.40), rear=(0.06, 0.12),
                      nose=(0.50, 0.70), tail=(0.95, 1.0), wr=(0.28, 0.34), p=(2.8, 4.0)),
    "wagon": dict(L=(4.4, 5.0), W=(1.70, 1.90), clear=(0.13, 0.19), h=(0.55, 0.70), ch=(0.42, 0.50),
                  s0=(0.28, 0.34), ws=(0.12, 0.16), roof=(0.42, 0.52), rear=(0.03, 0.08),
                  nose=(0.50, 0.70), tail=(0.95, 1.0), wr=(0.30, 0.36), p=(3.0, 4.5)),
    "suv": dict(L=(4.2, 5.0), W=(1.80, 2.00), clear=(0.20, 0.30), h=(0.65, 0.85), ch=(0.50, 0.65),
                s0=(0.27, 0.33), ws=(0.08, 0.14), roof=(0.45, 0.55), rear=(0.02, 0.06),
                nose=(0.65, 0.85), tail=(0.95, 1.0), wr=(0.36, 0.44), p=(3.5, 6.0)),
    "coupe": dict(L=(4.0, 4.7), W=(1.75, 1.95), clear=(0.10, 0.14), h=(0.48, 0.60), ch=(0.32, 0.40),
                  s0=(0.32, 0.40), ws=(0.16, 0.22), roof=(0.10, 0.18), rear=(0.16, 0.26),
                  nose=(0.40, 0.60), tail=(0.85, 1.0), wr=(0.30, 0.35), p=(2.5, 3.5)),
    "van": dict(L=(4.4, 5.3), W=(1.80, 2.00), clear=(0.15, 0.20), h=(0.50, 0.65), ch=(0.85, 1.10),
                s0=(0.08, 0.16), ws=(0.06, 0.12), roof=(0.66, 0.76), rear=(0.01, 0.04),
                nose=(0.60, 0.80), tail=(0.95, 1.0), wr=(0.32, 0.38), p=(4.0, 7.0)),
    "pickup": dict(L=(4.8, 5.6), W=(1.80, 2.00), clear=(0.22, 0.32), h=(0.70, 0.85), ch=(0.50, 0.60),
                   s0=(0.27, 0.32), ws=(0.08, 0.12), roof=(0.12, 0.18), rear=(0.01, 0.03),
                   nose=(0.70, 0.85), tail=(0.95, 1.0), wr=(0.36, 0.42), p=(4.0, 6.0)),
}
_CAR_STYLE_P = {"sedan": 0.24, "hatchback": 0.16, "wagon": 0.1, "suv": 0.18, "coupe": 0.12,
                "van": 0.08, "pickup": 0.12}


def _build_car(rng) -> tuple[list[Part], dict]:
    """Car: body loft, cabin (tapered, sloped), 4 wheels, lamps, optional grille/spoiler/rack/bed."""
    styles = list(_CAR_STYLE_P)
    style = styles[int(rng.choice(len(styles), p=np.array([_CAR_STYLE_P[s] for s in styles])))]
    spec = _CAR_STYLES[style]

    def U(key):
        lo, hi = spec[key]
        return float(rng.uniform(lo, hi))

    L, W, c, h, ch = U("L"), U("W"), U("clear"), U("h"), U("ch")
    s0 = U("s0")
    s1 = s0 + U("ws")
    s2 = min(s1 + U("roof"), 0.93)
    s3 = min(s2 + U("rear"), 0.955)
    nose_h, tail_h = U("nose"), U("tail")
    wr = U("wr")
    ww = float(rng.uniform(0.18, 0.32))
    power = U("p")
    tumble = float(rng.uniform(0.0, 0.08))
    wheelbase = L * float(rng.uniform(0.56, 0.65))
    front_overhang = (L - wheelbase) * float(rng.uniform(0.42, 0.55))
    paint = _car_paint(rng)
    accent = _random_bright(rng) if rng.random() < 0.5 else _jitter(rng, (0.95, 0.95, 0.95))
    stripe = ("none", "racing", "side")[int(rng.choice(3, p=[0.65, 0.15, 0.2]))]

    parts: list[Part] = []
    # Body: rounded cross-sections lofted nose (-Z) to tail (+Z).
    hood_mid = nose_h + 0.08 + (1.0 - nose_h - 0.08) * float(rng.uniform(0.55, 0.8))
    st = [(0.0, nose_h, 0.07, 0.86), (0.025, nose_h + 0.08, 0.01, 0.95),
          (0.5 * s0, hood_mid, 0.0, 0.99), (s0, 1.0, 0.0, 1.0)]
    if s3 < 0.95:
        st.append((s3, 1.0, 0.0, 1.0))
    st += [(0.975, tail_h, 0.01, 0.97), (1.0, tail_h - 0.05, 0.08, 0.9)]
    rings = []
    for s, top, bot, wsc in st:
        y0, y1 = c + bot, c + h * top
        rings.append(_ring_superellipse([0.0, 0.5 * (y0 + y1), -L / 2 + s * L], _X, _Y,
                                        0.5 * W * wsc, 0.5 * (y1 - y0), 16, power, taper_top=tumble))
    parts.append(_part("body", "paint", _loft(rings)))
    body_top_s = np.array([x[0] for x in st])
    body_top_y = np.array([c + h * x[1] for x in st])

    def body_top(z):
        return float(np.interp((z + L / 2) / L, body_top_s, body_top_y))

    # Cabin: rounded plan-view rings lofted upwards, sloped windscreen and rear window.
    belt = c + h
    wb = 0.5 * W * (0.93 - tumble)
    wt = wb * (1.0 - float(rng.uniform(0.1, 0.22)))
    rp = float(rng.uniform(3.0, 6.0))
    zb0, zb1 = -L / 2 + s0 * L, -L / 2 + s3 * L
    zt0, zt1 = -L / 2 + s1 * L, -L / 2 + s2 * L
    cab = []
    for t, shrink in ((0.0, 1.0), (0.85, 1.0), (1.0, 0.96)):
        z0, z1 = zb0 + t * (zt0 - zb0), zb1 + t * (zt1 - zb1)
        a = (wb + t * (wt - wb)) * shrink
        cab.append(_ring_superellipse([0.0, belt - 0.04 + t * (ch + 0.04), 0.5 * (z0 + z1)], _X, _Z,
                                      a, 0.5 * (z1 - z0) * shrink, 16, rp))
    parts.append(_part("cabin", "cabin", _loft(cab)))
    roof_y = belt + ch

    # Wheels: cylinders along X; the lowest vertex of each sits exactly at y = 0.
    z_front = -L / 2 + front_overhang
    z_rear = z_front + wheelbase
    outer = 0.5 * W + float(rng.uniform(-0.03, 0.02))
    k = 0
    for z in (z_front, z_rear):
        for sx in (-1.0, 1.0):
            parts.append(cylinder(f"wheel_{k}", "tire", [sx * (outer - ww), wr, z], [sx * outer, wr, z],
                                  wr, n=24, ref=-_Y))
            k += 1

    # Lamps on the nose and tail.
    hl_w, hl_h = float(rng.uniform(0.18, 0.34)), float(rng.uniform(0.07, 0.14))
    hl_x = min(0.5 * W * float(rng.uniform(0.55, 0.72)), 0.5 * W * 0.84 - hl_w / 2)
    hl_y = c + h * nose_h * float(rng.uniform(0.62, 0.8))
    tl_w, tl_h = float(rng.uniform(0.15, 0.35)), float(rng.uniform(0.06, 0.14))
    tl_x = min(0.5 * W * float(rng.uniform(0.6, 0.75)), 0.5 * W * 0.84 - tl_w / 2)
    tl_y = c + h * tail_h * float(rng.uniform(0.7, 0.85))
    for i, sx in enumerate((-1.0, 1.0)):
        parts.append(box(f"headlight_{i}", "headlight", [sx * hl_x, hl_y, -L / 2 + 0.02],
                         [hl_w, hl_h, 0.07]))
    for i, sx in enumerate((-1.0, 1.0)):
        parts.append(box(f"taillight_{i}", "taillight", [sx * tl_x, tl_y, L / 2 - 0.02],
                         [tl_w, tl_h, 0.07]))
    if rng.random() < 0.6:
        gw = 2 * hl_x - hl_w - 0.06
        if gw > 0.2:
            parts.append(box("grille", "trim", [0.0, hl_y - 0.02, -L / 2 + 0.02],
                             [gw, hl_h * float(rng.uniform(1.0, 1.8)), 0.06]))

    # Optional extras.
    if style in ("sedan", "coupe") and rng.random() < 0.35:
        zs = L / 2 - float(rng.uniform(0.12, 0.22))
        ys = body_top(zs)
        hp = float(rng.uniform(0.07, 0.18))
        px = 0.5 * W * float(rng.uniform(0.45, 0.65))
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(beam(f"spoiler_post_{i}", "trim", [sx * px, ys - 0.03, zs],
                              [sx * px, ys + hp, zs], 0.035, 0.09, _X))
        tilt = math.radians(float(rng.uniform(-12.0, 4.0)))
        wing_dir = np.array([0.0, math.sin(tilt), math.cos(tilt)])
        parts.append(beam("spoiler_wing", "paint" if rng.random() < 0.5 else "trim",
                          [-0.5 * W * 0.85, ys + hp + 0.015, zs], [0.5 * W * 0.85, ys + hp + 0.015, zs],
                          float(rng.uniform(0.14, 0.26)), 0.03, wing_dir))
    if style in ("suv", "wagon", "van", "hatchback") and rng.random() < 0.4:
        rx = wt * 0.78
        za, zc = zt0 + 0.1, zt1 - 0.1
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(box(f"roof_rail_{i}", "trim", [sx * rx, roof_y + 0.02, 0.5 * (za + zc)],
                             [0.04, 0.05, zc - za]))
        nbar = int(rng.integers(2, 4))
        for i in range(nbar):
            zb = za + (zc - za) * (i + 0.5) / nbar
            parts.append(box(f"roof_bar_{i}", "trim", [0.0, roof_y + 0.055, zb], [2 * rx + 0.06, 0.025, 0.05]))
    if style == "pickup":
        hb = float(rng.uniform(0.22, 0.38))
        z0, z1 = zb1 + 0.06, L / 2 - 0.03
        wx = 0.5 * W * 0.95 - 0.03
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(box(f"bed_side_{i}", "paint", [sx * wx, belt + hb / 2 - 0.03, 0.5 * (z0 + z1)],
                             [0.05, hb + 0.06, z1 - z0]))
        parts.append(box("bed_tailgate", "paint", [0.0, belt + hb / 2 - 0.03, z1 - 0.025],
                         [2 * wx, hb + 0.06, 0.05]))
        parts.append(box("bed_front", "paint", [0.0, belt + hb / 2 - 0.03, z0 + 0.025],
                         [2 * wx, hb + 0.06, 0.05]))

    seams = sorted(float(x) for x in (s0 + 0.5 * (s3 - s0) * rng.uniform(0.2, 0.5),
                                      s0 + (s3 - s0) * rng.uniform(0.5, 0.8)))
    glass = _jitter(rng, (0.10, 0.13, 0.17), 0.3)
    rim = _jitter(rng, ((0.78, 0.79, 0.8), (0.12, 0.12, 0.13), (0.55, 0.45, 0.25))[int(rng.integers(3))], 0.05)
    materials = {
        "paint": _painter(_pat_paint, seed=_seed(rng), color=paint, accent=accent, stripe=stripe, seams=seams),
        "cabin": _painter(_pat_cabin, seed=_seed(rng), paint=paint, glass=glass,
                          pillars=(0.09, 0.41, 0.59, 0.91) + ((0.25, 0.75) if rng.random() < 0.7 else ()),
                          sunroof=bool(rng.random() < 0.3)),
        "tire": _painter(_pat_tire, seed=_seed(rng), rim=rim, spokes=int(rng.integers(4, 11)),
                         rim_r=float(rng.uniform(0.55, 0.75))),
        "headlight": _painter(_pat_light, seed=_seed(rng), color=_jitter(rng, (0.95, 0.93, 0.8), 0.05)),
        "taillight": _painter(_pat_light, seed=_seed(rng), color=_jitter(rng, (0.75, 0.05, 0.05), 0.1)),
        "trim": _painter(_pat_trim, seed=_seed(rng), color=_jitter(rng, (0.12, 0.12, 0.13), 0.2)),
    }
    return parts, materials
