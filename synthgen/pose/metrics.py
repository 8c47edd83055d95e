"""6-DoF pose error functions and accuracy summaries (pure numpy; bop_toolkit ``pose_error.py`` names).

Conventions (the same as bop_toolkit and :mod:`synthgen.geometry`):

* A pose ``(R, t)`` maps model points into the camera, ``x_cam = R @ x_model + t``. ``R`` is 3x3
  (or a 9-list, row-major), ``t`` is (3,) or (3, 1) in millimetres; ``pts`` are (N, 3) model points
  in millimetres; ``K`` is the 3x3 OpenCV intrinsics matrix (pixel centres at integers).
* Every error is a plain float; an estimate is "correct" when its error is *strictly below* the
  threshold (``e < th``), as in bop_toolkit and the LINEMOD literature.
* ``syms`` is a list of ``{"R": (3, 3), "t": (3,)}`` symmetry transformations of the model, the
  identity included (see :func:`symmetry_transformations`).

Metrics (thesis §4.6, Table 4.4, Table 3.5; bop_toolkit's ``pose_error.py``, on datasets in the BOP format:
https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md):

* :func:`add` - ADD, mean distance between corresponding model points; correct if
  ``< 0.1 * diameter`` (also reported at 0.05 and 0.15 as in thesis Table 4.4 / DeepIM).
* :func:`adi` - ADD-S, mean distance to the closest point, used for symmetric objects. The
  "ADD(-S)" of the LINEMOD tables is ADD for asymmetric and ADD-S for symmetric objects.
* :func:`proj` - mean 2D distance of projected model points; correct if ``< 5 px``.
* :func:`re` / :func:`te` - rotation error in degrees, translation error in mm ("5cm 5deg");
  :func:`re_te_sym` - both minimised over the object's symmetries (what :func:`evaluate_poses`
  reports when a model has ``syms``).
* :func:`mssd` / :func:`mspd` - maximum 3D / 2D distance minimised over the symmetries (BOP 19+).
* :func:`silhouette_iou` - IoU of the silhouettes under the two poses (thesis Table 3.5).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from synthgen.geometry import as_rotation, project_points, rotation_about_axis, transform_points
from synthgen.raster import silhouette

__all__ = [
    "ADD_THRESHOLDS",
    "BOP_RESULTS_HEADER",
    "IOU_BINS",
    "add",
    "adi",
    "box_iou",
    "cm_deg_correct",
    "evaluate_poses",
    "mean_pose",
    "mspd",
    "mssd",
    "proj",
    "re",
    "re_te_sym",
    "read_bop_results_csv",
    "silhouette_iou",
    "symmetry_transformations",
    "te",
    "write_bop_results_csv",
]

# ADD(-S) thresholds as fractions of the object diameter (thesis Table 4.4; 0.10 is the standard one).
ADD_THRESHOLDS = (0.05, 0.10, 0.15)
# Header of the BOP results CSV (bop_toolkit inout.save_bop_results).
BOP_RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
# Silhouette-IoU bins of thesis Table 3.5: (label, comparison, threshold).
IOU_BINS = ((">0.9", ">", 0.9), (">0.8", ">", 0.8), (">0.7", ">", 0.7), ("<0.2", "<", 0.2), ("<0.1", "<", 0.1))
# Model points per batch when evaluating many symmetries at once.
_SYM_BATCH_POINTS = 1 << 20


def _t(t) -> np.ndarray:
    return np.asarray(t, dtype=np.float64).reshape(3)


def _pts(pts) -> np.ndarray:
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


# --------------------------------------------------------------------------------------------------
# Pose errors
# --------------------------------------------------------------------------------------------------


def add(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD: mean Euclidean distance between model points under the estimated and the GT pose (mm).

    Example: ``e = add(R_est, t_est, R_gt, t_gt, model_pts); correct = e < 0.1 * diameter``.
    """
    pts = _pts(pts)
    d = transform_points(pts, R_est, _t(t_est)) - transform_points(pts, R_gt, _t(t_gt))
    return float(np.linalg.norm(d, axis=1).mean())


def adi(R_est, t_est, R_gt, t_gt, pts) -> float:
    """ADD-S: mean distance from each GT-posed model point to the closest estimated-pose point (mm).

    Invariant to the object's symmetries (given ``pts`` sample the surface densely enough). Uses a
    k-d tree (scipy ``cKDTree``) over the estimated points, as bop_toolkit does.

    Example: ``e = adi(R_est, t_est, R_gt, t_gt, model_pts)  # for eggbox / glue``.
    """
    pts = _pts(pts)
    pts_est = transform_points(pts, R_est, _t(t_est))
    pts_gt = transform_points(pts, R_gt, _t(t_gt))
    dist, _ = cKDTree(pts_est).query(pts_gt, k=1)
    return float(np.mean(dist))


def proj(R_est, t_est, R_gt, t_gt, K, pts) -> float:
    """2D projection error: mean pixel distance between the model points projected with both poses.

    Example: ``e = proj(R_est, t_est, R_gt, t_gt, K, model_pts); correct = e < 5``.
    """
    pts = _pts(pts)
    uv_est, _ = project_points(pts, K, R_est, _t(t_est))
    uv_gt, _ = project_points(pts, K, R_gt, _t(t_gt))
    return float(np.linalg.norm(uv_est - uv_gt, axis=1).mean())


def re(R_est, R_gt) -> float:
    """Rotation error in degrees: the angle of ``R_est @ R_gt.T``, in [0, 180].

    Computed as ``atan2(sin, cos)`` of the relative rotation (sine from its skew part, cosine from
    its trace), which is accurate at every angle, unlike ``arccos`` of the trace near 0 and 180 deg
    (arccos loses all precision below ~1e-7 rad). Inputs that are slightly non-orthonormal are fine.

    Example: ``re(rotation_about_axis([0, 0, 1], np.radians(3)), np.eye(3))  # 3.0``.
    """
    return float(_rotation_angles_deg(as_rotation(R_est) @ as_rotation(R_gt).T)[()])


def _rotation_angles_deg(dR) -> np.ndarray:
    """Angles in degrees of rotation matrices (..., 3, 3), by ``atan2(sin, cos)`` (see :func:`re`)."""
    cos = np.clip(0.5 * (np.trace(dR, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    skew = np.stack([dR[..., 2, 1] - dR[..., 1, 2], dR[..., 0, 2] - dR[..., 2, 0], dR[..., 1, 0] - dR[..., 0, 1]], -1)
    return np.degrees(np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), cos))


def re_te_sym(R_est, t_est, R_gt, t_gt, syms) -> tuple[float, float]:
    """Symmetry-aware rotation error (deg) and translation error (mm): ``(re, te)`` against the GT
    pose composed with the symmetry ``S = (R_s, t_s)`` that minimises the rotation error.

    A symmetry maps the model onto itself, so ``(R_gt R_s, R_gt t_s + t_gt)`` shows the same image
    as the GT pose; ``te`` is taken at the same ``S`` as ``re`` (ties: the smaller ``te``), so both
    criteria of "5cm 5deg" judge one consistent GT. ``syms`` as for :func:`mssd` (from
    :func:`symmetry_transformations`, continuous symmetries discretised); ``None`` or empty: the
    plain :func:`re` and :func:`te`.

    Example: ``re_te_sym(R_gt @ R_z180, t_gt, R_gt, t_gt, symmetry_transformations(eggbox_info))  # (0.0, 0.0)``.
    """
    Rs, ts = _sym_arrays(syms)
    R_gt, t_gt = as_rotation(R_gt), _t(t_gt)
    R_sym = np.einsum("ij,sjk->sik", R_gt, Rs)  # (S, 3, 3)
    t_sym = ts @ R_gt.T + t_gt  # (S, 3)
    angles = _rotation_angles_deg(np.einsum("ij,skj->sik", as_rotation(R_est), R_sym))
    dists = np.linalg.norm(t_sym - _t(t_est), axis=1)
    best = np.lexsort((dists, np.round(angles, 9)))[0]
    return float(angles[best]), float(dists[best])


def te(t_est, t_gt) -> float:
    """Translation error: Euclidean distance between the two translations (mm).

    Example: ``te([0, 0, 510], [0, 0, 500])  # 10.0``.
    """
    return float(np.linalg.norm(_t(t_est) - _t(t_gt)))


def _sym_arrays(syms):
    """Stack a symmetry list into (S, 3, 3) rotations and (S, 3) translations."""
    if syms is None or len(syms) == 0:
        return np.eye(3)[None], np.zeros((1, 3))
    Rs = np.stack([as_rotation(s["R"]) for s in syms])
    ts = np.stack([_t(s["t"]) for s in syms])
    return Rs, ts


def _sym_chunks(n_syms: int, n_pts: int):
    step = max(1, _SYM_BATCH_POINTS // max(1, n_pts))
    for start in range(0, n_syms, step):
        yield slice(start, min(n_syms, start + step))


def _symmetric_points(pts, Rs, ts) -> np.ndarray:
    """Model points moved by each symmetry: (S * N, 3), symmetry-major."""
    return (np.einsum("sij,nj->sni", Rs, pts) + ts[:, None, :]).reshape(-1, 3)


def mssd(R_est, t_est, R_gt, t_gt, pts, syms) -> float:
    """MSSD: maximum symmetry-aware surface distance (mm), BOP 2019+.

    ``min over symmetries S of max over points x of |(R_est x + t_est) - (R_gt S(x) + t_gt)|``.
    An empty or ``None`` ``syms`` means identity only.

    Example: ``e = mssd(R_est, t_est, R_gt, t_gt, pts, symmetry_transformations(models_info[obj_id]))``.
    """
    pts = _pts(pts)
    Rs, ts = _sym_arrays(syms)
    est = transform_points(pts, R_est, _t(t_est))
    best = np.inf
    for sl in _sym_chunks(len(Rs), len(pts)):
        gt = transform_points(_symmetric_points(pts, Rs[sl], ts[sl]), R_gt, _t(t_gt)).reshape(-1, len(pts), 3)
        best = min(best, float(np.linalg.norm(gt - est[None], axis=2).max(axis=1).min()))
    return best


def mspd(R_est, t_est, R_gt, t_gt, K, pts, syms) -> float:
    """MSPD: maximum symmetry-aware projection distance (px), BOP 2019+.

    ``min over symmetries S of max over points x of |proj(R_est x + t_est) - proj(R_gt S(x) + t_gt)|``.

    Example: ``e = mspd(R_est, t_est, R_gt, t_gt, K, pts, syms)``.
    """
    pts = _pts(pts)
    Rs, ts = _sym_arrays(syms)
    uv_est, _ = project_points(pts, K, R_est, _t(t_est))
    best = np.inf
    for sl in _sym_chunks(len(Rs), len(pts)):
        uv_gt, _ = project_points(_symmetric_points(pts, Rs[sl], ts[sl]), K, R_gt, _t(t_gt))
        uv_gt = uv_gt.reshape(-1, len(pts), 2)
        best = min(best, float(np.linalg.norm(uv_gt - uv_est[None], axis=2).max(axis=1).min()))
    return best


def symmetry_transformations(model_info: dict, max_sym_disc_step: float = 0.01) -> list[dict]:
    """Symmetry transformations ``[{"R": (3, 3), "t": (3,)}, ...]`` of a BOP ``models_info`` entry.

    * ``symmetries_discrete``: 4x4 row-major matrices (16-lists, mm), each used as ``(R, t)``.
    * ``symmetries_continuous``: ``{"axis": [3], "offset": [3]}`` rotations about the axis through
      ``offset``, discretised so that no surface point moves more than ``max_sym_disc_step *
      diameter`` between consecutive steps: a step of angle ``a`` moves a point at radius
      ``diameter / 2`` by at most ``a * diameter / 2``, so ``n = ceil(pi / max_sym_disc_step)`` steps
      of ``2 pi / n`` (the diameter cancels, as in bop_toolkit's ``get_symmetry_transformations``).

    Every discrete symmetry (identity included) is combined with every continuous step, the
    continuous step ``R_c`` applied after the discrete ``(R_d, t_d)``: ``R = R_c R_d``, ``t = R_c t_d
    + t_c``. The identity is always the first element. (Unlike bop_toolkit, the zero continuous step
    is kept, so the identity and the pure discrete symmetries stay in the list also when there are
    continuous symmetries.)

    Example: ``syms = symmetry_transformations(models_info["10"])  # eggbox: identity + 180 deg about z``.
    """
    disc = [(np.eye(3), np.zeros(3))]
    for sym in model_info.get("symmetries_discrete", []) or []:
        M = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        disc.append((M[:3, :3].copy(), M[:3, 3].copy()))
    cont = [(np.eye(3), np.zeros(3))]
    for sym in model_info.get("symmetries_continuous", []) or []:
        axis = np.asarray(sym["axis"], dtype=np.float64).reshape(3)
        offset = np.asarray(sym.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3)
        n = int(np.ceil(np.pi / max_sym_disc_step))
        for i in range(1, n):
            R = rotation_about_axis(axis, i * 2.0 * np.pi / n)
            cont.append((R, offset - R @ offset))
    out = []
    for R_d, t_d in disc:
        for R_c, t_c in cont:
            out.append({"R": R_c @ R_d, "t": R_c @ t_d + t_c})
    return out


def metric_points(vertices, faces, n: int = 1000, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 model points (mm) for the metrics: a fixed random subset of ``vertices``.

    A mesh with fewer than ``n`` vertices keeps them all and is completed with area-weighted surface
    samples of ``faces`` (vertices drawn again without faces). Deterministic for a ``seed`` (the
    trainers use the obj_id).

    Example: ``pts = metric_points(model.vertices, model.faces, 1000, seed=model.obj_id)``.
    """
    V = np.asarray(vertices, np.float64)
    n = int(n)
    rng = np.random.default_rng(seed)
    if len(V) >= n:
        return V[np.sort(rng.choice(len(V), n, replace=False))].astype(np.float32)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    k = n - len(V)
    if len(F) and area.sum() > 0:
        f = rng.choice(len(F), k, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(k)), rng.random(k)
        w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
        extra = np.einsum("kj,kjd->kd", w, tri[f])
    else:
        extra = V[rng.integers(0, len(V), k)]
    return np.concatenate([V, extra]).astype(np.float32)


def metric_model(points, model_info: dict) -> dict:
    """An :func:`evaluate_poses` model ``{"pts", "diameter", "symmetric", "syms"}`` from model points and a
    ``models_info`` entry (``diameter`` and optional ``symmetries_discrete`` / ``symmetries_continuous``).

    ``symmetric`` (ADD-S instead of ADD) when the entry lists any symmetry; ``syms`` from
    :func:`symmetry_transformations`. ``points`` are kept as given (array-like, (N, 3) mm).

    Example: ``models = {m.obj_id: metric_model(metric_points(m.vertices, m.faces, seed=m.obj_id), m.info)}``.
    """
    return {"pts": np.asarray(points), "diameter": float(model_info["diameter"]),
            "symmetric": bool(model_info.get("symmetries_discrete") or model_info.get("symmetries_continuous")),
            "syms": symmetry_transformations(model_info)}


def box_iou(box_a, box_b) -> float:
    """Intersection over union of two ``[x, y, w, h]`` boxes (BOP's ``bbox_visib`` layout); 0 when either is empty.

    Example: ``box_iou([0, 0, 10, 10], [5, 0, 10, 10])  # 0.333...``.
    """
    ax, ay, aw, ah = (float(v) for v in box_a)
    bx, by, bw, bh = (float(v) for v in box_b)
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    union = max(aw, 0.0) * max(ah, 0.0) + max(bw, 0.0) * max(bh, 0.0) - iw * ih
    return iw * ih / union if union > 0 else 0.0


def silhouette_iou(vertices, faces, K, R_est, t_est, R_gt, t_gt, width: int, height: int) -> float:
    """Intersection over union of the object silhouettes rendered with both poses (in the image).

    Uses :func:`synthgen.raster.silhouette`; returns NaN when both silhouettes are empty.

    Example: ``iou = silhouette_iou(mesh.vertices, mesh.faces, K, R_est, t_est, R_gt, t_gt, 640, 480)``.
    """
    a = silhouette(vertices, faces, K, R_est, _t(t_est), width, height)
    b = silhouette(vertices, faces, K, R_gt, _t(t_gt), width, height)
    union = int(np.count_nonzero(a | b))
    if union == 0:
        return float("nan")
    return float(np.count_nonzero(a & b) / union)


def cm_deg_correct(R_est, t_est, R_gt, t_gt, cm: float = 5, deg: float = 5, syms=None) -> bool:
    """The "n cm n deg" criterion: translation error below ``cm`` centimetres and rotation error below ``deg``.

    Translations are in millimetres, so the translation threshold is ``10 * cm`` mm. With ``syms``
    the errors are those of :func:`re_te_sym` (a pose rotated by a symmetry of the object is correct).

    Example: ``cm_deg_correct(R_est, t_est, R_gt, t_gt, syms=symmetry_transformations(info))  # 5cm 5deg``.
    """
    r, t = re_te_sym(R_est, t_est, R_gt, t_gt, syms)
    return bool(t < 10.0 * cm and r < deg)


# --------------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------------


def _threshold_key(frac: float) -> str:
    return f"add_s_{frac:.2f}"


def _record_errors(rec: dict, model: dict, K_default) -> dict:
    """Per-record errors; a record without an estimate (``R_est`` None) gets infinite errors."""
    pts = model["pts"]
    symmetric = bool(model.get("symmetric", False))
    K = rec.get("K")
    K = K_default if K is None else K
    out = {
        "scene_id": rec.get("scene_id"),
        "im_id": rec.get("im_id"),
        "obj_id": rec.get("obj_id"),
        "symmetric": symmetric,
    }
    R_est, t_est = rec.get("R_est"), rec.get("t_est")
    if R_est is None or t_est is None:
        out.update(add_s=np.inf, proj=np.inf if K is not None else np.nan, re=np.inf, te=np.inf, iou=0.0)
        return out
    R_gt, t_gt = rec["R_gt"], rec["t_gt"]
    fn = adi if symmetric else add
    out["add_s"] = fn(R_est, t_est, R_gt, t_gt, pts)
    out["proj"] = proj(R_est, t_est, R_gt, t_gt, K, pts) if K is not None else np.nan
    out["re"], out["te"] = re_te_sym(R_est, t_est, R_gt, t_gt, model.get("syms"))
    out["iou"] = np.nan
    faces = model.get("faces")
    width = model.get("width", rec.get("width"))
    height = model.get("height", rec.get("height"))
    if faces is not None and K is not None and width and height:
        verts = model.get("vertices", pts)
        out["iou"] = silhouette_iou(verts, faces, K, R_est, t_est, R_gt, t_gt, int(width), int(height))
    return out


def _summarise(errs: list[dict], diameters: np.ndarray, times: np.ndarray) -> dict:
    """Accuracy summary of a group of per-record errors."""
    n = len(errs)
    adds = np.array([e["add_s"] for e in errs], dtype=np.float64)
    pr = np.array([e["proj"] for e in errs], dtype=np.float64)
    rot = np.array([e["re"] for e in errs], dtype=np.float64)
    tra = np.array([e["te"] for e in errs], dtype=np.float64)
    iou = np.array([e["iou"] for e in errs], dtype=np.float64)
    s: dict = {"n": n}
    for frac in ADD_THRESHOLDS:
        s[_threshold_key(frac)] = float(np.mean(adds < frac * diameters)) if n else float("nan")
    has_proj = ~np.isnan(pr)
    s["proj_5px"] = float(np.mean(pr[has_proj] < 5.0)) if has_proj.any() else float("nan")
    s["cm5_deg5"] = float(np.mean((tra < 50.0) & (rot < 5.0))) if n else float("nan")
    s["median_re_deg"] = float(np.median(rot)) if n else float("nan")
    s["median_te_mm"] = float(np.median(tra)) if n else float("nan")
    finite = np.isfinite(adds)
    s["mean_add_s_mm"] = float(adds[finite].mean()) if finite.any() else float("nan")
    s["n_missing"] = int(np.count_nonzero(~finite))
    has_iou = ~np.isnan(iou)
    if has_iou.any():
        v = iou[has_iou]
        s["median_iou"] = float(np.median(v))
        s["iou_counts"] = {
            label: int(np.count_nonzero(v > th if op == ">" else v < th)) for label, op, th in IOU_BINS
        }
        s["iou_n"] = int(len(v))
    t_ok = times[times >= 0] if len(times) else times
    if len(t_ok):
        s["mean_time_s"] = float(t_ok.mean())
    return s


def evaluate_poses(records, models: dict, K_default=None) -> dict:
    """Summarise pose estimates with the thesis / LINEMOD metrics, per object and overall.

    Args:
        records: iterable of dicts ``{scene_id, im_id, obj_id, R_est, t_est, R_gt, t_gt, K, time,
            score}``; ``K`` may be missing (then ``K_default``), ``time`` (s) and ``score`` are
            optional. ``R_est``/``t_est`` = None marks a missed detection: it counts as incorrect for
            every criterion and is left out of the mean ADD(-S).
        models: ``{obj_id: {"pts": (N, 3) mm, "diameter": mm, "symmetric": bool, "syms": list
            optional, "faces": (M, 3) optional, "vertices": (V, 3) optional (for the IoU, defaults to pts), "width"/"height":
            image size, optional}}``. The silhouette IoU is computed when faces, the image size and K
            are known. ``syms`` (:func:`symmetry_transformations` of the object's ``models_info``
            entry) makes the rotation / translation errors, "5cm 5deg" and their medians
            symmetry-aware (:func:`re_te_sym`); without it they compare with the GT pose alone.
        K_default: intrinsics used for records without ``K``; without any K, proj is NaN.

    Returns:
        ``{"overall": S, "object_average": A, "per_object": {obj_id: S}, "per_record": [errors]}``
        where each summary ``S`` holds ``n``, ``add_s_0.05`` / ``add_s_0.10`` / ``add_s_0.15``
        (fraction of records with ADD(-S) below that fraction of the diameter: ADD-S for symmetric
        objects, ADD otherwise), ``proj_5px``, ``cm5_deg5`` (fractions in [0, 1]), ``median_re_deg``,
        ``median_te_mm``, ``mean_add_s_mm``, ``n_missing``, optional ``mean_time_s``, and when IoUs are
        available ``median_iou``, ``iou_n`` and ``iou_counts`` (record counts with IoU ``>0.9``,
        ``>0.8``, ``>0.7``, ``<0.2``, ``<0.1``, thesis Table 3.5). ``overall`` pools all records;
        ``object_average`` is the unweighted mean of the per-object accuracies (how LINEMOD tables
        report their "average" row). ``per_record`` lists ``{scene_id, im_id, obj_id, symmetric,
        add_s, proj, re, te, iou}``.

    Example: ``summary = evaluate_poses(records, {1: {"pts": V, "diameter": 102.1, "symmetric": False}}, K)``.
    """
    records = list(records)
    errs, diams, times, objs = [], [], [], []
    for rec in records:
        obj_id = rec["obj_id"]
        if obj_id not in models:
            raise KeyError(f"evaluate_poses: no model for obj_id {obj_id!r} (models has {sorted(models)})")
        model = models[obj_id]
        errs.append(_record_errors(rec, model, K_default))
        diams.append(float(model["diameter"]))
        t = rec.get("time")
        times.append(-1.0 if t is None else float(t))
        objs.append(obj_id)
    diams_a = np.asarray(diams, dtype=np.float64)
    times_a = np.asarray(times, dtype=np.float64)
    objs_a = np.asarray(objs, dtype=object)
    per_object = {}
    try:
        obj_ids = sorted(set(objs))
    except TypeError:
        obj_ids = sorted(set(objs), key=str)
    for obj_id in obj_ids:
        sel = np.nonzero(objs_a == obj_id)[0]
        per_object[obj_id] = _summarise([errs[i] for i in sel], diams_a[sel], times_a[sel])
    acc_keys = [_threshold_key(f) for f in ADD_THRESHOLDS] + ["proj_5px", "cm5_deg5"]
    object_average: dict = {"n_objects": len(per_object)}
    for k in acc_keys:
        vals = [s[k] for s in per_object.values() if not np.isnan(s[k])]
        object_average[k] = float(np.mean(vals)) if vals else float("nan")
    return {
        "overall": _summarise(errs, diams_a, times_a),
        "object_average": object_average,
        "per_object": per_object,
        "per_record": errs,
    }


# --------------------------------------------------------------------------------------------------
# BOP results CSV
# --------------------------------------------------------------------------------------------------


def _fmt(values) -> str:
    # repr of a Python float is the shortest string that round-trips exactly.
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).ravel())


def mean_pose(Rs, ts) -> tuple[np.ndarray, np.ndarray]:
    """The constant-prediction baseline of a training set: chordal mean rotation and mean translation.

    The rotation is the one closest (Frobenius norm) to the mean of ``Rs`` (N, 3, 3); ``ts`` (N, 3)
    are averaged. Predicting it for every test image is what a network that learned nothing but the
    pose distribution scores.

    Example: ``R0, t0 = mean_pose([r["R_gt"] for r in train], [r["t_gt"] for r in train])``.
    """
    U, _, Vt = np.linalg.svd(np.mean(np.asarray(Rs, np.float64).reshape(-1, 3, 3), axis=0))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return R, np.mean(np.asarray(ts, np.float64).reshape(-1, 3), axis=0)


def write_bop_results_csv(path, records) -> Path:
    """Write pose estimates in the BOP results format (``<method>_<dataset>-<split>.csv``).

    Header ``scene_id,im_id,obj_id,score,R,t,time``; ``R`` is 9 space-separated values (row-major),
    ``t`` 3 space-separated values in mm, ``time`` the per-image run time in seconds (-1 when the
    record has none), ``score`` defaults to 1.0. Estimates are read from ``R_est``/``t_est`` (or
    ``R``/``t``); records without an estimate are skipped. Floats are written with full precision.

    Example: ``write_bop_results_csv("out/mymethod_lm-test.csv", records)``.
    """
    path = Path(path)
    lines = [BOP_RESULTS_HEADER]
    for rec in records:
        R = rec.get("R_est", rec.get("R"))
        t = rec.get("t_est", rec.get("t"))
        if R is None or t is None:
            continue
        score = rec.get("score")
        score = 1.0 if score is None else float(score)
        time = rec.get("time")
        time = -1 if time is None or float(time) < 0 else float(time)
        lines.append(
            f"{int(rec['scene_id'])},{int(rec['im_id'])},{int(rec['obj_id'])},{score!r},"
            f"{_fmt(as_rotation(R))},{_fmt(_t(t))},{time!r}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def read_bop_results_csv(path) -> list[dict]:
    """Read a BOP results CSV into ``[{scene_id, im_id, obj_id, score, R_est (3, 3), t_est (3,), time}]``.

    The output can be passed straight back to :func:`write_bop_results_csv` (and, with GT added, to
    :func:`evaluate_poses`). ``time`` is -1.0 where unknown.

    Example: ``results = read_bop_results_csv("out/mymethod_lm-test.csv")``.
    """
    out = []
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or ",".join(h.strip() for h in header) != BOP_RESULTS_HEADER:
            raise ValueError(f"{path}: not a BOP results CSV (header {header!r}, expected {BOP_RESULTS_HEADER!r})")
        for row in reader:
            if not row:
                continue
            scene_id, im_id, obj_id, score, R, t, time = row
            out.append({
                "scene_id": int(scene_id),
                "im_id": int(im_id),
                "obj_id": int(obj_id),
                "score": float(score),
                "R_est": np.array(R.split(), dtype=np.float64).reshape(3, 3),
                "t_est": np.array(t.split(), dtype=np.float64).reshape(3),
                "time": float(time),
            })
    return out
