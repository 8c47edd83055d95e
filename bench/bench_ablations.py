"""The thesis ablations at CPU scale, several seeds per arm: does each direction reproduce?

    python bench/bench_ablations.py [--ablations regularizer,aspect,curriculum] [--seeds 0,1,2]
        [--data DIR] [--runs DIR] [--docs docs/learning] [--threads 1]

Every arm trains on ``bench_learning``'s dataset (object 3, 1000 training images, shard 5 held out) with
the same budget per arm and is scored on the held-out shard; ``docs/learning/ablations.md`` gets mean
± std over the seeds and ``ablation_regularizer.png`` the held-out error and ``||q| - 1|`` against epochs.

* ``regularizer`` (thesis Fig. 3.11): direct_pose with ``loss.regularizer=exponential|quadratic|none``
  on GT-box crops of 64 px with a narrow network (the loss is the subject, not the detection; from the
  whole image the CPU budget does not get past the constant prediction, see README.md); speed of convergence = the held-out median rotation error per epoch, and the distribution of ``|q|``
  during training (per-epoch mean of ``||q| - 1|`` of the raw predictions).
* ``aspect`` (Table 4.4): aspect_keypoints with ``aspect=true|false``, ADD(-S)@0.05d / 0.10d, 2D
  projection and rotation error on GT-oracle crops (both arms get the same perfect box, so the
  difference is the aspect head and its keypoints, not the detection of a briefly trained network).
* ``curriculum`` (Table 5.4): curriculum with ``curriculum=chapters|mixed`` and real chapter-2 data: the
  ``curriculum`` recipe's ``train_junkshop`` split (object 3, rendered at 320x240, 16 spp to fit the CPU;
  its last shard is held out and evaluated too), GT-oracle crops.

The budgets are far below the thesis' (minutes of two CPU cores, not GPU-days), so an arm's lead here is
a statement about early training at small data; the document says so next to each verdict.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_learning as bl  # noqa: E402  (dataset, commands, evaluation: one home)

JUNKSHOP = ["recipe=curriculum", "objects.obj_ids=[3]", "splits.train_uniform.num_images=1",
            "splits.train_photos.num_images=1", "splits.train_junkshop.num_images=90", "frames_per_shard=30",
            "camera.width=320", "camera.height=240", "camera.fx=286.2057", "camera.fy=286.7852", "camera.cx=162.6306",
            "camera.cy=121.0245", "render.samples=16", "seed=0"]
ABLATIONS = {
    "regularizer": {"method": "direct_pose", "key": "loss.regularizer", "arms": ["exponential", "quadratic", "none"],
                    "budget": ["crop=bbox", "image_size=64", "epochs=10", "batch_size=16", "workers=1", "optim.lr=2e-3",
                               "optim.lr_step=8", "model.stem=[16,32,48]", "model.blocks=2", "model.layers=2",
                               "model.growth=16", "model.fc=128", "model.dropout=0.0", "val_every=1", "iou=false"],
                    "metrics": ["median_re_deg", "median_te_mm", "add_s_0.10"],
                    "note": "Translation stays at the constant prediction's level in every arm by construction: a GT-box "
                            "crop hides where the object is and how large, and Fig. 3.11 is about the quaternion. Read "
                            "the speed of convergence off the plot (held-out error per epoch, mean ± std over seeds)."},
    "aspect": {"method": "aspect_keypoints", "key": "aspect", "arms": ["true", "false"],
               "budget": ["epochs=8", "image_size=64", "batch_size=16", "batch_double_at=[]",
                          "workers=1", "backbone.width_mult=0.35", "backbone.output_stride=16", "eval.crops=gt_oracle"],
               "metrics": ["add_s_0.05", "add_s_0.10", "proj_5px", "median_re_deg"],
               "note": "Eight epochs at 64 px (504 steps). With aspects the pose is solved from the keypoints of "
                       "the predicted aspect, and the aspect classifier is still weak at this budget (training "
                       "accuracy 29 %, held-out 20-27 %): a wrong keypoint set costs more than aspect-specific "
                       "keypoints gain, so the fixed fps8 keypoints of aspect=false win clearly. The thesis' "
                       "comparison assumes a trained classifier (Table 4.4, 100 epochs)."},
    "curriculum": {"method": "curriculum", "key": "curriculum", "arms": ["chapters", "mixed"],
                   "budget": ["workers=1", "image_size=64", "model.width_mult=0.35", "steps_per_epoch=40",
                              "chapters.ch1.epochs=4", "chapters.ch2.epochs=5", "chapters.ch3.epochs=2",
                              "hard.mine_groups=8", "val_every=0", "eval.crops=gt_oracle"],
                   "metrics": ["add_s_0.10", "proj_5px", "median_re_deg", "median_te_mm"],
                   "note": "Scored on the held-out shards of both roots (200 uniform-background images of object 3 and "
                           "30 junk-shop images). 11 epochs of 40 steps at 64 px (440 steps; batch 16 in chapter 1, "
                           "32 after) is early training.",
                   "learning_note": " The {epochs}-epoch, 96 px runs of [the learning benchmark](README.md) reach "
                                    "{median_re_deg:.1f}° with detected crops (mean of {seeds} seeds)."},
}
CHANCE_RE_DEG = 90.0  # median rotation errors above this are chance level on this pose range
# An arm has converged when the value it is judged by (its held-out median rotation error where the log has one per
# epoch, else its training loss), averaged over seeds, fell by less than this fraction over its last quarter of epochs.
CONVERGED_DROP = 0.05
DIRECTION = {  # what the thesis reports: (metric, the arm expected best, comparison), the first that differs decides
    "regularizer": [("median_re_deg", "exponential", "lowest")],
    "aspect": [("add_s_0.05", "true", "highest"), ("median_re_deg", "true", "lowest")],
    "curriculum": [("add_s_0.10", "chapters", "highest"), ("median_re_deg", "chapters", "lowest")],
}


def junkshop_data(runs: Path) -> Path:
    """Render (once) the curriculum recipe's junk-shop split for object 3; returns that split's root."""
    out = runs / "curriculum_ch2"
    bl.run([sys.executable, "-m", "synthgen.cli", "render", *JUNKSHOP, f"out={out}", "workers=2", "progress=false"],
           runs / "render_ch2.log")
    return out / "train_junkshop"


def arm_run(name: str, arm: str, seed: int, data: Path, runs: Path, extra: list[str]) -> dict:
    """Train one arm with one seed (the trainer's own final evaluation on the held-out shard); its summary."""
    spec = ABLATIONS[name]
    run_dir = runs / f"ablation-{name}-{arm}-seed{seed}"
    argv = bl.train_argv(spec["method"], data, run_dir, seed, [f"threads={bl.THREADS}", *spec["budget"],
                                                                f"{spec['key']}={arm}", *extra])
    seconds = bl.run(argv, run_dir / "bench.log")
    overall, _, summary = bl.read_eval(run_dir)
    row = {k: overall.get(k) for k in spec["metrics"]}
    row.update(seconds=seconds, crops=summary.get("crops") or f"GT box (crop={summary.get('crop')})",
               log=bl.read_log(run_dir / "log.csv"))
    return row


def mean_std(rows: list[dict], key: str) -> tuple[float, float]:
    """Mean and (population) std of ``key`` over seeds."""
    v = np.array([r[key] for r in rows], dtype=float)
    return float(v.mean()), float(v.std())


def verdict(name: str, table: dict) -> str:
    """Whether the thesis' direction reproduces: the expected arm leads by more than the seeds' spread.

    The first metric of ``DIRECTION[name]`` on which the arms' means differ decides (a metric at the
    same value in every arm, e.g. an accuracy of 0 after a short budget, says nothing); when every arm
    is still at chance level (``CHANCE_RE_DEG``) there is nothing to compare.
    """
    rotation = {arm: mean_std(rows, "median_re_deg")[0] for arm, rows in table.items()
                if rows[0].get("median_re_deg") is not None}
    if rotation and min(rotation.values()) > CHANCE_RE_DEG:
        return (f"no conclusion: no arm left chance level at this budget (median rotation error above "
                f"{CHANCE_RE_DEG:g} deg in every arm, the constant prediction scores 96 deg)")
    for metric, best, how in DIRECTION[name]:
        means = {arm: mean_std(rows, metric) for arm, rows in table.items()}
        if len({m for m, _ in means.values()}) > 1:
            break
    else:
        return "no difference on any metric at this budget"
    pick = (min if how == "lowest" else max)(means, key=lambda a: means[a][0])
    gap = min(abs(means[best][0] - means[o][0]) for o in means if o != best)
    spread = max(s for _, s in means.values())
    if pick == best and gap > spread:
        return f"reproduces: `{best}` has the {how} {metric}, ahead by more than the seeds' spread"
    if pick == best:
        return f"same direction but within the seeds' spread: `{best}` has the {how} {metric} by {gap:.3g} (std up to {spread:.3g})"
    return f"does not reproduce at this budget: `{pick}` has the {how} {metric}, not `{best}`"


def last_quarter_drop(values: list[float]) -> tuple[float, int, int]:
    """``(fraction fallen, first, last)``: how much ``values`` (one per epoch) fell from the start of their last
    quarter (epoch ``first``) to their end (epoch ``last``). Example: ``last_quarter_drop([9, 6, 5, 4])  # (0.2, 2, 3)``."""
    last = len(values) - 1
    first = max(0, last - max(1, round(len(values) / 4)))
    return relative_drop(values[first], values[last]), first, last


def relative_drop(start: float, end: float) -> float:
    """The fraction by which a value fell from ``start`` to ``end`` (0 when ``start`` is 0).
    Example: ``relative_drop(10, 8)  # 0.2``."""
    return (float(start) - float(end)) / abs(float(start)) if start else 0.0


def convergence(table: dict) -> dict:
    """Per arm, ``(what, drop, first, last)``: the series it is judged by (see :data:`CONVERGED_DROP`), mean over
    seeds, and :func:`last_quarter_drop` of it."""
    out = {}
    for arm, rows in table.items():
        key = "val_median_re_deg" if all("val_median_re_deg" in e for r in rows for e in r["log"]) else "loss"
        values = np.array([[e[key] for e in r["log"]] for r in rows], dtype=float).mean(0)
        what = "held-out median rotation error" if key != "loss" else "training loss"
        out[arm] = (what, *last_quarter_drop(list(values)))
    return out


def convergence_lines(name: str, conv: dict, learning: dict) -> list[str]:
    """Whether each arm converged (``conv``: :func:`convergence` of the arms), and how far the learning benchmark's
    preset for the method got by the same rule (its held-out median rotation error at its last checkpoints): the
    budget a converged comparison would need."""
    parts = [f"`{arm}` {what} fell {drop:.0%} over epochs {first}-{last} "
             f"({'converged' if drop < CONVERGED_DROP else 'not converged'})"
             for arm, (what, drop, first, last) in conv.items()]
    lines = [f"Convergence (an arm counts as converged when the value fell by less than {CONVERGED_DROP:.0%} over its "
             "last quarter of epochs, mean over seeds): " + "; ".join(parts) + "."]
    method = ABLATIONS[name]["method"]
    runs = bl.method_runs(learning, method)
    if runs and all(len(r.get("curve", [])) >= 2 for r in runs):
        before = float(np.mean([r["curve"][-2]["median_re_deg"] for r in runs]))
        after = float(np.mean([r["curve"][-1]["median_re_deg"] for r in runs]))
        drop = relative_drop(before, after)
        steps = int(np.mean([sum(e.get("steps", 0) for e in r["log"]) for r in runs]))
        epochs = (runs[0]["curve"][-2]["epoch"], runs[0]["curve"][-1]["epoch"])
        state = "had converged" if drop < CONVERGED_DROP else "had not converged either"
        lines.append(f"For scale, the [learning benchmark](README.md)'s `{method}` preset ({steps} steps, 96 px, "
                     f"detected crops, {len(runs)} seed{'s' if len(runs) > 1 else ''}) {state} by that rule: its held-out "
                     f"median rotation error went from {before:.1f}° to {after:.1f}° between epochs {epochs[0]} and "
                     f"{epochs[1]}, so a converged comparison needs {'about' if drop < CONVERGED_DROP else 'more than'} "
                     "that many steps per arm.")
    return lines


def converged(conv: dict) -> bool:
    """Whether every arm converged (``conv``: :func:`convergence` of the arms; :data:`CONVERGED_DROP`)."""
    return all(drop < CONVERGED_DROP for _, drop, _, _ in conv.values())


def plot_regularizer(table: dict, path: Path) -> None:
    """Held-out median rotation error and mean ||q| - 1| against epochs, mean over seeds per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for arm, rows in table.items():
        epochs = [r["epoch"] for r in rows[0]["log"]]
        for ax, key in zip(axes, ("val_median_re_deg", "q_dev")):
            vals = np.array([[e.get(key, np.nan) for e in r["log"]] for r in rows], dtype=float)
            ax.errorbar(epochs, vals.mean(0), yerr=vals.std(0), label=arm, capsize=2, marker="o", ms=3)
    axes[0].set(title="held-out median rotation error (deg)", xlabel="epoch")
    axes[1].set(title="training mean of ||q| - 1| (raw quaternion)", xlabel="epoch", yscale="log")
    axes[0].legend(title="loss.regularizer")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def note(spec: dict, learning: dict) -> str:
    """An ablation's note, plus its ``learning_note`` with the learning benchmark's curriculum numbers
    (``{epochs}``, ``{median_re_deg}`` and ``{seeds}``, read from ``docs/learning/results.json`` so the pages agree) when
    that benchmark has a curriculum result."""
    runs = bl.method_runs(learning, "curriculum")
    if "learning_note" not in spec or not runs:
        return spec["note"]
    return spec["note"] + spec["learning_note"].format(
        epochs=len(runs[0]["log"]), median_re_deg=float(np.mean([r["held_out"]["median_re_deg"] for r in runs])),
        seeds=len(runs))


def section(name: str, table: dict, seeds: list[int], learning: dict) -> list[str]:
    """The markdown of one ablation: settings, mean ± std table, verdict (``learning``: bench_learning's results)."""
    spec = ABLATIONS[name]
    head = "| " + spec["key"] + " | " + " | ".join(spec["metrics"]) + " | training min |"
    lines = [f"## {name}: `{spec['method']}` with `{spec['key']}=" + "|".join(spec["arms"]) + "`", "",
             f"Budget per arm and seed: `{' '.join(spec['budget'])}`; seeds {seeds}; crops: "
             f"{next(iter(table.values()))[0]['crops']}.", "", head, "|" + "---|" * (len(spec["metrics"]) + 2)]
    for arm, rows in table.items():
        cells = [f"{m:.3f} ± {s:.3f}" if abs(m) < 10 else f"{m:.1f} ± {s:.1f}"
                 for m, s in (mean_std(rows, k) for k in spec["metrics"])]
        lines.append(f"| {arm} | " + " | ".join(cells) + f" | {np.mean([bl.train_minutes(r['log']) for r in rows]):.1f} |")
    conv = convergence(table)
    lines += ["", note(spec, learning), "", *convergence_lines(name, conv, learning), ""]
    scope = "" if converged(conv) else " (the arms have not converged: this is about early training)"
    lines += [f"Verdict{scope}: " + verdict(name, table) + ".", ""]
    if name == "regularizer":
        lines += ["![regularizer](ablation_regularizer.png)", ""]
    return lines


def write_doc(results: dict, docs: Path, seeds: list[int]) -> None:
    """``docs/ablations.md`` from every ablation in ``results``."""
    learning_path = docs / "results.json"
    learning = json.loads(learning_path.read_text()) if learning_path.is_file() else {}
    lines = ["# Thesis ablations at CPU scale", "",
             "Written by `python bench/bench_ablations.py` (do not edit by hand): mean ± std over seeds, the same "
             "budget for every arm, scored on the held-out shard of `bench_learning`'s dataset (object 3, 1000 "
             "training images; random init). The budgets are minutes of two CPU cores, far from the thesis' "
             "schedules, so a verdict is about early training on small data.", ""]
    for name in ABLATIONS:
        if name in results:
            lines += section(name, results[name], seeds, learning)
    (docs / "ablations.md").write_text("\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ablations", default=",".join(ABLATIONS))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--data", type=Path, default=bl.CACHE / "lm3")
    ap.add_argument("--runs", type=Path, default=bl.CACHE / "runs")
    ap.add_argument("--docs", type=Path, default=bl.ROOT / "docs" / "learning")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--doc-only", action="store_true", help="rewrite ablations.md and the plot from ablations.json")
    args = ap.parse_args()
    bl.THREADS = args.threads
    names = [n for n in args.ablations.split(",") if n]
    bad = sorted(set(names) - set(ABLATIONS))
    if bad:
        ap.error(f"unknown ablation(s) {bad}; choose from {sorted(ABLATIONS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    path = args.docs / "ablations.json"
    if args.doc_only:
        results = json.loads(path.read_text())
        if "regularizer" in results:
            plot_regularizer(results["regularizer"], args.docs / "ablation_regularizer.png")
        write_doc(results, args.docs, seeds)
        return 0
    bl.render(args.data, args.runs / "render.log")
    for name in names:
        extra = [f"data_ch2={junkshop_data(args.runs)}"] if name == "curriculum" else []
        table = {arm: [arm_run(name, arm, s, args.data, args.runs, extra) for s in seeds]
                 for arm in ABLATIONS[name]["arms"]}
        results = json.loads(path.read_text()) if path.is_file() else {}
        results[name] = table
        args.docs.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=1, default=float) + "\n")
        if name == "regularizer":
            plot_regularizer(table, args.docs / "ablation_regularizer.png")
        write_doc(results, args.docs, seeds)
        print(f"{name}: {verdict(name, table)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
