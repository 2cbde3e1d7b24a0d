"""lsp-train on ~64 generated DVM-CAR images: learning, exact resume, checkpoint contract, torchrun DDP."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from lsp.model import load_checkpoint
from lsp.train import (
    TrainConfig,
    budget_cut,
    budget_epochs,
    config_hash,
    lr_factor,
    lr_factor_cut,
    parse_config,
    train,
)

TIMING_KEYS = {"train_img_per_s", "train_time_s"}


def _config(data_root: Path, out: Path, **kw) -> TrainConfig:
    base = dict(
        data_root=str(data_root), out=str(out), image_size=64, epochs=2, batch_size=8, lr=5e-4, lr_end=4e-4,
        warmup_epochs=0.5, workers=0, progress=False, keep_every=1, seed=0, validate_at_start=True,
    )  # fmt: skip
    return TrainConfig(**{**base, **kw})


def _replayable(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING_KEYS}


@pytest.fixture(scope="module")
def two_epoch_run(train_dvm, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("run")
    return _config(train_dvm.root, out), train(_config(train_dvm.root, out))


def test_two_epochs_lower_validation_loss(two_epoch_run) -> None:
    _, result = two_epoch_run
    m0, m1, m2 = result.metrics  # epoch 0: the untrained model
    assert (m0["epoch"], m1["epoch"], m2["epoch"]) == (0, 1, 2)
    assert m2["val_l1"] < 0.9 * m0["val_l1"]
    assert m2["step"] == 2 * m1["step"] > 0
    for d in ("height", "width", "length"):
        assert 0 < m2[f"val_abs_rel_{d}"] < 1


def test_run_directory_and_checkpoint_contract(two_epoch_run) -> None:
    config, result = two_epoch_run
    out = Path(config.out)
    saved = json.loads((out / "config.json").read_text())
    assert saved == config.to_dict()
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1, 2]
    ckpt = torch.load(out / "last.pt", weights_only=False)
    for key in ("model_config", "model", "config", "config_hash", "epoch", "step", "optimizer", "scheduler",
                "scaler", "rng", "metrics", "best"):  # fmt: skip
        assert key in ckpt, key
    assert ckpt["config_hash"] == config_hash(ckpt["config"]) == result.config_hash
    assert ckpt["epoch"] == 2 and ckpt["best"] == pytest.approx(result.best_abs_rel)
    assert not list(out.glob("*.tmp"))
    model, _ = load_checkpoint(out / "best.pt")
    mean = torch.tensor(model.config.target_mean)
    assert 1.4 < float(mean[0]) < 2.0 and 4.0 < float(mean[2]) < 5.0  # training-split statistics in metres
    assert model(torch.zeros(2, 3, 64, 64)).shape == (2, 3)


def test_resume_from_epoch_one_reproduces_epoch_two(two_epoch_run, tmp_path) -> None:
    config, result = two_epoch_run
    resumed = train(_config(config.data_root, tmp_path, resume=str(Path(config.out) / "epoch_001.pt")))
    assert [m["epoch"] for m in resumed.metrics] == [0, 1, 2]
    expected, got = _replayable(result.metrics[2]), _replayable(resumed.metrics[2])
    assert got.keys() == expected.keys()
    for k, v in expected.items():
        assert got[k] == pytest.approx(v, rel=1e-6, abs=1e-7), k
    a = torch.load(Path(config.out) / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "last.pt", weights_only=False)["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)


def test_run_folder_safety_and_resume_auto(two_epoch_run, tmp_path) -> None:
    config, _ = two_epoch_run
    with pytest.raises(FileExistsError, match="already holds a run"):
        train(_config(config.data_root, config.out))
    with pytest.raises(FileNotFoundError, match="to resume from"):
        train(_config(config.data_root, tmp_path / "empty", resume="auto"))
    # resume auto on a finished run: <out>/last.pt, nothing left to train, the log unchanged.
    before = (Path(config.out) / "metrics.jsonl").read_text()
    again = train(_config(config.data_root, config.out, resume="auto"))
    assert [m["epoch"] for m in again.metrics] == [0, 1, 2]
    assert (Path(config.out) / "metrics.jsonl").read_text() == before
    assert parse_config(["--data-root", "d", "--resume"]).resume == "auto"
    assert parse_config(["--data-root", "d", "--overwrite"]).overwrite


def test_lr_schedule_warms_up_then_decays_linearly() -> None:
    f = [lr_factor(s, warmup_steps=5, total_steps=15, end_ratio=0.8) for s in range(15)]
    assert f[0] == pytest.approx(0.2) and f[4] == pytest.approx(1.0)
    assert f[5] == pytest.approx(1.0) and f[-1] == pytest.approx(1.0 - 0.2 * 9 / 10)
    assert all(a >= b for a, b in itertools.pairwise(f[4:]))


def test_cli_flags_and_config_replay(tmp_path) -> None:
    cfg = parse_config(["--data-root", "d", "--out", "o", "--dims", "height", "--no-beam", "--epochs", "3"])
    assert cfg.dims == ["height"] and not cfg.augment.beam and cfg.augment.instance and cfg.epochs == 3
    assert (cfg.lr, cfg.lr_end, cfg.weight_decay, cfg.warmup_epochs, cfg.batch_size, cfg.image_size) == (
        5e-4, 4e-4, 0.05, 5.0, 32, 300,
    )  # fmt: skip
    path = tmp_path / "config.json"
    path.write_text(json.dumps(cfg.to_dict()))
    replay = parse_config(["--config", str(path), "--epochs", "4"])
    assert (
        replay.epochs == 4
        and replay.dims == ["height"]
        and not replay.augment.beam
        and replay.data_root == "d"
    )


def test_torchrun_two_processes_gloo(train_dvm, tmp_path) -> None:
    out = tmp_path / "ddp"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "lsp.train", "--data-root", str(train_dvm.root), "--out", str(out), "--image-size", "48",
        "--epochs", "1", "--batch-size", "8", "--workers", "0", "--no-progress", "--device", "cpu",
        "--max-images", "32", "--warmup-epochs", "0",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NO_ALBUMENTATIONS_UPDATE": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    names = sorted(p.name for p in out.iterdir())
    assert names == ["best.pt", "config.json", "last.pt", "metrics.jsonl", "tb"]
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 1
    row = json.loads(lines[0])
    ckpt = torch.load(out / "last.pt", weights_only=False)
    assert len(ckpt["rng"]) == 2 and ckpt["epoch"] == 1
    assert row["val_images"] > 0 and proc.stderr.count("epoch 1/1") == 1  # logged by rank 0 only


def test_tensorboard_curves(two_epoch_run) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    config, _ = two_epoch_run
    events = EventAccumulator(str(Path(config.out) / "tb"), size_guidance={"scalars": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/train_loss", "val/val_l1", "lr/lr"} <= tags
    assert {f"val/val_abs_rel_{d}" for d in config.dims} <= tags
    assert [e.step for e in events.Scalars("val/val_l1")] == [0, 1, 2]  # epoch 0: before training


def test_resolve_amp_keeps_cpus_in_fp32_unless_bf16_is_asked_for() -> None:
    from lsp.train import resolve_amp

    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert resolve_amp("auto", cpu) is None and resolve_amp("fp16", cpu) is None
    assert resolve_amp("bf16", cpu) == torch.bfloat16
    assert resolve_amp("none", gpu) is None and resolve_amp("fp16", gpu) == torch.float16


def test_time_budget_picks_epochs_after_epoch_one_and_replays_as_plain_epochs(train_dvm, tmp_path) -> None:
    """A generous budget trains the cap, with the very schedule (and weights) of --epochs N; a tiny one
    trains one epoch; config.json then records the epochs and no budget; a resume keeps the decision."""
    torch.set_num_threads(1)
    kw = dict(epochs=2, warmup_epochs=1.0, validate_at_start=False)
    plain = train(_config(train_dvm.root, tmp_path / "plain", **kw))
    roomy = train(_config(train_dvm.root, tmp_path / "roomy", time_budget_min=600.0, **kw))
    assert [m["epoch"] for m in roomy.metrics] == [1, 2]
    assert roomy.metrics[0]["budget"]["epochs"] == 2 and roomy.metrics[0]["budget"]["max_epochs"] == 2
    assert [m["lr"] for m in roomy.metrics] == [m["lr"] for m in plain.metrics]
    a = torch.load(plain.last_path, weights_only=False)["model"]
    b = torch.load(roomy.last_path, weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    saved = json.loads((tmp_path / "roomy" / "config.json").read_text())
    assert saved["epochs"] == 2 and saved["time_budget_min"] is None
    assert saved == json.loads((tmp_path / "plain" / "config.json").read_text()) | {"out": saved["out"]}

    tight = train(_config(train_dvm.root, tmp_path / "tight", time_budget_min=1e-6, **{**kw, "epochs": 5}))
    assert [m["epoch"] for m in tight.metrics] == [1]
    assert tight.metrics[0]["budget"] == {**tight.metrics[0]["budget"], "epochs": 1, "max_epochs": 5}
    assert json.loads((tmp_path / "tight" / "config.json").read_text())["epochs"] == 1
    # Resumed with the same flags (budget and cap): the checkpoint's decision stands.
    tight_kw = {**kw, "epochs": 5, "time_budget_min": 1e-6}
    again = train(_config(train_dvm.root, tmp_path / "tight", resume="auto", **tight_kw))
    assert [m["epoch"] for m in again.metrics] == [1]


def test_budget_cut_arithmetic_and_a_continuous_shortened_lr() -> None:
    # 10 min, epoch 1 60 s -> 10 epochs; epoch 2 took 120 s (180 s spent): 8 more would need 960 s
    # of the 420 left, so the run ends after epoch 2 + 3 = 5; a pace that fits changes nothing.
    assert budget_cut(10.0, 180.0, 120.0, 2, 10) == 5
    assert budget_cut(10.0, 120.0, 60.0, 2, 10) == 10
    assert budget_cut(10.0, 590.0, 60.0, 9, 10) == 9  # no room for one more
    base = dict(warmup_steps=10, total_steps=100, end_ratio=0.1)
    assert lr_factor_cut(30, cuts=(), **base) == lr_factor(30, **base)
    cuts = ((40, 60),)  # at step 40 of 100 the run is cut to 60 steps
    at = lr_factor(40, **base)
    assert lr_factor_cut(39, cuts=cuts, **base) == lr_factor(39, **base)
    assert lr_factor_cut(40, cuts=cuts, **base) == pytest.approx(at)  # continuous
    assert lr_factor_cut(50, cuts=cuts, **base) == pytest.approx(at + (0.1 - at) * 0.5)
    assert lr_factor_cut(60, cuts=cuts, **base) == pytest.approx(0.1)
    twice = ((40, 60), (50, 55))  # cut again at step 50, from the first cut's value there
    mid = lr_factor_cut(50, cuts=cuts, **base)
    assert lr_factor_cut(50, cuts=twice, **base) == pytest.approx(mid)
    assert lr_factor_cut(55, cuts=twice, **base) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="budget_cuts end the run at 3 epochs but epochs is 4"):
        TrainConfig(epochs=4, budget_cuts=[[10, 5, 3]])


def _fake_epoch_clock(monkeypatch: pytest.MonkeyPatch, seconds_by_epoch: Callable[[int], float]) -> None:
    """lsp.train's clock advances by ``seconds_by_epoch(epoch)`` per training epoch (and 1 ms a read)."""
    import types

    import lsp.train as lsp_train

    clock = {"t": 0.0}

    def perf_counter() -> float:
        clock["t"] += 1e-3
        return clock["t"]

    real_epoch = lsp_train.train_one_epoch

    def timed_epoch(*args, **kwargs):
        out = real_epoch(*args, **kwargs)
        clock["t"] += seconds_by_epoch(args[-2])  # (..., epoch, progress)
        return out

    monkeypatch.setattr(lsp_train, "time", types.SimpleNamespace(perf_counter=perf_counter))
    monkeypatch.setattr(lsp_train, "train_one_epoch", timed_epoch)


def _same_weights(a: Path, b: Path) -> bool:
    wa, wb = (torch.load(p, weights_only=False)["model"] for p in (a, b))
    return all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_budget_below_the_cap_trains_the_plain_run_of_its_epochs(train_dvm, tmp_path, monkeypatch) -> None:
    """Epoch 1 at 59 s in a 5-min budget, cap 8: 5 epochs, the very weights of --epochs 5 (every param
    group's lr follows the chosen schedule: the no-decay group once kept the cap's)."""
    torch.set_num_threads(1)
    kw = dict(warmup_epochs=1.0, validate_at_start=False, lr_end=5e-5)
    plain = train(_config(train_dvm.root, tmp_path / "plain", epochs=5, **kw))
    _fake_epoch_clock(monkeypatch, lambda epoch: 59.0)
    budget = train(_config(train_dvm.root, tmp_path / "budget", epochs=8, time_budget_min=5.0, **kw))
    assert budget.metrics[0]["budget"]["epochs"] == 5 and [m["epoch"] for m in budget.metrics] == [
        1,
        2,
        3,
        4,
        5,
    ]
    assert _same_weights(plain.last_path, budget.last_path)


def test_a_budget_that_runs_short_ends_sooner_with_its_lr_decayed_and_replays(
    train_dvm, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Epochs that slow down after the first end the run sooner (the budget holds); the lr still reaches
    lr_end at the new end; config.json records the cut, and replaying it trains the same weights."""
    torch.set_num_threads(1)
    _fake_epoch_clock(monkeypatch, lambda epoch: 59.0 if epoch == 1 else 120.0)
    kw = dict(epochs=8, warmup_epochs=1.0, validate_at_start=False, lr_end=5e-5)
    cut = train(_config(train_dvm.root, tmp_path / "cut", time_budget_min=5.0, **kw))
    # 300 s: epoch 1 (59 s) plans 5 epochs; after epoch 2 (120 s, 179 s spent) only one more fits.
    assert cut.metrics[0]["budget"]["epochs"] == 5
    assert [m["epoch"] for m in cut.metrics] == [1, 2, 3]
    assert cut.metrics[1]["budget_cut"]["epochs"] == 3
    saved = json.loads((tmp_path / "cut" / "config.json").read_text())
    steps = cut.metrics[0]["step"]
    assert saved["epochs"] == 3 and saved["budget_cuts"] == [[2 * steps, 5, 3]]
    assert cut.metrics[-1]["lr"] == pytest.approx(5e-5, rel=0.05)  # decayed to lr_end by the new end
    monkeypatch.undo()
    replay = train(TrainConfig.from_dict({**saved, "out": str(tmp_path / "replay"), "progress": False}))
    assert [m["lr"] for m in replay.metrics] == [m["lr"] for m in cut.metrics]
    assert _same_weights(cut.last_path, replay.last_path)
    # Resumed from epoch 2's checkpoint with the budget flags: the cut stands, the same weights come out.
    resumed_dir = tmp_path / "resumed"
    resumed_dir.mkdir()
    resume_kw = {**kw, "time_budget_min": 5.0, "resume": str(tmp_path / "cut" / "epoch_002.pt")}
    resumed = train(_config(train_dvm.root, resumed_dir, **resume_kw))
    assert [m["epoch"] for m in resumed.metrics] == [1, 2, 3]
    assert _same_weights(cut.last_path, resumed.last_path)


def test_time_budget_needs_a_full_warmup_epoch_and_a_positive_budget(tmp_path) -> None:
    with pytest.raises(ValueError, match="warmup_epochs >= 1"):
        _config(tmp_path, tmp_path / "o", time_budget_min=10.0, warmup_epochs=0.5)
    with pytest.raises(ValueError, match="time_budget_min must be > 0"):
        _config(tmp_path, tmp_path / "o", time_budget_min=0.0, warmup_epochs=1.0)
    assert budget_epochs(10.0, 60.0, 50) == 10 and budget_epochs(10.0, 601.0, 50) == 1
    assert budget_epochs(100.0, 1.0, 50) == 50
    cfg = parse_config(["--data-root", "d", "--time-budget-min", "45", "--warmup-epochs", "1"])
    assert cfg.time_budget_min == 45.0
