"""Evaluation every trainer shares: one GT-box (dataset) loop, one detected-crop loop, one results writer.

A method supplies one estimator, ``estimate(batch) -> [dict, ...]``: for a batch of network inputs (``image``,
``K`` their intrinsics, ``A`` their crop transforms, ``obj_id``, ``seed``) one dict per item with ``R``, ``t``
(None: no pose), optionally ``score`` and anything else to keep. :func:`evaluate_crops` runs it on GT-box
crops or on crops found without GT, then :func:`write_evaluation` scores the records and writes the BOP results
CSV and ``summary.json`` in one schema for every method.

Example: ``summary, _ = write_evaluation(out, "direct_pose", "gt_oracle", "out/lm", "train_pbr", recs, recs, models)``.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import Subset

from synthgen.dataset import bop_io
from synthgen.dataset.bop_io import split_root
from synthgen.pose.metrics import ADD_THRESHOLDS, evaluate_poses, write_bop_results_csv

from .common import progress, write_summary
from .config import loader_workers
from .data import make_loader
from .inference import (CROPS, bop_images, bop_results_name, crops_note, detect_settings, detection_numbers,
                        infer_images, match_estimates, metric_models)

__all__ = ["HEADLINE", "dataset_estimates", "evaluate_crops", "eval_models", "write_evaluation", "summary_line", "one_crop_batch",
           "with_silhouettes", "fmt_number", "sync_device", "frames_of", "validation_numbers", "finite_median",
           "runtime_per_image", "runtime_note", "instance_rows", "write_table", "warm_up", "error_groups"]

# The numbers at the top level of every summary.json (the full ``overall`` block is nested beside them).
HEADLINE = ("median_re_deg", "median_te_mm", "add_s_0.05", "add_s_0.10", "add_s_0.15", "proj_5px", "cm5_deg5",
            "mean_add_s_mm", "mean_time_s")

Estimator = Callable[[dict], list]


def sync_device(device) -> None:
    """Wait for the device's queued work (CUDA only), so that a timer reads the work done.

    Example: ``sync_device(torch.device("cuda")); t0 = time.perf_counter()``.
    """
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def warm_up(model, image_size: int, device) -> None:
    """One forward pass of ``model`` (left in eval mode) on a zero image before any timed one: lazy initialisation and
    cuDNN autotuning stay out of the timed region.

    Example: ``warm_up(net, 128, torch.device("cuda")); recs = dataset_estimates(ds, estimate, 8, device="cuda")``.
    """
    model.eval()
    with torch.no_grad():
        model(torch.zeros(1, 3, image_size, image_size, device=device), torch.zeros(1, dtype=torch.long, device=device))
        sync_device(device)


def dataset_estimates(dataset, estimate: Estimator, batch_size: int, workers: int | None = 0, indices=None,
                      desc: str | None = None, show: bool = False, device=None, seed: int | None = None) -> list[dict]:
    """One record per item of ``dataset`` (``indices``: those only): the estimate and its GT, ready to score.

    Example: ``recs = dataset_estimates(held_ds, estimate, 8, desc="eval", show=True)``.
    """
    record = dataset.record
    sub = dataset if indices is None else Subset(dataset, list(indices))
    loader = make_loader(sub, max(1, int(batch_size)), shuffle=False, num_workers=workers, persistent_workers=False)
    out = []
    for batch in (progress(loader, desc, leave=False) if show and desc else loader):
        batch = {**batch, "seed": batch["index"] if seed is None else torch.full_like(batch["index"], int(seed))}
        sync_device(device)
        t0 = time.perf_counter()
        ests = estimate(batch)
        sync_device(device)
        dt = (time.perf_counter() - t0) / max(len(ests), 1)
        for b, est in enumerate(ests):
            est = dict(est)
            rec = record(int(batch["index"][b]))
            R, t = est.pop("R", None), est.pop("t", None)
            out.append({**est, "scene_id": int(rec["scene_id"]), "im_id": int(rec["im_id"]), "gt_id": int(rec["gt_id"]),
                        "obj_id": int(batch["obj_id"][b]), "index": int(batch["index"][b]), "R_est": R, "t_est": t,
                        "score": float(est.get("score", 1.0)), "R_gt": np.asarray(rec["R"], np.float64),
                        "t_gt": np.asarray(rec["t"], np.float64), "K": rec["K"], "aspect_gt": rec.get("aspect", -1),
                        "time": dt})
    per_image: dict = {}
    for r in out:
        per_image[(r["scene_id"], r["im_id"])] = per_image.get((r["scene_id"], r["im_id"]), 0.0) + r["time"]
    for r in out:
        r["time"] = per_image[(r["scene_id"], r["im_id"])]
    return out


def with_silhouettes(recs: list[dict], dataset, data_root, iou: bool = True) -> tuple[list[dict], dict]:
    """(records with their source image's size, metric models of ``dataset``'s objects with their meshes from
    ``data_root/models`` when ``iou``): :func:`evaluate_poses` then adds the silhouette IoU (thesis Table 3.5),
    on the rendered image.

    Example: ``recs, models = with_silhouettes(recs, held_ds, "out/lm"); write_evaluation(..., recs, models)``.
    """
    from synthgen.models import load_models

    obj_ids = sorted({r["obj_id"] for r in recs})
    meshes = {m.obj_id: m for m in load_models(split_root(data_root)[0] / "models", obj_ids=obj_ids)} if iou and obj_ids else {}
    models = {}
    for o in obj_ids:
        models[o] = dataset.metric_model(o, 1000)
        if o in meshes:
            models[o].update(vertices=np.asarray(meshes[o].vertices, np.float64), faces=np.asarray(meshes[o].faces, np.int64))
    hw: dict = {}
    for r in recs:
        root = dataset.records[r["index"]]["root"]
        if root not in hw:
            cam = bop_io.load_json(bop_io.camera_path(root)) if bop_io.camera_path(root).is_file() else {}
            hw[root] = ((int(cam["height"]), int(cam["width"])) if "width" in cam and "height" in cam else
                        tuple(bop_io.load_rgb(dataset.records[r["index"]]["rgb"]).shape[:2]))
        r["height"], r["width"] = hw[root]
    return recs, models


def one_crop_batch(crop: dict, obj_id: int, seed: int) -> dict:
    """The one-item estimator batch of a detected crop (:func:`trainers.inference.infer_images`' ``crop``).

    Example: ``estimate(one_crop_batch(crop, 1, 0))[0]["R"]``.
    """
    return {"image": crop["image"][None], "K": torch.as_tensor(np.asarray(crop["K"], np.float64))[None],
            "A": torch.as_tensor(np.asarray(crop["A"], np.float64))[None],
            "obj_id": torch.tensor([int(obj_id)]), "seed": torch.tensor([int(seed)])}


def evaluate_crops(cfg, method: str, out, estimate: Estimator, dataset, image_sets, *, crop_size: int, bbox_pad: float,
                   obj_ids, batch_size: int, objects: dict | None = None, model_points: int = 1000,
                   models: Callable | None = None, segment=None, detect_size: int | None = None,
                   crops: str | None = None, extra: dict | None = None, seed: int | None = None, device=None,
                   min_visib_fract: float = 0.0) -> tuple[dict, dict, list, list, list]:
    """The evaluation of every method, on the crops ``crops`` (default ``cfg.eval.crops``): those ``segment`` finds
    without GT in ``image_sets`` ``[(root, split, frames), ...]`` (``detected``; ``cfg.detect``, in ``eval`` mode
    ``eval.targets``; ``detect_size``: the side of ``detect.size=0``, the head's method's, said in the summary as
    ``detect_size``), else the GT-box crops of ``dataset`` (:func:`dataset_estimates`; one image row per frame, without
    detection time). The metric models are ``models(records) -> (records, models)``, by default :func:`eval_models` of
    ``objects`` (a checkpoint's) completed from ``dataset``. :func:`write_evaluation` then writes ``out``, naming the first
    image set's root and split, its ``seconds`` included. Returns ``(summary, evaluation, estimates, records, images)``.

    Example: ``summary, *_ = evaluate_crops(cfg, "curriculum", "runs/c", est, held, [("out/lm", "train_pbr", None)],
    crop_size=128, bbox_pad=1.3, obj_ids=[1], batch_size=32, objects=state["objects"])``.
    """
    t0 = time.perf_counter()
    crops, workers, show = crops or str(cfg.eval.crops), loader_workers(cfg), bool(cfg.progress)
    if crops != "detected":
        records = estimates = dataset_estimates(dataset, estimate, batch_size, workers, desc="eval", show=show,
                                                device=device, seed=seed)
        images = [{"scene_id": s, "im_id": i, "seg_ms": 0.0}
                  for s, i in dict.fromkeys((r["scene_id"], r["im_id"]) for r in records)]
    else:
        def one(crop, obj_id, seed):
            est = dict(estimate(one_crop_batch(crop, obj_id, seed))[0])
            est.setdefault("score", float(crop["score"]))
            return est

        targets = (str(cfg.eval.get("targets", "")) or None) if cfg.mode == "eval" else None
        detect = cfg.detect if detect_size is None else detect_settings(cfg.detect, detect_size)
        if detect_size is not None:
            extra = {**(extra or {}), "detect_size": detect.size}
        estimates, records, images = [], [], []
        for root, split, frames in image_sets:
            ims = bop_images(root, split, targets=targets, frames=frames, obj_ids=obj_ids, min_visib_fract=min_visib_fract)
            res = infer_images(ims, segment, one, int(crop_size), float(bbox_pad), detect, show_progress=show)
            estimates += res["estimates"]
            records += match_estimates(ims, res["estimates"])
            images += res["images"]
    entry = None if crops == "detected" else lambda o: dataset.metric_model(o, model_points)
    records, metric = models(records) if models is not None else (records, eval_models(records, objects, entry))
    summary, ev = write_evaluation(out, method, crops, image_sets[0][0], image_sets[0][1], estimates, records, metric,
                                   {**(extra or {}), "seconds": time.perf_counter() - t0})
    return summary, ev, estimates, records, images


def eval_models(recs: list[dict], objects: dict | None, entry: Callable[[int], dict] | None = None) -> dict:
    """The metric models of ``recs``' objects: a checkpoint's ``objects`` (:func:`trainers.inference.metric_models`),
    completed with ``entry(obj_id)`` (e.g. a dataset's ``metric_model``) for the objects they lack.

    Example: ``models = eval_models(recs, state.get("objects"), lambda o: ds.metric_model(o, 1000))``.
    """
    models = metric_models(objects) if objects else {}
    missing = sorted({r["obj_id"] for r in recs} - set(models)) if entry is not None else []
    return {**models, **{o: entry(o) for o in missing}}


def write_evaluation(out, method: str, crops: str, root, split: str, estimates: list, records: list, models: dict,
                     extra: dict | None = None) -> tuple[dict, dict]:
    """Score ``records``, write the BOP results CSV and ``out/summary.json``; returns ``(summary, evaluation)``.

    Example: ``summary, ev = write_evaluation("runs/dp", "direct_pose", "full", "out/lm", "train_pbr", recs, recs, models)``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ev = (evaluate_poses(records, models) if records else
          {"overall": {"n": 0}, "object_average": {}, "per_object": {}, "per_record": []})
    ov = ev["overall"]
    csv_path = write_bop_results_csv(out / bop_results_name(method.replace("_", ""), root, split, crops), estimates)
    summary = {"method": method, "crops": crops, "split": split, "n": len(records),
               "n_detected": int(sum(r.get("R_est") is not None for r in records)), "n_estimates": len(estimates),
               **{k: ov.get(k, float("nan")) for k in HEADLINE}}
    summary.update(detection_numbers(records))
    if "iou_counts" in ov:
        n_iou = max(1, int(ov["iou_n"]))
        summary.update(median_iou=ov["median_iou"], iou_n=int(ov["iou_n"]), iou_counts=dict(ov["iou_counts"]),
                       iou_fractions={k: v / n_iou for k, v in ov["iou_counts"].items()})
    summary.update(overall=ov, object_average=ev["object_average"],
                   per_object={str(k): v for k, v in ev["per_object"].items()}, results_csv=str(csv_path),
                   **(extra or {}))
    summary["line"] = summary_line(summary)
    write_summary(out / "summary.json", summary)
    return summary, ev


def fmt_number(x, fmt: str = "{:.3f}") -> str:
    """``x`` formatted, or ``n/a`` for None / NaN. Example: ``fmt_number(0.5)  # '0.500'``."""
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def summary_line(summary: dict) -> str:
    """The one-line result of a summary, naming the crops (``crops`` ``full``: whole images, no crops).

    Example: ``direct_pose (detected crops): 812 instances (809 found), 809 estimates, median re 12.3 deg, ...``.
    """
    crops = summary["crops"]
    head = f"{summary['method']} ({crops_note(crops)})" if crops in CROPS else summary["method"]
    adds = " / ".join(fmt_number(summary.get(f"add_s_{th:.2f}")) for th in ADD_THRESHOLDS)
    line = (f"{head}: {summary['n']} instances ({summary['n_detected']} found), {summary['n_estimates']} estimates, "
            f"median re {fmt_number(summary['median_re_deg'], '{:.1f}')} deg, te {fmt_number(summary['median_te_mm'], '{:.1f}')} mm, "
            f"ADD(-S)@0.05/0.10/0.15 {adds}, proj5px {fmt_number(summary['proj_5px'])}")
    if "iou_fractions" in summary:
        line += f", IoU>0.7 {summary['iou_fractions']['>0.7']:.2f}"
    if "box_iou_0.7" in summary:
        line += f", boxes IoU>0.7 {summary['box_iou_0.7']:.2f}"
    return line


def frames_of(records) -> dict[int, list[int]]:
    """``{scene_id: [im_id, ...]}`` (sorted, unique) of annotation records: the frames a dataset selected.

    Example: ``frames_of([{"scene_id": 0, "im_id": 3}, {"scene_id": 0, "im_id": 1}])  # {0: [1, 3]}``.
    """
    out: dict = {}
    for r in records:
        out.setdefault(int(r["scene_id"]), set()).add(int(r["im_id"]))
    return {k: sorted(v) for k, v in out.items()}


def validation_numbers(dataset, estimate: Estimator, batch_size: int, workers: int | None = 0, *, keys, indices=None,
                       device=None, seed: int | None = None, models: dict | None = None) -> dict:
    """``{"val_KEY": value}`` of :func:`evaluate_poses`' overall ``keys`` for ``estimate`` on ``dataset`` (``indices``:
    those items only): the validation columns of a ``log.csv`` row. ``models`` caches ``dataset.metric_model``'s.

    Example: ``validation_numbers(held_ds, estimate, 8, keys=("median_te_mm",))  # {"val_median_te_mm": 8.8}``.
    """
    recs = dataset_estimates(dataset, estimate, batch_size, workers, indices=indices, device=device, seed=seed)
    models = {} if models is None else models
    for o in sorted({r["obj_id"] for r in recs} - set(models)):
        models[o] = dataset.metric_model(o, 1000)
    overall = evaluate_poses(recs, models)["overall"]
    return {f"val_{k}": overall[k] for k in keys}


def finite_median(values) -> float | None:
    """The median of the finite values (None when there is none). Example: ``finite_median([1, 3, inf])  # 2.0``."""
    vals = np.array(list(values), float)
    vals = vals[np.isfinite(vals)]
    return float(np.median(vals)) if len(vals) else None


RUNTIME_STAGES = ("detect", "network", "voting", "pnp")


def error_groups(rows: list[dict], diameters: dict, groups: dict[str, list[bool]]) -> dict:
    """Errors of the rows each group selects: ``{name: {n, median_re_deg, median_te_mm, add_s_0.10}}`` over
    ``rows`` (dicts with ``obj_id``, ``re_deg``, ``te_mm``, ``add_s_mm``) and ``groups`` (``{name: one bool per
    row}``); ``add_s_0.10`` is None where ``diameters`` (``{obj_id: mm}``) lacks an object of the group.

    Example: ``error_groups(rows, {3: 325.0}, {"near": [r["te_mm"] < 50 for r in rows]})["near"]["n"]``.
    """
    out = {}
    for name, chosen in groups.items():
        sel = [r for r, keep in zip(rows, chosen) if keep]
        known = [r for r in sel if int(r["obj_id"]) in diameters]
        add = (float(np.mean([r["add_s_mm"] < 0.1 * diameters[int(r["obj_id"])] for r in known]))
               if known and len(known) == len(sel) else None)
        out[name] = {"n": len(sel), "median_re_deg": finite_median(r["re_deg"] for r in sel),
                     "median_te_mm": finite_median(r["te_mm"] for r in sel), "add_s_0.10": add}
    return out


def runtime_per_image(estimates: list, images: list) -> dict:
    """Mean per-image ms of the detection pass (``images``' ``seg_ms``) and of the estimates' ``network_ms``,
    ``voting_ms`` and ``pnp_ms``, and their ``total`` (all None without an image).

    Example: ``runtime_per_image(estimates, images)["total"]  # 1015.8``.
    """
    runtime = dict.fromkeys(RUNTIME_STAGES + ("total",))
    if images:
        per = {(i["scene_id"], i["im_id"]): {"detect": i["seg_ms"], "network": 0.0, "voting": 0.0, "pnp": 0.0}
               for i in images}
        for e in estimates:
            p = per[(e["scene_id"], e["im_id"])]
            for k in RUNTIME_STAGES[1:]:
                p[k] += float(e.get(f"{k}_ms", 0.0))
        for k in RUNTIME_STAGES:
            runtime[k] = float(np.mean([p[k] for p in per.values()]))
        runtime["total"] = sum(runtime[k] for k in RUNTIME_STAGES)
    return runtime


def runtime_note(runtime: dict, device) -> str:
    """:func:`runtime_per_image`'s numbers in words, for a summary line.

    Example: ``runtime_note(runtime, "cpu")  # 'runtime detect 25.1 / network 26.4 / voting 170.0 / PnP 62.3 ms per image (cpu)'``.
    """
    ms = {k: fmt_number(runtime[k], "{:.1f}") for k in RUNTIME_STAGES}
    return (f"runtime detect {ms['detect']} / network {ms['network']} / voting {ms['voting']} / PnP {ms['pnp']} ms "
            f"per image ({device})")


def instance_rows(records: list, per_record: list, crops: str, fields) -> list[dict]:
    """One table row per GT target instance of ``records`` (:func:`write_evaluation`'s, ``per_record`` their errors):
    the ``fields`` a record has (one it lacks: 0, or -1 for ``aspect_pred`` / ``aspect_gt``), with ``crops``,
    ``detected`` (0: a missed detection, its errors infinite), ``add_s_mm``, ``proj_px``, ``re_deg`` and ``te_mm``.

    Example: ``write_table(out / "eval_instances.csv", FIELDS, instance_rows(recs, ev["per_record"], "detected", FIELDS))``.
    """
    rows = []
    for r, err in zip(records, per_record):
        row = {k: r.get(k, -1 if k in ("aspect_pred", "aspect_gt") else 0) for k in fields}
        row.update(crops=crops, detected=int(r["R_est"] is not None), add_s_mm=err["add_s"], proj_px=err["proj"],
                   re_deg=err["re"], te_mm=err["te"])
        rows.append(row)
    return rows


def write_table(path, fields, rows: list[dict]) -> Path:
    """Write ``rows`` as a CSV with the columns ``fields``; returns the path.

    Example: ``write_table("runs/ak/eval_instances.csv", ("scene_id", "im_id"), rows)``.
    """
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fields)
        w.writeheader()
        w.writerows(rows)
    return Path(path)
