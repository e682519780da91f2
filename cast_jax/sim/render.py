"""A forward-facing pinhole camera rendered by column ray casting (numpy only).

Each image column casts one ray through the 2-D world; the nearest few hits per column are drawn
back to front as vertical spans between their floor and top heights, so short objects (benches,
bins) let taller ones behind them show. The floor is a projected tile pattern (it gives motion
parallax), the ceiling or sky a gradient. Surfaces are lit by their angle to the ray and fade with
distance.

The spans are not painted pixel by pixel: colours are computed once per column and hit, each column
is rasterised as runs of palette entries, and frames can be drawn in batches (`render_many`). The
images are bit-identical to painting the spans back to front in floats (tests/sim pin this).

`render_surfaces` also says what each pixel shows (the sky or ceiling, the floor, which wall, which object): dense
labels for perception targets (per-patch kinds and colours, the named object's pixels).
"""

from __future__ import annotations

import numpy as np

from cast_jax.sim import geometry
from cast_jax.sim.constants import CAMERA_FOV, CAMERA_HEIGHT, IMAGE_SIZE
from cast_jax.sim.world import COLOURS, MATERIALS, SceneObject, Wall, World

_FLOOR = {  # two tile tones and the tile size in metres
    "office": ((176, 172, 164), (158, 154, 148), 0.6),
    "kitchen": ((150, 112, 72), (136, 100, 64), 0.4),
    "park": ((86, 146, 62), (78, 136, 56), 1.0),
}
_CEILING = {"office": (210, 210, 205), "kitchen": (220, 215, 205), "park": None}
_FOG = {"office": (200, 200, 198), "kitchen": (205, 200, 190), "park": (190, 210, 230)}
_FOG_DISTANCE = {"office": 30.0, "kitchen": 30.0, "park": 45.0}
_LAYERS = 4  # hits drawn per column
SKY, FLOOR = -2, -1  # surface ids of the background; walls and objects are indices into `Renderer.surfaces`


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
        self._cos_angles = np.cos(self._angles)
        self._rows = centres  # (H,)
        self._build_primitives()
        self._build_background()

    @property
    def surfaces(self) -> tuple[Wall | SceneObject, ...]:
        """What a non-negative surface id of `render_surfaces` names: the world's walls, then its objects."""
        return (*self.world.walls, *self.world.objects)

    def _build_primitives(self) -> None:
        segs, seg_style = [], []  # style: r, g, b, z0, z1, pattern period
        seg_owner, circle_owner = [], []  # the surface id each primitive belongs to
        for i, w in enumerate(self.world.walls):
            colour, period = MATERIALS[w.material]
            segs.append((*w.start, *w.end))
            seg_style.append((*colour, 0.0, w.height, period))
            seg_owner.append(i)
        circles, circle_style = [], []
        for i, o in enumerate(self.world.objects, start=len(self.world.walls)):
            colour = COLOURS[o.colour]
            if o.shape == "box":
                for edge in geometry.box_edges(np.array([o.x, o.y, o.yaw, *o.size])):
                    segs.append(tuple(edge))
                    seg_style.append((*colour, 0.0, o.height, 0.0))
                    seg_owner.append(i)
                continue
            if o.kind == "tree":  # brown trunk, green canopy above the robot
                circles.append((o.x, o.y, o.size[0]))
                circle_style.append((*COLOURS["brown"], 0.0, 1.8))
                circles.append((o.x, o.y, 1.1))
                circle_style.append((*COLOURS[o.colour], 1.6, o.height))
                circle_owner += [i, i]
            elif o.kind == "person":  # shirt colour, then a head
                circles.append((o.x, o.y, o.size[0]))
                circle_style.append((*colour, 0.0, 1.45))
                circles.append((o.x, o.y, 0.12))
                circle_style.append((225, 185, 150, 1.45, o.height))
                circle_owner += [i, i]
            else:
                circles.append((o.x, o.y, o.size[0]))
                circle_style.append((*colour, 0.0, o.height))
                circle_owner.append(i)
        self._owner = np.array(seg_owner + circle_owner, dtype=np.int32)  # primitives in style order
        self._segs = np.array(segs, dtype=np.float64).reshape(-1, 4)
        self._seg_len = np.linalg.norm(self._segs[:, 2:] - self._segs[:, :2], axis=1)
        self._circles = np.array(circles, dtype=np.float64).reshape(-1, 3)
        seg_style = np.array(seg_style, dtype=np.float64).reshape(-1, 6)
        circle_style = np.array(circle_style, dtype=np.float64).reshape(-1, 5)
        # One style row per primitive, segments first: r, g, b, z_bottom, z_top, stripe period.
        self._style = np.concatenate([seg_style, np.pad(circle_style, ((0, 0), (0, 1)))], axis=0)
        edges = self._segs[:, 2:] - self._segs[:, :2]
        self._seg_edges = edges.T.copy()  # (2, S), the x and y rows used per ray
        seg_normals = edges[:, ::-1] * [1.0, -1.0] / np.maximum(self._seg_len[:, None], 1e-9)
        # Per primitive, per axis: the wall normal (circles get theirs per hit), the circle centre,
        # the colour, and focal * (z - camera height) of the span's top and bottom, which a hit
        # divides by its depth.
        self._normals = np.concatenate([seg_normals, np.zeros((len(self._circles), 2))]).T.copy()
        self._centres = np.concatenate([np.zeros((len(self._segs), 2)), self._circles[:, :2]]).T.copy()
        self._rgb, self._period = self._style[:, :3].T.copy(), self._style[:, 5].copy()
        self._focal_top = self.focal * (self._style[:, 4] - self.camera_height)
        self._focal_bottom = self.focal * (self._style[:, 3] - self.camera_height)
        self._fog = np.array(_FOG[self.world.kind], dtype=np.float64)[:, None, None, None]
        self._layers = min(_LAYERS, len(self._style))
        # Rasterising: span k (the hits, then the background) has priority L + 1 - k.
        self._priority = (self._layers + 1 - np.arange(self._layers + 1, dtype=np.uint8))[:, None, None]

    def _build_background(self) -> None:
        """Everything of the image that does not move with the pose.

        The ceiling (or sky) is one colour per row, the floor one of two tile tones per row (faded
        by the fixed distance that row sees): rendering only picks the tone of each floor pixel.
        """
        n, kind = self.size, self.world.kind
        below = self._rows > n / 2
        self._floor_start = int(np.count_nonzero(~below))  # the first row below the horizon
        fwd = (self.camera_height * self.focal / (self._rows[below] - n / 2))[:, None]
        # Robot-frame ground point of each floor pixel; the pose moves it to the world frame.
        self._floor_local = np.stack([np.broadcast_to(fwd, (len(fwd), n)), fwd * self._lateral], -1)
        t = (self._rows[~below] / (n / 2))[:, None]  # 0 at the top, 1 at the horizon
        top = np.array(_CEILING[kind] or (110, 160, 225), dtype=np.float64)
        fog = np.array(_FOG[kind], dtype=np.float64)
        sky = top * (1 - t) * 0.9 + fog * t
        f = 1.0 - np.exp(-fwd / _FOG_DISTANCE[kind])
        light, dark, _ = _FLOOR[kind]
        tones = [np.concatenate([sky, np.array(tone, dtype=np.float64) * (1 - f) + fog * f])
                 for tone in (light, dark)]
        # Palette entry 2 * row + tone is the background (tone 1: a dark tile; sky rows repeat
        # their colour); the hits' entries follow, set per batch.
        self._background = np.clip(np.stack(tones, axis=1).reshape(-1, 3), 0, 255).astype(np.uint8)
        self._base_index = np.repeat(2 * np.arange(n, dtype=np.int32), n).reshape(n, n)

    def render(self, pose: np.ndarray) -> np.ndarray:
        """The (H, W, 3) uint8 image seen from pose (x, y, yaw)."""
        return self._render_batch(np.asarray(pose, dtype=np.float64).reshape(1, 3))[0]

    def render_many(self, poses: np.ndarray, batch: int = 8) -> np.ndarray:
        """The (N, H, W, 3) uint8 images seen from poses (N, 3), each the same as `render` gives.

        Frames are drawn `batch` at a time: numpy's per-call overhead, which dominates one small
        frame, is shared by the batch; larger batches than the default leave the CPU caches.
        """
        return self._render_batches(poses, batch, surfaces=False)[0]

    def render_surfaces(self, poses: np.ndarray, batch: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """The images (N, H, W, 3) uint8 of `render_many` and what each pixel shows (N, H, W) int32: SKY (the sky or
        ceiling), FLOOR, or the index in `surfaces` of the wall or object whose colour the pixel has."""
        images, surfaces = self._render_batches(poses, batch, surfaces=True)
        return images, surfaces

    def _render_batches(self, poses: np.ndarray, batch: int, surfaces: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """`_render_batch` over poses (N, 3), `batch` frames at a time, into preallocated outputs."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        n = self.size
        images = np.empty((len(poses), n, n, 3), dtype=np.uint8)
        ids = np.empty((len(poses), n, n), dtype=np.int32) if surfaces else None
        for i in range(0, len(poses), batch):
            if ids is None:
                images[i:i + batch] = self._render_batch(poses[i:i + batch])
            else:
                images[i:i + batch], ids[i:i + batch] = self._render_batch(poses[i:i + batch], surfaces=True)
        return images, ids

    def _segment_hits(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """geometry.ray_segment_hits for rays (N, W, 2) from origins (N, 2), per-segment terms once.

        Returns the distance (N, W, S) along each ray (inf on a miss) and where along the segment
        the ray meets its line (meaningful only where the distance is finite).
        """
        (e0, e1), d0, d1 = self._seg_edges, dirs[..., :1], dirs[..., 1:]
        w0 = self._segs[:, 0] - origin[:, :1, None]
        w1 = self._segs[:, 1] - origin[:, 1:, None]
        denom = d0 * e1 - d1 * e0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w0 * e1 - w1 * e0) / denom
            u = (w0 * d1 - w1 * d0) / denom
        ok = (np.abs(denom) > 1e-12) & (t > 1e-6) & (u >= 0.0) & (u <= 1.0)
        return np.where(ok, t, np.inf), u

    def _circle_hits(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """geometry.ray_circle_hits (N, W, C) for rays (N, W, 2) from origins (N, 2), all at once.

        Only its matmul stays per pose, so that BLAS sees the very same operands.
        """
        oc = origin[:, None] - self._circles[:, :2]  # (N, C, 2)
        b = np.stack([r @ o.T for r, o in zip(dirs, oc, strict=True)])
        c = (oc * oc).sum(-1) - self._circles[:, 2] ** 2
        disc = b * b - c[:, None]
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(disc)
        return np.where((disc >= 0.0) & (t > 1e-6), t, np.inf)

    def _render_batch(self, poses: np.ndarray, surfaces: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The images (N, H, W, 3) of poses (N, 3), with their surface ids (N, H, W) if `surfaces`.

        Each pixel is a palette entry: its row's background, or the colour of the nearest hit
        whose vertical span covers it in its column. Colours are computed per column and hit, not
        per pixel, and the result matches painting float spans far to near bit for bit.
        """
        n, kind, layers, frames = self.size, self.world.kind, self._layers, len(poses)
        ray_yaw = poses[:, 2:] + self._angles
        dirs = np.empty((frames, n, 2))  # (N, W, 2) unit rays
        np.cos(ray_yaw, out=dirs[..., 0])
        np.sin(ray_yaw, out=dirs[..., 1])
        origin = poses[:, :2]

        # Floor: the tile tone at the ground point of each pixel below the horizon. This is
        # geometry.to_world_frame: one matmul per pose, then the pose added per axis (a broadcast
        # over a length-2 axis is slow).
        ground = np.empty((frames, *self._floor_local.shape))
        for i, pose in enumerate(poses):
            np.matmul(self._floor_local, geometry.rotation(pose[2]).T, out=ground[i])
        ground[..., 0] += poses[:, 0, None, None]
        ground[..., 1] += poses[:, 1, None, None]
        np.floor(np.divide(ground, _FLOOR[kind][2], out=ground), out=ground)
        dark = (ground[..., 0] + ground[..., 1]).astype(np.int64) & 1  # checkerboard parity

        # Walls and objects: distance, colour and height span of the nearest hits per ray.
        seg_t, seg_u = self._segment_hits(origin, dirs)
        dist = np.concatenate([seg_t, self._circle_hits(origin, dirs)], axis=2)  # (N, W, M)
        idx = np.argsort(dist, axis=2)[..., :layers]  # nearest first, ties in argsort's order
        d = dist.take(np.arange(frames * n).reshape(frames, n, 1) * dist.shape[2] + idx)
        hit = np.isfinite(d)
        # Shading by the angle to the ray: wall normals are fixed, a circle's is radial at the hit.
        # Per axis, as (N, W, L) arrays: numpy is slow on operands with a short last axis.
        dx, dy = dirs[..., :1], dirs[..., 1:]
        on_circle = hit & (idx >= len(self._segs))
        with np.errstate(invalid="ignore", divide="ignore"):  # misses give nan, never used
            rx = origin[:, :1, None] + d * dx - self._centres[0].take(idx)
            ry = origin[:, 1:, None] + d * dy - self._centres[1].take(idx)
            norm = np.sqrt(rx * rx + ry * ry)  # np.linalg.norm's arithmetic
            nx = np.where(on_circle, rx / norm, self._normals[0].take(idx))
            ny = np.where(on_circle, ry / norm, self._normals[1].take(idx))
        shade = 0.5 + 0.5 * np.abs(nx * dx + ny * dy)
        # Stripes (window frames, glass panels, bricks) along patterned walls.
        period = self._period.take(idx)  # 0 for plain walls and circles
        patterned = hit & (period > 0)
        if patterned.any():
            frame, col, _ = np.nonzero(patterned)
            along = seg_u[frame, col, idx[patterned]] * self._seg_len[idx[patterned]]
            stripe = np.zeros(idx.shape, dtype=bool)
            stripe[patterned] = (along / period[patterned]) % 1.0 < 0.12
            shade = np.where(stripe, shade * 0.7, shade)
        f = 1.0 - np.exp(-np.where(hit, d, 0.0) / _FOG_DISTANCE[kind])  # fog
        colour = self._rgb.take(idx, axis=1) * shade * (1 - f) + self._fog * f  # (3, N, W, L)
        # The palette: the background's entries, then hit k of ray (frame, column) at
        # 2 H + (frame W + column) L + k, clipped and cast per entry as the image was per pixel.
        hit_colours = np.clip(colour, 0, 255).reshape(3, -1).T.astype(np.uint8)
        palette = np.concatenate([self._background, hit_colours])

        # Hit k shows on the rows whose centres lie in [top, bottom): rows [lo, hi), found exactly
        # by searchsorted. A last sentinel span covers every row: the background.
        depth = np.where(hit, d, 1.0) * self._cos_angles[:, None]  # perpendicular: no fisheye
        rays = frames * n
        lo, hi = np.zeros((layers + 1, rays), dtype=np.intp), np.full((layers + 1, rays), n)
        top = n / 2 - self._focal_top.take(idx) / depth
        bottom = n / 2 - self._focal_bottom.take(idx) / depth
        lo[:-1] = np.where(hit, np.searchsorted(self._rows, top), 0).reshape(rays, layers).T
        hi[:-1] = np.where(hit, np.searchsorted(self._rows, bottom), 0).reshape(rays, layers).T

        # Rasterise: cut each column at every span end into runs. A run shows the nearest span that
        # covers its first row: the one of highest priority, L + 1 - k (the sentinel's is 1).
        cuts = np.sort(np.concatenate([lo, hi]).T, axis=1)  # (N W, 2L + 2)
        starts = cuts[:, :-1]
        covers = (lo[:, :, None] <= starts) & (starts < hi[:, :, None])  # (L + 1, N W, runs)
        priority = np.max(covers * self._priority, axis=0)
        # Palette entry per ray and priority: 0 (only an empty run at a column's end) and the
        # sentinel give -1, resolved per pixel below; the rest the ray's hits, farthest first.
        hits = 2 * n + np.arange(rays * layers, dtype=np.int32).reshape(rays, layers)
        entries = np.concatenate([np.full((rays, 2), -1, np.int32), hits[:, ::-1]], axis=1)
        entry = entries.take(np.arange(rays)[:, None] * (layers + 2) + priority)
        runs = np.repeat(entry.ravel(), np.diff(cuts, axis=1).ravel()).reshape(frames, n, n)
        runs = runs.transpose(0, 2, 1)  # (N, H, W)
        # Background runs (-1) take the row's sky or floor tone: every hit entry is larger.
        index = np.empty((frames, n, n), dtype=np.int32)
        floor = self._floor_start
        np.maximum(runs[:, :floor], self._base_index[:floor], out=index[:, :floor])
        np.maximum(runs[:, floor:], self._base_index[floor:] + dark, out=index[:, floor:])
        images = palette.take(index, axis=0)
        if not surfaces:
            return images
        # The same palette indices, read as surfaces: a hit entry's primitive's owner, a background one's row.
        owners = np.concatenate([np.full(floor, SKY), np.full(n - floor, FLOOR)]).astype(np.int32)
        owners = np.concatenate([np.repeat(owners, 2), self._owner.take(idx.reshape(-1))])
        return images, owners.take(index)
