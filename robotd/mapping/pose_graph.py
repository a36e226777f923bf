"""A 2D pose graph over scan nodes, optimised by sparse Gauss–Newton/LM (scipy.sparse).

Each edge says "node j seen from node i is z" with a standard deviation per
axis. Sequential edges come from the front end (scan-to-submap matching, very
confident); loop-closure edges come from matching a scan against an old submap
and may be wrong, so only they go through a robust (Huber) loss — a false
loop closure then pulls with bounded force instead of folding the map.
Node 0 is held fixed (the map frame is where mapping started).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as splinalg

from .se2 import between, wrap


@dataclass
class Edge:
    i: int
    j: int
    z: np.ndarray  # (3,) pose of j in i
    sigma: tuple[float, float]  # translation (m), rotation (rad)
    robust: bool = False


class PoseGraph:
    def __init__(self, huber_delta: float = 2.0) -> None:
        self.poses = np.zeros((0, 3))  # global (map-frame) estimates
        self.edges: list[Edge] = []
        self.huber_delta = huber_delta  # in standard deviations
        self.last_cost: float | None = None

    @property
    def num_nodes(self) -> int:
        return len(self.poses)

    def add_node(self, pose) -> int:
        self.poses = np.vstack([self.poses, np.asarray(pose, float)[None]])
        return len(self.poses) - 1

    def add_edge(self, i: int, j: int, z, sigma: tuple[float, float], robust: bool = False) -> None:
        self.edges.append(Edge(i, j, np.asarray(z, float), sigma, robust))

    def optimize(self, max_nfev: int = 30, first_free: int = 0) -> dict:
        """Re-estimate node poses ≥ ``first_free``' neighbourhood (all nodes; node 0 fixed)."""
        n = len(self.poses)
        if n < 2 or not self.edges:
            return {"nodes": n, "edges": len(self.edges), "nfev": 0}
        E = len(self.edges)
        ei = np.array([e.i for e in self.edges])
        ej = np.array([e.j for e in self.edges])
        z = np.stack([e.z for e in self.edges])
        wt = np.array([1.0 / e.sigma[0] for e in self.edges])
        wr = np.array([1.0 / e.sigma[1] for e in self.edges])
        robust = np.array([e.robust for e in self.edges])
        # residual layout: edge k → rows 3k, 3k+1, 3k+2
        d = self.huber_delta
        x0 = self.poses[1:].ravel().copy()

        def unpack(x):
            P = np.empty((n, 3))
            P[0] = self.poses[0]
            P[1:] = x.reshape(-1, 3)
            return P

        def fun(x):
            P = unpack(x)
            pi, pj = P[ei], P[ej]
            c, s = np.cos(pi[:, 2]), np.sin(pi[:, 2])
            dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
            ex = c * dx + s * dy - z[:, 0]
            ey = -s * dx + c * dy - z[:, 1]
            et = wrap(pj[:, 2] - pi[:, 2] - z[:, 2])
            return np.stack([wt * ex, wt * ey, wr * et], axis=1).ravel()

        # variable index of node v's x is 3*(v-1); node 0 has none
        def jac(x):
            P = unpack(x)
            pi, pj = P[ei], P[ej]
            c, s = np.cos(pi[:, 2]), np.sin(pi[:, 2])
            dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
            rows, cols, vals = [], [], []

            def put(r_off, node, var, v):
                m = node > 0
                rows.append(3 * np.arange(E)[m] + r_off)
                cols.append(3 * (node[m] - 1) + var)
                vals.append(v[m])

            # ex = c*dx + s*dy ; ey = -s*dx + c*dy
            put(0, ei, 0, -wt * c)
            put(0, ei, 1, -wt * s)
            put(0, ei, 2, wt * (-s * dx + c * dy))
            put(0, ej, 0, wt * c)
            put(0, ej, 1, wt * s)
            put(1, ei, 0, wt * s)
            put(1, ei, 1, -wt * c)
            put(1, ei, 2, wt * (-c * dx - s * dy))
            put(1, ej, 0, -wt * s)
            put(1, ej, 1, wt * c)
            put(2, ei, 2, -wr)
            put(2, ej, 2, wr)
            return sparse.csr_matrix(
                (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * E, 3 * (n - 1))
            )

        def robust_cost(r):
            # per-edge Huber on the whitened 3-vector of loop edges; squares for the rest
            e2 = (r.reshape(-1, 3) ** 2).sum(axis=1)
            rho = e2.copy()
            big = robust & (e2 > d * d)
            rho[big] = 2.0 * d * np.sqrt(e2[big]) - d * d
            w = np.ones(E)
            w[big] = d / np.sqrt(e2[big])
            return 0.5 * float(rho.sum()), np.repeat(w, 3)

        # Levenberg–Marquardt with iteratively reweighted (Huber) normal equations, solved
        # by a sparse LU factorisation. scipy.optimize.least_squares (trf + LSMR) needs
        # hundreds of evaluations on a 1000-node graph, a direct solve converges in a few.
        x = x0
        r = fun(x)
        cost, w = robust_cost(r)
        lam = 1e-4
        nfev, status = 1, 0
        for _ in range(max_nfev):
            J = jac(x)
            Jw = sparse.diags(w) @ J
            H = (J.T @ Jw).tocsc()
            g = J.T @ (w * r)
            diag = H.diagonal()
            try:
                dx = -splinalg.spsolve(H + sparse.diags(lam * (diag + 1e-9)), g)
            except RuntimeError:
                status = -1
                break
            xn = x + dx
            rn = fun(xn)
            nfev += 1
            cn, wn = robust_cost(rn)
            if cn < cost:
                rel = (cost - cn) / max(cost, 1e-12)
                x, r, cost, w = xn, rn, cn, wn
                lam = max(lam * 0.3, 1e-9)
                if rel < 1e-7 or np.abs(dx).max() < 1e-7:
                    status = 1
                    break
            else:
                lam *= 10.0
                if lam > 1e6:
                    status = 2
                    break

        class _Res:
            pass

        res = _Res()
        res.x, res.cost, res.nfev, res.status = x, cost, nfev, status
        self.poses[1:] = res.x.reshape(-1, 3)
        self.poses[:, 2] = wrap(self.poses[:, 2])
        self.last_cost = float(res.cost)
        return {"nodes": n, "edges": E, "nfev": int(res.nfev), "cost": float(res.cost), "status": int(res.status)}

    def edge_errors(self) -> np.ndarray:
        """Per-edge whitened error norm at the current estimate (for pruning, inspection and tests)."""
        if not self.edges:
            return np.zeros(0)
        ei = np.array([e.i for e in self.edges])
        ej = np.array([e.j for e in self.edges])
        z = np.stack([e.z for e in self.edges])
        sig = np.array([e.sigma for e in self.edges])
        err = between(z, between(self.poses[ei], self.poses[ej]))
        return np.hypot(np.hypot(err[:, 0], err[:, 1]) / sig[:, 0], wrap(err[:, 2]) / sig[:, 1])
