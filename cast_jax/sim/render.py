"""A forward-facing pinhole camera rendered by column ray casting (numpy only).

Each image column casts one ray through the 2-D world; the nearest few hits per column are drawn
back to front as vertical spans between their floor and top heights, so short objects (benches,
bins) let taller ones behind them show. The floor is a projected tile pattern (it gives motion
parallax), the ceiling or sky a gradient. Surfaces are lit by their angle to the ray and fade with
distance.
"""

from __future__ import annotations

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import CAMERA_FOV, CAMERA_HEIGHT, IMAGE_SIZE
from cast_jax.sim.world import COLOURS, MATERIALS, World

_FLOOR = {  # two tile tones and the tile size in metres
    "office": ((176, 172, 164), (158, 154, 148), 0.6),
    "kitchen": ((150, 112, 72), (136, 100, 64), 0.4),
    "park": ((86, 146, 62), (78, 136, 56), 1.0),
}
_CEILING = {"office": (210, 210, 205), "kitchen": (220, 215, 205), "park": None}
_FOG = {"office": (200, 200, 198), "kitchen": (205, 200, 190), "park": (190, 210, 230)}
_FOG_DISTANCE = {"office": 30.0, "kitchen": 30.0, "park": 45.0}
_LAYERS = 4  # hits drawn per column


class Renderer:
    """Renders RGB views of one world; holds the world's primitives and the camera's rays."""

    def __init__(
        self, world: World, image_size: int = IMAGE_SIZE, fov: float = CAMERA_FOV,
        camera_height: float = CAMERA_HEIGHT,
    ) -> None:
        if image_size < 8:
            raise ValueError(f"image_size must be at least 8 pixels, got {image_size}")
        if not 0.1 < fov < np.pi - 0.1:
            raise ValueError(f"fov must lie in (0.1, pi - 0.1) radians, got {fov}")
        self.world, self.size, self.camera_height = world, image_size, camera_height
        n = image_size
        self.focal = (n / 2) / np.tan(fov / 2)
        centres = np.arange(n) + 0.5
        self._lateral = (n / 2 - centres) / self.focal  # (W,) tan of the angle left of forward
        self._angles = np.arctan(self._lateral)
        self._rows = centres  # (H,)
        self._build_primitives()
        self._build_background()

    def _build_primitives(self) -> None:
        segs, seg_style = [], []  # style: r, g, b, z0, z1, pattern period
        for w in self.world.walls:
            colour, period = MATERIALS[w.material]
            segs.append((*w.start, *w.end))
            seg_style.append((*colour, 0.0, w.height, period))
        circles, circle_style = [], []
        for o in self.world.objects:
            colour = COLOURS[o.colour]
            if o.shape == "box":
                for edge in geometry.box_edges(np.array([o.x, o.y, o.yaw, *o.size])):
                    segs.append(tuple(edge))
                    seg_style.append((*colour, 0.0, o.height, 0.0))
                continue
            if o.kind == "tree":  # brown trunk, green canopy above the robot
                circles.append((o.x, o.y, o.size[0]))
                circle_style.append((*COLOURS["brown"], 0.0, 1.8))
                circles.append((o.x, o.y, 1.1))
                circle_style.append((*COLOURS[o.colour], 1.6, o.height))
            elif o.kind == "person":  # shirt colour, then a head
                circles.append((o.x, o.y, o.size[0]))
                circle_style.append((*colour, 0.0, 1.45))
                circles.append((o.x, o.y, 0.12))
                circle_style.append((225, 185, 150, 1.45, o.height))
            else:
                circles.append((o.x, o.y, o.size[0]))
                circle_style.append((*colour, 0.0, o.height))
        self._segs = np.array(segs, dtype=np.float64).reshape(-1, 4)
        self._seg_style = np.array(seg_style, dtype=np.float64).reshape(-1, 6)
        self._seg_len = np.linalg.norm(self._segs[:, 2:] - self._segs[:, :2], axis=1)
        self._circles = np.array(circles, dtype=np.float64).reshape(-1, 3)
        circle_style = np.array(circle_style, dtype=np.float64).reshape(-1, 5)
        # One style row per primitive, segments first: r, g, b, z_bottom, z_top, stripe period.
        self._style = np.concatenate(
            [self._seg_style, np.pad(circle_style, ((0, 0), (0, 1)))], axis=0
        ).reshape(-1, 6)
        edges = self._segs[:, 2:] - self._segs[:, :2]
        self._seg_normals = edges[:, ::-1] * [1.0, -1.0] / np.maximum(self._seg_len[:, None], 1e-9)

    def _build_background(self) -> None:
        n, kind = self.size, self.world.kind
        below = self._rows > n / 2
        self._floor_rows = np.nonzero(below)[0]
        # Forward distance of the floor seen by each row below the horizon.
        self._floor_depth = self.camera_height * self.focal / (self._rows[below] - n / 2)
        background = np.empty((n, n, 3))
        t = (self._rows[~below] / (n / 2))[:, None, None]  # 0 at the top, 1 at the horizon
        top = np.array(_CEILING[kind] or (110, 160, 225), dtype=np.float64)
        bottom = np.array(_FOG[kind], dtype=np.float64)
        background[~below] = top * (1 - t) * 0.9 + bottom * t
        self._background = background

    def render(self, pose: np.ndarray) -> np.ndarray:
        """The (H, W, 3) uint8 image seen from pose (x, y, yaw)."""
        pose = np.asarray(pose, dtype=np.float64)
        kind = self.world.kind
        image = self._background.copy()
        fog = np.array(_FOG[kind], dtype=np.float64)
        fog_distance = _FOG_DISTANCE[kind]
        ray_yaw = pose[2] + self._angles
        dirs = np.stack([np.cos(ray_yaw), np.sin(ray_yaw)], axis=-1)  # (W, 2)
        origin = pose[:2]

        # Floor: tiles at the ground point of each pixel below the horizon.
        light, dark, tile = _FLOOR[kind]
        fwd = self._floor_depth[:, None]
        local = np.stack([np.broadcast_to(fwd, (len(fwd), self.size)), fwd * self._lateral], -1)
        ground = geometry.to_world_frame(local, pose)
        checker = (np.floor(ground[..., 0] / tile) + np.floor(ground[..., 1] / tile)) % 2
        floor = np.where(checker[..., None] > 0, np.array(dark, float), np.array(light, float))
        f = 1.0 - np.exp(-fwd / fog_distance)
        image[self._floor_rows] = floor * (1 - f[..., None]) + fog * f[..., None]

        # Walls and objects: distance, colour, height span and shading of every hit.
        seg_t, seg_u = geometry.ray_segment_hits(origin, dirs, self._segs)
        circ_t = geometry.ray_circle_hits(origin, dirs, self._circles)
        dist = np.concatenate([seg_t, circ_t], axis=1)  # (W, M)
        layers = min(_LAYERS, dist.shape[1])
        order = np.argsort(dist, axis=1)[:, :layers]  # nearest first
        cols, n_seg, half = np.arange(self.size), len(self._segs), self.size / 2
        for k in range(layers - 1, -1, -1):  # far to near, so near hits paint over far ones
            idx = order[:, k]
            d = dist[cols, idx]
            hit = np.isfinite(d)
            on_seg, on_circle = hit & (idx < n_seg), hit & (idx >= n_seg)
            style = self._style[idx]
            normal = np.zeros((self.size, 2))
            normal[on_seg] = self._seg_normals[idx[on_seg]]
            if on_circle.any():
                centre = self._circles[idx[on_circle] - n_seg, :2]
                radial = origin + d[on_circle, None] * dirs[on_circle] - centre
                normal[on_circle] = radial / np.linalg.norm(radial, axis=1, keepdims=True)
            shade = 0.5 + 0.5 * np.abs((normal * dirs).sum(-1))
            # Stripes (window frames, glass panels, bricks) along patterned walls.
            period = style[:, 5]
            along = np.zeros(self.size)
            along[on_seg] = seg_u[cols[on_seg], idx[on_seg]] * self._seg_len[idx[on_seg]]
            patterned = on_seg & (period > 0)
            stripe = np.zeros(self.size, dtype=bool)
            stripe[patterned] = (along[patterned] / period[patterned]) % 1.0 < 0.12
            shade = np.where(stripe, shade * 0.7, shade)
            depth = np.where(hit, d, 1.0) * np.cos(self._angles)  # perpendicular: no fisheye
            top = half - self.focal * (style[:, 4] - self.camera_height) / depth
            bottom = half - self.focal * (style[:, 3] - self.camera_height) / depth
            mask = hit[None, :] & (self._rows[:, None] >= top) & (self._rows[:, None] < bottom)
            f = (1.0 - np.exp(-np.where(hit, d, 0.0) / fog_distance))[:, None]
            colour = style[:, :3] * shade[:, None] * (1 - f) + fog * f
            image = np.where(mask[..., None], colour[None], image)
        return np.clip(image, 0, 255).astype(np.uint8)
