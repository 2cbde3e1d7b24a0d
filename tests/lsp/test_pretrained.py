"""``lsp-train --pretrained PATH``: a local timm state dict fills the backbone, the head stays new."""

from __future__ import annotations

from pathlib import Path

import pytest
import timm
import torch

from lsp import entry
from lsp.model import create_model, load_checkpoint
from lsp.train import TrainConfig, train

BACKBONE = "convnextv2_atto"


@pytest.fixture(scope="module")
def atto_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, torch.Tensor]]:
    """A timm ``convnextv2_atto`` state dict (with its 1000-class head) saved with ``torch.save``."""
    torch.manual_seed(123)
    reference = timm.create_model(BACKBONE, pretrained=False)
    state = {k: v.clone() for k, v in reference.state_dict().items()}
    path = tmp_path_factory.mktemp("weights") / "atto.pth"
    torch.save(state, path)
    return path, state


def test_backbone_comes_from_the_file_and_the_head_is_new(atto_file) -> None:
    path, state = atto_file
    torch.manual_seed(0)
    net = create_model(BACKBONE, pretrained=path)
    backbone = net.backbone.state_dict()
    assert set(backbone) == set(state) - {"head.fc.weight", "head.fc.bias"}
    for key, value in backbone.items():
        assert torch.equal(value, state[key]), key
    # The head is initialised exactly as without the file (same seed), not taken from it.
    torch.manual_seed(0)
    fresh = create_model(BACKBONE)
    for (k, a), b in zip(net.head.state_dict().items(), fresh.head.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    assert not torch.equal(fresh.backbone.stem[0].weight, backbone["stem.0.weight"])  # the file mattered


def test_training_starts_from_the_file_and_takes_steps(atto_file, train_dvm, tmp_path: Path) -> None:
    path, state = atto_file
    torch.set_num_threads(1)
    config = TrainConfig(
        data_root=str(train_dvm.root), out=str(tmp_path / "run"), pretrained=str(path), image_size=32,
        epochs=1, batch_size=8, max_images=24, warmup_epochs=0.0, workers=0, progress=False,
        tensorboard=False,
    )  # fmt: skip
    result = train(config)
    model, ckpt = load_checkpoint(result.last_path)
    assert ckpt["config"]["pretrained"] == str(path)
    trained = model.backbone.state_dict()
    assert result.metrics[-1]["train_loss"] > 0
    changed = [k for k, v in trained.items() if v.is_floating_point() and not torch.equal(v, state[k])]
    assert changed  # the optimiser moved the loaded weights
    # Small steps from the file's weights, not from a fresh random init.
    stem = trained["stem.0.weight"]
    assert (stem - state["stem.0.weight"]).abs().max() < 0.05 * state["stem.0.weight"].abs().max()


def test_a_file_of_another_backbone_is_a_one_line_error(
    train_dvm, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    wrong = tmp_path / "resnet18.pth"
    torch.save(timm.create_model("resnet18", pretrained=False).state_dict(), wrong)
    argv = ["--data-root", str(train_dvm.root), "--out", str(tmp_path / "run"), "--pretrained", str(wrong)]
    assert entry.run("lsp-train", argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("lsp-train: error: --pretrained weights")
    assert str(wrong) in err and f"not a {BACKBONE} state dict" in err
    assert "tensors missing (stem.0.weight" in err and "unexpected (conv1.weight" in err
    # A file of the right family but another size: shapes differ.
    femto = tmp_path / "femto.pth"
    torch.save(timm.create_model("convnextv2_femto", pretrained=False).state_dict(), femto)
    with pytest.raises(ValueError, match=r"of another shape \(stem\.0\.weight \(48, 3, 4, 4\) in the file"):
        create_model(BACKBONE, pretrained=femto)
    with pytest.raises(FileNotFoundError, match="no such file"):
        create_model(BACKBONE, pretrained=tmp_path / "missing.pth")


def test_any_timm_backbone_builds_and_loads_its_own_weights(tmp_path: Path) -> None:
    """Not only the paper's ConvNeXt V2: a ResNet (fast from random init on a CPU) builds, gives
    metres, and takes a timm ResNet state dict such as the depth pretraining's ``encoder.pth``."""
    torch.manual_seed(1)
    reference = timm.create_model("resnet18", pretrained=False)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    net = create_model("resnet18", pretrained=path, input_size=32).eval()
    assert torch.equal(net.backbone.conv1.weight, reference.conv1.weight)
    with torch.no_grad():
        metres = net(torch.zeros(2, 3, 32, 32))
    assert metres.shape == (2, 3) and torch.isfinite(metres).all()
    assert net.crop_spec.mean == tuple(reference.pretrained_cfg["mean"])


def test_an_unknown_backbone_name_is_a_one_line_error(
    train_dvm, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ValueError, match=r"backbone must be a timm model name .*'convnext_v9'"):
        create_model("convnext_v9")
    argv = ["--data-root", str(train_dvm.root), "--out", str(tmp_path / "run"), "--backbone", "convnext_v9"]
    assert entry.run("lsp-train", argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "convnext_v9" in err
