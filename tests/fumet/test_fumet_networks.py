"""Shape and plumbing tests of the Monodepth2 depth and pose networks (small, CPU)."""

from __future__ import annotations

import pytest
import timm
import torch

from fumet import networks as N


@pytest.fixture(scope="module")
def depth_net() -> N.DepthNet:
    torch.manual_seed(0)
    return N.create_depth_net("resnet18").eval()


def test_depth_net_outputs_four_scales(depth_net: N.DepthNet) -> None:
    with torch.no_grad():
        out = depth_net(torch.rand(1, 3, 96, 320))
    assert set(out) == {("disp", s) for s in range(4)}
    for s in range(4):
        disp = out[("disp", s)]
        assert disp.shape == (1, 1, 96 // 2**s, 320 // 2**s)
        assert (disp >= 0).all() and (disp <= 1).all()
    assert isinstance(depth_net, N.DepthNet)


def test_pose_net_outputs_axis_angle_and_translation() -> None:
    net = N.create_pose_net("resnet18").eval()
    with torch.no_grad():
        axis_angle, translation = net(torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96))
    assert axis_angle.shape == (2, 3) and translation.shape == (2, 3)
    assert net.encoder.conv1.weight.shape[1] == 6


def test_disp_to_depth_range() -> None:
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = N.disp_to_depth(disp, 0.1, 100.0)
    assert torch.allclose(depth[[0, 2]], torch.tensor([100.0, 0.1]))
    assert torch.allclose(scaled * depth, torch.ones(3))


def test_local_pretrained_weights_load_and_missing_file_fails(tmp_path) -> None:
    torch.manual_seed(3)
    reference = timm.create_model("resnet18", pretrained=False)
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    net = N.create_depth_net("resnet18", pretrained=path)
    assert torch.equal(net.encoder.layer1[0].conv1.weight, reference.layer1[0].conv1.weight)
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        N.create_depth_net("resnet18", pretrained=tmp_path / "missing.pth")
    with pytest.raises(ValueError, match="unknown depth network"):
        N.create_depth_net("vgg11")


def test_registry_plugs_in_other_depth_nets() -> None:
    class Flat(N.DepthNet):
        def forward(self, image: torch.Tensor) -> dict[tuple[str, int], torch.Tensor]:
            B, _, H, W = image.shape
            return {("disp", s): torch.full((B, 1, H >> s, W >> s), 0.5) for s in self.scales}

    N.register_depth_net("flat_test", lambda pretrained=None, **kw: Flat())
    assert "flat_test" in N.depth_net_names()
    out = N.create_depth_net("flat_test")(torch.zeros(1, 3, 32, 64))
    assert out[("disp", 3)].shape == (1, 1, 4, 8)


def test_resnet50_depth_net_uses_its_wider_encoder() -> None:
    net = N.create_depth_net("resnet50").eval()
    assert net.encoder.feature_info.channels() == [64, 256, 512, 1024, 2048]
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 64))
    assert out[("disp", 0)].shape == (1, 1, 64, 64)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_networks_run_on_cuda(depth_net: N.DepthNet) -> None:
    net = depth_net.cuda()
    with torch.no_grad():
        out = net(torch.rand(2, 3, 96, 320, device="cuda"))
    assert out[("disp", 0)].is_cuda and out[("disp", 3)].shape == (2, 1, 12, 40)
    depth_net.cpu()
