"""How many targets leave the support they rest on: tabletop drops settled without rendering, junk-shop placements.

    python bench/bench_support.py [--frames 24] [--configs default,one_model,one_model_views,junkshop] [--obj-id 1]
        [key=value ...]

For each configuration the first ``--frames`` images of ``recipe=clutter`` are planned as the renderer plans
them, and each arrangement's rigid-body drop is settled in Blender exactly as a render worker settles it
(``BlenderScene.simulate``; nothing is rendered, so only the poses are measured). A target counts as off its
support when the centre of its posed bounding box ends below the table top or outside the top's rectangle.
The table top is found independently of the planner's rule: the highest static box under the drop centre.
Views of one arrangement share its settled poses, so an arrangement is settled once and counted once per view.

Configurations: ``default`` (the recipe as shipped), ``one_model`` (only model ``--obj-id``: every target an
instance of one CAD model, as in a bin or table of one part), ``one_model_views`` (the same with four views per
arrangement). Printed per configuration: targets off the support / all targets, the arrangements that needed
re-drops and the physics seconds per arrangement (wall time, on a shared machine: noisy). ``scene.max_drops=1``
as an override measures the planned drops alone (no re-drops).

``junkshop`` and ``junkshop_stable`` (``scene.resting_pose=stable``) measure the junk shop's resting targets,
which are placed on ray-cast supports without physics: a target counts as off its support when a ray cast down
from its bounding-box centre, from just above its lowest point, does not meet the interior within 1 mm of
that point (the overrides given apply to these too).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from synthgen.generate.config import load_recipe  # noqa: E402
from synthgen.models import load_models, rescale_to_diameter  # noqa: E402
from synthgen.generate.render import hull_vertices, split_jobs  # noqa: E402

SMALL = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
         "camera.cy=60.3", "render.samples=4", "render.denoise=false", "progress=false", "labels.enabled=false"]


JUNKSHOP = {"junkshop": [], "junkshop_stable": ["scene.resting_pose=stable"]}


def configurations(obj_id: int) -> dict[str, list[str]]:
    """The measured configurations as recipe overrides. Example: ``configurations(1)["one_model"]``."""
    one = [f"objects.obj_ids=[{obj_id}]"]
    return {"default": [], "one_model": one,
            "one_model_views": [*one, "scene.views_per_scene=4", "frames_per_shard=4"]}


def table_top(props: list) -> tuple[np.ndarray, np.ndarray, float]:
    """``(xy_min, xy_max, z_top)`` of the highest static box that lies under the drop centre (x = y = 0).

    Example: ``lo, hi, z = table_top(spec.props)``.
    """
    best = None
    for p in props:
        if p.role != "scene" or p.shape != "box" or not np.allclose(p.R, np.eye(3)):
            continue
        half, t = 0.5 * np.asarray(p.scale, float), np.asarray(p.t, float)
        if np.all(np.abs(t[:2]) <= half[:2]) and t[2] + half[2] < 500.0 and (best is None or t[2] + half[2] > best[2]):
            best = (t[:2] - half[:2], t[:2] + half[:2], float(t[2] + half[2]))
    if best is None:
        raise SystemExit("bench_support: no static box under the drop centre (not a tabletop scene?)")
    return best


def off_support(spec, models_by_id: dict) -> list[bool]:
    """Per target of a settled ``spec``: whether its posed bounding-box centre is below or outside the table top."""
    lo, hi, z_top = table_top(spec.props)
    out = []
    for placement in spec.objects:
        V = np.asarray(models_by_id[placement.obj_id].vertices, float)
        c = np.asarray(placement.R_m2w, float) @ (0.5 * (V.min(0) + V.max(0))) + np.asarray(placement.t_m2w, float)
        out.append(bool(c[2] < z_top or np.any(c[:2] < lo) or np.any(c[:2] > hi)))
    return out


def planned(recipe: str, frames: int, overrides: list[str]) -> tuple:
    """``(cfg, models, planner)`` of ``recipe``'s first ``frames`` images, as the renderer plans them."""
    cfg = load_recipe(recipe, [f"num_images={frames}", *SMALL, *overrides])
    models = rescale_to_diameter(load_models(cfg.objects.source, obj_ids=cfg.objects.obj_ids), cfg.objects.diameter_mm)
    return cfg, models, split_jobs(cfg, models, {m.obj_id: hull_vertices(m.vertices) for m in models})[0].planner


def support_gap(mesh, vertices: np.ndarray) -> float:
    """Distance (mm) from a posed body's lowest point down to the interior ``mesh`` under its bounding-box centre
    (inf: nothing below). Example: ``support_gap(trimesh.Trimesh(env.vertices, env.faces), V)``."""
    c = 0.5 * (vertices.min(0) + vertices.max(0))
    origin = np.array([[c[0], c[1], vertices[:, 2].min() + 5.0]])
    hits, _, _ = mesh.ray.intersects_location(origin, np.array([[0.0, 0.0, -1.0]]), multiple_hits=True)
    return float((origin[0, 2] - hits[:, 2]).min() - 5.0) if len(hits) else float("inf")


def measure_junkshop(frames: int, overrides: list[str]) -> dict:
    """Plan the first ``frames`` junkshop images; counts of targets without a support under their centre.

    Example: ``measure_junkshop(8, ["scene.resting_pose=stable"])["off"]``.
    """
    import trimesh

    cfg, models, planner = planned("junkshop", frames, overrides)
    models_by_id = {m.obj_id: m for m in models}
    meshes = [trimesh.Trimesh(env.vertices, env.faces, process=False) for env in planner.envs]
    off = total = 0
    for index in range(frames):
        spec = planner.plan(index)
        for p in spec.objects:
            V = np.asarray(models_by_id[p.obj_id].vertices) @ np.asarray(p.R_m2w).T + p.t_m2w
            off += abs(support_gap(meshes[spec.layout], V)) > 1.0
            total += 1
    return {"off": off, "total": total}


def measure(frames: int, overrides: list[str]) -> dict:
    """Settle the first ``frames`` images' arrangements; counts of targets off the support and physics time.

    Example: ``measure(8, ["objects.obj_ids=[1]"])["off"]``.
    """
    from synthgen.blender.scene import BlenderScene
    from synthgen.blender.scene_builders import scene_builder

    cfg, models, planner = planned("clutter", frames, overrides)
    models_by_id = {m.obj_id: m for m in models}
    scene = BlenderScene(cfg, models, threads=2, builder=scene_builder(cfg, planner.blender_setup()))
    views = cfg.scene.views_per_scene
    off = total = redropped = 0
    seconds = []
    for first in range(0, frames, views):
        spec = planner.plan(first)
        t0 = time.perf_counter()
        scene.simulate(spec)
        seconds.append(time.perf_counter() - t0)
        n_views = min(views, frames - first)
        flags = off_support(spec, models_by_id)
        off += n_views * sum(flags)
        total += n_views * len(flags)
        redropped += int(spec.support.drops > 1)
    scene.close()
    return {"off": off, "total": total, "arrangements": len(seconds), "redropped": redropped,
            "seconds": float(np.mean(seconds))}


def main() -> int:
    """Print the off-support fraction of each configuration. Example: ``python bench/bench_support.py --frames 8``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24, help="images per configuration (default 24)")
    ap.add_argument("--configs", default="default,one_model,one_model_views",
                    help="comma-separated: default, one_model, one_model_views, junkshop, junkshop_stable")
    ap.add_argument("--obj-id", type=int, default=1, help="the model of the one-model configurations (default 1)")
    ap.add_argument("overrides", nargs="*", help="recipe overrides key=value for every configuration")
    args = ap.parse_args()
    configs = configurations(args.obj_id)
    for name in args.configs.split(","):
        if name in JUNKSHOP:
            r = measure_junkshop(args.frames, [*JUNKSHOP[name], *args.overrides])
            how = "placed on supports (no physics)"
        else:
            r = measure(args.frames, [*configs[name], *args.overrides])
            how = (f"{r['redropped']} / {r['arrangements']} arrangements re-dropped, "
                   f"physics {r['seconds']:.2f} s/arrangement")
        share = 100.0 * r["off"] / r["total"]
        print(f"{name:16s} off support {r['off']:3d} / {r['total']:3d} targets ({share:4.1f} %), {how}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
