"""Fixed textured rooms for the localization tests (independent of the sampled world)."""

from __future__ import annotations

import dataclasses

import numpy as np

from jpanocal.data import synthetic as S
from jpanocal.data.synthetic import rooms as RM

LO, HI = (-2.2, -2.0, 0.0), (2.2, 2.0, 2.6)
BOXES = [
    ((1.3, 1.2, 0.0), (2.2, 2.0, 0.8)),
    ((-2.2, -0.6, 0.0), (-1.6, 0.6, 1.9)),
    ((-0.4, -2.0, 0.0), (0.6, -1.5, 0.5)),
]
REF = (0.0, 0.0, 1.3)


def textured_room(cameras, *, boxes=BOXES, rotations=None) -> S.RoomSpec:
    """A 4.4 × 4.0 × 2.6 m room with furniture and fixed, mostly non-repetitive textures
    (wood grain, a poster, tiles, stripes), lit by two lights."""
    spec = S.box_room(LO, HI, cameras, boxes=boxes, rotations=rotations)
    n = RM.N_SURFACES
    fam = np.full(n, RM.WOOD, np.int32)
    fam[:6] = [RM.WOOD, RM.POSTER, RM.TILES, RM.WOOD, RM.WOOD, RM.PLAIN]
    fam[6:9] = [RM.TILES, RM.WOOD, RM.STRIPES]
    rng = np.random.default_rng(0)
    c1 = rng.uniform(0.35, 0.9, (n, 3)).astype(np.float32)
    c2 = (c1 * rng.uniform(0.4, 0.7, (n, 1))).astype(np.float32)
    param = np.zeros((n, 4), np.float32)
    param[1] = [-1.0, 0.9, 1.2, 0.8]  # the poster on the +x wall: u0, v0, width, height
    return dataclasses.replace(
        spec,
        tex_family=fam,
        tex_c1=c1,
        tex_c2=c2,
        tex_scale=rng.uniform(0.3, 0.6, n).astype(np.float32),
        tex_param=param,
        tex_seed=(np.arange(n, dtype=np.int32) * 7919 + 11).astype(np.int32),
        light_pos=np.array([[0.8, 0.5, 2.45], [-1.0, -0.8, 2.45]], np.float32),
        light_intensity=np.array([1.6, 0.7], np.float32),
        ambient=np.asarray(0.35, np.float32),
    )


def render(spec, h, w, camera=0):
    image, depth = S.render_jit(spec, camera, h=h, w=w)
    return np.asarray(image), np.asarray(depth)


H, W = 96, 192  # one size for every render of these tests: one compilation of each jitted piece
