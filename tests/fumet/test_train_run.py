"""fumet-train end to end on a tiny fumet-synth world (CPU): two epochs, exact resume, camera-height modes,
fumet-eval on the result, and a two-process gloo torchrun whose ranks agree on H*.

The Monodepth2 ResNet-18 runs check the loop, logs, checkpoints and exact resume. A freshly initialised
network has no usable geometry (its road heights are noise), so the tests that need camera-height
samples on every frame plug in ``OracleDepthNet``: the world's rendered depth times one learnable
unknown scale, i.e. a perfect but scale-ambiguous depth network. With it the trainer must recover the
world's camera height (1.65 m) from the cars alone.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from fumet_scenes import write_world
from torch import nn

from fumet.config import TrainConfig
from fumet.data import NO_AUGMENT, KittiRawDataset, resolve_split_dir
from fumet.evaluate import run_eval
from fumet.networks import DepthNet, register_depth_net
from fumet.train import build_parser, config_from_args, train

SIZE = (192, 64)
TOY_CAMERA_HEIGHT_M = 1.65
# Exact depth and true car heights give H* within 4 % at 320x96; at this test's 192x64 the far cars
# are a few pixels tall and the Silhouette Projector's half-pixel quantisation reaches ~9 %.
H_STAR_REL_TOL = 0.10
TIMING_KEYS = {"step_s_mean", "step_s_median", "epoch_s"}
ORACLE = {"encoder": "world_oracle", "pose_encoder": "resnet18", "flip_prob": 0.0, "jitter_prob": 0.0}


def image_key(image: torch.Tensor) -> bytes:
    return (image * 255).round().to(torch.uint8).cpu().numpy().tobytes()


class OracleDepthNet(DepthNet):
    """Test double: the rendered depth of a world frame (looked up by its pixels) times ``exp(log_scale)``.

    A perfect depth network up to one unknown scale (initially 1/5); ``log_scale`` is trainable.
    ``train_mode_factor`` multiplies the depth in train mode only: the stand-in for a BatchNorm network
    whose batch statistics scale its depth differently from its running statistics.
    """

    def __init__(
        self,
        data_path: str,
        pretrained: str | None = None,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        train_mode_factor: float = 1.0,
    ):
        super().__init__()
        self.train_mode_factor = train_mode_factor
        self.scales = tuple(scales)
        self.log_scale = nn.Parameter(torch.tensor(float(np.log(0.2))))
        self.table = {}
        for part in ("train", "val", "test"):
            ds = KittiRawDataset.from_split(
                Path(data_path), resolve_split_dir(Path(data_path), "synth"), part, size=SIZE,
                augment=NO_AUGMENT, frame_offsets=(0,), require_masks=False,
            )  # fmt: skip
            for i, record in enumerate(ds.records):
                depth = torch.from_numpy(np.load(ds.depth_gt_path(record)))
                self.table[image_key(ds[i]["image"][0])] = torch.where(
                    depth > 0, depth, torch.full_like(depth, 80.0)
                )

    def forward(self, image: torch.Tensor) -> dict[tuple[str, int], torch.Tensor]:
        depth = torch.stack([self.table[image_key(im)] for im in image]).unsqueeze(1).to(image.device)
        factor = self.train_mode_factor if self.training else 1.0
        scaled_disp = 1.0 / (depth * self.log_scale.exp() * factor)
        disp = ((scaled_disp - 0.01) / (10.0 - 0.01)).clamp(0, 1)  # inverse of disp_to_depth(0.1, 100)
        return {("disp", s): F.avg_pool2d(disp, 2**s) if s else disp for s in self.scales}


def register_oracle(data_path: Path, name: str = "world_oracle", train_mode_factor: float = 1.0) -> None:
    register_depth_net(
        name,
        lambda pretrained=None, **kw: OracleDepthNet(
            str(data_path), train_mode_factor=train_mode_factor, **kw
        ),
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Two drives of six frames: four training frames (frames 1 and 2 of each drive).
    return write_world(tmp_path_factory.mktemp("world"), sequences=2, frames=6, size=SIZE, heights="1.65")


def config(world: Path, out: Path, **overrides) -> TrainConfig:
    values = dict(
        data_path=str(world), split="synth", lsp="npz", out=str(out), width=SIZE[0], height=SIZE[1],
        encoder="resnet18", batch_size=2, num_workers=0, epochs=2, log_every=0, device="cpu",
        first_update_epoch=0,  # H* from epoch 1 on (the official default 1 is tested on its own)
    )  # fmt: skip
    values.update(overrides)
    return TrainConfig(**values)


@pytest.fixture(scope="module")
def full_run(world: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("run_full")
    result = train(config(world, out))
    return {"out": out, **result}


def without_timing(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


def test_two_epochs_log_and_checkpoint(full_run: dict) -> None:
    out: Path = full_run["out"]
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2]
    first, second = lines
    # After epoch 1, H* of each rig with samples is that epoch's median (eq. 6 with one epoch).
    assert first["camera_height_m"], "no camera-height sample in epoch 1"
    assert first["camera_height_m"] == first["epoch_median_m"]
    assert set(first["samples"]) <= {
        "2030_01_01/2030_01_01_drive_0001_sync",
        "2030_01_01/2030_01_01_drive_0002_sync",
    }
    assert first["cam"] == 0.0 and first["lam_cam"] == 0.0 and second["lam_cam"] > 0
    assert second["cam"] > 0  # L_cam is on once H* exists
    for r in lines:
        assert all(np.isfinite(r[k]) for k in ("loss", "rec", "smooth", "aux"))
        assert r["frames"] == 4 and r["steps"] == 2 and r["cars"] >= r["inliers"] >= 0
    assert "H*" in (out / "train.log").read_text()
    ckpt = torch.load(out / "last.pt", weights_only=False)
    assert ckpt["epoch"] == 2 and ckpt["step"] == 4
    assert set(ckpt["bank"]["history"]) == set(first["camera_height_m"])
    saved = TrainConfig.from_dict(json.loads((out / "config.json").read_text()))
    assert saved == TrainConfig.from_dict(ckpt["config"]) and saved.epochs == 2


@pytest.fixture(scope="module")
def oracle_run(world: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    register_oracle(world)
    out = tmp_path_factory.mktemp("run_oracle")
    return {"out": out, **train(config(world, out, epochs=1, **ORACLE))}


def test_official_first_update_epoch_discards_the_first_epochs_samples(world: Path, tmp_path: Path) -> None:
    register_oracle(world)
    result = train(config(world, tmp_path, epochs=2, first_update_epoch=1, **ORACLE))
    first, second = result["history"]
    assert first["samples_discarded"] and first["camera_height_m"] == {} and first["samples"]
    assert not second["samples_discarded"]
    # The first H* is epoch 2's median alone (eq. 6 over the epochs that count).
    assert second["camera_height_m"] == second["epoch_median_m"]
    for height in second["camera_height_m"].values():
        assert height == pytest.approx(TOY_CAMERA_HEIGHT_M, rel=H_STAR_REL_TOL)


def test_camera_height_recovered_from_scale_ambiguous_depth(oracle_run: dict) -> None:
    record = oracle_run["history"][0]
    assert record["frames_with_scale"] == record["frames"] == 4
    assert record["inliers"] == record["cars"] > 0  # no prior yet: every car counts
    for rig, height in oracle_run["camera_height_m"].items():
        assert height == pytest.approx(TOY_CAMERA_HEIGHT_M, rel=H_STAR_REL_TOL), rig


def test_resume_is_exact(world: Path, full_run: dict, tmp_path: Path) -> None:
    train(config(world, tmp_path, epochs=1))
    resumed = train(config(world, tmp_path, epochs=2), resume=True)
    assert [without_timing(r) for r in resumed["history"]] == [without_timing(r) for r in full_run["history"]]
    a = torch.load(full_run["out"] / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "last.pt", weights_only=False)
    assert a["bank"] == b["bank"]
    assert all(torch.equal(a["depth"][k], b["depth"][k]) for k in a["depth"])
    with pytest.raises(ValueError, match="lr"):
        train(config(world, tmp_path, epochs=3, lr=1e-3), resume=True)


def test_run_folders_are_never_mixed(world: Path, full_run: dict, tmp_path: Path) -> None:
    """Nothing to resume is an error; a folder holding a run is replaced only with overwrite."""
    with pytest.raises(FileNotFoundError, match=r"no checkpoint .*last\.pt to resume from"):
        train(config(world, tmp_path / "empty", epochs=1), resume="auto")
    with pytest.raises(FileExistsError, match="already holds a run"):
        train(config(world, full_run["out"], epochs=1))
    out = tmp_path / "again"
    train(config(world, out, epochs=1, max_steps_per_epoch=1))
    train(config(world, out, epochs=1, max_steps_per_epoch=1), overwrite=True)
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 1  # one run, not two appended
    # Resume from an explicit checkpoint of another folder; the metrics log is the checkpoint's.
    other = tmp_path / "continued"
    result = train(config(world, other, epochs=2, max_steps_per_epoch=1), resume=str(out / "last.pt"))
    lines = (other / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2] == [r["epoch"] for r in result["history"]]


def test_offline_mode_keeps_a_given_height(world: Path, oracle_run: dict, tmp_path: Path) -> None:
    cfg = config(world, tmp_path, epochs=1, camera_height_mode="offline", initial_camera_height="1.5",
                 max_steps_per_epoch=1, **ORACLE)  # fmt: skip
    record = train(cfg)["history"][0]
    assert set(record["camera_height_m"].values()) == {1.5}  # fixed: never updated
    assert record["epoch_median_m"]  # the epoch's samples were still measured and logged
    assert all(m != 1.5 for m in record["epoch_median_m"].values())


def test_plain_monodepth2_run_has_no_metric_terms(world: Path, tmp_path: Path) -> None:
    cfg = config(world, tmp_path, epochs=1, alpha=0.0, beta=0.0, max_steps_per_epoch=1)
    record = train(cfg)["history"][0]
    assert record["aux"] == 0.0 and record["cam"] == 0.0 and record["frames_with_scale"] == 0
    assert record["camera_height_m"] == {} and record["rec"] > 0


def test_fine_tune_estimates_before_training(world: Path, oracle_run: dict, tmp_path: Path) -> None:
    cfg = config(world, tmp_path, epochs=1, camera_height_mode="fine-tune", max_steps_per_epoch=1,
                 init_checkpoint=str(oracle_run["out"] / "last.pt"), **ORACLE)  # fmt: skip
    result = train(cfg)
    log = (tmp_path / "train.log").read_text()
    assert "initial H* from" in log
    record = result["history"][0]
    initial = result["initial_camera_height_m"]
    assert set(initial) == set(oracle_run["camera_height_m"])
    for height in initial.values():
        assert height == pytest.approx(TOY_CAMERA_HEIGHT_M, rel=H_STAR_REL_TOL)
    assert record["frames_with_scale"] == record["frames"] == 2
    for height in result["camera_height_m"].values():
        assert height == pytest.approx(TOY_CAMERA_HEIGHT_M, rel=H_STAR_REL_TOL)


def test_eval_on_the_trained_checkpoint(world: Path, full_run: dict, tmp_path: Path) -> None:
    ckpt = str(full_run["out"] / "last.pt")
    argv = ["--data-path", str(world), "--checkpoint", ckpt, "--split", "synth", "--out", str(tmp_path)]
    n_test = len((world / "splits/synth/test_files.txt").read_text().splitlines())
    assert n_test >= 1
    summary = run_eval(argv)
    assert summary["n_images"] == n_test and summary["crop"] == "none"
    for key in ("raw", "median_scaled"):
        assert set(summary[key]) == {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "abs_m"}
    assert summary["median_scaled"]["abs_rel"] <= summary["raw"]["abs_rel"] + 1e-9
    assert json.loads((tmp_path / "eval.json").read_text())["n_images"] == n_test
    assert "| per-image median |" in (tmp_path / "eval.md").read_text()


def test_cli_defaults_and_config_replay(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    help_text = capsys.readouterr().out
    assert "--camera-height-mode" in help_text and "(default: online)" in help_text
    defaults = TrainConfig()
    assert (defaults.lr, defaults.epochs, defaults.batch_size, defaults.tau_mid) == (5e-5, 50, 8, 20)
    assert (defaults.width, defaults.height, defaults.encoder, defaults.alpha, defaults.beta) == (
        640, 192, "resnet50", 0.01, 1.0,
    )  # fmt: skip
    saved = tmp_path / "config.json"
    saved.write_text(
        json.dumps(TrainConfig(data_path="d", split="s", out="o", lsp="npz", epochs=7).to_dict())
    )
    argv = ["--config", str(saved), "--batch-size", "3", "--no-amp", "--resume"]
    cfg, resume, overwrite = config_from_args(argv)
    assert (cfg.epochs, cfg.batch_size, cfg.amp, cfg.data_path, resume) == (7, 3, False, "d", "auto")
    assert not overwrite
    _, resume, overwrite = config_from_args(["--resume", "runs/x/last.pt", "--overwrite"])
    assert (resume, overwrite) == ("runs/x/last.pt", True)
    assert config_from_args([])[1] is None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


DDP_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from test_train_run import register_oracle
from fumet.train import main
register_oracle(Path({data!r}))
main(sys.argv[1:])
"""


def test_torchrun_two_ranks_agree_on_camera_height(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).resolve().parent), data=str(world)))
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
        "--master_port", str(free_port()), str(script), "--data-path", str(world), "--split", "synth",
        "--lsp", "npz", "--out", str(out), "--width", str(SIZE[0]), "--height", str(SIZE[1]),
        "--encoder", "world_oracle", "--pose-encoder", "resnet18", "--flip-prob", "0", "--jitter-prob", "0",
        "--batch-size", "1", "--num-workers", "0", "--epochs", "1", "--max-steps-per-epoch", "1",
        "--rig-mode", "rig", "--device", "cpu", "--log-every", "0", "--first-update-epoch", "0",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NO_ALBUMENTATIONS_UPDATE": "1", "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((out / f"bank_rank{r}.jsonl").read_text().splitlines()[-1]) for r in (0, 1)]
    assert ranks[0]["camera_height_m"] == ranks[1]["camera_height_m"]
    local = [ranks[r]["local_samples"]["2030_01_01"] for r in (0, 1)]
    assert [len(x) for x in local] == [1, 1] and local[0] != local[1]  # one different frame per rank
    single_process_median = float(np.median(local[0] + local[1]))
    assert ranks[0]["camera_height_m"]["2030_01_01"] == pytest.approx(single_process_median, rel=1e-12)
    assert json.loads((out / "metrics.jsonl").read_text())["frames"] == 2


def test_frozen_depth_epochs_train_only_the_pose(world: Path, tmp_path: Path) -> None:
    from fumet.networks import create_depth_net, create_pose_net

    cfg = config(world, tmp_path, epochs=1, freeze_depth_epochs=1, max_steps_per_epoch=1, pose_lr_scale=3.0)
    train(cfg)
    ckpt = torch.load(tmp_path / "last.pt", weights_only=False)
    torch.manual_seed(cfg.seed)
    depth0, pose0 = create_depth_net("resnet18"), create_pose_net("resnet18")
    for name, p in depth0.named_parameters():  # weights untouched (BatchNorm statistics may adapt)
        assert torch.equal(ckpt["depth"][name], p.detach()), name
    assert any(not torch.equal(ckpt["pose"][n], p.detach()) for n, p in pose0.named_parameters())
    assert [g["lr"] for g in ckpt["optimizer"]["param_groups"]] == pytest.approx([cfg.lr, 3.0 * cfg.lr])


def test_pose_candidates_compete_in_the_warm_up_without_touching_the_main_run(
    world: Path, tmp_path: Path
) -> None:
    plain = config(world, tmp_path / "k1", epochs=2, freeze_depth_epochs=1, max_steps_per_epoch=2,
                   pose_lr_scale=3.0)  # fmt: skip
    train(plain)
    three = dataclasses.replace(plain, out=str(tmp_path / "k3"), pose_candidates=3)
    train(three)
    k1, k3 = ([json.loads(x) for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
              for d in ("k1", "k3"))  # fmt: skip
    tally = k3[0]["pose_candidates"]
    assert len(tally["rec"]) == 3 and tally["steps"] == 1  # the second half of a two-step epoch
    assert tally["kept"] == int(np.argmin(tally["rec"]))
    assert "pose_candidates" not in k1[0] and "pose_candidates" not in k3[1]  # epoch 1 only
    # Candidate 0 is the K = 1 run itself: its epoch-1 losses are that run's, to the bit.
    assert k3[0]["rec"] == k1[0]["rec"]
    assert (k3[1]["rec"] == k1[1]["rec"]) == (tally["kept"] == 0)  # a kept candidate > 0 changes epoch 2
    with pytest.raises(ValueError, match="needs --freeze-depth-epochs >= 1"):
        TrainConfig(data_path="d", split="s", out="o", lsp="l", pose_candidates=2).validate()
    with pytest.raises(ValueError, match="pose_candidates must be >= 1"):
        TrainConfig(data_path="d", split="s", out="o", lsp="l", pose_candidates=0).validate()


def test_keep_best_installs_the_winning_pose_and_its_adam_state() -> None:
    from fumet.networks import create_pose_net
    from fumet.train import Models, PoseCandidates
    from lsp.utils.distributed import DistInfo

    info = DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    cfg = TrainConfig(data_path="d", split="s", out="o", lsp="l", encoder="resnet18", freeze_depth_epochs=1,
                      pose_candidates=3, channels_last=False)  # fmt: skip
    torch.manual_seed(0)
    main_pose = create_pose_net("resnet18")
    models = Models(nn.Identity(), main_pose, nn.Identity(), main_pose)  # type: ignore[arg-type]
    optimizer = torch.optim.Adam(main_pose.parameters(), lr=1e-3)
    candidates = PoseCandidates.build(cfg, info)
    frames = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    for net, opt in zip([main_pose, *candidates.nets], [optimizer, *candidates.optimizers], strict=True):
        axis_angle, translation = net(*frames)
        (axis_angle.sum() + translation.sum()).backward()
        opt.step()
    pairs = zip(candidates.modules[0].parameters(), candidates.modules[1].parameters(), strict=True)
    assert any(not torch.equal(a, b) for a, b in pairs)  # their own initialisations
    winner = candidates.modules[1]  # candidate 2
    candidates.record([0.3, 0.2, 0.1])
    tally = candidates.keep_best(models, optimizer, info)
    assert tally == {"rec": pytest.approx([0.3, 0.2, 0.1]), "kept": 2, "steps": 1}
    for (name, got), want in zip(main_pose.state_dict().items(), winner.state_dict().values(), strict=True):
        assert torch.equal(got, want), name
    for p_main, p_won in zip(main_pose.parameters(), winner.parameters(), strict=True):
        ours, theirs = optimizer.state[p_main], candidates.optimizers[1].state[p_won]
        assert torch.equal(ours["exp_avg"], theirs["exp_avg"]) and ours["exp_avg"] is not theirs["exp_avg"]


def test_road_masking_epochs_mask_the_road_in_the_warm_up_only(
    world: Path, tmp_path: Path, monkeypatch
) -> None:
    import fumet.train as fumet_train

    excluded: list[bool] = []  # per step: did the road skip the identity candidates of the automask?
    real = fumet_train.min_reprojection_loss

    def recording(*args, **kwargs):
        excluded.append(kwargs.get("identity_excluded") is not None)
        return real(*args, **kwargs)

    monkeypatch.setattr(fumet_train, "min_reprojection_loss", recording)
    cfg = config(world, tmp_path, epochs=2, max_steps_per_epoch=1, road_masking_epochs=1, scales=[0])
    assert not cfg.road_masking and [cfg.road_masked(e) for e in range(3)] == [True, False, False]
    train(cfg)
    assert excluded == [False, True]  # epoch 1 auto-masks the road like any pixel, epoch 2 is official
    with pytest.raises(ValueError, match="road_masking_epochs must be >= 0"):
        TrainConfig(data_path="d", split="s", out="o", lsp="l", road_masking_epochs=-1).validate()


def test_predict_writes_metric_depth_maps(world: Path, full_run: dict, tmp_path: Path) -> None:
    from PIL import Image

    from fumet.predict import colour_map, main

    frames = sorted(world.glob("*/*/image_02/data/*.jpg"))[:2]
    assert len(frames) == 2
    folder = tmp_path / "in"
    folder.mkdir()
    for f in frames:
        (folder / f"{f.parent.parent.parent.name}_{f.name}").write_bytes(f.read_bytes())
    (folder / "notes.txt").write_text("not an image, skipped by suffix")
    out = tmp_path / "out"
    main([str(folder), "--checkpoint", str(full_run["out"] / "last.pt"), "--out", str(out), "--figure"])
    cfg = TrainConfig.from_dict(torch.load(full_run["out"] / "last.pt", weights_only=False)["config"])
    for f in sorted(folder.glob("*.jpg")):
        w, h = Image.open(f).size
        depth = np.load(out / f"{f.stem}_depth.npy")
        assert depth.shape == (h, w) and depth.dtype == np.float32
        assert np.isfinite(depth).all()
        assert cfg.min_depth_m * 0.99 <= depth.min() and depth.max() <= cfg.max_depth_m * 1.01
        png = Image.open(out / f"{f.stem}_depth.png")
        assert png.mode == "RGB" and png.size == (w, h)
        assert Image.open(out / f"{f.stem}_figure.png").size[0] > 100
    # Near is bright, far is dark (magma on inverse depth).
    ramp = colour_map(np.linspace(2.0, 50.0, 64, dtype=np.float32).reshape(1, 64)).astype(float).sum(-1)[0]
    assert ramp[0] > ramp[-1] and np.all(np.diff(ramp) <= 1e-9)


def test_predict_errors_are_one_line(full_run: dict, tmp_path: Path) -> None:
    from fumet.predict import main

    image = tmp_path / "a.png"
    image.write_bytes(b"\x89PNG broken")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    cases = [
        ([str(image), "--checkpoint", str(tmp_path / "missing.pt")], "missing.pt: no such file"),
        ([str(image), "--checkpoint", str(bad)], "bad.pt: not a readable torch file"),
        ([str(tmp_path / "nowhere")], "nowhere: no such file or folder"),
        ([str(image), "--checkpoint", str(full_run["out"] / "last.pt")], "a.png: not a readable image"),
    ]
    for argv, message in cases:
        if "--checkpoint" not in argv:
            argv += ["--checkpoint", str(full_run["out"] / "last.pt")]
        with pytest.raises(SystemExit) as e:
            main([*argv, "--out", str(tmp_path / "out")])
        assert message in str(e.value) and "\n" not in str(e.value)


def test_tensorboard_has_curves_heights_and_a_depth_picture(full_run: dict) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(full_run["out"] / "tb"), size_guidance={"images": 0, "scalars": 0})
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    assert {"loss/rec", "loss/cam", "loss/aux", "schedule/lam_cam", "schedule/lr"} <= scalars
    assert any(t.startswith("camera_height_m/") for t in scalars)
    assert [e.step for e in events.Scalars("loss/rec")] == [1, 2]
    (first, second) = events.Images("depth/sample")
    assert (first.step, second.step) == (1, 2) and first.height == 2 * SIZE[1] and first.width == SIZE[0]


def test_warp_cannot_see_a_scale_shared_by_depth_and_translation() -> None:
    # Why --scale-parameter leaves the photometric loss alone: s D with s t warps every pixel alike.
    from fumet import geometry as G

    torch.manual_seed(0)
    K = torch.tensor([[[60.0, 0, 32], [0, 60.0, 16], [0, 0, 1]]])
    src = torch.rand(1, 3, 32, 64)
    depth = 5 + 10 * torch.rand(1, 1, 32, 64)
    axis_angle, t = torch.tensor([[0.01, -0.02, 0.005]]), torch.tensor([[0.1, -0.05, 0.8]])
    plain = G.warp_image(src, depth, K, torch.linalg.inv(K), G.transformation_from_parameters(axis_angle, t))
    T_scaled = G.transformation_from_parameters(axis_angle, 7.3 * t)
    scaled = G.warp_image(src, 7.3 * depth, K, torch.linalg.inv(K), T_scaled)
    assert torch.allclose(plain, scaled, atol=1e-5)


def test_scale_parameter_learns_the_metre_and_checkpoints_carry_it(world: Path, tmp_path: Path) -> None:
    from fumet.train import load_depth_model

    register_oracle(world)  # perfect geometry at 1/5 of the metre
    cfg = config(
        world,
        tmp_path,
        epochs=2,
        tau_mid=1,
        scale_losses="global",
        scale_parameter=True,
        scale_lr=0.5,
        **ORACLE,
    )
    result = train(cfg)
    for height in result["camera_height_m"].values():  # H* reads the geometry, whatever s is
        assert height == pytest.approx(TOY_CAMERA_HEIGHT_M, rel=H_STAR_REL_TOL)
    ckpt = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=False)
    log_s = ckpt["metric_log_scale"]
    assert log_s > 0.8  # moved from 0 towards log 5 = 1.61 (the oracle's depth is 5x short)
    _, loaded = load_depth_model(tmp_path / "last.pt")
    assert loaded.min_depth_m == pytest.approx(cfg.min_depth_m * np.exp(log_s), rel=1e-6)
    assert loaded.max_depth_m == pytest.approx(cfg.max_depth_m * np.exp(log_s), rel=1e-6)
    with pytest.raises(ValueError, match="--scale-parameter needs --scale-losses global"):
        config(world, tmp_path, scale_parameter=True).validate()
    # An option that would change nothing is refused (a 2026-12-18 ablation row trained it for nothing).
    with pytest.raises(ValueError, match="--aux-normalisation cars needs --scale-losses per-pixel"):
        config(world, tmp_path, scale_losses="global", aux_normalisation="cars").validate()


def _eval_scale_ratio(world: Path, checkpoint: Path, metric_scale: str) -> float:
    argv = ["--data-path", str(world), "--checkpoint", str(checkpoint), "--split", "synth", "--part", "train"]
    return run_eval([*argv, "--metric-scale", metric_scale])["scale_ratio_median"]


def test_scale_calibration_refits_the_metre_to_inference_mode(world: Path, tmp_path: Path) -> None:
    # Train mode gives 1.3x the depth of eval mode: the trained s fits training batches, so inference
    # (eval mode) with it is short by that factor; the refit on eval-mode frames must undo it.
    from fumet.calibrate import calibrate_checkpoint

    register_oracle(world, "world_oracle_bn", train_mode_factor=1.3)
    overrides = dict(epochs=3, tau_mid=1, scale_losses="global", scale_parameter=True, scale_lr=0.5)
    cfg = config(world, tmp_path / "run", **overrides, **{**ORACLE, "encoder": "world_oracle_bn"},
                 scale_calibration="inference")  # fmt: skip
    result = train(cfg)
    h_star = np.mean(list(result["camera_height_m"].values()))
    assert h_star == pytest.approx(TOY_CAMERA_HEIGHT_M, rel=H_STAR_REL_TOL)
    records = [json.loads(line) for line in (tmp_path / "run/metrics.jsonl").read_text().splitlines()]
    assert records[0]["calibration"] is not None  # first_update_epoch 0: H* after epoch 1
    ckpt_path = tmp_path / "run/last.pt"
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    assert ckpt["inference_log_scale"] == pytest.approx(records[-1]["calibration"]["log_scale"])
    # Eval mode with the refit is metric up to H*'s own error (a refit in train mode would be 1.3x off);
    # --metric-scale trained evaluates the trained s instead.
    truth = TOY_CAMERA_HEIGHT_M / h_star
    assert _eval_scale_ratio(world, ckpt_path, "inference") == pytest.approx(truth, rel=0.03)
    trained = _eval_scale_ratio(world, ckpt_path, "trained")
    assert trained / truth == pytest.approx(
        np.exp(ckpt["inference_log_scale"] - ckpt["metric_log_scale"]), rel=0.03
    )
    # fumet-calibrate afterwards gives what the option gave (the refit never feeds back into training).
    posthoc = calibrate_checkpoint(ckpt_path, tmp_path / "posthoc.pt")
    assert posthoc["log_scale"] == pytest.approx(ckpt["inference_log_scale"], abs=1e-6)
    with pytest.raises(ValueError, match="--scale-calibration inference needs --scale-parameter"):
        config(world, tmp_path, scale_calibration="inference").validate()


def test_fumet_calibrate_refuses_a_run_without_a_scale_parameter(full_run: dict, tmp_path: Path) -> None:
    from lsp.entry import run

    ckpt = full_run["out"] / "last.pt"
    before = ckpt.read_bytes()
    assert run("fumet-calibrate", ["--checkpoint", str(ckpt), "--out", str(tmp_path / "x.pt")]) == 2
    assert ckpt.read_bytes() == before and not (tmp_path / "x.pt").exists()


@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="needs a CPU with native bf16")
def test_cpu_bf16_autocasts_the_forward_pass_only(world: Path, tmp_path: Path, monkeypatch) -> None:
    import fumet.train as fumet_train

    seen: list[tuple[bool, torch.dtype, torch.dtype]] = []
    real = fumet_train.forward_batch

    def recording(*args, **kwargs):
        out = real(*args, **kwargs)
        seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"), out["disp"][0].dtype))
        return out

    monkeypatch.setattr(fumet_train, "forward_batch", recording)
    result = train(config(world, tmp_path, epochs=1, cpu_bf16=True))
    assert seen and all(on and dtype == torch.bfloat16 for on, dtype, _ in seen)
    assert {disp for *_, disp in seen} == {torch.float32}  # the sigmoid runs in fp32
    assert all(np.isfinite(h) for h in result["camera_height_m"].values())
    seen.clear()
    train(config(world, tmp_path / "fp32", epochs=1))  # the default: no autocast on a CPU
    assert seen and not any(on for on, *_ in seen)


def test_cpu_bf16_without_native_bf16_trains_in_fp32_and_says_so(
    world: Path, tmp_path: Path, monkeypatch, caplog
) -> None:
    import types

    import fumet.train as fumet_train

    monkeypatch.setattr(fumet_train, "cpu_has_native_bf16", lambda: False)
    fumet_train._warn_no_native_bf16.cache_clear()
    cpu = types.SimpleNamespace(device=torch.device("cpu"))
    with caplog.at_level("WARNING", logger="fumet.train"):
        assert fumet_train.autocast_dtype(config(world, tmp_path, cpu_bf16=True), cpu) is None
        assert fumet_train.autocast_dtype(config(world, tmp_path, cpu_bf16=True), cpu) is None
    assert caplog.text.count("no AMX or AVX-512 BF16") == 1  # said once, not every epoch
    fumet_train._warn_no_native_bf16.cache_clear()
