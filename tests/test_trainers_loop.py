"""trainers.loop: resume, the CSV log, the step cap, validation every N epochs, a non-finite loss; the shared
config-error wording and the JSON sanitiser."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from synthgen.dataset.bop_io import json_safe
from synthgen.schema_help import did_you_mean
from synthgen.trainers.loop import EpochBatches, LoopSettings, augment_epoch, epoch_steps, eval_folder, run_training


class Toy:
    """One weight fitted to 3.0 by SGD on batches [0, 1, 2, ...]; the loss is a NaN from epoch ``nan_at`` on."""

    log_fields = ("loss", "lr", "val")

    def __init__(self, n_batches: int = 4, nan_at: int | None = None):
        self.n_batches, self.nan_at = n_batches, nan_at
        self.built_from, self.validated, self.seen, self.repeats = "unset", [], [], []

    def build(self, state):
        self.built_from = None if state is None else int(state["epoch"])
        self.w = torch.zeros(1, requires_grad=True) if state is None else state["w"].clone().requires_grad_(True)
        self.opt = torch.optim.SGD([self.w], lr=0.1)

    def epoch_batches(self, epoch, repeat=0):
        self.epoch = epoch
        self.repeats.append((epoch, repeat))
        first = 100 * repeat  # a repeat pass's batches are told apart from the first pass's
        return EpochBatches(range(first, first + self.n_batches), self.n_batches, f"epoch {epoch}")

    def step(self, batch):
        self.seen.append((self.epoch, batch))
        loss = (self.w - 3.0).pow(2).sum()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return {"loss": float("nan") if self.nan_at is not None and self.epoch >= self.nan_at else float(loss.detach())}

    def end_epoch(self, epoch, sums, steps):
        return {"loss": sums["loss"] / steps, "lr": 0.1}

    def validate(self):
        self.validated.append(self.epoch)
        return {"val": float(self.w.detach())}

    def epoch_line(self, row):
        return f"epoch {row['epoch']}: loss {row['loss']:.4f}"

    def state(self):
        return {"w": self.w.detach().clone()}

    def final_eval(self, checkpoint, epoch):
        return {"checkpoint": str(checkpoint), "epoch": epoch, "w": float(self.w.detach())}


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_run_training_logs_checkpoints_resumes_and_evaluates(tmp_path):
    settings = LoopSettings(out=tmp_path / "run", epochs=2, progress=False, val_every=2)
    lines = []
    toy = Toy()
    first = result = run_training(toy, settings, lines.append)
    assert toy.built_from is None and result["epoch"] == 1 and result["checkpoint"].endswith("last.pt")
    rows = _rows(settings.out / "log.csv")
    assert list(rows[0]) == ["epoch", "loss", "lr", "val", "steps", "seconds"]
    assert [r["epoch"] for r in rows] == ["0", "1"] and [r["steps"] for r in rows] == ["4", "4"]
    assert rows[0]["val"] == "" and rows[1]["val"] != "" and toy.validated == [1]  # every 2nd epoch and the last
    assert lines == ["epoch 0: loss " + f"{float(rows[0]['loss']):.4f}", "epoch 1: loss " + f"{float(rows[1]['loss']):.4f}"]

    more = Toy()
    result = run_training(more, LoopSettings(out=settings.out, epochs=3, progress=False), lines.append)
    assert more.built_from == 1 and {e for e, _ in more.seen} == {2} and result["epoch"] == 2
    assert "resuming from" in lines[2] and "(epoch 1)" in lines[2]
    assert [r["epoch"] for r in _rows(settings.out / "log.csv")] == ["0", "1", "2"]
    assert first["w"] < result["w"] < 3.0  # training went on from the checkpoint's weight


def test_a_fresh_start_drops_the_old_log_and_the_cap_limits_steps(tmp_path):
    out = tmp_path / "run"
    run_training(Toy(), LoopSettings(out=out, epochs=2, progress=False), print)
    toy = Toy(n_batches=5)
    run_training(toy, LoopSettings(out=out, epochs=1, progress=False, resume=False, steps_per_epoch=2), print)
    rows = _rows(out / "log.csv")
    assert toy.built_from is None and [r["epoch"] for r in rows] == ["0"] and rows[0]["steps"] == "2"
    assert [b for _, b in toy.seen] == [0, 1]


def test_min_steps_per_epoch_passes_over_a_small_set_again_and_the_cap_still_wins(tmp_path):
    toy = Toy(n_batches=4)
    run_training(toy, LoopSettings(out=tmp_path / "a", epochs=2, progress=False, min_steps_per_epoch=10), print)
    assert [r["steps"] for r in _rows(tmp_path / "a" / "log.csv")] == ["10", "10"]
    assert toy.repeats == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert [b for e, b in toy.seen if e == 0] == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201]
    enough = Toy(n_batches=4)  # a set that fills the minimum: one pass, as without the key
    run_training(enough, LoopSettings(out=tmp_path / "b", epochs=1, progress=False, min_steps_per_epoch=4), print)
    assert enough.repeats == [(0, 0)] and [b for _, b in enough.seen] == [0, 1, 2, 3]
    capped = Toy(n_batches=4)
    run_training(capped, LoopSettings(out=tmp_path / "c", epochs=1, progress=False, min_steps_per_epoch=10,
                                      steps_per_epoch=6), print)
    assert [b for _, b in capped.seen] == [0, 1, 2, 3, 100, 101]


def test_a_loader_shorter_than_its_steps_ends_the_epoch_without_a_minimum(tmp_path):
    class Short(Toy):
        def epoch_batches(self, epoch, repeat=0):
            plan = super().epoch_batches(epoch, repeat)
            return EpochBatches(plan.batches, plan.steps + 3, plan.label)  # promises 3 more than it yields

    short = Short(n_batches=4)
    run_training(short, LoopSettings(out=tmp_path / "s", epochs=1, progress=False), print)
    assert short.repeats == [(0, 0)] and len(short.seen) == 4


def test_augment_epoch_and_epoch_steps():
    assert augment_epoch(3) == 3 and augment_epoch(3, 1) == 3 + 65536 != augment_epoch(4, 1)
    assert epoch_steps(38, 62) == 62 and epoch_steps(80, 62) == 80 and epoch_steps(80, 62, cap=40) == 40


def test_non_finite_loss_stops_with_the_epoch_and_step(tmp_path):
    with pytest.raises(FloatingPointError, match="epoch 1 step 0"):
        run_training(Toy(nan_at=1), LoopSettings(out=tmp_path / "run", epochs=3, progress=False), print)
    assert [r["epoch"] for r in _rows(tmp_path / "run" / "log.csv")] == ["0"]


def test_eval_folder_is_the_checkpoints_run():
    assert eval_folder("", "runs/ak/checkpoints/last.pt") == Path("runs/ak")
    assert eval_folder("", "models/ak.pt") == Path("models")
    assert eval_folder("elsewhere", "runs/ak/checkpoints/last.pt") == Path("elsewhere")


def test_did_you_mean_full_key_then_leaf():
    keys = ["render.samples", "camera.width", "optim.lr", "seed"]
    assert did_you_mean("render.sampels", keys) == " (did you mean 'render.samples'?)"
    assert did_you_mean("train.lr", keys) == " (did you mean 'optim.lr'?)"
    assert did_you_mean("zzzzzz", keys) == ""


def test_json_safe_numpy_and_non_finite():
    data = {np.int64(3): [np.float32(1.5), float("nan")], "t": np.arange(2), "ok": np.bool_(True), "p": (1, 2)}
    assert json.loads(json.dumps(json_safe(data))) == {"3": [1.5, None], "t": [0, 1], "ok": True, "p": [1, 2]}
    kept = json_safe({"x": np.float64("inf")}, nan_to_null=False)
    assert math.isinf(kept["x"])
