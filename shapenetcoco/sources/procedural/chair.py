"""Procedural chairs: seat, back, legs / pedestal / sled base, arms and stretchers, with their materials."""

from __future__ import annotations

import math

import numpy as np

from .mesh import _X, _Y, _Z, Part, beam, box, cylinder
from .paint import (
    _hsv,
    _jitter,
    _painter,
    _pat_checker,
    _pat_fabric,
    _pat_metal,
    _pat_plastic,
    _pat_wood,
    _random_bright,
    _seed,
)

# --------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------

_WOODS = ((0.76, 0.60, 0.42), (0.36, 0.22, 0.13), (0.55, 0.27, 0.16), (0.86, 0.74, 0.55),
          (0.18, 0.13, 0.10), (0.62, 0.45, 0.28))


# --------------------------------------------------------------------------
# Chairs
# --------------------------------------------------------------------------

def _chair_materials(rng, frame_kind: str, seat_kind: str) -> dict:
    """Painters for the chair's frame, seat, cushion and base materials."""
    wood = _jitter(rng, _WOODS[int(rng.integers(len(_WOODS)))], 0.08)
    dark = tuple(0.55 * x for x in wood)
    metal = _jitter(rng, ((0.78, 0.79, 0.81), (0.12, 0.12, 0.13), (0.55, 0.42, 0.25),
                          (0.9, 0.9, 0.88))[int(rng.integers(4))], 0.05)
    fabric = _hsv(rng.random(), rng.uniform(0.15, 0.75), rng.uniform(0.25, 0.85))
    accent = _hsv(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.9))
    if rng.random() < 0.6:
        plastic = _random_bright(rng)
    else:
        plastic = _jitter(rng, ((0.92,) * 3, (0.1,) * 3)[int(rng.integers(2))])

    def make(kind):
        if kind == "wood":
            return _painter(_pat_wood, seed=_seed(rng), color=wood, dark=dark)
        if kind == "metal":
            return _painter(_pat_metal, seed=_seed(rng), color=metal, bands=int(rng.integers(2, 6)))
        if kind == "plastic":
            return _painter(_pat_plastic, seed=_seed(rng), color=plastic)
        if kind == "checker":
            return _painter(_pat_checker, seed=_seed(rng), color=fabric, other=accent, n=int(rng.integers(4, 12)))
        fk = ("weave", "plaid", "quilted")[int(rng.integers(3))]
        return _painter(_pat_fabric, seed=_seed(rng), color=fabric, accent=accent, kind=fk)

    return {"frame": make(frame_kind), "seat": make(seat_kind), "cushion": make("fabric"),
            "base": make("metal" if rng.random() < 0.6 else "plastic")}


def _leg(name, material, top, foot, thick, taper, round_) -> Part:
    if round_:
        return cylinder(name, material, foot, top, 0.5 * thick * taper, 0.5 * thick, n=16, ref=_Z)
    return beam(name, material, foot, top, thick * taper, thick * taper, _X, w1=thick, d1=thick)


def _build_chair(rng) -> tuple[list[Part], dict]:
    """Chair: seat, back (solid/slatted/ladder/spindles), 4 legs, pedestal or sled base, arms, stretchers."""
    base_kind = ("four_legs", "pedestal", "sled")[int(rng.choice(3, p=[0.68, 0.16, 0.16]))]
    if base_kind == "pedestal":
        back_kind = "solid" if rng.random() < 0.85 else "vertical_slats"
    else:
        back_kind = ("solid", "vertical_slats", "horizontal_slats", "spindles")[
            int(rng.choice(4, p=[0.34, 0.28, 0.22, 0.16]))]
    sw = float(rng.uniform(0.38, 0.62))
    sd = float(rng.uniform(0.38, 0.58))
    sh = float(rng.uniform(0.38, 0.52))
    st = float(rng.uniform(0.02, 0.07)) if base_kind != "pedestal" else float(rng.uniform(0.05, 0.1))
    bh = float(rng.uniform(0.28, 0.62))
    recline = math.radians(float(rng.uniform(0.0, 18.0)))
    frame_kind = ("wood", "metal", "plastic")[int(rng.choice(3, p=[0.6, 0.25, 0.15]))]
    if base_kind == "pedestal":
        frame_kind = "plastic" if rng.random() < 0.5 else "metal"
    seat_kind = (frame_kind, "fabric", "checker")[int(rng.choice(3, p=[0.45, 0.45, 0.1]))]
    round_legs = bool(rng.random() < 0.5) or frame_kind == "metal"
    lt = float(rng.uniform(0.022, 0.05)) if frame_kind != "metal" else float(rng.uniform(0.016, 0.03))
    taper = float(rng.uniform(0.55, 1.0)) if rng.random() < 0.5 else 1.0
    inset = float(rng.uniform(0.0, 0.05))
    parts: list[Part] = []

    # Seat (flat box or rounded slab) and optional cushion. ``corner`` pulls legs and
    # back posts inwards so they stay under a rounded seat's corners.
    if rng.random() < 0.4 or base_kind == "pedestal":
        power = float(rng.uniform(3.0, 8.0))
        parts.append(beam("seat", "seat", [0, sh - st, 0], [0, sh, 0], sw, sd, _X, power=power, n=20))
        corner = 0.95 * 2.0 ** (-1.0 / power)
    else:
        parts.append(box("seat", "seat", [0, sh - st / 2, 0], [sw, st, sd]))
        corner = 1.0
    seat_top = sh
    if rng.random() < 0.3 and seat_kind != "fabric":
        ct = float(rng.uniform(0.03, 0.07))
        parts.append(beam("seat_cushion", "cushion", [0, sh - 0.005, 0], [0, sh + ct, 0],
                          sw * 0.94, sd * 0.94, _X, w1=sw * 0.9, d1=sd * 0.9, power=5.0, n=20))
        seat_top = sh + ct

    # Legs / base.
    hx, hz = (sw / 2 - inset - lt / 2) * corner, (sd / 2 - inset - lt / 2) * corner
    legs: list[tuple[np.ndarray, np.ndarray]] = []
    if base_kind == "four_legs":
        splay = math.tan(math.radians(float(rng.uniform(0.0, 10.0)))) if rng.random() < 0.4 else 0.0
        leg_h = sh - st + 0.01
        for i, (sx, sz) in enumerate(((-1, -1), (1, -1), (-1, 1), (1, 1))):
            top = np.array([sx * hx, leg_h, sz * hz])
            foot = np.array([sx * (hx + splay * leg_h), 0.0, sz * (hz + splay * leg_h)])
            legs.append((foot, top))
            parts.append(_leg(f"leg_{i}", "frame", top, foot, lt, taper, round_legs))
        if rng.random() < 0.5:
            kind = ("box", "H", "sides")[int(rng.integers(3))]
            ys = float(rng.uniform(0.08, 0.25))
            sth = 0.6 * lt

            def at(i):
                foot, top = legs[i]
                return foot + (top - foot) * (ys / leg_h)

            pairs = [(0, 2), (1, 3)]
            if kind == "box":
                pairs += [(0, 1), (2, 3)]
            for k, (a, b) in enumerate(pairs):
                parts.append(_leg(f"stretcher_{k}", "frame", at(a), at(b), sth, 1.0, round_legs))
            if kind == "H":
                parts.append(_leg(f"stretcher_{len(pairs)}", "frame", 0.5 * (at(0) + at(2)),
                                  0.5 * (at(1) + at(3)), sth, 1.0, round_legs))
    elif base_kind == "sled":
        rt = float(rng.uniform(0.018, 0.035))
        rx = sw / 2 - float(rng.uniform(0.0, 0.04))
        zf, zr = -sd / 2 - float(rng.uniform(0.0, 0.06)), sd / 2 + float(rng.uniform(-0.04, 0.04))
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(_leg(f"runner_{i}", "frame", [sx * rx, rt / 2, zf], [sx * rx, rt / 2, zr], rt, 1.0, True))
        for i, (sx, z_foot, z_top) in enumerate(((-1, zf + rt, -hz), (1, zf + rt, -hz),
                                                  (-1, zr - rt, hz), (1, zr - rt, hz))):
            parts.append(_leg(f"leg_{i}", "frame", [sx * hx, sh - st + 0.01, z_top],
                              [sx * rx, rt / 2, z_foot], rt, 1.0, True))
    else:  # pedestal: column, hub, five spokes with casters
        rc = float(rng.uniform(0.022, 0.032))
        hub_y = 2 * rc + float(rng.uniform(0.03, 0.08))
        col_r = float(rng.uniform(0.02, 0.035))
        parts.append(cylinder("base_column", "base", [0, hub_y, 0], [0, sh - st + 0.01, 0], col_r, n=16, ref=_Z))
        parts.append(cylinder("base_hub", "base", [0, hub_y - 0.03, 0], [0, hub_y + 0.03, 0],
                              col_r * 1.8, col_r * 1.5, n=16, ref=_Z))
        nspoke = 5
        ls = float(rng.uniform(0.25, 0.34))
        phase = float(rng.uniform(0.0, 2 * math.pi / nspoke))
        for i in range(nspoke):
            ang = phase + 2 * math.pi * i / nspoke
            d = np.array([math.cos(ang), 0.0, math.sin(ang)])
            tip = d * ls + [0.0, 2 * rc + 0.005, 0.0]
            parts.append(beam(f"base_spoke_{i}", "base", [0, hub_y, 0], tip, 0.045, 0.03,
                              np.cross(_Y, d), w1=0.03, d1=0.025))
            tang = np.cross(_Y, d)
            ctr = tip * [1, 0, 1] + [0.0, rc, 0.0]
            parts.append(cylinder(f"caster_{i}", "base", ctr - tang * 0.011, ctr + tang * 0.011, rc, n=12))

    # Back.
    pt = lt if base_kind != "pedestal" else float(rng.uniform(0.02, 0.04))
    zb = (sd / 2 - inset - pt / 2) * corner
    up = np.array([0.0, math.cos(recline), math.sin(recline)])
    normal = np.array([0.0, -math.sin(recline), math.cos(recline)])
    origin = np.array([0.0, seat_top, zb])

    def back_point(x, t):
        return origin + [x, 0.0, 0.0] + up * (t * bh)

    post_x = (sw / 2 - inset - pt / 2) * corner
    posts = back_kind != "solid" or rng.random() < 0.4
    gap = 0.0
    if back_kind == "solid":
        gap = float(rng.uniform(0.0, 0.12)) if (posts or base_kind == "pedestal") else 0.0
        bt = float(rng.uniform(0.015, 0.05)) if base_kind != "pedestal" else float(rng.uniform(0.04, 0.09))
        bw = sw * float(rng.uniform(0.75, 1.0))
        top_scale = float(rng.uniform(0.8, 1.15))
        p0 = back_point(0, gap / bh) + normal * (bt / 2 - pt / 2)
        p1 = back_point(0, 1.0) + normal * (bt / 2 - pt / 2)
        rounded = base_kind == "pedestal" or rng.random() < 0.3
        parts.append(beam("back_panel", "seat" if seat_kind != frame_kind and rng.random() < 0.7 else "frame",
                          p0, p1, bw, bt, _X, w1=bw * top_scale, power=5.0 if rounded else None, n=20))
        if base_kind == "pedestal":
            parts.append(beam("back_support", "base", [0, sh - st * 0.6, sd / 2 - 0.12],
                              back_point(0, (gap + 0.1) / bh) + normal * bt,
                              0.05, 0.02, _X))
            posts = False
    if posts:  # along the back plane, from the seat's underside to the top of the back
        below = (seat_top - (sh - st)) / up[1]
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(_leg(f"back_post_{i}", "frame", back_point(sx * post_x, 1.0) - up * 0.005,
                              origin + [sx * post_x, 0.0, 0.0] - up * below, pt, 1.0, round_legs))
    span = 2 * post_x - pt
    if back_kind in ("vertical_slats", "spindles"):
        rail_h = float(rng.uniform(0.04, 0.11))
        t_top = 1.0 - rail_h / bh
        parts.append(beam("back_rail_0", "frame", back_point(-post_x, 1.0 - rail_h / (2 * bh)),
                          back_point(post_x, 1.0 - rail_h / (2 * bh)), rail_h, pt * 0.8, up))
        t_bot = 0.0
        if rng.random() < 0.5:
            t_bot = float(rng.uniform(0.1, 0.3))
            parts.append(beam("back_rail_1", "frame", back_point(-post_x, t_bot), back_point(post_x, t_bot),
                              0.035, pt * 0.7, up))
        if back_kind == "vertical_slats":
            n = int(rng.integers(2, 7))
            w = min(float(rng.uniform(0.02, 0.07)), 0.8 * span / n)
            th = float(rng.uniform(0.012, 0.022))
        else:
            n = int(rng.integers(3, 10))
            w = min(float(rng.uniform(0.014, 0.028)), 0.6 * span / n)
        for i in range(n):
            x = -span / 2 + span * (i + 0.5) / n
            a, b = back_point(x, t_bot) - up * 0.01, back_point(x, t_top + 0.01)
            if back_kind == "vertical_slats":
                parts.append(beam(f"back_slat_{i}", "frame", a, b, w, th, _X))
            else:
                parts.append(cylinder(f"back_slat_{i}", "frame", a, b, w / 2, n=10, ref=_X))
    elif back_kind == "horizontal_slats":
        n = int(rng.integers(2, 6))
        rh = min(float(rng.uniform(0.03, 0.09)), 0.6 * bh / n)
        t0 = float(rng.uniform(0.2, 0.45))
        for i in range(n):
            t = t0 + (1.0 - rh / (2 * bh) - t0) * (i / (n - 1) if n > 1 else 1.0)
            parts.append(beam(f"back_rail_{i}", "frame", back_point(-post_x, t), back_point(post_x, t),
                              rh, pt * 0.7, up))

    # Armrests.
    if rng.random() < (0.5 if base_kind == "pedestal" else 0.3):
        ha = float(rng.uniform(0.16, 0.27))
        aw, at = float(rng.uniform(0.035, 0.07)), float(rng.uniform(0.02, 0.04))
        ax = sw / 2 + (0.02 if base_kind == "pedestal" else -aw / 2)
        zf = -sd / 2 + float(rng.uniform(0.04, 0.12))
        zback = zb + ha * math.tan(recline)
        for i, sx in enumerate((-1.0, 1.0)):
            parts.append(_leg(f"arm_support_{i}", "frame" if base_kind != "pedestal" else "base",
                              [sx * ax, seat_top + ha, zf + 0.02], [sx * ax, sh - st / 2, zf + 0.02],
                              min(aw, 0.04), 1.0, round_legs and base_kind != "pedestal"))
            parts.append(beam(f"arm_{i}", "frame" if base_kind != "pedestal" else "base",
                              [sx * ax, seat_top + ha + at / 2, zf - 0.04], [sx * ax, seat_top + ha + at / 2, zback],
                              aw, at, _X))

    return parts, _chair_materials(rng, frame_kind, seat_kind)
