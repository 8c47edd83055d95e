"""Fingerprint of the three trainers on tiny datasets: per-step losses, log rows, eval summaries, weights.

A refactor of ``trainers/`` that keeps behaviour gives the same fingerprint (losses bitwise or within 1e-6).
Training takes a few minutes on a CPU (one thread, fixed seeds, no loader workers).

Usage::

    python bench/trainer_equivalence.py render WORK          # two tiny rendered datasets in WORK (Blender)
    python bench/trainer_equivalence.py run WORK OUT.json [LABEL ...]  # train + eval each trainer (or those)
    python bench/trainer_equivalence.py eval-old WORK CKPT_DIR REF.json   # eval CKPT_DIR/LABEL.last.pt, compare
    python bench/trainer_equivalence.py compare A.json B.json
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

TINY = ["camera.width=160", "camera.height=120", "camera.fx=143.1", "camera.fy=143.4", "camera.cx=81.2",
        "camera.cy=60.3", "views.r_min=330", "views.r_max=450", "views.lookat_jitter_mm=10", "views.margin_px=2",
        "render.samples=8", "render.denoise=false", "progress=false", "labels.n_aspects=16", "labels.views=600",
        "workers=1"]
COMMON = ["workers=0", "threads=1", "progress=false", "seed=3"]
AK_SMALL = ["image_size=64", "backbone.width_mult=0.35", "decoder.channels=[32,16,16,16]", "decoder.aspect_hidden=32",
            "voting.n_hypotheses=64"]
CU_FAST = ["image_size=64", "model.width_mult=0.35", "chapters.ch1.batch_size=4", "chapters.ch2.batch_size=6",
           "chapters.ch3.batch_size=6", "mixed.batch_size=6", "val_max_items=8", "hard.mine_groups=4"]


def render(work: Path) -> None:
    """Render ``WORK/tiny`` (6 images, shards of 4) and ``WORK/groups`` (6 images, pose groups of 3)."""
    for name, extra in (("tiny", ["frames_per_shard=4"]), ("groups", ["pose_groups.size=3", "frames_per_shard=3"])):
        subprocess.run([sys.executable, "-m", "synthgen.cli", "render", "recipe=linemod", f"out={work / name}", *TINY,
                        "num_images=6", *extra], check=True)


def runs(work: Path) -> list[tuple[str, str, list[str], list[str]]]:
    """(label, method, train args, eval args) of every fingerprinted run."""
    tiny, groups = work / "tiny", work / "groups"
    return [
        ("dp_full", "direct_pose", [f"data={tiny}", "epochs=2", "batch_size=4", "image_size=64"], ["iou=false"]),
        ("dp_bbox", "direct_pose", [f"data={tiny}", "epochs=2", "batch_size=4", "image_size=64", "crop=bbox",
                                    "loss.seg_context=96", "detect.size=160"], ["eval.crops=gt_oracle"]),
        ("ak", "aspect_keypoints", [f"data={tiny}", "epochs=2", "batch_size=2", *AK_SMALL], ["eval.crops=gt_oracle"]),
        ("ak_noaspect", "aspect_keypoints", [f"data={tiny}", "epochs=1", "batch_size=4", "aspect=false", *AK_SMALL],
         []),
        ("cu", "curriculum", [f"data={groups}", f"data_ch2={tiny}", *CU_FAST, "chapters.ch1.epochs=1",
                              "chapters.ch2.epochs=1", "chapters.ch3.epochs=1", "eval.crops=gt_oracle"],
         ["eval.crops=detected", f"detector={work / 'runs' / 'ak' / 'checkpoints' / 'last.pt'}"]),
    ]


VOLATILE = ("ms", "seconds", "time", "runtime", "line", "results_csv", "device")


def _clean(value):
    """Drop timings and printed lines (they vary run to run) from a summary."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items() if not any(w in k.split("_") or k == w for w in VOLATILE)}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def weights_digest(path: Path) -> str:
    """sha256 over the checkpoint's network tensors, in key order."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    h = hashlib.sha256()
    for key in sorted(state["model"]):
        h.update(key.encode())
        h.update(state["model"][key].detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def run(work: Path, out_json: Path, only=()) -> None:
    """Train and evaluate the runs of :func:`runs` (``only``: those labels), recording each optimisation step's
    values; the fingerprint of each run is added to ``out_json`` as soon as it is done."""
    import importlib

    import torch

    from synthgen.trainers import loop

    torch.set_num_threads(1)
    steps: list = []
    original = loop.run_training

    def recording(method, settings, say=print):
        inner = method.step

        def step(batch):
            terms = inner(batch)
            steps.append({k: float(v) for k, v in terms.items()})
            return terms

        method.step = step
        return original(method, settings, say)

    loop.run_training = recording
    result = json.loads(out_json.read_text()) if out_json.is_file() else {}
    for label, method, train_args, eval_args in runs(work):
        if only and label not in only:
            continue
        out = work / "runs" / label
        shutil.rmtree(out, ignore_errors=True)
        steps.clear()
        main = importlib.import_module(f"synthgen.trainers.{method}").main
        assert main([*train_args, *COMMON, f"out={out}"]) == 0, label
        with open(out / "log.csv", newline="") as f:
            log = [{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(f)]
        ckpt = out / "checkpoints" / "last.pt"
        ev = work / "runs" / f"{label}_eval"
        shutil.rmtree(ev, ignore_errors=True)
        data = next(a for a in train_args if a.startswith("data="))
        assert main(["eval", data, f"checkpoint={ckpt}", f"out={ev}", *COMMON, *eval_args]) == 0, label
        result[label] = {"steps": list(steps), "log": log, "weights": weights_digest(ckpt),
                         "summary": _clean(json.loads((out / "summary.json").read_text())),
                         "eval_summary": _clean(json.loads((ev / "summary.json").read_text()))}
        out_json.write_text(json.dumps(result, indent=1, sort_keys=True))


def eval_old(work: Path, checkpoints: Path, ref_json: Path) -> int:
    """Evaluate the checkpoints ``checkpoints/LABEL.last.pt`` (written by another version) with this code, as
    :func:`run` does, and compare each summary with ``ref_json``'s ``eval_summary``; 0 when all match."""
    import importlib

    ref, bad = json.loads(ref_json.read_text()), 0
    for label, method, train_args, eval_args in runs(work):
        ckpt = checkpoints / f"{label}.last.pt"
        if label not in ref or not ckpt.is_file():
            continue
        ev = work / "runs" / f"{label}_oldeval"
        shutil.rmtree(ev, ignore_errors=True)
        data = next(a for a in train_args if a.startswith("data="))
        main = importlib.import_module(f"synthgen.trainers.{method}").main
        assert main(["eval", data, f"checkpoint={ckpt}", f"out={ev}", *COMMON, *eval_args]) == 0, label
        diffs: list = []
        got = {k: v for k, v in _clean(json.loads((ev / "summary.json").read_text())).items() if k != "checkpoint"}
        want = {k: v for k, v in ref[label]["eval_summary"].items() if k != "checkpoint"}  # its path differs
        _diff(want, got, label, 1e-6, diffs)
        print(f"{label}: old checkpoint evaluates {'the same' if not diffs else 'differently'}", *diffs[:5], sep="\n  ")
        bad += bool(diffs)
    return bad


def _diff(a, b, where: str, tol: float, out: list) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{where}.{k}: only in {'B' if k not in a else 'A'}")
            else:
                _diff(a[k], b[k], f"{where}.{k}", tol, out)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{where}[{i}]", tol, out)
    elif isinstance(a, float) and isinstance(b, float):
        if abs(a - b) > tol * max(1.0, abs(a)):
            out.append(f"{where}: {a!r} != {b!r}")
    elif a != b:
        out.append(f"{where}: {a!r} != {b!r}")


def compare(a: Path, b: Path, tol: float = 1e-6) -> int:
    """Print every difference beyond ``tol`` (relative) and the bitwise-equal counts; 0 when none."""
    A, B = json.loads(a.read_text()), json.loads(b.read_text())
    diffs: list = []
    _diff(A, B, "", tol, diffs)
    for label in A:
        same = A[label]["steps"] == B.get(label, {}).get("steps")
        print(f"{label}: {len(A[label]['steps'])} steps, losses bitwise {'equal' if same else 'different'}, "
              f"weights {'equal' if A[label]['weights'] == B.get(label, {}).get('weights') else 'different'}")
    print("\n".join(diffs) if diffs else f"no differences beyond {tol}")
    return 1 if diffs else 0


if __name__ == "__main__":
    cmd, *paths = sys.argv[1:]
    if cmd == "render":
        render(Path(paths[0]))
    elif cmd == "eval-old":
        raise SystemExit(eval_old(Path(paths[0]), Path(paths[1]), Path(paths[2])))
    elif cmd == "run":
        run(Path(paths[0]), Path(paths[1]), paths[2:])
    else:
        raise SystemExit(compare(Path(paths[0]), Path(paths[1])))
