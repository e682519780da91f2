"""An over-the-shoulder RGB camera, ray cast per pixel in numpy (no per-pixel Python loop).

Every pixel's ray is intersected with the table plane, each item (upright boxes and cylinders) and the
gripper (a link, a palm and two fingers, turned by its yaw); the nearest hit is lit by one directional
light. Vessels one puts things *in* show a darker inside on their top. A soft spot under the fingertips
(the gripper's shadow under an overhead light) tells how high the gripper is above what lies below.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cast_jax.sim.world import COLOURS
from cast_jax.tabletop.constants import IMAGE_SIZE, TABLE_HIGH, TABLE_LOW
from cast_jax.tabletop.gripper import ArmState
from cast_jax.tabletop.scene import Item, Scene

_LIGHT = np.array([-0.3, 0.4, 1.0]) / np.linalg.norm([-0.3, 0.4, 1.0])
_AMBIENT = 0.45
_TABLE = np.array([196.0, 170.0, 132.0])
_FLOOR = np.array([92.0, 92.0, 98.0])
_WALL = np.array([205.0, 210.0, 215.0])
_GRIPPER = np.array([60.0, 60.0, 66.0])
_SHADOW_RADIUS = 0.025  # metres
_FINGER_HALF = np.array([0.006, 0.004, 0.022])  # half sizes along the gripper's x, y, z
_FINGER_GAP = (0.008, 0.032)  # metres from the axis to each finger, closed and open
_PALM = (np.array([0.0, 0.0, 0.055]), np.array([0.014, 0.045, 0.011]))  # centre above the tips, half sizes
_LINK = (np.array([-0.04, 0.0, 0.085]), np.array([0.05, 0.014, 0.014]))  # the forearm, towards the base


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera at `position` (3,) looking at `target` (3,), horizontal field of view `fov`."""

    position: tuple[float, float, float] = (-0.04, 0.0, 0.52)
    target: tuple[float, float, float] = (0.41, 0.0, 0.0)
    fov: float = float(np.radians(56.0))


def camera_basis(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The camera's position and its forward, right and up unit vectors, each (3,), in the base frame."""
    eye, target = np.array(camera.position), np.array(camera.target)
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return eye, forward, right, np.cross(right, forward)


def camera_rays(camera: Camera, size: int) -> np.ndarray:
    """Unit ray directions (size * size, 3), row-major from the top-left pixel, in the base frame."""
    _, forward, right, up = camera_basis(camera)
    half = np.tan(camera.fov / 2)
    u = ((np.arange(size) + 0.5) / size * 2 - 1) * half  # left to right
    v = (1 - (np.arange(size) + 0.5) / size * 2) * half  # top to bottom
    rays = forward + u[None, :, None] * right + v[:, None, None] * up  # (H, W, 3)
    return (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).reshape(-1, 3)


def project(camera: Camera, size: int, points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) as (column, row) of base-frame points (N, 3) in a size x size image."""
    eye, forward, right, up = camera_basis(camera)
    local = np.atleast_2d(points) - eye
    depth = local @ forward
    half = np.tan(camera.fov / 2)
    u, v = (local @ right) / depth / half, (local @ up) / depth / half
    return np.stack([(u + 1) / 2 * size - 0.5, (1 - v) / 2 * size - 0.5], axis=-1)


def hit_box(origin: np.ndarray, rays: np.ndarray, centre: np.ndarray, half: np.ndarray,
            yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray distances (P,) to a box turned by `yaw` about z (inf on a miss) and the normals (P, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    to_local = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    o = to_local @ (origin - centre)
    d = rays @ to_local.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    near = np.where(np.isnan(near), -np.inf, near)
    far = np.where(np.isnan(far), np.inf, far)
    t_near, t_far = near.max(axis=1), far.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    axis = near.argmax(axis=1)
    local_normal = np.zeros_like(d)
    local_normal[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    return np.where(hit, t_near, np.inf), local_normal @ to_local


def hit_cylinder(origin: np.ndarray, rays: np.ndarray, centre: np.ndarray, radius: float,
                 bottom: float, top: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray distances (P,) to an upright cylinder (inf on a miss), normals (P, 3), top-cap hits (P,)."""
    o = origin[:2] - centre
    d = rays[:, :2]
    a = (d * d).sum(1)
    b = 2 * (d @ o)
    disc = b * b - 4 * a * (o @ o - radius * radius)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
    z_side = origin[2] + t_side * rays[:, 2]
    side = (disc >= 0) & (t_side > 0) & (z_side >= bottom) & (z_side <= top)
    with np.errstate(divide="ignore"):
        t_cap = (top - origin[2]) / rays[:, 2]
    cap_xy = origin[:2] + t_cap[:, None] * d - centre
    cap = (t_cap > 0) & ((cap_xy * cap_xy).sum(1) <= radius * radius) & ~side
    t = np.where(side, t_side, np.where(cap, t_cap, np.inf))
    normal = np.zeros_like(rays)
    radial = origin[:2] + np.where(side, t_side, 0.0)[:, None] * d - centre
    normal[:, :2] = np.where(side[:, None], radial / radius, 0.0)
    normal[:, 2] = np.where(cap, 1.0, 0.0)
    return t, normal, cap


def item_hit(origin: np.ndarray, rays: np.ndarray, item: Item, position: np.ndarray,
             rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances (P,), normals (P, 3) and colours (P, 3) of rays (P, 3) on `item` standing at `position`."""
    spec = item.spec
    if spec.shape == "box":
        half = np.array([*spec.size, spec.height / 2])
        t, n = hit_box(origin, rays, position + np.array([0.0, 0.0, spec.height / 2]), half, 0.0)
        cap = n[:, 2] > 0.5
    else:
        t, n, cap = hit_cylinder(origin, rays, position[:2], spec.size[0], position[2], position[2] + spec.height)
    inside = cap & (spec.preposition == "in")  # looking into a bowl or basket
    return t, n, np.where(inside[:, None], rgb * 0.55, rgb)


def gripper_boxes(state: ArmState) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(centre (3,), half sizes (3,), yaw) of the gripper's boxes: the fingers and palm turn, the link does not."""
    tip, yaw = state.pose[:3], float(state.pose[5])
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    gap = _FINGER_GAP[1] if state.is_open else _FINGER_GAP[0]
    fingers = [(np.array([0.0, side * gap, _FINGER_HALF[2]]), _FINGER_HALF) for side in (-1, 1)]
    hand = [(tip + turn @ offset, half, yaw) for offset, half in (*fingers, _PALM)]
    return [*hand, (tip + _LINK[0], _LINK[1], 0.0)]


def ground(origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (P,) and colours (P, 3) of the table (inf beyond it), the floor and the wall behind."""
    with np.errstate(divide="ignore"):
        t_plane = np.where(rays[:, 2] < 0, -origin[2] / rays[:, 2], np.inf)
    point = origin[:2] + np.where(np.isfinite(t_plane), t_plane, 0.0)[:, None] * rays[:, :2]
    on_table = np.all((point >= TABLE_LOW) & (point <= TABLE_HIGH), axis=1) & np.isfinite(t_plane)
    grain = 1.0 - 0.05 * (np.floor(point[:, 0] / 0.04) % 2)  # planks across the view give depth
    colour = np.where(rays[:, 2:] < 0, _FLOOR, _WALL) * np.ones((len(rays), 3))
    colour = np.where(on_table[:, None], _TABLE * grain[:, None], colour)
    return np.where(on_table, t_plane, np.inf), colour


class Renderer:
    """Renders one scene's frames; holds the camera's rays (fixed) and each item's colour."""

    def __init__(self, scene: Scene, image_size: int = IMAGE_SIZE, camera: Camera | None = None) -> None:
        if image_size < 8:
            raise ValueError(f"image_size must be at least 8 pixels, got {image_size}")
        self.scene, self.size, self.camera = scene, image_size, camera or Camera()
        self._origin = np.array(self.camera.position, dtype=np.float64)
        self._rays = camera_rays(self.camera, image_size)
        self._colours = [np.array(COLOURS[i.colour], dtype=np.float64) for i in scene.items]
        self._ground_depth, self._ground_colour = ground(self._origin, self._rays)
        self._ground_normal = np.tile([0.0, 0.0, 1.0], (len(self._rays), 1))

    def _near(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the rays that pass within `radius` of `centre` (3,): only they can hit what is there."""
        offset = centre - self._origin
        distance = float(np.linalg.norm(offset))
        cone = np.cos(np.arcsin(min(1.0, radius / distance)))
        return np.nonzero(self._rays @ (offset / distance) >= cone)[0]

    def render(self, state: ArmState) -> np.ndarray:
        """The (S, S, 3) uint8 view of `state`."""
        origin, rays = self._origin, self._rays
        depth, colour, normal = self._ground_depth.copy(), self._ground_colour.copy(), self._ground_normal.copy()

        def paint(near: np.ndarray, t: np.ndarray, n: np.ndarray, rgb: np.ndarray) -> None:
            nearer = t < depth[near]
            index = near[nearer]
            depth[index], normal[index], colour[index] = t[nearer], n[nearer], rgb[nearer]

        for item, position, rgb in zip(self.scene.items, state.positions, self._colours, strict=True):
            mid = position + np.array([0.0, 0.0, item.spec.height / 2])
            near = self._near(mid, float(np.hypot(item.extent, item.spec.height / 2)))
            paint(near, *item_hit(origin, rays[near], item, position, rgb))
        for centre, half, yaw in gripper_boxes(state):
            near = self._near(centre, float(np.linalg.norm(half)))
            t, n = hit_box(origin, rays[near], centre, half, yaw)
            paint(near, t, n, np.broadcast_to(_GRIPPER, n.shape))

        tip = state.pose[:3]
        hit_point = origin + np.where(np.isfinite(depth), depth, 0.0)[:, None] * rays
        below = (hit_point[:, 2] < tip[2] - 1e-3) & np.isfinite(depth)
        spot = np.hypot(*(hit_point[:, :2] - tip[:2]).T) / _SHADOW_RADIUS
        shadow = np.where(below, 1.0 - 0.45 * np.clip(1.2 - spot, 0.0, 1.0), 1.0)
        light = _AMBIENT + (1 - _AMBIENT) * np.clip(normal @ _LIGHT, 0.0, 1.0)
        image = colour * (light * shadow)[:, None]
        return np.clip(image, 0, 255).astype(np.uint8).reshape(self.size, self.size, 3)
