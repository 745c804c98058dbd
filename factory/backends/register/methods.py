"""Model-to-cloud registration: PCA + ICP, open3d global registration (RANSAC on FPFH, FGR) +
ICP, and many hypotheses scored by the largest common pointset. Within these methods every
radius and threshold comes from one voxel size (the cloud cleaning and the search around them
use fixed metres: docs/labelling.md); the observed cloud is the source, the model the target,
so a partial view is matched into the whole model."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
from numba import njit
from scipy.spatial import cKDTree

from factory.backends.register.nearest import KDTree, nearest
from factory.geometry.registration import METHODS, pca_alignments
from factory.geometry.transforms import invert, transform_points

reg = o3d.pipelines.registration


FreeSpace = Callable[[np.ndarray], float]  # posed model points (world) -> share seen through


@dataclass(frozen=True)
class Model:
    """An object model prepared for registration and projection (model frame, metres)."""

    class_name: str
    points: np.ndarray  # dense surface samples
    normals: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    diameter_m: float


@dataclass(frozen=True)
class Fit:
    T_world_obj: np.ndarray
    lcp: float  # share of cloud points within the inlier distance of the model surface
    rmse_m: float  # of those inliers
    hypotheses: int
    coarse: tuple[np.ndarray, ...] = ()  # every candidate after coarse ICP (T_world_obj), for callers that judge them otherwise


def model_from_mesh(mesh: Any, class_name: str, *, samples: int = 6000, seed: int = 0) -> Model:
    """Surface samples (seeded) with face normals, plus the mesh for projection."""
    import trimesh

    pts, face_idx = trimesh.sample.sample_surface_even(mesh, samples, seed=seed)
    if len(pts) < samples // 2:
        pts, face_idx = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    ext = np.ptp(np.asarray(mesh.vertices), axis=0)
    return Model(class_name, np.asarray(pts, float), np.asarray(mesh.face_normals[face_idx], float),
                 np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), float(np.linalg.norm(ext)))


def to_pcd(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An open3d cloud of Nx3 points (and normals)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, np.float64))
    return pcd


def preprocess(pcd: o3d.geometry.PointCloud, voxel_m: float) -> tuple[o3d.geometry.PointCloud, Any]:
    """Downsample, normals (radius 2 voxels), FPFH (radius 5 voxels)."""
    down = pcd.voxel_down_sample(voxel_m)
    if not down.has_normals():
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_m, max_nn=30))
    fpfh = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100))
    return down, fpfh


class Scorer:
    """The largest-common-pointset fraction of a cloud under a transform into the model."""

    def __init__(self, model: Model, inlier_m: float) -> None:
        self.tree = KDTree(model.points)  # cKDTree's answers, compiled (nearest.py)
        self.inlier_m = inlier_m

    def __call__(self, cloud: np.ndarray, T_model_world: np.ndarray) -> tuple[float, float]:
        d, _ = self.tree.query(transform_points(T_model_world, cloud), distance_upper_bound=self.inlier_m)
        ok = np.isfinite(d)
        if not ok.any():
            return 0.0, float("inf")
        return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2)))


SHARED_DRAWS = ("ransac-fpfh-icp", "fgr-icp")  # the methods that draw from open3d's one process-wide generator

COARSE = ((6.0, 3.0, 20), (3.0, 2.0, 20))  # (max distance, Tukey k) in voxels, iterations
FINE = ((1.5, 1.0, 40),)
POLISH_POINTS = 2000  # Registration.polish: a larger cloud is thinned for the coarse stages


def icp(tree: KDTree, normals: np.ndarray, cloud: np.ndarray, T_init: np.ndarray, voxel_m: float,
        stages: tuple[tuple[float, float, int], ...] = COARSE + FINE) -> np.ndarray:
    """Point-to-plane ICP with a Tukey kernel, from coarse (6 voxels) to fine (1.5 voxels): the
    cloud's points (N x 3, world) onto the model's (`tree`, a KDTree over them, and their
    `normals`), from T_init (T_model_world); returns T_model_world. Compiled (_icp_kernel): one
    call, free of the GIL, so that candidates' fits run on the worker's threads."""
    return _icp_kernel(*tree.arrays(), tree.points, np.ascontiguousarray(normals, np.float64), np.ascontiguousarray(cloud, np.float64),
                       np.ascontiguousarray(T_init, np.float64), float(voxel_m), np.array(stages, np.float64).reshape(-1, 3))


@njit(cache=True, nogil=True, error_model="numpy")
def _fitness(d: np.ndarray) -> tuple[float, float]:
    """The share of points with a match (finite distance) and the matches' RMS distance."""
    n, ss = 0, 0.0
    for i in range(d.shape[0]):
        if d[i] < np.inf:
            n += 1
            ss += d[i] * d[i]
    return n / max(1, d.shape[0]), (np.sqrt(ss / n) if n else 0.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _point_to_plane(P: np.ndarray, idx: np.ndarray, target: np.ndarray, normals: np.ndarray, k: float) -> np.ndarray:
    """One Gauss-Newton step of point-to-plane ICP with Tukey weights (width k): the 6 x 6 normal
    equations of the residuals (p - q) . n, the small-angle solution (rotations about x, y, z
    composed as Rz Ry Rx, then the shift). Directions the matches do not constrain (a flat face
    slides along itself) are not moved: the solve leaves out eigenvalues under 1e-10 of the largest."""
    m = target.shape[0]
    A, b, J = np.zeros((6, 6)), np.zeros(6), np.empty(6)
    for i in range(P.shape[0]):
        j = idx[i]
        if j >= m:
            continue
        sx, sy, sz = P[i, 0], P[i, 1], P[i, 2]
        nx, ny, nz = normals[j, 0], normals[j, 1], normals[j, 2]
        r = (sx - target[j, 0]) * nx + (sy - target[j, 1]) * ny + (sz - target[j, 2]) * nz
        if abs(r) > k:
            continue
        w = (1.0 - (r / k) ** 2) ** 2
        J[0], J[1], J[2] = sy * nz - sz * ny, sz * nx - sx * nz, sx * ny - sy * nx  # p x n
        J[3], J[4], J[5] = nx, ny, nz
        for a in range(6):
            wa = w * J[a]
            b[a] += wa * r
            for c in range(6):
                A[a, c] += wa * J[c]
    T = np.eye(4)
    ev, V = np.linalg.eigh(A)
    if not ev[5] > 0:
        return T
    x = np.zeros(6)
    for a in range(6):
        if ev[a] > 1e-10 * ev[5]:
            y = 0.0
            for c in range(6):
                y += V[c, a] * b[c]
            for c in range(6):
                x[c] -= V[c, a] * y / ev[a]
    ca, sa, cb, sb, cg, sg = np.cos(x[0]), np.sin(x[0]), np.cos(x[1]), np.sin(x[1]), np.cos(x[2]), np.sin(x[2])
    T[0, 0], T[0, 1], T[0, 2] = cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa
    T[1, 0], T[1, 1], T[1, 2] = sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa
    T[2, 0], T[2, 1], T[2, 2] = -sb, cb * sa, cb * ca
    T[0, 3], T[1, 3], T[2, 3] = x[3], x[4], x[5]
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _icp_kernel(sorted_pts: np.ndarray, order: np.ndarray, dim: np.ndarray, split: np.ndarray, left: np.ndarray, right: np.ndarray,
                start: np.ndarray, end: np.ndarray, target: np.ndarray, normals: np.ndarray, cloud: np.ndarray, T0: np.ndarray,
                voxel_m: float, stages: np.ndarray) -> np.ndarray:
    """icp's stages (max distance, Tukey width in voxels; iterations), each iterating until the
    matches' share and RMS distance change by under 1e-6 (open3d's ICP criteria). `target`: the
    model's points in their own order, the tree's arrays before it."""
    T = T0.copy()
    for s in range(stages.shape[0]):
        bound, k = stages[s, 0] * voxel_m, stages[s, 1] * voxel_m
        P = _moved(T, cloud)
        d, idx = nearest(sorted_pts, order, dim, split, left, right, start, end, P, bound)
        fit, rmse = _fitness(d)
        for _ in range(int(stages[s, 2])):
            U = _point_to_plane(P, idx, target, normals, k)
            T = U @ T
            P = _moved(U, P)
            d, idx = nearest(sorted_pts, order, dim, split, left, right, start, end, P, bound)
            fit_next, rmse_next = _fitness(d)
            if abs(fit - fit_next) < 1e-6 and abs(rmse - rmse_next) < 1e-6:
                break
            fit, rmse = fit_next, rmse_next
    return T


@dataclass(frozen=True)
class Prepared:
    """A cloud (world) with what lcp-hypotheses needs of it: normals, voxel grid, FPFH, and each
    grid point's three nearest model points in FPFH space (the same for every draw)."""

    points: np.ndarray
    src: o3d.geometry.PointCloud
    down: o3d.geometry.PointCloud
    fpfh: Any
    nn: np.ndarray


class Registration:
    """One object's model, ready to be registered to clouds with any method."""

    def __init__(self, model: Model, voxel_m: float) -> None:
        self.model, self.voxel_m = model, voxel_m
        # the model's features for global registration; ICP and settling use its points through the Scorer's tree
        self.model_down, self.model_fpfh = preprocess(to_pcd(model.points, model.normals), voxel_m)
        self.score = Scorer(model, 2.0 * voxel_m)
        self._fpfh_tree: cKDTree | None = None

    def feature_matches(self, fpfh: Any, workers: int = 1) -> np.ndarray:
        """Each of a cloud's FPFH features' three nearest model features (indices, N x 3), the
        query on `workers` threads."""
        if self._fpfh_tree is None:  # the model's features' tree, built once
            self._fpfh_tree = cKDTree(np.asarray(self.model_fpfh.data).T)
        return self._fpfh_tree.query(np.asarray(fpfh.data).T, k=3, workers=max(1, workers))[1].reshape(-1, 3)

    def run(self, cloud_world: np.ndarray, method: str, seed: int, free_space: FreeSpace | None = None) -> Fit:
        """Candidates from `method`, each refined by ICP; the best by LCP fraction, less the share
        of model points that `free_space` says the sensors saw through (when given)."""
        if method not in METHODS:
            raise ValueError(f"registration method {method!r}; known: {', '.join(METHODS)}")
        o3d.utility.random.seed(seed)
        src = to_pcd(cloud_world)
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * self.voxel_m, max_nn=30))
        if method == "pca-icp":
            inits = pca_alignments(cloud_world, self.model.points)
        elif method == "lcp-hypotheses":
            inits = self._hypotheses(src, cloud_world, seed)
        else:
            inits = [self._global(src, method)]
        probe = self.model.points[:: max(1, len(self.model.points) // 600)]

        def ranked(Ts: list[np.ndarray], sub: np.ndarray) -> list[tuple[float, float, int]]:
            out = []
            for i, T in enumerate(Ts):
                lcp, rmse = self.score(sub, T)
                out.append((lcp - (free_space(transform_points(invert(T), probe)) if free_space else 0.0), -rmse, -i))
            return sorted(out, reverse=True)

        coarse = [self.icp(cloud_world, T0, COARSE) for T0 in inits]  # the best three go on to the fine stage
        fine = [self.icp(cloud_world, coarse[-i], FINE) for _, _, i in ranked(coarse, cloud_world)[:3]]
        _, _, i = ranked(fine, cloud_world)[0]
        T = self.settle(cloud_world, fine[-i])
        lcp, rmse = self.score(cloud_world, T)
        return Fit(invert(T), lcp, rmse, len(inits), tuple(invert(T) for T in coarse))

    def prepare(self, cloud_world: np.ndarray, workers: int = 1) -> Prepared:
        """A cloud ready for `hypotheses`: normals, and its voxel grid's FPFH features (the same
        for every draw), their model matches found on `workers` threads."""
        src = to_pcd(cloud_world)
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * self.voxel_m, max_nn=30))
        down, fpfh = preprocess(src, self.voxel_m)
        return Prepared(cloud_world, src, down, fpfh, self.feature_matches(fpfh, workers))

    def hypotheses(self, prepared: Prepared, seed: int, keep: int) -> list[np.ndarray]:
        """lcp-hypotheses' candidates before ICP (T_model_world), the best `keep` by LCP of a
        subsample; `polish` fits them to `prepared.src`."""
        o3d.utility.random.seed(seed)
        return self._hypotheses(prepared.src, prepared.points, seed, keep=keep, features=(prepared.down, prepared.fpfh), nn=prepared.nn)

    def polish(self, src: o3d.geometry.PointCloud, cloud_world: np.ndarray, T_model_world: np.ndarray) -> np.ndarray:
        """One candidate through the coarse ICP stages and `settle`: T_model_world. A cloud of
        more than POLISH_POINTS points goes through the coarse stages (6 and 3 voxels) thinned to
        one point in 2 x 2 x 2 voxels (a shelf object's part: a quarter of its points, a third of
        the time); `settle` then fits every point. A small object's cloud is fitted whole: thinned,
        it loses poses."""
        if len(src.points) > POLISH_POINTS:
            src = src.voxel_down_sample(2 * self.voxel_m)
        return self.settle(cloud_world, self.icp(np.asarray(src.points), T_model_world, COARSE))

    def icp(self, cloud: np.ndarray, T_model_world: np.ndarray, stages: tuple[tuple[float, float, int], ...] = COARSE + FINE) -> np.ndarray:
        """`icp` onto this model."""
        return icp(self.score.tree, self.model.normals, cloud, T_model_world, self.voxel_m, stages)

    def settle(self, cloud: np.ndarray, T_model_world: np.ndarray, iterations: int = 3) -> np.ndarray:
        """A few point-to-point steps on the inliers: the pose then depends only on the final
        correspondences, not on the last bits of open3d's parallel sums, so reruns agree exactly."""
        return _settle(*self.score.tree.arrays(), np.ascontiguousarray(cloud, np.float64), self.score.tree.points,
                       np.ascontiguousarray(T_model_world, np.float64), float(self.score.inlier_m), int(iterations))

    def _global(self, src: o3d.geometry.PointCloud, method: str) -> np.ndarray:
        down, fpfh = preprocess(src, self.voxel_m)
        dist = 1.5 * self.voxel_m
        if method == "fgr-icp":
            res = reg.registration_fgr_based_on_feature_matching(
                down, self.model_down, fpfh, self.model_fpfh, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=dist))
        else:
            res = reg.registration_ransac_based_on_feature_matching(
                down, self.model_down, fpfh, self.model_fpfh, True, dist, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
                reg.RANSACConvergenceCriteria(100000, 0.999))
        return np.asarray(res.transformation)

    def _hypotheses(self, src: o3d.geometry.PointCloud, cloud: np.ndarray, seed: int, n: int = 3000, keep: int = 6,
                    features: tuple[o3d.geometry.PointCloud, Any] | None = None, nn: np.ndarray | None = None) -> list[np.ndarray]:
        """Many rigid hypotheses from triplets of FPFH correspondences (plus the PCA ones),
        ranked by the LCP fraction of a subsample; the best few go on to ICP. `features`: the
        source's (voxel grid, FPFH), and `nn` its feature_matches, when already computed."""
        rng = np.random.default_rng(seed)
        down, fpfh = features or preprocess(src, self.voxel_m)
        a = np.asarray(down.points)
        b = np.asarray(self.model_down.points)
        if nn is None:
            nn = self.feature_matches(fpfh)
        corr_a = np.repeat(np.arange(len(a)), 3)
        corr_b = nn.reshape(-1)
        hyps = list(pca_alignments(cloud, self.model.points))
        if len(a) >= 3:
            tri = rng.integers(0, len(corr_a), size=(n, 3))
            pa, pb = a[corr_a[tri]], b[corr_b[tri]]
            la = np.linalg.norm(pa - pa[:, [1, 2, 0]], axis=2)
            lb = np.linalg.norm(pb - pb[:, [1, 2, 0]], axis=2)
            ok = np.all((np.abs(la - lb) < 0.1 * np.maximum(la, lb) + 0.5 * self.voxel_m) & (la > 2 * self.voxel_m), axis=1)
            hyps += list(_kabsch_many(np.ascontiguousarray(pa[ok]), np.ascontiguousarray(pb[ok])))
        sub = cloud[rng.choice(len(cloud), size=min(300, len(cloud)), replace=False)]
        # every hypothesis' LCP of the subsample from one query of them all (Scorer's arithmetic)
        d, _ = self.score.tree.query(np.concatenate([_moved(T, sub) for T in hyps]), distance_upper_bound=self.score.inlier_m)
        scores = np.isfinite(d).reshape(len(hyps), len(sub)).mean(axis=1)
        order = np.argsort(scores)[::-1][:keep]
        return [hyps[i] for i in sorted(order)]


@njit(cache=True, nogil=True, error_model="numpy")
def _moved(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """transform_points, compiled (free of the GIL)."""
    out = np.empty_like(points)
    for i in range(points.shape[0]):
        a, b, c = points[i, 0], points[i, 1], points[i, 2]
        for r in range(3):
            out[i, r] = T[r, 0] * a + T[r, 1] * b + T[r, 2] * c + T[r, 3]
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _rigid(H: np.ndarray, cs: np.ndarray, cd: np.ndarray) -> np.ndarray:
    """The rotation of the cross-covariance `H` (Kabsch, reflections excluded) and the shift
    of centroid `cs` onto `cd`."""
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _kabsch_matched(src: np.ndarray, dst: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, int]:
    """The rigid transform (least squares, Kabsch) that maps the points `src[i]` onto `dst[idx[i]]`
    that have a match (idx[i] < len(dst): cKDTree's mark of none within its bound), and how many
    did; the identity under 3. Sums in a fixed order: reruns agree exactly."""
    m = dst.shape[0]
    cs, cd, n = np.zeros(3), np.zeros(3), 0
    for i in range(src.shape[0]):
        j = idx[i]
        if j < m:
            n += 1
            for r in range(3):
                cs[r] += src[i, r]
                cd[r] += dst[j, r]
    if n < 3:
        return np.eye(4), n
    cs /= n
    cd /= n
    H = np.zeros((3, 3))
    for i in range(src.shape[0]):
        j = idx[i]
        if j < m:
            for r in range(3):
                for q in range(3):
                    H[r, q] += (src[i, r] - cs[r]) * (dst[j, q] - cd[q])
    return _rigid(H, cs, cd), n


@njit(cache=True, nogil=True, error_model="numpy")
def _settle(sorted_pts: np.ndarray, order: np.ndarray, dim: np.ndarray, split: np.ndarray, left: np.ndarray, right: np.ndarray,
            start: np.ndarray, end: np.ndarray, cloud: np.ndarray, model: np.ndarray, T: np.ndarray, bound: float,
            iterations: int) -> np.ndarray:
    """Registration.settle compiled whole (one call, free of the GIL): each step the cloud's
    nearest model points within `bound` (the model's KDTree, its arrays first) and their rigid fit."""
    for _ in range(iterations):
        _, idx = nearest(sorted_pts, order, dim, split, left, right, start, end, _moved(T, cloud), bound)
        T_next, n = _kabsch_matched(cloud, model, idx)
        if n < 3:
            return T
        T = T_next
    return T


@njit(cache=True, nogil=True, error_model="numpy")
def _kabsch_many(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """_kabsch_matched of each of M point sets (M x P x 3) onto its match, point by point: M x 4 x 4."""
    out = np.empty((src.shape[0], 4, 4))
    every = np.arange(src.shape[1])
    for k in range(src.shape[0]):
        out[k] = _kabsch_matched(src[k], dst[k], every)[0]
    return out
