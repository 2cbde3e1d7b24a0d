"""fumet-pretrain (scale-free supervised pretraining) and the per-epoch diagnostics, on a tiny world."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from fumet.data import NO_AUGMENT, KittiRawDataset, resolve_split_dir
from fumet.diagnostics import epoch_diagnostics, true_translation_m
from fumet.lsp_client import official_car_heights
from fumet.networks import DepthNet, create_depth_net, create_pose_net
from fumet.pretrain import main as pretrain_main
from fumet.pretrain import scale_invariant_loss
from synth import fumet_synth

SIZE = (128, 64)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("world")
    argv = ["--out", str(out), "--sequences", "2", "--frames", "8", "--width", "128", "--height", "64"]
    assert fumet_synth.main([*argv, "--camera-heights", "1.4,1.8", "--seed", "3"]) == 0
    return out


def test_scale_invariant_loss_ignores_the_unit() -> None:
    gen = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 1, 8, 8, generator=gen) * 30 + 1
    gt[0, 0, :2] = 0  # no ground truth there
    pred = gt.clamp_min(1.0) * torch.exp(0.1 * torch.randn(2, 1, 8, 8, generator=gen))
    base = scale_invariant_loss(pred, gt, anchor=0.0)
    for c in (1e-3, 0.5, 7.0):
        assert torch.allclose(scale_invariant_loss(pred * c, gt, anchor=0.0), base, rtol=1e-4)
    assert scale_invariant_loss(gt * 3.0, gt, anchor=0.0).item() < 1e-3  # exact up to scale
    valid = gt > 0
    log_mean = torch.stack([torch.log(p[v]).mean() for p, v in zip(pred, valid, strict=True)])
    unit = pred / torch.exp(log_mean).view(-1, 1, 1, 1)  # geometric mean 1 over the valid pixels ...
    assert scale_invariant_loss(unit, gt, anchor=1.0).item() == pytest.approx(base.item(), abs=0.05)
    assert scale_invariant_loss(unit * 5, gt, anchor=1.0).item() > base.item() + 1.0  # ... the anchor


def test_pretrain_writes_weights_that_fumet_train_loads(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "pre"
    argv = ["--data-path", str(world), "--out", str(out), "--width", "128", "--height", "64"]
    assert pretrain_main([*argv, "--steps", "3", "--batch-size", "2", "--checkpoint-every", "2"]) == 0
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [2, 3] and all(np.isfinite(x["loss"]) for x in lines)
    state = torch.load(out / "depth.pt", weights_only=False)
    depth = create_depth_net("resnet18", pretrained=out / "encoder.pth")
    depth.load_state_dict(state["depth"])
    pose = create_pose_net("resnet18", pretrained=out / "encoder.pth")
    # The pose encoder starts from the same weights (conv1 tiled over 6 channels and halved).
    w = state["depth"]["encoder.conv1.weight"]
    assert torch.allclose(pose.encoder.conv1.weight, torch.cat([w, w], 1) / 2, atol=1e-6)
    assert torch.equal(pose.encoder.layer4[1].conv2.weight, state["depth"]["encoder.layer4.1.conv2.weight"])
    # Resume continues the step count; a missing checkpoint is a one-line error.
    assert pretrain_main([*argv, "--steps", "4", "--batch-size", "2", "--resume"]) == 0
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 4
    with pytest.raises(SystemExit, match=r"last\.pt: no such file"):
        pretrain_main([*argv, "--out", str(tmp_path / "none"), "--resume"])


class TruthDepthNet(DepthNet):
    """Test double: the world's exact depth of a frame (looked up by its pixels) divided by ``unit``."""

    def __init__(self, dataset: KittiRawDataset, unit: float) -> None:
        super().__init__()
        self.unit = unit
        self.dummy = nn.Parameter(torch.zeros(()))
        self.table = {}
        for i, record in enumerate(dataset.records):
            gt = torch.from_numpy(np.load(dataset.depth_gt_path(record)))
            key = (dataset[i]["image"][0] * 255).round().to(torch.uint8).numpy().tobytes()
            self.table[key] = torch.where(gt > 0, gt, torch.full_like(gt, 90.0)) / unit

    def forward(self, image: torch.Tensor) -> dict[tuple[str, int], torch.Tensor]:
        keys = [(im * 255).round().to(torch.uint8).numpy().tobytes() for im in image]
        depth = torch.stack([self.table[k] for k in keys]).unsqueeze(1)
        disp = ((1.0 / depth - 0.01) / (10.0 - 0.01)).clamp(0, 1)  # inverse of disp_to_depth(0.1, 100)
        return {("disp", 0): F.avg_pool2d(disp, 1)}


def test_diagnostics_of_an_exact_but_unscaled_network_are_one(world: Path) -> None:
    ds = KittiRawDataset.from_split(
        world, resolve_split_dir(world, "synth"), "train", size=SIZE, frame_offsets=(0, 1), augment=NO_AUGMENT
    )
    ds.set_car_heights(official_car_heights(ds))
    assert true_translation_m(ds, 0) == pytest.approx(1.0, abs=0.15)  # about 1 m per frame
    d = epoch_diagnostics(TruthDepthNet(ds, unit=4.0), None, ds, torch.device("cpu"), max_frames=32)
    assert d is not None and d["frames"] == len(ds)
    assert d["scale_ratio"] == pytest.approx(4.0, rel=1e-3)
    assert d["abs_rel_median"] < 2e-3
    assert d["road_height_ratio"] == pytest.approx(1.0, abs=1e-3)
    if d["silhouette_cars"]:
        assert d["silhouette_ratio"] == pytest.approx(1.0, abs=1e-2)
    assert d["translation_ratio"] is None  # no pose network given
