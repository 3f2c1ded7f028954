"""Hypothesis refinement (point-to-plane ICP, open3d) and scoring against the depth image."""
from __future__ import annotations

import math

import numpy as np
import torch

from posekit._open3d import open3d
from posekit.types import CameraIntrinsics

from .kernels import available, consistency_cpu, icp_cpu, use_kernels
from .neighbours import GridStack

__all__ = ["icp_refine", "icp_batch", "consistency_scores", "render_scores"]


def icp_refine(
    R: np.ndarray,
    t: np.ndarray,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    scene_points: np.ndarray,
    scene_normals: np.ndarray,
    max_distance: float,
    iterations: int = 30,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Point-to-plane ICP of the camera-facing model points onto the scene points (open3d).

    The reference implementation the batched :func:`icp_batch` is checked against.

    Args:
        R, t: initial object-to-camera pose (3, 3), (3,) mm.
        model_points, model_normals: (M, 3) model samples in object coordinates.
        scene_points, scene_normals: (S, 3) target points in the camera frame (mm).
        max_distance: correspondence distance in mm.

    Returns:
        The refined R, t and the inlier fitness (fraction of model points matched).
    """
    o3d = open3d()
    cam_n = model_normals @ R.T
    cam_p = model_points @ R.T + t
    facing = (cam_n * cam_p).sum(1) < 0
    if facing.sum() < 6 or len(scene_points) < 6:
        return R, t, 0.0
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model_points[facing].astype(np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_points.astype(np.float64)))
    dst.normals = o3d.utility.Vector3dVector(scene_normals.astype(np.float64))
    init = np.eye(4)
    init[:3, :3], init[:3, 3] = R, t
    reg = o3d.pipelines.registration
    result = reg.registration_icp(
        src, dst, max_distance, init,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations),
    )
    T = np.asarray(result.transformation)
    Rn = T[:3, :3]
    u, _, vt = np.linalg.svd(Rn)  # re-orthonormalise against drift
    Rn = u @ vt
    if np.linalg.det(Rn) < 0:
        return R, t, 0.0
    return Rn, T[:3, 3].copy(), float(result.fitness)


# w (3,) @ _SKEW = the 9 entries of the skew matrix [w]x, row-major.
_SKEW = torch.tensor([[0, 0, 0, 0, 0, -1, 0, 1, 0],
                      [0, 0, 1, 0, 0, 0, -1, 0, 0],
                      [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=torch.float64)


def icp_batch(
    R: torch.Tensor,
    t: torch.Tensor,
    scene_points: torch.Tensor,
    scene_normals: torch.Tensor,
    use: torch.Tensor | None,
    grids: GridStack,
    which: torch.Tensor | None,
    max_distance: torch.Tensor | float,
    iterations: int,
    max_normal_angle_deg: float = 60.0,
    tolerance: float = 1e-4,
    kernels: str = "torch",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Point-to-plane ICP of H poses at once: scene points onto each model's surface (torch, or compiled).

    Each scene point, moved into the model's frame by the current pose, takes
    the model sample its :class:`ClosestPointGrid` cell stores as its
    correspondence (one lookup, no search), if it lies within ``max_distance``
    and the normals agree; the 6-dof update minimising the point-to-plane
    distances to the model's tangent planes is solved per pose (a damped 6x6
    system). The models' grids are built once per model and stacked, so one
    iteration is a few tensor operations for every pose of every object of an
    image together, on any device.

    Args:
        R, t: (H, 3, 3), (H, 3) object-to-camera poses (mm); float64 recommended.
        scene_points, scene_normals: (S, 3) camera-frame points (mm) and unit normals shared by
            every pose, or (H, S, 3): each pose's own.
        use: (H, S) bool, which scene points each pose may match (None: all).
        grids: the models' nearest-sample grids; pose h refines against grid ``which[h]``.
        which: (H,) int64 grid of each pose (None: all grid 0).
        max_distance: correspondence distance (mm), one or (H,).
        iterations: at most this many updates per pose; a pose stops once its update moves it by
            less than ``tolerance`` (radians of rotation, and mm of translation times 1e-2), and
            the poses still moving go on without it (smaller batches, and only as many scene
            columns as the widest of them uses).
        kernels: "auto" runs the loop as one compiled CPU kernel (:func:`.kernels.icp_cpu`, the same
            arithmetic, its 6x6 sums in float64) when the poses are on the CPU and numba imports;
            "torch" (the default here; the estimators pass their ``kernels`` parameter) always
            runs the torch code below (the CUDA path).

    Returns:
        The refined R (H, 3, 3), t (H, 3), and (H,) the fraction of usable scene points matched.
    """
    H = len(R)
    dt = R.dtype
    dev = R.device
    if H == 0 or scene_points.shape[-2] == 0:
        return R, t, torch.zeros(H, dtype=dt, device=dev)
    # Per-point work in float32 (millimetre coordinates, residuals of tenths of a millimetre:
    # plenty), the 6x6 systems and the poses in the poses' dtype.
    pt = torch.float32
    q = scene_points.to(pt)
    qn = scene_normals.to(pt)
    if q.dim() == 2:
        q, qn = q[None], qn[None]
    if which is None:
        which = torch.zeros(H, dtype=torch.int64, device=dev)
    cos_lim = math.cos(math.radians(max_normal_angle_deg))
    reach = torch.minimum(torch.as_tensor(max_distance, dtype=dt, device=dev).expand(H), grids.reach[which].to(dt))
    reach2 = (reach * reach)[:, None].to(pt)
    n_use = use.sum(1).to(dt).clamp_min(1.0) if use is not None else torch.full((H,), float(q.shape[1]), dtype=dt, device=dev)
    if use_kernels(kernels, dev):
        return icp_cpu(R, t, q, qn, use, grids, which, reach2[:, 0], n_use, cos_lim, iterations, tolerance)
    surface = grids.surface.to(pt)
    damping = 1e-9 * torch.eye(6, dtype=dt, device=dev)
    eye3 = torch.eye(3, dtype=dt, device=dev)
    frac = torch.zeros(H, dtype=dt, device=dev)
    # Columns each pose needs: up to its last usable scene point (rows padded with unused points).
    cols = torch.arange(1, q.shape[1] + 1, device=dev)
    width = (use * cols).amax(1) if use is not None else torch.full((H,), q.shape[1], device=dev)
    R, t = R.clone(), t.clone()
    active = torch.arange(H, device=dev)
    shared = q.shape[0] == 1
    S = int(width.max())
    qa, qna, ua, wa, ra = q[:, :S], qn[:, :S], None if use is None else use[:, :S], which, reach2  # poses moving
    for _ in range(max(1, iterations)):
        Ra, ta = R[active], t[active]
        Ha = len(active)
        Rf, tf = Ra.to(pt), ta.to(pt)
        x = (qa - tf[:, None, :]) @ Rf  # (Ha, S, 3): R^T (q - t), the model frame
        xn = qna @ Rf  # the scene normals in the model frame
        found = grids.lookup(x, xn, wa)  # -1: no sample stored near the point's cell
        mn = surface[found.clamp_min(0)]
        diff = x - mn[..., :3]
        n = mn[..., 3:]
        ok = (found >= 0) & ((diff * diff).sum(-1) < ra)
        ok &= (n * xn).sum(-1) > cos_lim  # same side of the surface
        if ua is not None:
            ok &= ua
        w = ok.to(pt)
        count = w.sum(1).to(dt)
        frac[active] = count / n_use[active]
        # Rows [J, r] of the linearised point-to-plane system, weighted: one product gives J^T J and J^T r.
        Jr = torch.cat([torch.linalg.cross(x, n, dim=-1), n, (diff * n).sum(-1, keepdim=True)], -1) * w[..., None]
        M = (Jr.transpose(1, 2) @ Jr).to(dt)  # (Ha, 7, 7)
        delta = torch.linalg.solve(M[:, :6, :6] + damping, -M[:, :6, 6:])[..., 0] * (count[:, None] >= 6)
        # The update acts on the camera-to-model transform: x' = dR x + v, dR the Cayley
        # rotation (I - W/2)^-1 (I + W/2) of the skew matrix W = [w]x (exactly orthonormal,
        # exp([w]x) to second order).
        W = (delta[:, :3] @ _SKEW.to(device=dev, dtype=dt)).view(Ha, 3, 3) * 0.5
        dR = torch.linalg.solve(eye3 - W, eye3 + W)
        R_inv = dR @ Ra.transpose(1, 2)
        t_inv = delta[:, 3:] - (R_inv @ ta[..., None])[..., 0]  # dR (-R^T t) + v
        Rn = R_inv.transpose(1, 2)
        R[active] = Rn
        t[active] = -(Rn @ t_inv[..., None])[..., 0]
        moving = torch.maximum(delta[:, :3].abs().amax(1), 1e-2 * delta[:, 3:].abs().amax(1)) >= tolerance
        if not bool(moving.all()):
            if not bool(moving.any()):
                break
            keep = torch.nonzero(moving).squeeze(1)
            active = active[keep]
            S = int(width[active].max())
            qa = (q if shared else qa[keep])[:, :S]
            qna = (qn if shared else qna[keep])[:, :S]
            ua = None if ua is None else ua[keep][:, :S]
            wa, ra = wa[keep], ra[keep]
    return R, t, frac


def consistency_scores(
    R: torch.Tensor,
    t: torch.Tensor,
    model_points: torch.Tensor,
    model_normals: torch.Tensor,
    depth: torch.Tensor,
    normals: torch.Tensor,
    normal_valid: torch.Tensor,
    camera: CameraIntrinsics,
    tolerance: float,
    max_normal_angle_deg: float = 35.0,
    region: torch.Tensor | None = None,
    normals_origin: tuple[int, int] = (0, 0),
    kernels: str = "torch",
) -> torch.Tensor:
    """Scores in [0, 1] of poses (H, 3, 3), (H, 3) against the observed depth.

    Each camera-facing model point that projects into the image is
    *supported* if the observed depth there is within ``tolerance`` mm and the
    scene normal agrees (angle < ``max_normal_angle_deg``), *in free space*
    (a violation: the model lies in front of what the sensor saw) if it is
    nearer than the observed depth by more than ``tolerance``, and occluded if
    farther. score = (supported - violations) / camera-facing points, clipped
    at 0: an occluded object scores lower than a fully visible one, a pose
    floating in front of the scene scores 0. ``region`` (H_img, W_img) bool
    optionally restricts support to a detection's (dilated) mask.

    Args:
        depth: (H_img, W_img) observed depth in mm (0 = missing).
        normals, normal_valid: (h, w, 3) scene normals and their validity, of the image
            window whose top-left pixel is ``normals_origin`` = (x0, y0) (the whole image by default).
        region: (h, w) bool, same window.
        kernels: "auto": on the CPU, one compiled pass per pose (:func:`.kernels.consistency_cpu`,
            the same float32 arithmetic) instead of (H, M) temporaries.
    """
    cos_lim = math.cos(math.radians(max_normal_angle_deg))
    if use_kernels(kernels, depth.device) and depth.dtype == torch.float32:
        return consistency_cpu(R, t, model_points, model_normals, depth, normals, normal_valid, camera, tolerance,
                               cos_lim, region, normals_origin)
    H, W = depth.shape
    p = model_points[None] @ R.transpose(1, 2) + t[:, None, :]  # (H, M, 3)
    n = model_normals[None] @ R.transpose(1, 2)
    facing = (n * p).sum(-1) < 0
    z = p[..., 2].clamp_min(1e-6)
    u = torch.round(p[..., 0] / z * camera.fx + camera.cx).long()
    v = torch.round(p[..., 1] / z * camera.fy + camera.cy).long()
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (p[..., 2] > 0)
    uc, vc = u.clamp(0, W - 1), v.clamp(0, H - 1)
    z_obs = depth[vc, uc]
    has = inside & (z_obs > 0)
    diff = p[..., 2] - z_obs
    x0, y0 = normals_origin
    h, w = normal_valid.shape
    un, vn = uc - x0, vc - y0
    in_win = (un >= 0) & (un < w) & (vn >= 0) & (vn < h)
    un, vn = un.clamp(0, w - 1), vn.clamp(0, h - 1)
    n_obs = normals[vn, un]
    agree = ((n_obs * n).sum(-1) > cos_lim) & normal_valid[vn, un] & in_win
    supported = facing & has & (diff.abs() < tolerance) & agree
    if region is not None:
        supported &= region[vn, un]
    violating = facing & has & (diff < -tolerance)
    total = (facing & inside).sum(1).clamp_min(1)
    score = (supported.sum(1) - violating.sum(1)).float() / total.float()
    return score.clamp(0.0, 1.0)


def render_scores(
    raycaster,
    key,
    poses: list,
    depth: np.ndarray,
    camera: CameraIntrinsics,
    tolerance: float,
    mask: np.ndarray | None = None,
    surface: tuple[np.ndarray, np.ndarray] | None = None,
    step: int = 1,
    max_rays: int = 0,
    kernels: str = "torch",
    mask_box: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """Scores in [0, 1] of poses from their rendered depth against the observed depth.

    The model is rendered at each pose (in the window it covers, and the mask's).
    A rendered pixel *agrees* where the observed depth is within ``tolerance``
    mm, *violates* where the model would lie in front of what the sensor saw
    (free space), and is occluded where it lies behind.

    With a detection mask: score = (mask pixels explained by agreeing render
    pixels) / (mask pixels with depth), times (1 - violating / rendered): the
    pose must explain the detected instance and not contradict the depth around it.

    Without a mask (full-scene search) the score is the fraction of the model's
    surface that the scene confirms, as HALCON's surface matching defines it:
    ``surface`` = (M, 3) samples and normals of the model; a sample counts if it
    faces the camera, is not hidden by the model itself (its depth is the
    render's there) and the observed depth agrees; the count is divided by M/2,
    the most of a convex object's surface that one view shows, minus the
    samples in free space. A pose sunk into a plane, with one face coinciding
    with the table, so confirms only that face and scores low.

    Args:
        raycaster: a :class:`posekit.render.ModelRaycaster` holding the mesh under ``key``.
        poses: posekit Poses.
        depth: (H, W) observed depth in mm, 0 = missing.
        mask: optional (H, W) bool detection mask.
        surface: model samples (M, 3) mm and normals (M, 3); required without a mask.
        step: render and compare every ``step``-th pixel of each window in each direction
            (all poses in one ray cast); the scores are ratios, so a regular subsample
            estimates them with 1/step^2 of the rays.
        max_rays: > 0: a window with more pixels than this is rendered with the smallest
            larger step that fits (big objects near the camera), small ones at ``step``.
        kernels: "auto": with a mask, the rays are made and the renders scored by compiled passes
            (``_numba.window_rays``, ``_numba.mask_scores``: the same windows and counts), in one cast.
        mask_box: the mask's pixel bounds (x0, y0, x1, y1), exclusive ends, if the caller has them
            (``cv2.boundingRect`` of ``mask`` otherwise).
    """
    out = np.zeros(len(poses))
    if mask is not None:
        if mask_box is None:
            import cv2

            x, y, w, h = cv2.boundingRect(np.ascontiguousarray(mask, dtype=bool).view(np.uint8))
            mask_box = (x, y, x + w, y + h)
        if mask_box[2] <= mask_box[0]:
            return out
    elif surface is None:
        raise ValueError("render_scores needs the model surface samples when there is no mask")
    compiled = bool(poses) and kernels == "auto" and available()
    if compiled:  # every pose's window in one pass
        from ._numba import hull_windows

        R = np.stack([np.asarray(p.R, np.float64) for p in poses])
        t = np.stack([np.asarray(p.t, np.float64) for p in poses])
        f64 = np.float64
        found, ok = hull_windows(raycaster.hull(key), R, t, f64(camera.fx), f64(camera.fy), f64(camera.cx),
                                 f64(camera.cy), int(camera.width), int(camera.height))
        todo = [int(i) for i in np.flatnonzero(ok)]
        windows = [tuple(int(v) for v in found[i]) for i in todo]
    else:
        todo, windows = [], []
        for i, pose in enumerate(poses):
            win = raycaster.window(key, pose, camera)
            if win is not None:
                todo.append(i)
                windows.append(win)
    if mask_box is not None:
        windows = [(min(w[0], mask_box[0]), min(w[1], mask_box[1]), max(w[2], mask_box[2]), max(w[3], mask_box[3]))
                   for w in windows]
    steps = [_window_step(win, step, max_rays) for win in windows]
    compiled = compiled and bool(todo)
    if mask is not None and compiled:
        out[todo] = _mask_scores_compiled(raycaster, key, [poses[i] for i in todo], windows, steps, depth, mask,
                                          camera, tolerance)
        return np.clip(out, 0.0, 1.0)
    if compiled:
        renders = _raster_depths(raycaster, key, [poses[i] for i in todo], windows, steps, camera)
    else:
        renders = raycaster.depth_many(key, [poses[i] for i in todo], camera, windows, steps)
    for i, win, st, rendered in zip(todo, windows, steps, renders):
        x0, y0, x1, y1 = win
        observed = depth[y0:y1:st, x0:x1:st]
        if mask is not None:
            out[i] = _mask_score(rendered, observed, mask[y0:y1:st, x0:x1:st], tolerance)
        else:
            out[i] = _surface_score(rendered, observed, win, poses[i], camera, surface, tolerance, st)
    return np.clip(out, 0.0, 1.0)


def _mask_scores_compiled(raycaster, key, poses, windows, steps, depth, mask, camera, tolerance) -> np.ndarray:
    from ._numba import mask_scores

    win, st = np.asarray(windows, np.int64), np.asarray(steps, np.int64)
    z = rasterise(raycaster, key, poses, win, st, camera)
    return mask_scores(z, win, st, np.ascontiguousarray(depth, np.float32), np.ascontiguousarray(mask, np.bool_),
                       np.float32(tolerance))


def rasterise(raycaster, key, poses, windows: np.ndarray, steps: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Depths of ``key``'s mesh at ``poses``, each in its window at its step, as one flat array.

    The samples of :meth:`posekit.render.ModelRaycaster.depth_many` (float32 mm, inf where no
    triangle), pose after pose and row-major in each, from the compiled z-buffer
    (``_numba.raster_windows``: 2-3x quicker than casting the rays for the few thousand pixels
    of a hypothesis' window; back faces culled where the mesh is closed). A pose with a vertex
    at or behind the camera plane has its rays cast instead. Counts in the raycaster's ``renders``.
    """
    from ._numba import raster_windows, window_rays

    R = np.stack([np.asarray(p.R, np.float64) for p in poses])
    t = np.stack([np.asarray(p.t, np.float64) for p in poses])
    f64 = np.float64
    z, ok = raster_windows(raycaster.vertices(key), raycaster.faces(key), raycaster.closed(key), R, t, windows, steps,
                           f64(camera.fx), f64(camera.fy), f64(camera.cx), f64(camera.cy))
    raycaster.renders += len(poses)
    if not ok.all():  # a pose reaching behind the camera: the ray cast handles it
        sizes = -(-(windows[:, 2] - windows[:, 0]) // steps) * -(-(windows[:, 3] - windows[:, 1]) // steps)
        starts = np.concatenate([[0], np.cumsum(sizes)])
        origins = -np.einsum("pji,pj->pi", R, t)  # R^T (0 - t)
        f32 = np.float32
        for p in np.flatnonzero(~ok):
            rays = window_rays(windows[p:p + 1], steps[p:p + 1], R[p:p + 1].astype(f32), origins[p:p + 1].astype(f32),
                               f32(camera.fx), f32(camera.fy), f32(camera.cx), f32(camera.cy))
            z[starts[p]:starts[p + 1]] = raycaster.cast(key, rays, 0)
    return z


def _raster_depths(raycaster, key, poses, windows, steps, camera: CameraIntrinsics) -> list[np.ndarray]:
    """:meth:`posekit.render.ModelRaycaster.depth_many`'s arrays (0 = background), from :func:`rasterise`."""
    win, st = np.asarray(windows, np.int64), np.asarray(steps, np.int64)
    z = rasterise(raycaster, key, poses, win, st, camera)
    z[~np.isfinite(z)] = 0.0
    out, at = [], 0
    for (x0, y0, x1, y1), s in zip(win, st):
        h, w = -(-(y1 - y0) // s), -(-(x1 - x0) // s)
        out.append(z[at:at + h * w].reshape(h, w))
        at += h * w
    return out


def _window_step(win, step: int, max_rays: int) -> int:
    """``step``, or with ``max_rays`` > 0 the smallest larger one that renders at most that many of ``win``'s pixels."""
    if max_rays <= 0:
        return step
    area = (win[2] - win[0]) * (win[3] - win[1])
    return max(step, math.ceil(math.sqrt(area / max_rays)))


def _mask_score(rendered, observed, m, tolerance) -> float:
    r = rendered > 0
    n_r = int(r.sum())
    with_depth = int((m & (observed > 0)).sum())
    if n_r == 0 or with_depth == 0:
        return 0.0
    both = r & (observed > 0)
    diff = rendered - observed
    agree = both & (np.abs(diff) < tolerance)
    violate = both & (diff < -tolerance)
    return float((agree & m).sum() / with_depth * (1.0 - violate.sum() / n_r))


def _surface_score(rendered, observed, win, pose, camera, surface, tolerance, step: int = 1) -> float:
    pts, nrm = surface
    p = pts @ pose.R.T + pose.t
    n = nrm @ pose.R.T
    facing = (n * p).sum(1) < 0
    z = p[:, 2]
    ok = facing & (z > 1e-6)
    # Nearest pixel of the (step-subsampled) grid of the window.
    u = np.round((p[:, 0] / np.where(ok, z, 1.0) * camera.fx + camera.cx - win[0]) / step).astype(np.int64)
    v = np.round((p[:, 1] / np.where(ok, z, 1.0) * camera.fy + camera.cy - win[1]) / step).astype(np.int64)
    h, w = rendered.shape
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    u, v, z = u[ok], v[ok], z[ok]
    r = rendered[v, u]
    seen = (r > 0) & (np.abs(z - r) < tolerance)  # not hidden by the model itself
    o = observed[v, u]
    has = seen & (o > 0)
    agree = has & (np.abs(z - o) < tolerance)
    violate = has & (z < o - tolerance)
    return float((agree.sum() - violate.sum()) / (0.5 * len(pts)))
