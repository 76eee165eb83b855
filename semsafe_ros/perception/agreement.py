"""How well the closed-form footprint model of I agrees with the exact pair renderer.

The controller uses I to rank views (is this pose more informative than that one?) and
its pose gradient to turn towards information, so the comparison reports, over many
poses of one scene and one masked set:

- ``ratio_median``, ``ratio_iqr``: I_footprint / I_exact (the scale: I_c means the same
  for both models when it is near 1);
- ``rel_error_median``: median |I_f / I_e - 1|, and ``rel_error_scaled_median`` after
  dividing out the median ratio (the shape of I over the poses);
- ``spearman``: rank correlation of I across the poses;
- ``grad_cosine_median``, ``grad_sign_agreement``: the footprint autograd gradient
  against the exact model's smoothed FD gradient (its default), yaw scaled by the
  median depth of the masked Gaussians so that all four components are in metres;
- ``trace_spearman_median``, ``trace_rel_error_median``: per-Gaussian
  tr(H_i H_prior_i^-1) of the two models at each pose (Gaussians that the exact
  model sees), rank correlation and median relative error after the median ratio.
"""
from __future__ import annotations

import numpy as np


def random_poses(center, n, distance=(0.8, 1.6), height=0.15, yaw_jitter=0.35, seed=0):
    """(n, 4) robot poses around ``center`` looking roughly at it (yaw +- yaw_jitter)."""
    rng = np.random.default_rng(seed)
    center = np.asarray(center, dtype=np.float64)
    ang = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(*distance, n)
    pos = center + np.column_stack([d * np.cos(ang), d * np.sin(ang),
                                    rng.uniform(-height, height, n)])
    yaw = np.arctan2(center[1] - pos[:, 1], center[0] - pos[:, 0]) + rng.uniform(
        -yaw_jitter, yaw_jitter, n)
    return np.column_stack([pos, yaw])


def _traces(util, pose, ids):
    """Per-Gaussian tr(H_i P_i^-1) of ``util``'s model at ``pose`` (float64 numpy)."""
    import torch

    from .pose import camera_to_world
    from .utility import prior_information
    T = camera_to_world(pose, util.mount)
    P = prior_information(util.gmap.info, ids, util.params.reg)
    if util.params.model == 'footprint':
        with torch.no_grad():
            H, _ = util.footprint_model().information(T, ids, util.render_camera, util.noise,
                                                      util.params.near, util.params.far)
        H = H.double().cpu().numpy()
    else:
        from semsafe_ros.render.information import position_information
        H = position_information(util._tensors, util.render_camera, T, util.noise, ids=ids,
                                 near=util.params.near, far=util.params.far)
    return np.einsum('nij,nji->n', np.linalg.inv(P), H)


def compare_models(gmap, poses, ids, params=None, camera=None, gradient_poses=8,
                   traces=True) -> dict:
    """Footprint vs exact I over ``poses`` for the masked set ``ids`` (see module doc)."""
    from dataclasses import replace

    from scipy.stats import spearmanr

    from .pose import camera_to_world
    from .utility import PerceptionParams, PerceptionUtility
    params = PerceptionParams() if params is None else params
    ids = np.asarray(ids, dtype=np.int64)
    fp = PerceptionUtility(gmap, camera=camera, params=replace(params, model='footprint',
                                                                gradient='autograd'))
    ex = PerceptionUtility(gmap, camera=camera, params=replace(params, model='exact',
                                                                gradient='fd'))
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    If, Ie, cos, sign, tsp, terr = [], [], [], [], [], []
    for k, pose in enumerate(poses):
        with_grad = k < gradient_poses
        a = fp.evaluate(pose, ids=ids, gradient=with_grad)
        b = ex.evaluate(pose, ids=ids, gradient=with_grad)
        If.append(a.info)
        Ie.append(b.info)
        if with_grad and b.info > 0:
            zm = ex.median_depth(camera_to_world(pose, ex.mount), ids)
            ga, gb = a.grad_pose * [1, 1, 1, 1 / zm], b.grad_pose * [1, 1, 1, 1 / zm]
            na, nb = np.linalg.norm(ga), np.linalg.norm(gb)
            if na > 0 and nb > 0:
                cos.append(float(ga @ gb / (na * nb)))
                big = np.abs(gb) > 0.1 * nb   # components that matter
                sign.append(float(np.mean(np.sign(ga[big]) == np.sign(gb[big]))))
        if traces and b.info > 0:
            tf, te = _traces(fp, pose, ids), _traces(ex, pose, ids)
            seen = te > 1e-3 * te.max()
            if seen.sum() > 10:
                tsp.append(float(spearmanr(tf[seen], te[seen])[0]))
                r = np.median(tf[seen] / te[seen])
                terr.append(float(np.median(np.abs(tf[seen] / (r * te[seen]) - 1.0))))
    If, Ie = np.asarray(If), np.asarray(Ie)
    ok = Ie > 0
    ratio = If[ok] / Ie[ok]
    med = float(np.median(ratio)) if ok.any() else float('nan')
    q = np.percentile(ratio, [25, 75]) if ok.any() else [np.nan, np.nan]
    out = {'poses': int(len(poses)), 'masked': int(len(ids)), 'seen_poses': int(ok.sum()),
           'ratio_median': med, 'ratio_iqr': [float(q[0]), float(q[1])],
           'rel_error_median': float(np.median(np.abs(ratio - 1.0))) if ok.any() else float('nan'),
           'rel_error_scaled_median': float(np.median(np.abs(ratio / med - 1.0)))
           if ok.any() else float('nan'),
           'spearman': float(spearmanr(If, Ie)[0]) if len(If) > 2 else float('nan'),
           'grad_cosine_median': float(np.median(cos)) if cos else float('nan'),
           'grad_cosines': cos,
           'grad_sign_agreement': float(np.mean(sign)) if sign else float('nan'),
           'trace_spearman_median': float(np.median(tsp)) if tsp else float('nan'),
           'trace_rel_error_median': float(np.median(terr)) if terr else float('nan'),
           'info_footprint': If.tolist(), 'info_exact': Ie.tolist()}
    return out
