"""The planning view of a traversability grid: free space for the robot, A*, segment checks.

A cell is free for the robot's centre when the obstacle cells (Υ ≥ threshold, unknown cells
included) are at least ``half width + margin`` away (Euclidean distance transform), so the
footprint's widest circle never touches one.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.grid import RULES, TraverseGrid

__all__ = ["PlanningGrid", "RobotParams"]

F64 = npt.NDArray[np.float64]


@dataclass
class RobotParams:
    """A car-like robot and its limits."""

    width: float = 0.6
    """Robot width (m)."""
    length: float = 0.8
    """Robot length (m)."""
    min_turn_radius: float = 0.6
    """Minimum turning radius (m)."""
    margin: float = 0.1
    """Clearance kept beyond half the width (m)."""
    v_sample: float = 0.2
    """Top speed while sampling (m/s), the paper's 0.2."""
    v_transit: float = 1.0
    """Top speed otherwise (m/s)."""
    a_max: float = 0.5
    """Longitudinal acceleration and braking limit (m/s²)."""
    a_lat: float = 0.5
    """Lateral acceleration limit (m/s²): v ≤ sqrt(a_lat / κ)."""

    def __post_init__(self) -> None:
        for name in ("width", "length", "min_turn_radius", "v_sample", "v_transit", "a_max", "a_lat"):
            if not getattr(self, name) > 0:
                raise InputError(f"robot {name} must be > 0, got {getattr(self, name)}")
        if not self.margin >= 0:
            raise InputError(f"robot margin must be >= 0, got {self.margin}")

    @property
    def radius(self) -> float:
        return self.width / 2 + self.margin


class PlanningGrid:
    """Free space, distance field and risk of a ``TraverseGrid`` for one robot."""

    def __init__(self, grid: TraverseGrid, robot: RobotParams, risk_weight: float = 2.0) -> None:
        from scipy.ndimage import distance_transform_edt

        self.grid = grid
        self.robot = robot
        self.res = grid.resolution
        self.origin = np.asarray(grid.origin, dtype=np.float64)
        self.obstacle = grid.obstacles()
        # distance (m) from each cell centre to the nearest obstacle cell's edge
        if self.obstacle.any():
            edt, nearest = distance_transform_edt(~self.obstacle, return_indices=True)
            self._nearest = np.asarray(nearest, dtype=np.int32)  # (2, ny, nx): the nearest obstacle cell
        else:
            edt, self._nearest = np.full(grid.shape, 1e6), np.zeros((2, *grid.shape), np.int32)
        self.dist = np.asarray(edt, dtype=np.float64) * self.res - self.res / 2
        if self.obstacle.any():  # signed: inside an obstacle, minus the distance to its edge
            inner = np.asarray(distance_transform_edt(self.obstacle), dtype=np.float64) * self.res
            self.dist[self.obstacle] = -(inner[self.obstacle] - self.res / 2)
        # a little beyond the radius: the distance field is cell-centred, the polygons exact
        self.free = self.dist >= robot.radius + self.res / 4
        self._components: npt.NDArray[np.int32] | None = None
        self.cost = np.where(self.free, grid.cost, np.inf).astype(np.float64)
        self.risk_weight = risk_weight
        gy, gx = np.gradient(self.dist, self.res)
        self._grad = (gx, gy)

    # -- look-ups --------------------------------------------------------------------------------
    def cell(self, xy: npt.ArrayLike) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        return self.grid.cell_of(xy)

    def inside(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        return self.grid.inside(xy)

    def distance(self, xy: npt.ArrayLike) -> F64:
        """(n,) distance to the nearest obstacle (m), bilinear; negative deep inside, -1 outside."""
        from scipy.ndimage import map_coordinates

        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        fx = (p[:, 0] - self.origin[0]) / self.res - 0.5
        fy = (p[:, 1] - self.origin[1]) / self.res - 0.5
        return np.asarray(map_coordinates(self.dist, [fy, fx], order=1, mode="constant", cval=-1.0))

    def distance_gradient(self, xy: npt.ArrayLike) -> F64:
        """(n, 2) ∇ of the distance field at the points."""
        from scipy.ndimage import map_coordinates

        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        fx = (p[:, 0] - self.origin[0]) / self.res - 0.5
        fy = (p[:, 1] - self.origin[1]) / self.res - 0.5
        gx = map_coordinates(self._grad[0], [fy, fx], order=1, mode="nearest")
        gy = map_coordinates(self._grad[1], [fy, fx], order=1, mode="nearest")
        return np.column_stack([gx, gy])

    def clearance(self, xy: npt.ArrayLike, reach: float = 0.6) -> F64:
        """(n,) exact distance (m) from each point to the nearest obstacle cell, as the obstacle
        polygons measure it (they are the union of the cells), capped at ``reach``; 0 inside
        an obstacle or outside the grid.

        The bilinear ``distance`` field is cell-centred and reads up to ~3.5 cm off near
        obstacles; this one takes the nearest obstacle cells of the 5 x 5 cells around each
        point (from the distance transform) and measures the distance to their squares.
        """
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(p), float(reach))
        if len(p) == 0 or not self.obstacle.any():
            return out
        ny, nx = self.obstacle.shape
        fx = (p[:, 0] - self.origin[0]) / self.res
        fy = (p[:, 1] - self.origin[1]) / self.res
        ix, iy = np.floor(fx).astype(np.intp), np.floor(fy).astype(np.intp)
        ins = self.inside(p)
        out[~ins] = 0.0
        sel = np.flatnonzero(ins)
        sel = sel[self.dist[iy[sel], ix[sel]] < reach + self.res]
        if len(sel) == 0:
            return out
        best = np.full(len(sel), np.inf)
        for dy in (-2, -1, 0, 1, 2):
            for dx in (-2, -1, 0, 1, 2):
                cy = np.clip(iy[sel] + dy, 0, ny - 1)
                cx = np.clip(ix[sel] + dx, 0, nx - 1)
                oy, ox = self._nearest[0, cy, cx], self._nearest[1, cy, cx]
                gx = np.maximum(np.maximum(ox - fx[sel], fx[sel] - (ox + 1)), 0.0)
                gy = np.maximum(np.maximum(oy - fy[sel], fy[sel] - (oy + 1)), 0.0)
                best = np.minimum(best, np.hypot(gx, gy))
        out[sel] = np.minimum(best * self.res, reach)
        return out

    def blockers(self, xy: npt.ArrayLike) -> tuple[F64, list[str]]:
        """What blocks each point: (n, 2) the centre of its nearest obstacle cell (NaN when the
        point lies outside the grid or the grid has no obstacle) and why that cell is one
        (``unobserved``, ``collision`` or its slope and step)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full((len(p), 2), np.nan)
        why = ["outside the grid"] * len(p)
        ins = np.flatnonzero(self.inside(p))
        if not self.obstacle.any():
            return out, ["no obstacle"] * len(p)
        iy, ix = self.cell(p[ins])
        oy, ox = self._nearest[0, iy, ix], self._nearest[1, iy, ix]
        out[ins] = self.grid.centers(oy, ox)
        g = self.grid
        for k, cy, cx in zip(ins, oy, ox, strict=True):
            if not g.known[cy, cx]:
                why[k] = "unobserved ground"
            elif g.collision[cy, cx] >= g.obstacle_threshold:
                why[k] = "a collision cell"
            elif g.rule is not None and 0 < int(g.rule[cy, cx]) < len(RULES):
                why[k] = RULES[int(g.rule[cy, cx])]
            else:
                slope, step = math.degrees(float(g.slope[cy, cx])), float(g.step[cy, cx])
                why[k] = f"a cell of slope {slope:.0f}° and step {step:.2f} m"
        return out, why

    def is_free(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ok = self.inside(p)
        out = np.zeros(len(p), dtype=bool)
        iy, ix = self.cell(p[ok])
        out[ok] = self.free[iy, ix]
        return out

    def segments_free(self, a: npt.ArrayLike, b: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """(m,) whether each straight segment a[k] -> b[k] stays in free space (sampled at res/2)."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        n = np.maximum(2, np.ceil(np.linalg.norm(b - a, axis=1) / (self.res / 2)).astype(int) + 1)
        seg = np.repeat(np.arange(len(a)), n)
        start = np.repeat(np.cumsum(n) - n, n)
        f = (np.arange(int(n.sum())) - start) / np.repeat(n - 1, n)
        pts = a[seg] + f[:, None] * (b[seg] - a[seg])
        ok = self.is_free(pts)
        return np.asarray(np.bincount(seg, weights=~ok, minlength=len(a)) == 0)

    # -- A* --------------------------------------------------------------------------------------
    def astar(self, a: npt.ArrayLike, b: npt.ArrayLike, pad: float = 4.0,
              max_expansions: int = 400_000) -> F64 | None:
        """Shortest risk-weighted 8-connected path a -> b on free cells, as (k, 2) points from a
        to b (string-pulled); None when there is none. The search is limited to the box around
        a and b grown by ``pad``, then the whole grid."""
        a = np.asarray(a, dtype=np.float64).reshape(2)
        b = np.asarray(b, dtype=np.float64).reshape(2)
        if self.segments_free(a, b)[0]:
            return np.vstack([a, b])
        ny, nx = self.free.shape
        (ay,), (ax,) = self.cell(a)
        (by,), (bx,) = self.cell(b)
        if not (0 <= ay < ny and 0 <= ax < nx and 0 <= by < ny and 0 <= bx < nx):
            return None
        if not (self.free[ay, ax] and self.free[by, bx]):
            return None
        comp = self.components
        if comp[ay, ax] != comp[by, bx]:  # no path at all: spare the search of the whole grid
            return None
        for p in (pad, None):
            if p is None:
                box = (0, ny, 0, nx)
            else:
                k = math.ceil(p / self.res)
                box = (max(0, min(ay, by) - k), min(ny, max(ay, by) + k + 1),
                       max(0, min(ax, bx) - k), min(nx, max(ax, bx) + k + 1))
            cells = self._astar_cells((ay, ax), (by, bx), box, max_expansions)
            if cells is not None:
                pts = np.column_stack([self.origin[0] + (cells[:, 1] + 0.5) * self.res,
                                       self.origin[1] + (cells[:, 0] + 0.5) * self.res])
                pts[0], pts[-1] = a, b
                return self.shortcut(pts)
            if box == (0, ny, 0, nx):
                break
        return None

    @property
    def components(self) -> npt.NDArray[np.int32]:
        """(ny, nx) label of each cell's 8-connected region of free space (0: not free)."""
        if self._components is None:
            from scipy.ndimage import label

            self._components = np.asarray(label(self.free, structure=np.ones((3, 3), bool))[0], dtype=np.int32)
        return self._components

    def _astar_cells(self, s: tuple[int, int], g: tuple[int, int], box: tuple[int, int, int, int],
                     max_expansions: int) -> npt.NDArray[np.intp] | None:
        y0, y1, x0, x1 = box
        free = self.free[y0:y1, x0:x1]
        risk = np.nan_to_num(self.cost[y0:y1, x0:x1], posinf=0.0) * self.risk_weight
        h, w = free.shape
        sy, sx, gy, gx = s[0] - y0, s[1] - x0, g[0] - y0, g[1] - x0
        gscore = np.full(h * w, np.inf)
        parent = np.full(h * w, -1, dtype=np.int64)
        closed = np.zeros(h * w, dtype=bool)
        free_f = free.ravel()
        risk_f = risk.ravel()
        start, goal = sy * w + sx, gy * w + gx
        gscore[start] = 0.0
        moves = [(-1, -1, math.sqrt(2)), (-1, 0, 1.0), (-1, 1, math.sqrt(2)), (0, -1, 1.0), (0, 1, 1.0),
                 (1, -1, math.sqrt(2)), (1, 0, 1.0), (1, 1, math.sqrt(2))]
        heap = [(math.hypot(sy - gy, sx - gx), start)]
        n_exp = 0
        while heap:
            _, cur = heapq.heappop(heap)
            if closed[cur]:
                continue
            if cur == goal:
                out = [cur]
                while parent[out[-1]] >= 0:
                    out.append(int(parent[out[-1]]))
                idx = np.array(out[::-1], dtype=np.int64)
                return np.column_stack([idx // w + y0, idx % w + x0]).astype(np.intp)
            closed[cur] = True
            n_exp += 1
            if n_exp > max_expansions:
                return None
            cy, cx = divmod(cur, w)
            gc = gscore[cur]
            for dy, dx, step in moves:
                yy, xx = cy + dy, cx + dx
                if yy < 0 or yy >= h or xx < 0 or xx >= w:
                    continue
                nb = yy * w + xx
                if closed[nb] or not free_f[nb]:
                    continue
                ng = gc + step * (1.0 + 0.5 * (risk_f[cur] + risk_f[nb]))
                if ng < gscore[nb]:
                    gscore[nb] = ng
                    parent[nb] = cur
                    heapq.heappush(heap, (ng + math.hypot(yy - gy, xx - gx), nb))
        return None

    def shortcut(self, pts: F64) -> F64:
        """String-pulling: drop points while the straight line to a later one stays free."""
        if len(pts) <= 2:
            return pts
        keep = [0]
        i = 0
        n = len(pts)
        while i < n - 1:
            # the farthest j whose segment from i is free (binary search over a monotone-ish test)
            cand = np.arange(i + 1, min(n, i + 400))
            ok = self.segments_free(np.repeat(pts[i][None], len(cand), axis=0), pts[cand])
            j = int(cand[np.flatnonzero(ok)[-1]]) if ok.any() else i + 1
            keep.append(j)
            i = j
        return pts[keep]
