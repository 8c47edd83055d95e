"""Learning benchmark: do networks trained on synthgen data estimate poses on images they never saw?

    python bench/bench_learning.py [--data DIR] [--runs DIR] [--methods direct_pose,aspect_keypoints,curriculum]
        [--seeds 0,1,2] [--transfer NAME,...] [--docs docs/learning]

1. Renders (once; a re-run finds the complete shards and skips them) one fixed dataset: builtin
   object 3 alone, LINEMOD camera and distances, elevation 20-70 deg, in-plane roll <= 15 deg,
   1200 images in 6 shards of 200. The last shard (200 images) is held out; the trainers train on
   the other 1000 (``common.split_frames``: no pose group straddles the split).
2. Scores the constant-prediction baseline on the held-out images: the chordal mean rotation and
   the mean translation of the training poses, predicted for every image.
3. Trains each method with its CPU preset (``PRESETS``: random init, narrow networks, 96-128 px
   crops, a fixed number of epochs; the wall time is reported), keeping every epoch's checkpoint.
4. Evaluates with detector-free inference (``eval.crops=detected``: each method's own segmentation
   head finds the crop; curriculum's is direct_pose's, ``DETECTOR``) the final network on the held-out shard **and** on training shard 0, and a few
   intermediate checkpoints on the held-out shard for the learning curve. Every number also gets the
   BOP19 score (:func:`synthgen.pose.bop19.evaluate_bop19`: AR over VSD, MSSD, MSPD).
5. Writes ``DOCS/README.md`` (a summary table of mean and standard deviation over the seeds, the table of
   every run, commands, the machine in words), ``DOCS/METHOD.png`` (training loss and held-out metrics
   against epochs, one line per seed) and ``DOCS/results.json`` (``METHOD -> seed -> run``).

``--transfer lm1-wide,lm7-wide,lm3-600`` runs the same presets, unchanged, on data they were not tuned on instead
(``TRANSFER``: two other builtin objects with a wider pose range, rendered once into ``DATA/../NAME``, and the
benchmark dataset with 600 training images; runs ``RUNS/NAME/METHOD-seedS``): held-out numbers only, beside each
dataset's constant prediction and the method's AR on the benchmark object, in the README's own table.

``--seeds`` trains and scores every method once per seed (runs ``RUNS/METHOD-seedS``). ``--methods``
runs a subset (curriculum's detector is direct_pose's final checkpoint of the same seed, so that one
must have run first); the README is written from every ``results.json`` entry present, so benches of
other methods or seeds may run beside each other (with ``--threads 1``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from synthgen.dataset import bop_io  # noqa: E402
from synthgen.pose.bop19 import evaluate_bop19  # noqa: E402
from synthgen.dataset.bop_reader import read_shard  # noqa: E402
from synthgen.pose.metrics import evaluate_poses, mean_pose, metric_model, metric_points, write_bop_results_csv  # noqa: E402
from synthgen.models import load_models  # noqa: E402

DATASET = ["recipe=linemod", "num_images=1200", "frames_per_shard=200", "objects.obj_ids=[3]",
           "views.elevation_min=20", "views.elevation_max=70", "views.inplane_rot_max=15", "seed=0"]
# Datasets the presets were not tuned on (--transfer): other objects than object 3 (the driller, 302 mm) in other
# shapes and sizes, with a wider pose range and their own seeds, the same size and split as DATASET; and DATASET
# itself with fewer training images (a subset of its shards, the same held-out shard).
_WIDE = ["views.elevation_min=10", "views.elevation_max=80", "views.inplane_rot_max=30"]
_SIZE = ["recipe=linemod", "num_images=1200", "frames_per_shard=200"]
TRANSFER = {
    "lm1-wide": {"render": [*_SIZE, "objects.obj_ids=[1]", *_WIDE, "seed=1"],
                 "about": "object 1 (duck, 134 mm, rounded), wider pose range"},
    "lm7-wide": {"render": [*_SIZE, "objects.obj_ids=[7]", *_WIDE, "seed=7"],
                 "about": "object 7 (glue bottle, 186 mm, slender, symmetric under 180 deg about z), wider pose range"},
    "lm3-600": {"subset": [0, 1, 2],
                "about": "the benchmark dataset with 600 of its 1000 training images (shards 0-2)"},
}
HELD_OUT_SHARD = 5
TRAIN_EVAL_SHARD = 0
CURVE_POINTS = 6
THREADS = 2  # torch threads of every trainer run; --threads
CACHE = Path(os.environ.get("SYNTHGEN_CACHE", Path.home() / ".cache" / "synthgen")) / "bench_learning"

# aspect_keypoints' detection pass letterboxes the 640x480 image to 320 px: the object then has about the size
# its segmentation head saw in its 96 px training crops (at the default, the crop size, it is 3-4x smaller).
DETECT = "detect.size=320"
# direct_pose's lighter segmentation head is also trained on whole images letterboxed to 256 px
# (loss.seg_context). Trained on crops only it found a box with IoU > 0.7 for 41 % of the held-out
# objects at best (at 640 px; 26 % at 448, 10 % at 320, 1 % at 224). It detects at 512 px, the best of
# 256 / 512 / 640 on training shard 0 (median translation error 37.8 / 30.6 / 31.3 mm): its translation
# reads depth from the crop's zoom, and a 256 px pass quantises the box to 2.5 source pixels.
# Curriculum (ch. 5) finds its crops with that head too, at the same size. On training shard 0 it gave
# 9.4 deg and 38.5 mm (9.8 / 10.1 deg at 320 / 640 px), aspect_keypoints' head at 320 px 78.4 deg and
# 496 mm (that preset's 12 epochs leave the head weak on whole images; issue 10 allows either detector).
DETECTOR = "direct_pose"
DETECTOR_SIZE = "detect.size=512"
# CPU presets: what fits about 20 minutes of 2 cores per method (see docs/learning/README.md).
# Every preset's budget is its epochs of at least 60 steps (min_steps_per_epoch): on the 1000 training images one
# pass makes 62-63 steps, so nothing changes there, and a smaller training set is passed over again instead of
# getting fewer steps.
COMMON = ["progress=false", "keep_checkpoints=1000", "resume=true", "min_steps_per_epoch=60"]
PRESETS = {
    # GT-box crops for training (SITE translation, allocentric rotation), its own seg head finds the crops at eval;
    # a narrow network (0.5 s per step of 16 at 96 px on one thread) gets 1500 steps; no quaternion regulariser
    # (tests/test_learning.py: it slows the rotation down in short budgets).
    "direct_pose": ["crop=bbox", "image_size=96", "epochs=24", "batch_size=16", "workers=1", "optim.lr=1e-3",
                    "optim.lr_step=10", "loss.regularizer=none", "model.stem=[16,32,64]", "model.growth=16",
                    "model.fc=256", "loss.seg_context=256", DETECTOR_SIZE],
    # 36 epochs, past the 20 minutes: at 12 (and 24) epochs its segmentation head does not yet find the
    # object in the whole image (held-out 91.8 deg / 80.7 deg with detected crops, 34.9 deg with GT boxes at 12).
    # Its head also learns on 96 px windows of the 320 px detection letterbox, 6 per batch (loss.seg_context):
    # trained on crops alone it found the object (IoU > 0.7) for 1-74 % of held-out objects, by seed.
    # Its heads sit on the stride-2 block (decoder.head_stride=2): about half the step of the full-resolution
    # decoder, and over three seeds at least as good per step. It votes the centre and the silhouette-ray points
    # only (keypoint_order=silhouette): the SIFT points' fields are the least precise (docs/learning/NOTES.md).
    "aspect_keypoints": ["epochs=36", "image_size=96", "batch_size=16", "batch_double_at=[]", "workers=1",
                         "backbone.width_mult=0.35", "backbone.output_stride=16", "decoder.head_stride=2",
                         "keypoint_order=silhouette", "loss.seg_context=320", "loss.seg_context_window=96",
                         "loss.seg_context_samples=6", DETECT],
    "curriculum": ["workers=1", "image_size=96", "model.width_mult=0.35", "chapters.ch1.epochs=8",
                   "chapters.ch2.epochs=8", "chapters.ch3.epochs=6", "hard.mine_groups=0", DETECTOR_SIZE],
}
TARGETS = {  # the held-out targets each preset is meant to reach, as (metric, comparison, value)
    "direct_pose": [("median_re_deg", "<=", 20.0), ("median_te_mm", "<=", 30.0)],
    "aspect_keypoints": [("add_s_0.10", ">=", 0.30)],
    "curriculum": [("median_re_deg", "<=", 15.0), ("proj_5px", ">=", 0.50)],
}


def run(argv: list[str], log_path: Path) -> float:
    """Run a command with its output appended to ``log_path``; returns the wall seconds (raises on failure)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log_path, "a") as log:
        log.write("$ " + " ".join(argv) + "\n")
        log.flush()
        proc = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    if proc.returncode != 0:
        raise SystemExit(f"bench_learning: {' '.join(argv[:4])} ... failed (exit {proc.returncode}); see {log_path}")
    return time.perf_counter() - t0


def trainer(method: str, *args: str) -> list[str]:
    """The command line of a trainer: ``python -m synthgen.trainers.METHOD args``."""
    return [sys.executable, "-m", f"synthgen.trainers.{method}", *args]


def render(data: Path, log_path: Path, dataset: list[str] = DATASET) -> None:
    """Render ``dataset`` (recipe arguments; default the benchmark's) into ``data`` (complete shards are kept, so a
    second call is cheap)."""
    run([sys.executable, "-m", "synthgen.cli", "render", *dataset, f"out={data}", "workers=2", "progress=false"],
        log_path)


def shard_subset(data: Path, dest: Path, shards: list[int]) -> None:
    """Make ``dest`` the dataset ``data`` with only ``shards`` (links to its files and shard folders, ids kept, so the
    last one is the held-out one)."""
    dest.mkdir(parents=True, exist_ok=True)
    for entry in data.iterdir():
        if entry.name != "train_pbr" and not (dest / entry.name).exists():
            (dest / entry.name).symlink_to(entry.resolve())
    for sid in shards:
        link = bop_io.shard_dir(dest, "train_pbr", sid)
        if not link.exists():
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(bop_io.shard_dir(data, "train_pbr", sid).resolve())


def gt_records(data: Path, shards: list[int]) -> list[dict]:
    """GT instances of ``shards``: ``[{scene_id, im_id, obj_id, R_gt, t_gt, K}]``."""
    frames = [f for sid in shards for f in read_shard(bop_io.shard_dir(data, "train_pbr", sid))]
    return [{"scene_id": f.scene_id, "im_id": f.im_id, "obj_id": g.obj_id, "R_gt": g.R, "t_gt": g.t, "K": f.K}
            for f in frames for g in f.instances()]


def metric_models(data: Path) -> dict:
    """``evaluate_poses`` models of the dataset's objects: the trainers' 1000 metric points (the same
    :func:`synthgen.pose.metrics.metric_points` their checkpoints store) and models_info's symmetries."""
    return {m.obj_id: metric_model(metric_points(m.vertices, m.faces, 1000, seed=m.obj_id), m.info)
            for m in load_models(data / "models")}


def constant_baseline(data: Path, out: Path) -> dict:
    """Score the constant prediction (mean training pose) on the held-out shard; writes its results CSV."""
    train = gt_records(data, [s for s in bop_io.shard_ids(data / "train_pbr") if s != HELD_OUT_SHARD])
    R, t = mean_pose([r["R_gt"] for r in train], [r["t_gt"] for r in train])
    held = [dict(r, R_est=R, t_est=t, score=1.0) for r in gt_records(data, [HELD_OUT_SHARD])]
    out.mkdir(parents=True, exist_ok=True)
    csv_path = write_bop_results_csv(out / f"constant_{data.name}-train_pbr.csv", held)
    return score(data, evaluate_poses(held, metric_models(data))["overall"], csv_path, HELD_OUT_SHARD)


def score(data: Path, overall: dict, csv_path: Path, shard: int) -> dict:
    """The benchmark's numbers of one evaluation: pose metrics plus the BOP19 ARs of its results CSV."""
    keys = ("n", "median_re_deg", "median_te_mm", "add_s_0.05", "add_s_0.10", "add_s_0.15", "proj_5px", "cm5_deg5")
    row = {k: overall.get(k) for k in keys}
    row.update(evaluate_bop19(data, "train_pbr", csv_path, scenes=[shard]))
    return row


def read_eval(out: Path) -> tuple[dict, Path, dict]:
    """(overall metrics, results CSV, whole summary) of a trainer's eval folder (``summary.json``)."""
    path = out / "summary.json"
    if not path.is_file():
        raise SystemExit(f"bench_learning: no summary in {out}")
    summary = json.loads(path.read_text())
    return summary.get("overall", summary), Path(summary["results_csv"]), summary


# The sections of a trainer's config that its evaluation reads: a run's settings of these reach its eval commands.
TEST_TIME = ("detect.", "voting.", "pnp.")


def eval_settings(method: str, extra: list[str] = ()) -> list[str]:
    """The test-time settings (:data:`TEST_TIME`) of ``method``'s preset and then of ``extra`` (``--extra``): its
    evaluations find their crops and poses as its training's final evaluation does."""
    return [a for a in [*PRESETS[method], *extra] if a.startswith(TEST_TIME)]


def eval_argv(method: str, data: Path, ckpt: Path, out: Path, shard: int, detector: Path | None,
              extra: list[str] = ()) -> list[str]:
    """The eval command of ``method`` for one shard of the benchmark dataset, detector-free."""
    argv = ["eval", f"data={data}", f"checkpoint={ckpt}", f"out={out}", f"eval.shards=[{shard}]",
            f"threads={THREADS}", "progress=false"]
    argv += ["eval.crops=detected", *eval_settings(method, extra)]
    if method == "curriculum":
        argv.append(f"detector={detector}")
    return trainer(method, *argv)


def evaluate(method: str, data: Path, ckpt: Path, out: Path, shard: int, detector: Path | None, log: Path,
             extra: list[str] = ()) -> dict:
    """Evaluate one checkpoint on one shard (``extra``: the run's own settings, see :func:`eval_settings`); returns
    :func:`score`'s row plus the method's extra numbers."""
    seconds = run(eval_argv(method, data, ckpt, out, shard, detector, extra), log)
    overall, csv_path, summary = read_eval(out)
    row = score(data, overall, csv_path, shard)
    row.update(crops=summary.get("crops") or f"whole image (crop={summary.get('crop', 'full')})", eval_seconds=seconds)
    row.update({k: summary[k] for k in ("box_iou_median", "box_iou_0.7") if k in summary})
    if "aspect_accuracy" in summary:
        row["aspect_accuracy"] = summary["aspect_accuracy"]
    return row


def train_argv(method: str, data: Path, run_dir: Path, seed: int, extra: list[str]) -> list[str]:
    """The training command of ``method`` with its CPU preset (``extra``, e.g. ``threads=1``, appended last)."""
    return trainer(method, f"data={data}", f"out={run_dir}", f"seed={seed}", *COMMON, *PRESETS[method], *extra)


def checkpoint_epochs(run_dir: Path) -> list[int]:
    """Epochs with a kept checkpoint in ``run_dir/checkpoints``."""
    return sorted(int(p.stem.split("_")[1]) for p in (run_dir / "checkpoints").glob("epoch_*.pt"))


def curve_epochs(epochs: list[int], points: int = CURVE_POINTS) -> list[int]:
    """About ``points`` epochs spread over ``epochs``, the last one included."""
    if len(epochs) <= points:
        return epochs
    pick = np.unique(np.round(np.linspace(0, len(epochs) - 1, points)).astype(int))
    return [epochs[i] for i in pick]


def bench_method(method: str, data: Path, runs: Path, seed: int, detector: Path | None, extra: list[str],
                 full: bool = True) -> dict:
    """Train ``method``, evaluate it on held-out images and (``full``) on training images and its learning curve."""
    run_dir = runs / f"{method}-seed{seed}"
    log = run_dir / "bench.log"
    t_train = run(train_argv(method, data, run_dir, seed, extra), log)
    last = run_dir / "checkpoints" / "last.pt"
    result = {"method": method, "seed": seed, "train_seconds": t_train,
              "preset": shown_args(PRESETS[method] + extra, seed),
              "held_out": evaluate(method, data, last, run_dir / "eval_held", HELD_OUT_SHARD, detector, log, extra)}
    if not full:
        return {**result, "log": read_log(run_dir / "log.csv")}
    result["train_images"] = evaluate(method, data, last, run_dir / "eval_train", TRAIN_EVAL_SHARD, detector, log,
                                      extra)
    curve = []
    for epoch in curve_epochs(checkpoint_epochs(run_dir)):
        ckpt = run_dir / "checkpoints" / f"epoch_{epoch:04d}.pt"
        curve.append({"epoch": epoch, **evaluate(method, data, ckpt, run_dir / f"eval_epoch{epoch}", HELD_OUT_SHARD,
                                                  detector, log, extra)})
    result["curve"] = curve
    result["log"] = read_log(run_dir / "log.csv")
    return result


def train_minutes(log: list[dict]) -> float:
    """Training time of a run from its per-epoch log rows (a resumed run keeps the time of its first part)."""
    return sum(float(e.get("seconds", 0.0)) for e in log) / 60.0


def read_log(path: Path) -> list[dict]:
    """The trainer's per-epoch CSV as rows of floats (empty cells dropped)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [{k: _number(v) for k, v in r.items() if v not in ("", None)} for r in rows]


def _number(v: str):
    try:
        return float(v)
    except ValueError:
        return v


def method_runs(results: dict, method: str) -> list[dict]:
    """The runs of ``method`` in ``results``, by seed (``METHOD -> seed -> run``; one flat run is seed ``run['seed']``)."""
    entry = results.get(method) or {}
    if "method" in entry:
        entry = {str(entry["seed"]): entry}
    return [entry[k] for k in sorted(entry, key=int)]


def plot(runs: list[dict], baseline: dict, path: Path) -> None:
    """Training loss and held-out metrics against epochs, one line style per seed, the constant baseline dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    styles = ("-o", "--s", ":^", "-.v")
    for i, result in enumerate(runs):
        style, first = styles[i % len(styles)], i == 0
        log = result["log"]
        axes[0].plot([r["epoch"] for r in log], [r["loss"] for r in log], style, ms=3, color="C0",
                     label=f"seed {result['seed']}")
        ep = [c["epoch"] for c in result["curve"]]
        for j, (key, label) in enumerate((("median_re_deg", "median rotation error (deg)"),
                                          ("median_te_mm", "median translation error (mm)"))):
            axes[1].plot(ep, [c[key] for c in result["curve"]], style, ms=4, color=f"C{j}", label=label if first else None)
        for j, (key, label) in enumerate((("add_s_0.10", "ADD(-S)@0.1d"), ("proj_5px", "2D proj < 5 px"), ("ar", "BOP19 AR"))):
            axes[2].plot(ep, [c[key] for c in result["curve"]], style, ms=4, color=f"C{j + 2}", label=label if first else None)
    for j, key in enumerate(("median_re_deg", "median_te_mm")):
        axes[1].axhline(baseline[key], ls="--", lw=1, color=f"C{j}")
    axes[0].set(title="training loss", xlabel="epoch", yscale="log")
    axes[0].legend(fontsize=7)
    axes[1].set(title="held-out errors (dashed: constant prediction)", xlabel="epoch", yscale="log")
    axes[1].legend(fontsize=7)
    axes[2].set(title="held-out accuracy", xlabel="epoch", ylim=(0, 1))
    axes[2].legend(fontsize=7)
    seeds = ", ".join(str(r["seed"]) for r in runs)
    fig.suptitle(f"{runs[0]['method']} (seeds {seeds}, crops: {runs[0]['held_out']['crops']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def target_met(method: str, row: dict) -> str:
    """``met``/``missed`` per held-out target of ``method`` (``TARGETS``) on a held-out row."""
    verdicts = []
    for key, op, value in TARGETS[method]:
        ok = row[key] <= value if op == "<=" else row[key] >= value
        verdicts.append(f"{key} {op} {value:g}: {'met' if ok else 'missed'}")
    return "; ".join(verdicts)


def machine() -> str:
    """The machine the benchmark runs on, in words (saved in ``results.json`` beside the numbers)."""
    return (f"a {os.cpu_count()}-core {platform.machine()} machine, CPU only (torch CPU), "
            f"Python {platform.python_version()}")


def shown_args(args: list[str], seed: int) -> list[str]:
    """``args`` as the page shows them: the detector checkpoint as a path under the ``--runs`` folder."""
    return [f"detector=RUNS/{DETECTOR}-seed{seed}/checkpoints/last.pt" if a.startswith("detector=") else a
            for a in args]


def _cell(v, key: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.1f}" if key.endswith(("_deg", "_mm", "_min")) or abs(v) >= 10 else f"{v:.3f}"
    return str(v)


TABLE_KEYS = ("median_re_deg", "median_te_mm", "add_s_0.10", "proj_5px", "cm5_deg5", "ar", "ar_vsd", "ar_mssd", "ar_mspd")


SUMMARY_KEYS = ("add_s_0.10", "median_re_deg", "median_te_mm", "ar")


def _spread(values: list[float], key: str = "") -> str:
    """``mean ± std`` (population std over the seeds) of ``values``, or the one value."""
    if len(values) == 1:
        return _cell(float(values[0]), key)
    return f"{_cell(float(np.mean(values)), key)} ± {_cell(float(np.std(values)), key)}"


def _table_start(labels: list[str], keys: tuple, constant: dict, constant_labels: list[str]) -> list[str]:
    """A markdown table's header, rule and constant-prediction row (``constant_labels`` fill the label columns)."""
    row = ["constant prediction", *constant_labels, *(_cell(constant.get(k), k) for k in keys)]
    return ["| " + " | ".join([*labels, *keys]) + " |", "|" + "---|" * (len(labels) + len(keys)),
            "| " + " | ".join(row) + " |"]


def summary_table(results: dict) -> str:
    """Held-out, detected crops: each method as mean ± std over its seeds, beside the constant prediction."""
    lines = _table_start(["method", "seeds", "training min"], SUMMARY_KEYS, results["constant"], ["-", "-"])
    for method in PRESETS:
        runs = method_runs(results, method)
        if not runs:
            continue
        cells = [_spread([r["held_out"][k] for r in runs], k) for k in SUMMARY_KEYS]
        minutes = _spread([train_minutes(r["log"]) for r in runs], "train_min")
        lines.append(f"| {method} | {', '.join(str(r['seed']) for r in runs)} | {minutes} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


TRANSFER_KEYS = ("add_s_0.10", "median_re_deg", "median_te_mm", "ar", "box_iou_0.7")


def transfer_table(results: dict) -> str:
    """Held-out, detected crops, on the objects of ``results["transfer"]``: each method and seed beside the dataset's
    constant prediction, with its AR on the benchmark object (same seed) and the difference."""
    lines = ["| dataset | method | seed | training min | steps | " + " | ".join(TRANSFER_KEYS)
             + " | AR on object 3 | AR change |", "|" + "---|" * (len(TRANSFER_KEYS) + 7)]
    found = results.get("transfer") or {}
    for name in sorted(found, key=lambda n: list(TRANSFER).index(n) if n in TRANSFER else len(TRANSFER)):
        entry = found[name]
        lines.append(f"| {name} | constant prediction | - | - | - | "
                     + " | ".join(_cell(entry["constant"].get(k), k) for k in TRANSFER_KEYS) + " | - | - |")
        for method in PRESETS:
            for r in method_runs(entry, method):
                bench = {b["seed"]: b["held_out"]["ar"] for b in method_runs(results, method)}.get(r["seed"])
                change = "-" if bench is None else f"{r['held_out']['ar'] - bench:+.3f}"
                steps = int(sum(e.get("steps", 0) for e in r["log"]))
                lines.append(f"| {name} | {method} | {r['seed']} | {train_minutes(r['log']):.1f} | {steps} | "
                             + " | ".join(_cell(r["held_out"].get(k), k) for k in TRANSFER_KEYS)
                             + f" | {_cell(bench)} | {change} |")
    return "\n".join(lines)


def transfer_section(results: dict) -> list[str]:
    """README lines on the objects the presets were not tuned on (none when the bench has not run them)."""
    if not results.get("transfer"):
        return []
    sets = [f"- `{name}`: {TRANSFER[name]['about']}"
            + (f": `synthgen render {' '.join(TRANSFER[name]['render'])}`" if "render" in TRANSFER[name] else ".")
            for name in TRANSFER if name in results["transfer"]]
    return ["## Datasets the presets were not tuned on", "",
            "The same presets, unchanged, on data they were not tuned on (a wider pose range is elevation 10-80 deg "
            "and in-plane roll up to 30 deg; each dataset has its own render seed and holds out its last 200 "
            "images):", "", *sets, "",
            "Held-out images, detected crops. `training min`: wall time of the logged epochs (these runs shared the "
            "two cores with other trainings and evaluations, which made them two to seven times as long as the "
            "same steps on an idle machine: compare `steps`, not minutes). `steps`: "
            "optimisation steps in all (a preset's epochs have at least 60 steps, so a smaller training set is "
            "passed over more often, not trained less). `box_iou_0.7`: the "
            "fraction of held-out objects whose detected box has IoU > 0.7 with the visible box (a missed object "
            "counts as 0).", "", transfer_table(results), ""]


def table(results: dict) -> str:
    """The markdown table of every run: constant baseline, then each method and seed on held-out and training images."""
    lines = _table_start(["method", "seed", "images", "crops"], TABLE_KEYS, results["constant"], ["-", "held-out", "-"])
    for method in PRESETS:
        for r in method_runs(results, method):
            for which, label in (("held_out", "held-out"), ("train_images", "training shard 0")):
                row = r[which]
                lines.append(f"| {method} | {r['seed']} | {label} | {row['crops']} | "
                             + " | ".join(_cell(row.get(k), k) for k in TABLE_KEYS) + " |")
    return "\n".join(lines)


def method_section(method: str, runs: list[dict]) -> list[str]:
    """README lines of one method: its curves, the command of its first seed, and per seed time and targets."""
    first = runs[0]
    lines = [f"## {method}", "", f"![{method}]({method}.png)", "",
             "Command (`DATA`: the dataset above; `RUNS`: the `--runs` folder; the other seeds change `seed=` only, and "
             "curriculum's `detector=` to the direct_pose run of the same seed):", "",
             "```bash",
             f"python -m synthgen.trainers.{method} data=DATA seed={first['seed']} "
             + " ".join(shown_args(COMMON + first["preset"], first["seed"])),
             "```", ""]
    for r in runs:
        held = r["held_out"]
        line = (f"- Seed {r['seed']}: training {train_minutes(r['log']):.1f} min ({len(r['log'])} epochs); evaluation "
                f"of the final network on 200 held-out images {held['eval_seconds']:.0f} s; targets: "
                f"{target_met(method, held)}")
        if held.get("aspect_accuracy") is not None:
            line += f"; aspect accuracy (held-out) {held['aspect_accuracy']:.3f}"
        lines.append(line + ".")
    return lines + [""]


def write_readme(results: dict, docs: Path, data: Path) -> None:
    """``docs/README.md`` from the results gathered so far (and ``docs/NOTES.md``, appended)."""
    lines = [
        "# Learning benchmark: held-out numbers of the three trainers on synthgen data",
        "",
        "Written by `python bench/bench_learning.py` from `results.json` (do not edit by hand; the notes at the end are "
        "`NOTES.md`). Dataset: `synthgen render "
        + " ".join(DATASET) + "` (1200 images in 6 shards; shard 5, 200 images, held out; the trainers see shards 0-4)."
        " Networks start from random weights (no pretrained backbone).",
        "",
        f"Measured on {results.get('machine') or machine()}.",
        "",
        "Crops: `detected` = found without ground truth (the method's segmentation head on the whole image; "
        f"curriculum uses the {DETECTOR} network's segmentation head as its detector). BOP19 AR = mean of AR_VSD, AR_MSSD, AR_MSPD over "
        "the BOP thresholds (`synthgen/pose/bop19.py`, as "
        "bop_toolkit's `eval_bop19_pose.py`). Fractions are in [0, 1].",
        "",
        "Held-out images, detected crops, mean ± standard deviation over the seeds listed (training minutes: the "
        "wall time of the logged epochs; runs that shared the two cores with other runs took up to three times as long for the same epochs):",
        "",
        summary_table(results),
        "",
        *transfer_section(results),
        "Every run, on the held-out images and on training shard 0:",
        "",
        table(results),
        "",
    ]
    for method in PRESETS:
        runs = method_runs(results, method)
        if runs:
            lines += method_section(method, runs)
    notes = docs / "NOTES.md"
    if notes.is_file():
        lines += [notes.read_text()]
    (docs / "README.md").write_text("\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=CACHE / "lm3", help="dataset folder (rendered there when incomplete)")
    ap.add_argument("--runs", type=Path, default=CACHE / "runs", help="training runs")
    ap.add_argument("--methods", default=",".join(PRESETS))
    ap.add_argument("--seeds", default="0", help="comma-separated training seeds, e.g. 0,1,2")
    ap.add_argument("--transfer", default="", help=f"instead of the benchmark dataset, these ({', '.join(TRANSFER)}): "
                                                    "held-out numbers of the unchanged presets on data they were not tuned on")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs" / "learning")
    ap.add_argument("--threads", type=int, default=2, help="torch threads per trainer (1 when running two benches at once)")
    ap.add_argument("--readme-only", action="store_true", help="rewrite README.md and the PNGs from results.json")
    ap.add_argument("--extra", action="append", default=[], help="METHOD:key=value added to that method's preset (its detect., voting. and pnp. keys to "
                         "its evaluations too)")
    args = ap.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    unknown = sorted(set(methods) - set(PRESETS))
    if unknown:
        ap.error(f"unknown method(s) {unknown}; choose from {sorted(PRESETS)}")
    transfer = [t for t in args.transfer.split(",") if t]
    if sorted(set(transfer) - set(TRANSFER)):
        ap.error(f"unknown --transfer dataset(s) {sorted(set(transfer) - set(TRANSFER))}; choose from {sorted(TRANSFER)}")
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    if args.readme_only:
        results = json.loads((args.docs / "results.json").read_text())
        for method in PRESETS:
            if method_runs(results, method):
                plot(method_runs(results, method), results["constant"], args.docs / f"{method}.png")
        write_readme(results, args.docs, args.data)
        return 0
    global THREADS
    THREADS = args.threads
    for name in transfer:
        data, runs = args.data.parent / name, args.runs / name
        if "subset" in TRANSFER[name]:
            render(args.data, args.runs / "render.log")
            shard_subset(args.data, data, TRANSFER[name]["subset"] + [HELD_OUT_SHARD])
        else:
            render(data, runs / "render.log", TRANSFER[name]["render"])
        constant = constant_baseline(data, runs / "constant")
        update_results(args.docs, args.data, lambda r: r.setdefault("transfer", {}).setdefault(name, {}).update(
            constant=constant))
        for method, seed, result in bench_runs(methods, seeds, data, runs, args.extra, full=False):
            update_results(args.docs, args.data, lambda r: set_run(r["transfer"][name], result))
    if transfer:
        return 0
    render(args.data, args.runs / "render.log")
    results = {"constant": constant_baseline(args.data, args.runs / "constant"), "machine": machine()}
    print(f"constant prediction (held-out): {results['constant']}", flush=True)
    update_results(args.docs, args.data, lambda r: r.update(results))
    for method, seed, result in bench_runs(methods, seeds, args.data, args.runs, args.extra, full=True):
        merged = update_results(args.docs, args.data, lambda r: set_run(r, result))
        plot(method_runs(merged, method), merged["constant"], args.docs / f"{method}.png")
    return 0


def bench_runs(methods: list[str], seeds: list[int], data: Path, runs: Path, extras: list[str], full: bool):
    """Yield ``(method, seed, result)`` of :func:`bench_method` for every method and seed on ``data`` (curriculum's
    detector: the direct_pose run of its seed in ``runs``)."""
    for method in methods:
        for seed in seeds:
            detector = runs / f"{DETECTOR}-seed{seed}" / "checkpoints" / "last.pt" if method == "curriculum" else None
            if detector is not None and not detector.is_file():
                raise SystemExit(f"bench_learning: curriculum needs {DETECTOR}'s checkpoint of seed {seed} as detector; "
                                 "run it first")
            extra = [f"threads={THREADS}"] + ([f"detector={detector}"] if detector else [])
            extra += [e.split(":", 1)[1] for e in extras if e.startswith(method + ":")]
            result = bench_method(method, data, runs, seed, detector, extra, full)
            print(f"{method} seed {seed} on {data.name}: held-out {result['held_out']}", flush=True)
            yield method, seed, result


def set_run(results: dict, run: dict) -> None:
    """Put ``run`` into ``results`` as ``results[method][seed]`` (a flat run of the older layout keeps its seed)."""
    entry = {str(r["seed"]): r for r in method_runs(results, run["method"])}
    entry[str(run["seed"])] = run
    results[run["method"]] = entry


def update_results(docs: Path, data: Path, change) -> dict:
    """Apply ``change(results)`` to ``docs/results.json`` under a lock (re-read first: benches of other methods or
    seeds may run beside), rewrite the README, and return the merged results."""
    import fcntl

    docs.mkdir(parents=True, exist_ok=True)
    path = docs / "results.json"
    with open(docs / ".results.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        results = json.loads(path.read_text()) if path.is_file() else {}
        change(results)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1, default=float) + "\n")
        tmp.replace(path)
        write_readme(results, docs, data)
    return results


if __name__ == "__main__":
    raise SystemExit(main())
