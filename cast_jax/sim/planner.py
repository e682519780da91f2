"""A privileged grid planner: shortest, obstacle-averse paths through a known world.

Used by the scripted explorer (training data) and the oracle policy (the benchmark's upper bound);
never by a policy under test. Cells closer than the robot radius plus a margin to any obstacle are
blocked; cells near obstacles cost more, so paths keep to the middle of free space.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from cast_jax.sim import geometry
from cast_jax.sim.constants import ROBOT_RADIUS
from cast_jax.sim.world import World


@dataclasses.dataclass(frozen=True)
class Goal:
    """Where a leg of a route ends: near an element, or within `radius` of a point.

    kind "point": `point` (x, y) and `radius`; kind "near": cells whose distance to the element
    `element_id` lies in [low, high] metres.
    """

    kind: str
    point: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.2
    element_id: str = ""
    low: float = 0.0
    high: float = 0.0

    @staticmethod
    def at(point: Iterable[float], radius: float = 0.2) -> Goal:
        x, y = point
        return Goal("point", point=(float(x), float(y)), radius=radius)

    @staticmethod
    def near(element_id: str, low: float = 0.25, high: float = 0.4) -> Goal:
        return Goal("near", element_id=element_id, low=low, high=high)


class NoPathError(RuntimeError):
    """No collision-free path exists between the requested places."""


class Planner:
    """Shortest paths on a grid over one world (the grid and graph are built once)."""

    def __init__(self, world: World, resolution: float = 0.1, margin: float = 0.04) -> None:
        self.world, self.res = world, resolution
        xmin, ymin, xmax, ymax = world.bounds
        self.origin = np.array([xmin, ymin])
        self.shape = (int(np.ceil((ymax - ymin) / resolution)), int(np.ceil((xmax - xmin) / resolution)))
        rows, cols = np.indices(self.shape)
        self.centres = self.origin + (np.stack([cols, rows], -1) + 0.5) * resolution  # (R, C, 2)
        flat = self.centres.reshape(-1, 2)
        self.clearance = np.concatenate(  # in chunks whose distance arrays stay in the CPU cache
            [world.clearance(chunk) for chunk in np.array_split(flat, max(1, len(flat) // 1024))]
        ).reshape(self.shape)
        # Only the free space connected to the world's start counts: not the outside of a building.
        labels, _ = ndimage.label(self.clearance > ROBOT_RADIUS + margin, structure=np.ones((3, 3)))
        start_label = labels[self._rc(np.array(world.start[:2]))]
        if start_label == 0:
            raise NoPathError(f"the start of {world.kind} world {world.seed} is not free")
        self.free = labels == start_label
        # Up to 3x cost within 0.6 m of an obstacle keeps paths off walls without long detours.
        self.cost = 1.0 + 2.0 * np.clip((0.6 - self.clearance) / 0.35, 0.0, 1.0)

    @functools.cached_property
    def _graph(self) -> sparse.csr_matrix:
        r, c = self.shape
        index = np.arange(r * c).reshape(self.shape)
        src, dst, weight = [], [], []
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            a = index[max(0, -dr): r - max(0, dr), max(0, -dc): c - max(0, dc)]
            b = index[max(0, dr): r - max(0, -dr) or None, max(0, dc): c - max(0, -dc) or None]
            a, b = a.ravel(), b.ravel()
            ok = self.free.ravel()[a] & self.free.ravel()[b]
            cost = 0.5 * (self.cost.ravel()[a] + self.cost.ravel()[b]) * np.hypot(dr, dc) * self.res
            src += [a[ok], b[ok]]
            dst += [b[ok], a[ok]]
            weight += [cost[ok], cost[ok]]
        n = r * c
        return sparse.csr_matrix(
            (np.concatenate(weight), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)
        )

    def _rc(self, point: np.ndarray) -> tuple[int, int]:
        """(row, column) of the grid cell holding `point`, clipped to the grid."""
        rc = np.floor((np.asarray(point) - self.origin) / self.res).astype(int)[::-1]
        return tuple(int(v) for v in np.clip(rc, 0, np.array(self.shape) - 1))

    def _cell(self, point: np.ndarray) -> int:
        """Flat index of the free cell nearest to `point` (the point itself may be blocked)."""
        rc = self._rc(point)
        if self.free[rc]:
            return int(np.ravel_multi_index(rc, self.shape))
        free = np.argwhere(self.free)
        if not len(free):
            raise NoPathError("the world has no free space")
        nearest = free[np.argmin(np.abs(free - rc).sum(axis=1))]
        return int(np.ravel_multi_index(tuple(nearest), self.shape))

    def goal_mask(self, goal: Goal) -> np.ndarray:
        """Boolean (R, C) grid of free cells that satisfy the goal."""
        if goal.kind == "point":
            d = np.linalg.norm(self.centres - np.array(goal.point), axis=-1)
            mask = d <= max(goal.radius, self.res)
        elif goal.kind == "near":
            d = self.world.distance_to(goal.element_id, self.centres.reshape(-1, 2))
            mask = ((d >= goal.low) & (d <= goal.high)).reshape(self.shape)
        else:
            raise ValueError(f"unknown goal kind {goal.kind!r}")
        return mask & self.free

    def plan(self, start: np.ndarray, goal: Goal) -> np.ndarray:
        """A smoothed collision-free path (P, 2) from `start` (x, y) to the goal region."""
        mask = self.goal_mask(goal)
        if not mask.any():
            raise NoPathError(f"goal {goal} has no free cell in this {self.world.kind} world")
        start_cell = self._cell(start)
        targets = np.flatnonzero(mask)
        dist, pred, source = csgraph.dijkstra(
            self._graph, indices=targets, min_only=True, return_predecessors=True
        )
        if not np.isfinite(dist[start_cell]):
            raise NoPathError(f"no path from {np.round(start, 2)} to goal {goal}")
        cells = [start_cell]
        while cells[-1] != source[start_cell]:
            cells.append(int(pred[cells[-1]]))
        path = self.centres.reshape(-1, 2)[cells]
        path = np.concatenate([np.asarray(start, dtype=np.float64)[None, :2], path[1:]], axis=0)
        return smooth_path(path)

    def plan_route(self, start: np.ndarray, goals: Iterable[Goal]) -> np.ndarray:
        """A path (P, 2) through a sequence of goals, each leg planned from the previous end."""
        legs, here = [np.asarray(start, dtype=np.float64)[None, :2]], np.asarray(start)[:2]
        for goal in goals:
            leg = self.plan(here, goal)
            legs.append(leg[1:])
            here = leg[-1]
        return np.concatenate(legs, axis=0)


def smooth_path(path: np.ndarray, window: int = 5) -> np.ndarray:
    """Moving-average smoothing of a grid path (P, 2) that keeps both end points."""
    if len(path) <= 2:
        return path
    pad = window // 2
    padded = np.concatenate([np.repeat(path[:1], pad, 0), path, np.repeat(path[-1:], pad, 0)])
    kernel = np.ones(window) / window
    smooth = np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], -1)
    smooth[0], smooth[-1] = path[0], path[-1]
    return smooth


def path_ahead(path: np.ndarray, position: np.ndarray, spacing: float, count: int,
               progress: int = 0, window: float = 2.0) -> tuple[np.ndarray, int]:
    """The next `count` points every `spacing` metres along `path` from the point nearest `position`.

    Only path points from index `progress` up to `window` metres further are candidates for the
    nearest point, so a path that doubles back is followed in order. Returns the points (count, 2),
    repeating the end once the path runs out, and the new progress index.
    """
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    candidates = np.nonzero((arc >= arc[progress]) & (arc <= arc[progress] + window))[0]
    nearest = candidates[np.argmin(np.linalg.norm(path[candidates] - position, axis=1))]
    ahead = geometry.resample_polyline(np.concatenate([position[None], path[nearest + 1:]]), spacing)
    points = ahead[1: count + 1]
    if len(points) < count:
        points = np.concatenate([points, np.repeat(path[-1:], count - len(points), 0)])
    return points, int(nearest)
