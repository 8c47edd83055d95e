"""Turn rendered passes into BOP annotations (pure numpy; :mod:`synthgen.generate.frame_pipeline` runs it per frame).

The renderer hands over linear premultiplied RGBA, planar depth and the object-index pass of one
frame; everything BOP needs (RGB over the background, uint16 depth, masks, scene_gt, gt_info) is
derived here from those same pixels, so visible masks agree with the RGB by construction. Frames with
several instances or props get each instance's occlusion-free silhouette and depth from our z-buffer.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from synthgen.generate.backgrounds import object_rgba, render_over_background
from synthgen.geometry import as_rotation, compose
from synthgen.dataset.gt_info import embed_in_canvas, gt_info_entry, visib_mask
from synthgen.labels.prepare import instance_labels
from synthgen.raster import rasterize, silhouette
from synthgen.generate.sampling import FrameSpec, fits_in_image, projected_bbox, record_dict
from synthgen.dataset.sidecar import FrameLabels, InstanceLabels


@dataclass
class FrameAnnotations:
    """BOP content of one frame: images plus the JSON entries for each scene_* file."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    masks: list
    masks_visib: list
    scene_camera: dict
    scene_gt: list
    scene_gt_info: list
    labels: FrameLabels = field(default_factory=dict)  # the image's sidecar entry
    object_rgba: np.ndarray | None = None


def instance_poses(spec: FrameSpec):
    """Model-to-camera poses ``[(obj_id, R_m2c, t_m2c)]`` of the frame's instances, in gt order.

    Example: ``instance_poses(spec)[0][1]``.
    """
    out = []
    for placement in spec.objects:
        R, t = compose(placement.R_m2w, placement.t_m2w, spec.R_w2c, spec.t_w2c)
        out.append((placement.obj_id, R, t))
    return out


def full_silhouette_canvas(mask_in_image: np.ndarray, vertices: np.ndarray, faces: np.ndarray, K, R, t):
    """Occlusion-free silhouette on BOP's 3x canvas (image at its centre), for ``px_count_all``/``bbox_obj``.

    Inside the image the rendered mask is used as is; only when the object's projection leaves the image
    is the part outside rasterised from the mesh (bop_toolkit renders the whole 3x canvas instead).

    Example: ``canvas = full_silhouette_canvas(mask, m.vertices, m.faces, K, R, t)``.
    """
    H, W = mask_in_image.shape
    canvas = embed_in_canvas(mask_in_image)
    bbox = projected_bbox(vertices, K, R, t)
    if fits_in_image(bbox, W, H, 0):
        return canvas
    K3 = np.asarray(K, float).copy()
    K3[0, 2] += W
    K3[1, 2] += H
    outside = silhouette(vertices, faces, K3, R, t, 3 * W, 3 * H)
    outside[H:2 * H, W:2 * W] = False
    return canvas | outside


def instance_mask_and_depth(seen: np.ndarray, depth_mm: np.ndarray, model, spec: FrameSpec, R, t, alone: bool):
    """BOP ``mask`` (silhouette ignoring occlusion) and model-only depth of one instance.

    Alone in the frame, the rendered pixels are the silhouette and the scene depth is the model's.
    Otherwise the model is z-buffered alone (:mod:`synthgen.raster`, same pixel-centre coverage as
    Cycles) and joined with the pixels the renderer saw of it, where the rendered depth is used as is.

    Example: ``mask, zm = instance_mask_and_depth(idx == 1, depth_mm, model, spec, R, t, False)``.
    """
    if alone:
        return seen, np.where(seen, depth_mm, 0.0)
    own = rasterize(model.vertices, model.faces, spec.K, R, t, spec.width, spec.height).depth
    model_depth = np.where(seen & (depth_mm > 0), depth_mm, own)
    return seen | (own > 0), model_depth


def annotate(spec: FrameSpec, rgba: np.ndarray, depth_m: np.ndarray, index_pass: np.ndarray,
             models_by_id: dict, depth_scale: float, visib_delta_mm: float, background: np.ndarray,
             color_match: float = 0.0, keep_object_rgba: bool = False,
             object_labels: dict | None = None) -> FrameAnnotations:
    """BOP annotations of one rendered frame.

    ``rgba``: (H,W,4) linear premultiplied; ``depth_m``: (H,W) planar depth in metres (background
    >= 1e9); ``index_pass``: (H,W) object pass index, ``gt_id + 1`` for instance ``gt_id``;
    ``background``: (H,W,3) uint8 sRGB image the render is composited over; ``object_labels``:
    ``{obj_id: (Aspects, keypoint sets)}`` for the sidecar's per-instance aspect and keypoint labels.

    Example: ``ann = annotate(spec, rgba, z, idx, {1: model}, 0.1, 15.0, bg)``.
    """
    hit = index_pass > 0.5
    # Single floating object: depth only on the object; 3D scenes and props: the whole rendered depth.
    alone = len(spec.objects) == 1 and not spec.props
    depth_mm = np.where((hit if alone else np.ones_like(hit)) & (depth_m < 1e9), depth_m * 1000.0, 0.0)
    # What the depth PNG will hold: pixels whose quantised depth is 0 are invalid for BOP.
    depth_valid = np.round(depth_mm / depth_scale) > 0
    rgb = render_over_background(rgba, background, color_match)
    poses = instance_poses(spec)
    gts, infos, masks, masks_visib, instances = [], [], [], [], []
    for gt_id, (obj_id, R, t) in enumerate(poses):
        model = models_by_id[obj_id]
        seen = np.rint(index_pass) == gt_id + 1
        mask, model_depth = instance_mask_and_depth(seen, depth_mm, model, spec, R, t, alone)
        mask_v = visib_mask(model_depth, depth_mm, visib_delta_mm, K=spec.K) & mask
        canvas = full_silhouette_canvas(mask, model.vertices, model.faces, spec.K, R, t)
        infos.append(gt_info_entry(canvas, mask_v, depth_valid))
        gts.append({"cam_R_m2c": as_rotation(R).reshape(-1).tolist(), "cam_t_m2c": t.tolist(), "obj_id": int(obj_id)})
        masks.append(mask)
        masks_visib.append(mask_v)
        if object_labels is not None:
            aspects, keypoint_sets = object_labels[obj_id]
            instances.append(InstanceLabels(gt_id=gt_id, obj_id=int(obj_id),
                                            **instance_labels(aspects, keypoint_sets, spec.K, R, t, mask_v)))
    camera = {
        "cam_K": np.asarray(spec.K, float).reshape(-1).tolist(),
        "depth_scale": float(depth_scale),
        "cam_R_w2c": np.asarray(spec.R_w2c, float).reshape(-1).tolist(),
        "cam_t_w2c": np.asarray(spec.t_w2c, float).reshape(-1).tolist(),
    }
    labels = FrameLabels(view=record_dict(spec.view_info), background_rgb=spec.background_rgb, ambient=spec.ambient,
                         lights=[asdict(l) for l in spec.lights],
                         materials=[record_dict(o.material) for o in spec.objects], layout=spec.layout)
    if spec.pose_group is not None:
        labels["pose_group"] = record_dict(spec.pose_group)
    if spec.props:
        labels["props"] = [{k: getattr(p, k) for k in ("shape", "obj_id", "scale", "R", "t", "role")}
                           for p in spec.props if p.role != "scene"]
    if any(p.texture for p in spec.props) or spec.layout_textures:  # materials.textures_dir sets
        labels["textures"] = {"props": [p.texture for p in spec.props], "layout": spec.layout_textures}
    if spec.world is not None:  # lights.hdri_dir: which HDRI, rotated how far, how strong
        labels["world"] = record_dict(spec.world)
    if spec.support is not None:  # physics: the support the targets had to stay on, and the drops it took
        labels["support"] = record_dict(spec.support)
    if instances:
        labels["instances"] = instances
    return FrameAnnotations(rgb, depth_mm, masks, masks_visib, camera, gts, infos, labels,
                            object_rgba(rgba) if keep_object_rgba else None)

