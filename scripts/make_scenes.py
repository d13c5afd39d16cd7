"""Write the drnerf scenes (scenes/lego, crane, glossy, analytic, community, room, street .xml).

The XML files are committed; this script is how they were made (deterministic, no downloads:
Mitsuba built-in shapes, BSDFs and the procedural 'checkerboard' texture only). Re-run it
after changing a scene here:

    python scripts/make_scenes.py [--out scenes]

World frame of lego, glossy, analytic: +Z up; every object inside [-1.5, 1.5]^3. Lighting is
a constant environment (plus delta lights, which cameras never see); the dataset command
renders with ``hide_emitters`` so the background stays transparent.

community.xml is built the way scenes found online often are: +Y up, a small object (about
0.5 x 1 x 0.5 units) far from the origin, its own perspective sensor (``lookat`` with
``up="0, 1, 0"``, a 4:3 film), its own integrator, and an environment map in Mitsuba's native
orientation (+Y up).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

HEADER = '<?xml version="1.0" encoding="utf-8"?>\n'


# ---------------------------------------------------------------------------------------------
# XML helpers
# ---------------------------------------------------------------------------------------------

def _f(x: float) -> str:
    return f"{x:.6g}"


def _vec(name: str, v, tag: str = "point") -> str:
    return f'<{tag} name="{name}" x="{_f(v[0])}" y="{_f(v[1])}" z="{_f(v[2])}"/>'


def _rgb(name: str, c) -> str:
    return f'<rgb name="{name}" value="{_f(c[0])}, {_f(c[1])}, {_f(c[2])}"/>'


def _to_world(scale=(1.0, 1.0, 1.0), rotate_z_deg: float = 0.0, rotate_x_deg: float = 0.0,
              rotate_y_deg: float = 0.0, translate=(0.0, 0.0, 0.0)) -> str:
    """Scale, then rotate about X, Y, Z (degrees), then translate (Mitsuba applies in order)."""
    ops = [f'<scale x="{_f(scale[0])}" y="{_f(scale[1])}" z="{_f(scale[2])}"/>']
    for axis, deg in (("x", rotate_x_deg), ("y", rotate_y_deg), ("z", rotate_z_deg)):
        if deg:
            v = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}[axis].split()
            ops.append(f'<rotate x="{v[0]}" y="{v[1]}" z="{v[2]}" angle="{_f(deg)}"/>')
    ops.append(f'<translate x="{_f(translate[0])}" y="{_f(translate[1])}" z="{_f(translate[2])}"/>')
    return '<transform name="to_world">' + "".join(ops) + "</transform>"


def box(name, centre, half, bsdf, rotate_z_deg=0.0, rotate_x_deg=0.0, rotate_y_deg=0.0):
    """An axis-aligned box of half-extents ``half`` (Mitsuba 'cube' is [-1, 1]^3)."""
    tw = _to_world(half, rotate_z_deg, rotate_x_deg, rotate_y_deg, centre)
    return f'  <shape type="cube" id="{name}">{tw}<ref id="{bsdf}"/></shape>'


def sphere(name, centre, radius, bsdf):
    return (f'  <shape type="sphere" id="{name}">{_vec("center", centre)}'
            f'<float name="radius" value="{_f(radius)}"/><ref id="{bsdf}"/></shape>')


def cylinder(name, p0, p1, radius, bsdf):
    """A solid (capped) cylinder from p0 to p1: the unit mesh meshes/cylinder.obj placed by a
    matrix (columns: radius x, radius y, axis p1 - p0, translation p0)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    z = p1 - p0
    length = float(np.linalg.norm(z))
    z = z / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = radius * x, radius * y, length * z, p0
    values = " ".join(_f(v) for v in m.ravel())
    return (f'  <shape type="obj" id="{name}"><string name="filename" value="meshes/cylinder.obj"/>'
            f'<transform name="to_world"><matrix value="{values}"/></transform>'
            f'<ref id="{bsdf}"/></shape>')


def capped_cylinder_z(name, x, y, z0, z1, radius, bsdf):
    """A vertical solid cylinder."""
    return [cylinder(name, (x, y, z0), (x, y, z1), radius, bsdf)]


def wheel_y(name, centre, radius, width, bsdf_tire, bsdf_hub):
    """A wheel whose axle is along Y: a solid cylinder and a hub sphere on each side."""
    cx, cy, cz = centre
    y0, y1 = cy - 0.5 * width, cy + 0.5 * width
    return [cylinder(name, (cx, y0, cz), (cx, y1, cz), radius, bsdf_tire),
            sphere(name + "_hub0", (cx, y0, cz), 0.45 * radius, bsdf_hub),
            sphere(name + "_hub1", (cx, y1, cz), 0.45 * radius, bsdf_hub)]


def cylinder_obj(n: int = 32) -> str:
    """A closed unit cylinder (radius 1, z in [0, 1]) as OBJ text: smooth side normals, flat caps."""
    v, vn, faces = [], [], []
    for k in range(n):
        a = 2 * math.pi * k / n
        c, s = math.cos(a), math.sin(a)
        v += [(c, s, 0.0), (c, s, 1.0)]
        vn += [(c, s, 0.0), (c, s, 0.0)]
    for k in range(n):
        a0, a1 = 2 * k, 2 * ((k + 1) % n)
        faces += [(a0, a1, a1 + 1), (a0, a1 + 1, a0 + 1)]
    for z, nz in ((1.0, 1.0), (0.0, -1.0)):
        centre = len(v)
        v.append((0.0, 0.0, z))
        vn.append((0.0, 0.0, nz))
        ring = len(v)
        for k in range(n):
            a = 2 * math.pi * k / n
            v.append((math.cos(a), math.sin(a), z))
            vn.append((0.0, 0.0, nz))
        for k in range(n):
            tri = (centre, ring + k, ring + (k + 1) % n)
            faces.append(tri if nz > 0 else tri[::-1])  # counter-clockwise seen from outside
    lines = ["# closed unit cylinder, radius 1, z in [0, 1]; generated by scripts/make_scenes.py"]
    lines += [f"v {_f(a)} {_f(b)} {_f(c)}" for a, b, c in v]
    lines += [f"vn {_f(a)} {_f(b)} {_f(c)}" for a, b, c in vn]
    lines += ["f " + " ".join(f"{i + 1}//{i + 1}" for i in tri) for tri in faces]
    return "\n".join(lines) + "\n"


def merged(parts: list[str]) -> list[str]:
    """Wrap every mesh shape (cube, obj) in one 'merge' shape: Mitsuba joins the meshes of each
    BSDF into one, so the renderer dispatches over a few shapes instead of hundreds."""
    meshes = [p for p in parts if 'type="cube"' in p or 'type="obj"' in p]
    rest = [p for p in parts if p not in meshes]
    return rest + ['  <shape type="merge" id="merged_meshes">'] + ["  " + m for m in meshes] + ["  </shape>"]


def lookat_sensor(origin, target, up, fov, size, id_=None, rfilter=None) -> str:
    """A perspective sensor with a ``lookat`` transform, a horizontal ``fov`` (degrees), an
    ``$spp`` independent sampler and an hdrfilm of ``size`` (w, h), as scene files shared
    online write it."""
    w, h = size
    ident = "" if id_ is None else f' id="{id_}"'
    filt = "" if rfilter is None else f'<rfilter type="{rfilter}"/>'
    return (f'  <sensor type="perspective"{ident}><float name="fov" value="{_f(fov)}"/>'
            '<string name="fov_axis" value="x"/><transform name="to_world">'
            f'<lookat origin="{", ".join(map(_f, origin))}" '
            f'target="{", ".join(map(_f, target))}" up="{", ".join(map(_f, up))}"/></transform>'
            '<sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>'
            f'<film type="hdrfilm"><integer name="width" value="{w}"/>'
            f'<integer name="height" value="{h}"/>{filt}</film></sensor>')


def plastic(id_, rgb, rough=None):
    if rough is None:
        return f'  <bsdf type="plastic" id="{id_}">{_rgb("diffuse_reflectance", rgb)}</bsdf>'
    return (f'  <bsdf type="roughplastic" id="{id_}">{_rgb("diffuse_reflectance", rgb)}'
            f'<float name="alpha" value="{_f(rough)}"/></bsdf>')


def diffuse(id_, rgb):
    return f'  <bsdf type="diffuse" id="{id_}">{_rgb("reflectance", rgb)}</bsdf>'


def checker(id_, c0, c1, scale, kind="diffuse"):
    name = "reflectance" if kind == "diffuse" else "diffuse_reflectance"
    return (f'  <bsdf type="{kind}" id="{id_}"><texture type="checkerboard" name="{name}">'
            f'{_rgb("color0", c0)}{_rgb("color1", c1)}'
            f'<transform name="to_uv"><scale x="{_f(scale[0])}" y="{_f(scale[1])}"/></transform>'
            f'</texture></bsdf>')


def scene(title: str, parts: list[str]) -> str:
    body = "\n".join(parts)
    return (f'{HEADER}<!-- {title} Generated by scripts/make_scenes.py; objects inside '
            f'[-1.5, 1.5]^3, +Z up. -->\n<scene version="3.0.0">\n{body}\n</scene>\n')


def own_frame_scene(title: str, parts: list[str]) -> str:
    """A scene in its own world frame (not the bundled [-1.5, 1.5]^3, +Z-up convention)."""
    body = "\n".join(parts)
    return (f'{HEADER}<!-- {title} Generated by scripts/make_scenes.py. -->\n'
            f'<scene version="3.0.0">\n{body}\n</scene>\n')


def lighting(constant: float, directional: list[tuple]) -> list[str]:
    out = [f'  <emitter type="constant"><rgb name="radiance" value="{_f(constant)}"/></emitter>']
    for direction, irradiance in directional:
        out.append(f'  <emitter type="directional">{_vec("direction", direction, "vector")}'
                   f'{_rgb("irradiance", irradiance)}</emitter>')
    return out


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------

def lego_scene() -> str:
    """A brick-built bulldozer on a studded base plate (~300 parts, 8 materials)."""
    p = _bulldozer_parts(plate=True)
    return scene("lego: a brick-built bulldozer on a studded base plate.", merged(p))


def crane_scene() -> str:
    """The lego bulldozer without its base plate, carrying a thin lattice crane: like the
    published NeRF-synthetic lego, a thin object floating in empty space, so most of every
    image is background (about 30 % of the pixels of a view hit it)."""
    p = _bulldozer_parts(plate=False)
    p.append("  <!-- crane: a lattice boom of thin struts, a hook on a cable -->")
    base, tip = np.array([-0.2, 0.0, 0.53]), np.array([0.75, 0.0, 1.25])
    axis = (tip - base) / np.linalg.norm(tip - base)
    side = np.array([0.0, 1.0, 0.0])
    up = np.cross(axis, side)
    corners = [0.07 * (a * side + b * up) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    n_bays = 6
    for k, c in enumerate(corners):
        p.append(cylinder(f"boom_chord_{k}", base + c, tip + c, 0.012, "yellow"))
    for j in range(n_bays + 1):
        centre = base + (tip - base) * j / n_bays
        for k in range(4):
            a, b = centre + corners[k], centre + corners[(k + 1) % 4]
            p.append(cylinder(f"boom_ring_{j}_{k}", a, b, 0.008, "grey"))
            if j < n_bays:   # diagonal brace of this bay's face
                nxt = base + (tip - base) * (j + 1) / n_bays
                p.append(cylinder(f"boom_brace_{j}_{k}", a, nxt + corners[(k + 1) % 4], 0.006,
                                  "grey"))
    p.append(cylinder("cable", tip, tip - np.array([0.0, 0.0, 0.85]), 0.006, "black"))
    p.append(sphere("hook_block", tip - np.array([0.0, 0.0, 0.88]), 0.05, "red"))
    p.append(cylinder("antenna", (0.45, -0.3, 0.54), (0.45, -0.3, 1.0), 0.008, "black"))
    p.append(sphere("antenna_tip", (0.45, -0.3, 1.01), 0.02, "red"))
    return scene("crane: the lego bulldozer without its base plate, with a thin lattice crane.",
                 merged(p))


def _bulldozer_parts(plate: bool) -> list[str]:
    """Materials, lighting and parts of the bulldozer (with or without the studded plate)."""
    p = ["  <!-- materials -->",
         plastic("yellow", (0.8, 0.55, 0.02)), plastic("red", (0.7, 0.05, 0.03)),
         plastic("black", (0.02, 0.02, 0.02), rough=0.3), plastic("grey", (0.35, 0.35, 0.37), rough=0.2),
         checker("plate_mat", (0.05, 0.3, 0.08), (0.1, 0.45, 0.12), (12, 12)),
         checker("decal", (0.9, 0.9, 0.9), (0.05, 0.05, 0.05), (6, 2), kind="plastic"),
         checker("tread", (0.04, 0.04, 0.04), (0.2, 0.2, 0.2), (16, 1)),
         '  <bsdf type="roughconductor" id="steel"><string name="material" value="Cr"/>'
         '<float name="alpha" value="0.15"/></bsdf>']
    p += lighting(0.7, [((-0.4, 0.6, -1.0), (1.8, 1.7, 1.5))])

    # base plate: 2.4 x 2.4, top at z = -0.5, with a 10 x 10 grid of studs
    top = -0.5
    if plate:
        p += ["  <!-- base plate with 10 x 10 studs -->",
              box("plate", (0, 0, top - 0.06), (1.2, 1.2, 0.06), "plate_mat")]
    for a in range(10 if plate else 0):
        for b in range(10):
            x, y = -1.08 + 0.24 * a, -1.08 + 0.24 * b
            if abs(x) < 0.8 and abs(y) < 0.9:
                continue  # under the vehicle
            p += capped_cylinder_z(f"plate_stud_{a}_{b}", x, y, top, top + 0.05, 0.07, "grey")

    # tracks: two long boxes with tread texture and four wheels each
    p.append("  <!-- tracks and wheels -->")
    for side, ys in (("l", -0.55), ("r", 0.55)):
        p.append(box(f"track_{side}", (0.0, ys, top + 0.17), (0.7, 0.14, 0.17), "tread"))
        for k, x in enumerate((-0.52, -0.17, 0.17, 0.52)):
            yw = ys + (-0.16 if side == "l" else 0.16)
            p += wheel_y(f"wheel_{side}{k}", (x, yw, top + 0.17), 0.13, 0.06, "black", "steel")

    # chassis and body bricks with studs on top
    p.append("  <!-- chassis, body, studs -->")
    z0 = top + 0.34
    p.append(box("chassis", (0.0, 0.0, z0 + 0.08), (0.62, 0.42, 0.08), "yellow"))
    p.append(box("engine", (-0.32, 0.0, z0 + 0.32), (0.28, 0.36, 0.16), "yellow"))
    p.append(box("engine_decal", (-0.32, -0.362, z0 + 0.32), (0.22, 0.004, 0.1), "decal"))
    for a in range(4):
        for b in range(5):
            p += capped_cylinder_z(f"engine_stud_{a}_{b}", -0.53 + 0.14 * a, -0.28 + 0.14 * b,
                                   z0 + 0.48, z0 + 0.53, 0.045, "yellow")
    # exhaust pipe with cap sphere
    p += capped_cylinder_z("exhaust", -0.45, 0.22, z0 + 0.48, z0 + 0.85, 0.035, "steel")
    p.append(sphere("exhaust_tip", (-0.45, 0.22, z0 + 0.87), 0.045, "black"))

    # cabin: pillars, roof, seat, steering column
    p.append("  <!-- cabin -->")
    for k, (x, y) in enumerate(((0.02, -0.3), (0.02, 0.3), (0.5, -0.3), (0.5, 0.3))):
        p.append(box(f"pillar_{k}", (x, y, z0 + 0.42), (0.025, 0.025, 0.26), "black"))
    p.append(box("roof", (0.26, 0.0, z0 + 0.7), (0.3, 0.36, 0.03), "red"))
    for a in range(4):
        for b in range(5):
            p += capped_cylinder_z(f"roof_stud_{a}_{b}", 0.05 + 0.14 * a, -0.28 + 0.14 * b,
                                   z0 + 0.73, z0 + 0.77, 0.04, "red")
    p.append(box("seat", (0.22, 0.0, z0 + 0.22), (0.1, 0.14, 0.06), "black"))
    p.append(box("seat_back", (0.12, 0.0, z0 + 0.34), (0.02, 0.14, 0.12), "black"))
    p.append(cylinder("steering", (0.38, 0.0, z0 + 0.16), (0.42, 0.0, z0 + 0.4), 0.015, "steel"))
    p.append(cylinder("steering_wheel", (0.42, 0.0, z0 + 0.4), (0.43, 0.0, z0 + 0.403), 0.07, "black"))
    p.append(sphere("beacon", (0.26, 0.0, z0 + 0.8), 0.05, "red"))

    # blade: arms, the blade itself (rotated), ribs and bolts
    p.append("  <!-- blade -->")
    for side, y in (("l", -0.35), ("r", 0.35)):
        p.append(box(f"arm_{side}", (0.8, y, z0 - 0.02), (0.22, 0.03, 0.03), "yellow", rotate_y_deg=20.0))
        p.append(cylinder(f"piston_{side}", (0.55, y * 0.8, z0 + 0.15), (0.88, y * 0.8, z0 + 0.02),
                          0.02, "steel"))
    p.append(box("blade", (1.02, 0.0, top + 0.2), (0.03, 0.68, 0.2), "yellow", rotate_y_deg=-12.0))
    for k in range(7):
        y = -0.6 + 0.2 * k
        p.append(box(f"blade_rib_{k}", (0.98, y, top + 0.2), (0.02, 0.012, 0.17), "grey", rotate_y_deg=-12.0))
        p.append(sphere(f"blade_bolt_{k}", (1.055, y, top + 0.33), 0.018, "steel"))
    p.append(box("blade_edge", (1.06, 0.0, top + 0.02), (0.02, 0.68, 0.02), "steel"))

    # rear ripper teeth and lights
    p.append("  <!-- ripper and lights -->")
    for k, y in enumerate((-0.25, 0.0, 0.25)):
        p.append(box(f"ripper_{k}", (-0.78, y, top + 0.25), (0.03, 0.03, 0.16), "grey", rotate_y_deg=15.0))
    p.append(box("ripper_bar", (-0.72, 0.0, top + 0.42), (0.04, 0.34, 0.03), "yellow"))
    for k, y in enumerate((-0.3, 0.3)):
        p.append(sphere(f"headlight_{k}", (0.63, y, z0 + 0.12), 0.04, "steel"))
    return p


def studio_envmap(width: int = 128, height: int = 64) -> np.ndarray:
    """A lat-long environment, float32 [H, W, 3] linear: blue sky gradient above the horizon,
    dark ground below, and three bright soft boxes (warm, cool, magenta) at different azimuths.

    Pixel (row r, column c) is elevation 90 - 180 (r + 0.5) / H degrees (row 0 = up) and
    azimuth 360 (c + 0.5) / W degrees in the map's own frame.
    """
    el = 90.0 - 180.0 * (np.arange(height) + 0.5) / height
    az = 360.0 * (np.arange(width) + 0.5) / width
    el, az = np.meshgrid(el, az, indexing="ij")
    up = np.clip(np.sin(np.radians(el)), 0.0, 1.0)[..., None]
    img = np.where(el[..., None] > 0, (1 - up) * np.array([0.55, 0.6, 0.7]) + up * np.array([0.1, 0.2, 0.5]),
                   np.array([0.08, 0.06, 0.05]))
    for az0, el0, daz, del_, rgb in ((40.0, 35.0, 40.0, 25.0, (9.0, 6.5, 3.5)),
                                     (170.0, 15.0, 25.0, 30.0, (2.0, 4.5, 9.0)),
                                     (280.0, 55.0, 50.0, 12.0, (7.0, 1.5, 5.0))):
        inside = (np.abs((az - az0 + 180.0) % 360.0 - 180.0) < 0.5 * daz) & (np.abs(el - el0) < 0.5 * del_)
        img[inside] = rgb
    return img.astype(np.float32)


def glossy_scene() -> str:
    """Metal and plastic spheres and a tilted metal box on a checkerboard stage."""
    p = ["  <!-- materials -->",
         checker("stage_mat", (0.08, 0.08, 0.1), (0.75, 0.75, 0.72), (10, 10)),
         '  <bsdf type="conductor" id="gold"><string name="material" value="Au"/></bsdf>',
         '  <bsdf type="roughconductor" id="copper"><string name="material" value="Cu"/>'
         '<float name="alpha" value="0.12"/></bsdf>',
         '  <bsdf type="roughconductor" id="alu"><string name="material" value="Al"/>'
         '<float name="alpha" value="0.05"/></bsdf>',
         plastic("blue_gloss", (0.05, 0.1, 0.5)),
         plastic("red_rough", (0.6, 0.06, 0.04), rough=0.08),
         '  <bsdf type="conductor" id="mirror"><string name="material" value="Ag"/></bsdf>']
    # a generated studio environment (sky gradient + three coloured soft boxes) makes the
    # mirrors' colour change with view; its +Y (Mitsuba's envmap up) is turned to world +Z
    p.append('  <emitter type="envmap"><string name="filename" value="textures/studio.exr"/>'
             '<transform name="to_world"><rotate x="1" y="0" z="0" angle="90"/></transform></emitter>')
    p += lighting(0.0, [((-0.5, 0.3, -1.0), (1.5, 1.3, 1.1))])[1:]
    p.append('  <emitter type="point"><point name="position" x="1.2" y="1.5" z="2.2"/>'
             '<rgb name="intensity" value="3.0"/></emitter>')
    p += ["  <!-- stage, spheres, box -->",
          box("stage", (0.0, 0.0, -0.6), (1.3, 1.3, 0.05), "stage_mat"),
          sphere("gold_ball", (0.0, 0.0, -0.05), 0.5, "gold"),
          sphere("copper_ball", (0.75, -0.6, -0.27), 0.28, "copper"),
          sphere("blue_ball", (-0.7, -0.65, -0.3), 0.25, "blue_gloss"),
          sphere("red_ball", (-0.75, 0.6, -0.3), 0.25, "red_rough"),
          sphere("mirror_ball", (0.1, 0.85, -0.35), 0.2, "mirror"),
          box("alu_box", (0.8, 0.45, -0.3), (0.22, 0.22, 0.22), "alu", rotate_z_deg=35.0, rotate_x_deg=0.0)]
    return scene("glossy: conductors and glossy plastics; colour depends strongly on view.", p)


#: the analytic scene, in world units: documented in scenes/README.md and used by the tests
ANALYTIC = {
    "spheres": {"big_sphere": ((0.0, 0.0, 0.0), 0.5), "small_sphere": ((0.75, -0.55, -0.2), 0.3)},
    # name: (centre, half extents, rotation about +Z in degrees)
    "boxes": {"base": ((0.0, 0.0, -0.55), (1.2, 1.2, 0.05), 0.0),
              "tower": ((-0.6, 0.55, -0.05), (0.2, 0.25, 0.45), 30.0),
              "cube": ((0.6, 0.6, -0.3), (0.2, 0.2, 0.2), 0.0)},
}


def analytic_scene() -> str:
    p = ["  <!-- materials -->",
         checker("base_mat", (0.2, 0.2, 0.25), (0.7, 0.7, 0.65), (8, 8)),
         diffuse("orange", (0.8, 0.35, 0.05)), diffuse("teal", (0.05, 0.5, 0.5)),
         checker("tower_mat", (0.7, 0.1, 0.1), (0.9, 0.85, 0.8), (2, 4)),
         diffuse("violet", (0.4, 0.15, 0.6))]
    p += lighting(1.0, [((-0.3, 0.5, -1.0), (1.0, 1.0, 1.0))])
    mats = {"big_sphere": "orange", "small_sphere": "teal", "base": "base_mat", "tower": "tower_mat",
            "cube": "violet"}
    p.append("  <!-- geometry: see scenes/README.md for the exact values -->")
    for name, (c, r) in ANALYTIC["spheres"].items():
        p.append(sphere(name, c, r, mats[name]))
    for name, (c, h, rz) in ANALYTIC["boxes"].items():
        p.append(box(name, c, h, mats[name], rotate_z_deg=rz))
    return scene("analytic: spheres and boxes of known size and position.", p)


#: the community scene (+Y up), in world units: documented in scenes/README.md, used by tests
COMMUNITY = {
    "spheres": {"ball": ((0.56, 0.28, 0.58), 0.18), "cap": ((0.37, 0.94, 0.38), 0.05)},
    # name: (centre, half extents, rotation about +Y in degrees)
    "boxes": {"plinth": ((0.5, 0.05, 0.5), (0.25, 0.05, 0.25), 0.0),
              "tower": ((0.37, 0.5, 0.38), (0.07, 0.4, 0.07), 30.0),
              "block": ((0.64, 0.17, 0.33), (0.07, 0.07, 0.07), 20.0)},
    # the scene's own camera: lookat origin, target, up; horizontal fov; film size
    "sensor": ((2.0, 1.4, 2.3), (0.5, 0.5, 0.5), (0.0, 1.0, 0.0), 40.0, (320, 240)),
}


def community_scene() -> str:
    c = COMMUNITY
    p = ['  <default name="spp" value="64"/>',
         '  <integrator type="path"><integer name="max_depth" value="12"/></integrator>',
         lookat_sensor(*c["sensor"]),
         "  <!-- materials -->",
         checker("plinth_mat", (0.15, 0.15, 0.17), (0.8, 0.78, 0.7), (4, 4)),
         plastic("red_rough", (0.65, 0.08, 0.05), rough=0.15),
         checker("tower_mat", (0.05, 0.35, 0.45), (0.85, 0.85, 0.8), (1, 6)),
         diffuse("yellow", (0.8, 0.6, 0.1)),
         '  <bsdf type="conductor" id="gold"><string name="material" value="Au"/></bsdf>',
         "  <!-- the studio environment in Mitsuba's own orientation: its +Y is up -->",
         '  <emitter type="envmap"><string name="filename" value="textures/studio.exr"/>'
         '<float name="scale" value="1.5"/></emitter>']
    mats = {"ball": "red_rough", "cap": "gold", "plinth": "plinth_mat", "tower": "tower_mat",
            "block": "yellow"}
    p.append("  <!-- geometry: see scenes/README.md for the exact values -->")
    for name, (centre, r) in c["spheres"].items():
        p.append(sphere(name, centre, r, mats[name]))
    for name, (centre, half, ry) in c["boxes"].items():
        p.append(box(name, centre, half, mats[name], rotate_y_deg=ry))
    return own_frame_scene("community: a small +Y-up object off the origin with its own camera, "
                           "integrator and environment map.", p)


#: the room scene (+Y up), in world units: a Cornell-box-style room open towards +Z, its own
#: camera outside the open side looking in; documented in scenes/README.md, used by tests
ROOM = {
    # walls: (centre, half extents) of a rectangle, 0 along its normal; normal (facing in)
    "walls": {"floor": ((0.5, 0.0, -0.5), (1.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
              "ceiling": ((0.5, 2.0, -0.5), (1.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
              "back": ((0.5, 1.0, -1.5), (1.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
              "left": ((-0.5, 1.0, -0.5), (0.0, 1.0, 1.0), (1.0, 0.0, 0.0)),
              "right": ((1.5, 1.0, -0.5), (0.0, 1.0, 1.0), (-1.0, 0.0, 0.0))},
    # the area light just below the ceiling, facing down
    "light": ((0.5, 1.98, -0.5), (0.25, 0.0, 0.25), (0.0, -1.0, 0.0)),
    # name: (centre, half extents, rotation about +Y in degrees)
    "boxes": {"short": ((0.95, 0.3, -0.1), (0.3, 0.3, 0.3), 17.0),
              "tall": ((0.1, 0.6, -0.95), (0.3, 0.6, 0.3), -18.0)},
    # the scene's own camera: lookat origin, target, up; horizontal fov; film size
    "sensor": ((0.5, 1.0, 3.2), (0.5, 1.0, -0.5), (0.0, 1.0, 0.0), 39.3, (256, 192)),
}


def _rectangle(name, centre, half, normal, inner: str) -> str:
    """A Mitsuba 'rectangle' ([-1, 1]^2 in its xy plane, normal +Z) turned to face ``normal``
    (a signed axis) with the extents ``half`` along the other two axes."""
    axis = int(np.argmax(np.abs(normal)))
    sign = float(np.sign(normal[axis]))
    if axis == 1:      # about X: -90 turns +Z to +Y (local x -> x, local y -> -z)
        scale, rot = (half[0], half[2], 1.0), {"rotate_x_deg": -90.0 * sign}
    elif axis == 0:    # about Y: +90 turns +Z to +X (local x -> -z, local y -> y)
        scale, rot = (half[2], half[1], 1.0), {"rotate_y_deg": 90.0 * sign}
    else:              # facing -Z: half a turn about Y
        scale, rot = (half[0], half[1], 1.0), ({} if sign > 0 else {"rotate_y_deg": 180.0})
    tw = _to_world(scale, translate=centre, **rot)
    return f'  <shape type="rectangle" id="{name}">{tw}{inner}</shape>'


def room_scene() -> str:
    c = ROOM
    p = ['  <default name="spp" value="128"/>',
         '  <integrator type="path"><integer name="max_depth" value="8"/></integrator>',
         lookat_sensor(*c["sensor"], id_="camera", rfilter="tent"),
         "  <!-- materials: two-sided diffuse, the classic Cornell box colours -->"]
    for id_, rgb in (("white", (0.73, 0.71, 0.68)), ("red", (0.63, 0.065, 0.05)),
                     ("green", (0.14, 0.45, 0.091)), ("grey", (0.55, 0.55, 0.6))):
        p.append(f'  <bsdf type="twosided" id="{id_}"><bsdf type="diffuse">'
                 f'{_rgb("reflectance", rgb)}</bsdf></bsdf>')
    mats = {"floor": "white", "ceiling": "white", "back": "white", "left": "red",
            "right": "green", "short": "grey", "tall": "white"}
    p.append("  <!-- geometry: see scenes/README.md for the exact values -->")
    for name, (centre, half, normal) in c["walls"].items():
        p.append(_rectangle(name, centre, half, normal, f'<ref id="{mats[name]}"/>'))
    centre, half, normal = c["light"]
    p.append(_rectangle("light", centre, half, normal,
                        '<emitter type="area"><rgb name="radiance" value="17, 12, 4"/></emitter>'))
    for name, (centre, half, ry) in c["boxes"].items():
        p.append(box(name, centre, half, mats[name], rotate_y_deg=ry))
    return own_frame_scene("room: a +Y-up Cornell-box-style room, open towards +Z, lit by an "
                           "area light under its ceiling, with its own camera outside looking "
                           "in.", p)


#: street.xml: a forward-facing scene, things from 1.5 to 20 units ahead of its sensor.
STREET = {
    "sensor": ((0.0, 1.2, 0.0), (0.0, 1.0, -10.0), (0.0, 1.0, 0.0), 55.0, (400, 300)),
    "floor": ((0.0, 0.0, -10.0), (12.0, 0.0, 12.0)),       # centre, half extents (y = 0)
    "wall": ((0.0, 4.0, -20.0), (12.0, 4.0, 0.0)),          # facing +Z
    "spheres": {"near_ball": ((-0.5, 0.9, -1.8), 0.25, "red"),
                "far_ball": ((3.0, 1.5, -14.0), 1.5, "red")},
    "boxes": {"crate": ((0.7, 0.3, -3.5), (0.3, 0.3, 0.3), 25.0)},
    "post": ((-2.0, 0.0, -8.0), (-2.0, 3.0, -8.0), 0.4),    # cylinder from, to, radius
}


def sun(direction, irradiance) -> str:
    """A directional emitter."""
    return ('  <emitter type="directional">' + _vec("direction", direction, "vector")
            + _rgb("irradiance", irradiance) + "</emitter>")


def own_frame_head(max_depth: int, sensor) -> list[str]:
    """The first lines of a scene in its own frame: 64 spp by default, a path tracer of
    ``max_depth``, its sensor (``lookat_sensor`` arguments) and the materials' heading."""
    return ['  <default name="spp" value="64"/>',
            f'  <integrator type="path"><integer name="max_depth" value="{max_depth}"/>'
            '</integrator>',
            lookat_sensor(*sensor, id_="camera"),
            "  <!-- materials -->"]


def street_scene() -> str:
    c = STREET
    p = own_frame_head(6, c["sensor"]) + [
         checker("floor_mat", (0.2, 0.2, 0.22), (0.8, 0.75, 0.7), (24, 24)),
         checker("wall_mat", (0.1, 0.3, 0.5), (0.9, 0.9, 0.85), (16, 6)),
         plastic("red", (0.7, 0.1, 0.05), rough=0.2),
         diffuse("green", (0.1, 0.6, 0.2)), diffuse("yellow", (0.8, 0.6, 0.1)),
         "  <!-- geometry: see scenes/README.md for the exact values -->"]
    centre, half = c["floor"]
    p.append(_rectangle("floor", centre, half, (0, 1, 0), '<ref id="floor_mat"/>'))
    centre, half = c["wall"]
    p.append(_rectangle("wall", centre, half, (0, 0, 1), '<ref id="wall_mat"/>'))
    for name, (centre, radius, mat) in c["spheres"].items():
        p.append(sphere(name, centre, radius, mat))
    for name, (centre, half, ry) in c["boxes"].items():
        p.append(box(name, centre, half, "yellow", rotate_y_deg=ry))
    p.append(cylinder("post", *c["post"], "green"))
    p.append('  <emitter type="constant"><rgb name="radiance" value="0.6, 0.65, 0.8"/>'
             '</emitter>')
    p.append(sun((-0.4, -1.0, -0.5), (2.5, 2.3, 2.0)))
    return own_frame_scene("street: a forward-facing +Y-up scene, a ball, a crate, a post and "
                           "a big ball from 1.5 to 15 units ahead of its camera on a checker "
                           "floor, a checker wall at 20 units and a sky.", p)


GARDEN = {
    "sensor": ((3.0, 1.6, 2.0), (0.0, 0.6, 0.0), (0.0, 1.0, 0.0), 50.0, (320, 240)),
    "lawn": ((0.0, 0.0, 0.0), (60.0, 0.0, 60.0)),           # centre, half extents (y = 0)
    "table": ((0.0, 0.5, 0.0), (0.6, 0.04, 0.4)),           # top: centre, half extents
    "legs": [(0.5, 0.3), (-0.5, 0.3), (0.5, -0.3), (-0.5, -0.3)],   # (x, z), 0.04 x 0.25 half
    "ball": ((-0.2, 0.72, 0.05), 0.18),
    "cube": ((0.25, 0.64, -0.05), 0.1, 30.0),               # centre, half size, turn about y
    "pillars": [(7.0, 0.0), (-7.0, 0.0), (0.0, 7.0), (0.0, -7.0), (4.95, 4.95),
                (-4.95, -4.95)],                            # (x, z), radius 0.4, height 2.5
    "hedges": [((0.0, 1.2, 15.0), (15.0, 1.2, 0.5)), ((0.0, 1.2, -15.0), (15.0, 1.2, 0.5)),
               ((15.0, 1.2, 0.0), (0.5, 1.2, 15.0)), ((-15.0, 1.2, 0.0), (0.5, 1.2, 15.0))],
    "houses": [((6.0, 3.0, -25.0), (4.0, 3.0, 3.0), "white"),
               ((-22.0, 4.0, 8.0), (3.0, 4.0, 3.0), "stone")],
}


def garden_scene() -> str:
    c = GARDEN
    p = own_frame_head(5, c["sensor"]) + [
         checker("lawn_mat", (0.15, 0.35, 0.12), (0.3, 0.5, 0.2), (60, 60)),
         checker("stone", (0.5, 0.45, 0.4), (0.75, 0.72, 0.65), (8, 4)),
         checker("hedge", (0.05, 0.25, 0.08), (0.2, 0.4, 0.1), (30, 3)),
         plastic("red", (0.7, 0.1, 0.05), rough=0.2),
         diffuse("wood", (0.45, 0.28, 0.12)), diffuse("blue", (0.1, 0.2, 0.6)),
         diffuse("white", (0.8, 0.8, 0.8)),
         "  <!-- geometry: see scenes/README.md for the exact values -->"]
    centre, half = c["lawn"]
    p.append(_rectangle("lawn", centre, half, (0, 1, 0), '<ref id="lawn_mat"/>'))
    p.append(box("table_top", *c["table"], "wood"))
    for k, (x, z) in enumerate(c["legs"]):
        p.append(box(f"leg_{k}", (x, 0.25, z), (0.04, 0.25, 0.04), "wood"))
    p.append(sphere("ball", *c["ball"], "red"))
    centre, half, ry = c["cube"]
    p.append(box("cube", centre, (half, half, half), "blue", rotate_y_deg=ry))
    for k, (x, z) in enumerate(c["pillars"]):
        p.append(cylinder(f"pillar_{k}", (x, 0.0, z), (x, 2.5, z), 0.4, "stone"))
    for k, (centre, half) in enumerate(c["hedges"]):
        p.append(box(f"hedge_{k}", centre, half, "hedge"))
    for k, (centre, half, mat) in enumerate(c["houses"]):
        p.append(box(f"house_{k}", centre, half, mat))
    p.append('  <emitter type="envmap"><string name="filename" value="textures/studio.exr"/>'
             '<float name="scale" value="1.2"/></emitter>')
    p.append(sun((-0.4, -1.0, -0.3), (2.0, 1.9, 1.7)))
    return own_frame_scene("garden: a +Y-up scene without bounds, a table with a ball and a "
                           "cube at its centre on a lawn to the horizon, stone pillars at 7, "
                           "hedges at 15, houses at 25 and a sky.", p)


def write_rgb_exr(path: Path, img: np.ndarray) -> None:
    """[H, W, 3] float32 as a half-float RGB EXR (via drnerf.io)."""
    import drnerf.io

    drnerf.io.write_exr(path, {c: img[..., k] for k, c in enumerate("RGB")}, half=True)
    path.chmod(0o644)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "scenes"),
                    help="folder for the XML files (default: the repository's scenes/)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    (out / "meshes" / "cylinder.obj").write_text(cylinder_obj())
    (out / "textures").mkdir(parents=True, exist_ok=True)
    write_rgb_exr(out / "textures" / "studio.exr", studio_envmap())
    for name, make in (("lego", lego_scene), ("crane", crane_scene), ("glossy", glossy_scene),
                       ("analytic", analytic_scene), ("community", community_scene),
                       ("room", room_scene), ("street", street_scene),
                       ("garden", garden_scene)):
        (out / f"{name}.xml").write_text(make())
        print(f"wrote {out / (name + '.xml')}")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "make_scenes.py"))
