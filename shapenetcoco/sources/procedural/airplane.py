"""Procedural airplanes: fuselage, wings, tail surfaces, engines and propellers, with their materials."""

from __future__ import annotations

import math

import numpy as np

from .mesh import _X, _Y, _Z, Part, _loft, _mirror_x, _part, _ring_superellipse, beam, lifting_surface
from .paint import _jitter, _painter, _pat_livery, _pat_metal, _pat_tail, _pat_wing, _random_bright, _seed

# --------------------------------------------------------------------------
# Airplanes
# --------------------------------------------------------------------------

_PLANE_TYPES = {  # p, span/L, sweep deg, taper, root chord/L, wing LE position, wing height (x R)
    "airliner": dict(p=0.45, span=(1.02, 1.3), sweep=(22, 38), taper=(0.2, 0.4), cr=(0.14, 0.22),
                     pos=(0.34, 0.44), height=(-0.6, -0.35), engines=("wing2", "wing4"), ep=(0.72, 0.28)),
    "bizjet": dict(p=0.2, span=(1.02, 1.25), sweep=(15, 32), taper=(0.3, 0.5), cr=(0.12, 0.18),
                   pos=(0.40, 0.50), height=(-0.6, -0.4), engines=("rear2",), ep=(1.0,)),
    "prop": dict(p=0.2, span=(1.1, 1.5), sweep=(0, 8), taper=(0.45, 1.0), cr=(0.12, 0.18),
                 pos=(0.25, 0.36), height=(-0.6, 0.75), engines=("nose", "wing2prop"), ep=(0.6, 0.4)),
    "cargo": dict(p=0.15, span=(1.05, 1.35), sweep=(0, 18), taper=(0.35, 0.6), cr=(0.12, 0.17),
                  pos=(0.33, 0.42), height=(0.7, 0.8), engines=("wing4", "wing4prop", "wing2"),
                  ep=(0.4, 0.4, 0.2)),
}


def _propeller(prefix, material, centre, radius, blades, chord, rng, hub_r) -> list[Part]:
    """Spinner cone (apex towards -Z) plus ``blades`` thin tapered blades in the XY plane."""
    centre = np.asarray(centre, float)
    ls = hub_r * float(rng.uniform(1.5, 2.5))
    rings = [_ring_superellipse(centre + [0, 0, -ls * f], _X, _Y, hub_r * r, hub_r * r, 12)
             for f, r in ((0.6, 0.7), (0.3, 0.95), (0.0, 1.0))]
    out = [_part(f"{prefix}spinner", material, _loft(rings, start_apex=centre + [0, 0, -ls]))]
    phase = float(rng.uniform(0, 2 * math.pi))
    pitch = math.radians(float(rng.uniform(15, 35)))
    for b in range(blades):
        ang = phase + 2 * math.pi * b / blades
        d = np.array([math.cos(ang), math.sin(ang), 0.0])
        tang = np.cross(_Z, d)
        wdir = math.cos(pitch) * tang + math.sin(pitch) * _Z
        c0 = centre + [0, 0, -0.4 * ls]
        out.append(beam(f"{prefix}blade_{b}", material, c0 + d * hub_r * 0.5, c0 + d * radius,
                        chord, chord * 0.15, wdir, w1=chord * 0.5, d1=chord * 0.08))
    return out


def _build_airplane(rng) -> tuple[list[Part], dict]:
    """Airplane: fuselage, swept/tapered wings, h-tail, fin, engines (wing/rear/propellers)."""
    types = list(_PLANE_TYPES)
    kind = types[int(rng.choice(len(types), p=np.array([_PLANE_TYPES[t]["p"] for t in types])))]
    spec = _PLANE_TYPES[kind]

    def U(key):
        lo, hi = spec[key]
        return float(rng.uniform(lo, hi))

    L = 1.0
    R = L * float(rng.uniform(0.035, 0.075))
    hr = float(rng.uniform(1.0, 1.15))                    # cross-section height / width
    nf = float(rng.uniform(0.07, 0.15)) if kind != "prop" else float(rng.uniform(0.05, 0.09))
    tf = float(rng.uniform(0.2, 0.32))
    q = float(rng.uniform(0.35, 0.6))                     # nose bluntness
    droop = float(rng.uniform(-0.3, 0.05)) * R
    upsweep = float(rng.uniform(0.3, 0.8)) * R
    r_tail = float(rng.uniform(0.1, 0.25))

    def profile(s):
        """Fuselage radius and centre height at fraction s (0 nose .. 1 tail)."""
        if s < nf:
            w = 1.0 - s / nf
            return R * (1.0 - w * w) ** q, droop * w * w
        if s <= 1.0 - tf:
            return R, 0.0
        w = (s - (1.0 - tf)) / tf
        return R * (1.0 - (1.0 - r_tail) * w ** 1.3), upsweep * w ** 1.5

    stations = list(nf * (1.0 - np.cos(0.5 * math.pi * np.arange(1, 9) / 8)))
    stations += [0.3, 0.5, 1.0 - tf]
    stations += list(1.0 - tf + tf * np.arange(1, 7) / 6)
    rings = []
    for s in stations:
        r, cy = profile(s)
        rings.append(_ring_superellipse([0.0, cy, -L / 2 + s * L], _X, _Y, r, r * hr, 20))
    parts = [_part("fuselage", "fuselage", _loft(rings, start_apex=[0.0, droop, -L / 2]))]

    # Wing parameters (the span is fixed last, once the fore-aft extent is known).
    semi = 0.5 * L * U("span")
    sweep = math.radians(U("sweep"))
    taper = U("taper")
    cr = L * U("cr")
    ct = cr * taper
    z_root = -L / 2 + L * U("pos")
    h_frac = U("height")
    y_root = h_frac * R * hr
    dihedral = math.radians(float(rng.uniform(2.0, 7.0)) if h_frac < 0.3 else float(rng.uniform(-3.0, 1.0)))
    tc_root, tc_tip = float(rng.uniform(0.1, 0.15)), float(rng.uniform(0.08, 0.11))
    crank = kind == "airliner" and rng.random() < 0.6
    layout = spec["engines"][int(rng.choice(len(spec["engines"]), p=np.array(spec["ep"])))]

    # Vertical fin on the tail cone.
    cf = L * float(rng.uniform(0.12, 0.22))
    hf = L * (float(rng.uniform(0.1, 0.19)) if kind != "prop" else float(rng.uniform(0.08, 0.13)))
    fin_sweep = math.radians(float(rng.uniform(25.0, 50.0)))
    fin_taper = float(rng.uniform(0.35, 0.75))
    zf = L / 2 - cf - L * float(rng.uniform(0.0, 0.04))
    rf, cyf = profile((zf + cf / 2 + L / 2) / L)
    y_fin = cyf + 0.3 * rf * hr
    fin_tip_le = np.array([0.0, y_fin + hf, zf + hf * math.tan(fin_sweep)])
    parts.append(lifting_surface("vtail", "tail", [[0.0, y_fin, zf], fin_tip_le], [cf, cf * fin_taper],
                                 [0.11, 0.09], _Z, _X))

    # Horizontal tail: conventional on the tail cone or T-tail on top of the fin.
    t_tail = rng.random() < {"airliner": 0.1, "bizjet": 0.65, "prop": 0.25, "cargo": 0.5}[kind]
    semi_h = L * float(rng.uniform(0.14, 0.24))
    ch_root = L * float(rng.uniform(0.07, 0.13))
    sweep_h = math.radians(min(math.degrees(sweep) + float(rng.uniform(0.0, 10.0)), 45.0))
    if t_tail:
        zh = fin_tip_le[2] + 0.1 * cf * fin_taper
        yh = fin_tip_le[1] - 0.01 * L
        ch_root = min(ch_root, 0.8 * cf * fin_taper)
    else:
        zh = L / 2 - ch_root - L * float(rng.uniform(0.0, 0.05))
        rh_, cyh = profile((zh + ch_root / 2 + L / 2) / L)
        yh = cyh + 0.1 * rh_
    dih_h = math.radians(float(rng.uniform(0.0, 8.0)) if not t_tail else float(rng.uniform(-3.0, 2.0)))
    ht_tip = np.array([semi_h, yh + semi_h * math.tan(dih_h), zh + semi_h * math.tan(sweep_h)])
    ht = lifting_surface("htail_right", "tail", [[0.0, yh, zh], ht_tip],
                         [ch_root, ch_root * float(rng.uniform(0.35, 0.7))], [0.1, 0.09], _Z, _Y)
    parts += [_mirror_x(ht, "htail_left"), ht]
    if layout == "nose":
        r0, _ = profile(0.02)
        parts += _propeller("prop_", "prop", [0.0, droop, -L / 2 + 0.01 * L], R * float(rng.uniform(2.0, 3.0)),
                            int(rng.integers(2, 5)), 0.45 * R, rng, max(0.55 * R, r0))

    # Wings: the span always exceeds the fore-aft extent (ShapeNet airplanes: X is the largest
    # extent), and the swept tip's trailing edge stays inside that extent.
    allz = np.concatenate([p.vertices[:, 2] for p in parts])
    z_lo, z_hi = float(allz.min()), float(allz.max())
    semi = max(semi, 0.52 * (z_hi - z_lo))
    max_tip = z_hi - 0.01 * L - ct - z_root
    if semi * math.tan(sweep) > max_tip:
        sweep = math.atan(max(max_tip, 0.0) / semi)

    def wing_le(f):
        x = f * semi
        return np.array([x, y_root + x * math.tan(dihedral), z_root + x * math.tan(sweep)])

    def wing_chord(f):
        return cr + (ct - cr) * f

    if crank:
        fk = float(rng.uniform(0.28, 0.4))
        fs = [0.0, fk, 1.0]
        chords = [1.25 * cr, wing_chord(fk), ct]     # straight leading edge, kinked trailing edge
    else:
        fs = [0.0, 1.0]
        chords = [cr, ct]
    tcs = [tc_root + (tc_tip - tc_root) * f for f in fs]
    right = lifting_surface("wing_right", "wing", [wing_le(f) for f in fs], chords, tcs, _Z, _Y)
    parts += [_mirror_x(right, "wing_left"), right]
    if kind in ("airliner", "bizjet") and rng.random() < 0.55:
        tip = wing_le(1.0)
        wh = ct * float(rng.uniform(0.7, 1.3))
        wl = lifting_surface("winglet_right", "tail", [tip + [-0.002, -0.002, 0.0], tip + [0.0, wh, 0.6 * ct]],
                             [ct, ct * 0.45], [0.09, 0.08], _Z, _X)
        parts += [_mirror_x(wl, "winglet_left"), wl]

    # Engines: nacelles under the wings (with pylons or propellers) or on the rear fuselage.
    nacelle_profile = ((0.0, 0.92), (0.06, 1.0), (0.35, 1.05), (0.75, 0.92), (1.0, 0.6))

    def nacelle(name, x, y, z, re, le):
        rings = [_ring_superellipse([x, y, z - le / 2 + fz * le], _X, _Y, re * rr, re * rr, 16)
                 for fz, rr in nacelle_profile]
        return _part(name, "engine", _loft(rings))

    if layout.startswith("wing"):
        count = 4 if layout.startswith("wing4") else 2
        prop = layout.endswith("prop")
        re = L * (float(rng.uniform(0.03, 0.045)) if count == 4 else float(rng.uniform(0.04, 0.065)))
        le = L * float(rng.uniform(0.12, 0.2))
        fr = [float(rng.uniform(0.28, 0.38))] + ([float(rng.uniform(0.58, 0.7))] if count == 4 else [])
        xs: list[float] = []
        for f in fr:
            x = max(f * semi, (xs[-1] + 2.6 * re) if xs else R + 1.6 * re)
            xs.append(min(x, 0.85 * semi))
        prop_r = min(xs[0] - R, (xs[1] - xs[0]) / 2 if len(xs) > 1 else 1.0) - 0.008 * L
        k = 0
        for x in xs:
            f = x / semi
            lep = wing_le(f)
            t_loc = wing_chord(f) * (tc_root + (tc_tip - tc_root) * f)
            zc = lep[2] - (0.5 if not prop else 0.3) * le + le / 2
            yc = lep[1] - 0.5 * t_loc - re * (1.15 if not prop else 0.2)
            for sx in (1.0, -1.0):
                parts.append(nacelle(f"engine_{k}", sx * x, yc, zc, re, le))
                if not prop:
                    parts.append(beam(f"pylon_{k}", "wing", [sx * x, yc + 0.6 * re, zc + 0.05 * le],
                                      [sx * x, lep[1] + 0.2 * t_loc, zc + 0.1 * le], 0.6 * le, 0.25 * re, _Z))
                else:
                    parts += _propeller(f"prop_{k}_", "prop", [sx * x, yc, zc - le / 2], max(prop_r, 1.5 * re),
                                        int(rng.integers(3, 5)), 0.5 * re, rng, 0.45 * re)
                k += 1
    elif layout == "rear2":
        re = L * float(rng.uniform(0.03, 0.045))
        le = L * float(rng.uniform(0.12, 0.18))
        s_e = 1.0 - tf * float(rng.uniform(0.75, 0.95))
        r_e, cy_e = profile(s_e)
        ze = -L / 2 + s_e * L
        ye = cy_e + 0.3 * r_e
        xe = r_e + 1.5 * re
        for k, sx in enumerate((1.0, -1.0)):
            parts.append(nacelle(f"engine_{k}", sx * xe, ye, ze, re, le))
            parts.append(beam(f"pylon_{k}", "wing", [0.0, ye, ze + 0.1 * le], [sx * xe, ye, ze + 0.1 * le],
                              0.5 * le, 0.2 * re, _Z))

    base = _jitter(rng, (0.95, 0.95, 0.95), 0.03) if rng.random() < 0.55 else (
        _jitter(rng, (0.78, 0.79, 0.81)) if rng.random() < 0.35 else _random_bright(rng))
    accent = _random_bright(rng)
    belly = _jitter(rng, (0.6, 0.62, 0.66), 0.1) if rng.random() < 0.5 else base
    style = ("line", "double", "tail", "plain")[int(rng.integers(4))]
    wing_col = _jitter(rng, (0.72, 0.73, 0.76), 0.06) if rng.random() < 0.7 else base
    materials = {
        "fuselage": _painter(_pat_livery, seed=_seed(rng), base=base, accent=accent, belly=belly, style=style,
                             nose=_jitter(rng, (0.2, 0.2, 0.22)) if rng.random() < 0.5 else base),
        "wing": _painter(_pat_wing, seed=_seed(rng), base=wing_col, accent=accent),
        "tail": _painter(_pat_tail, seed=_seed(rng), base=base, accent=accent,
                         logo=_random_bright(rng) if rng.random() < 0.5 else base),
        "engine": _painter(_pat_metal, seed=_seed(rng), color=accent if rng.random() < 0.3 else wing_col,
                           bands=int(rng.integers(2, 5))),
        "prop": _painter(_pat_metal, seed=_seed(rng), color=_jitter(rng, (0.15, 0.15, 0.16), 0.2), bands=3),
    }
    return parts, materials
