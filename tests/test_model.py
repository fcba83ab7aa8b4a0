"""The DSLP U-Net of docs/method.md §5: parameter counts, shapes, grid rule, input scaling."""

import json

import pytest
import torch

from agent.models.dslp import DslpNet, ModelArgs, count_parameters, network_input, parse_blocks
from replay.schema import LAYERS

torch.set_num_threads(1)


def test_parameter_count_matches_the_reference() -> None:
    paper = ModelArgs(in_channels=5, inputs=LAYERS[:5])  # the paper's five input channels
    assert count_parameters(DslpNet(paper)) == 1_379_221
    net = DslpNet()  # ours: nine, 4 x 16 x 3 x 3 more weights in the first convolution
    assert count_parameters(net) == 1_379_221 + 576
    assert count_parameters(net.encoder) == 686_928 + 576
    assert count_parameters(net.slp_decoder) == count_parameters(net.dp_decoder) == 345_536
    assert count_parameters(net.slp_head) + count_parameters(net.dp_head) == 1_221


@pytest.mark.parametrize("side", [128, 256])
def test_output_shapes(side: int) -> None:
    net = DslpNet().eval()
    with torch.inference_mode():
        out = net(torch.zeros(1, 9, side, side))
    assert out.slp.shape == (1, 1, side, side)
    assert out.dp.shape == (1, 36, side, side)


def test_grid_must_be_a_multiple_of_128() -> None:
    with pytest.raises(ValueError, match="multiple of 128"):
        DslpNet()(torch.zeros(1, 9, 192, 192))


def test_args_round_trip_and_rebuild_the_same_shapes() -> None:
    args = ModelArgs(encoder="2x8,1x16", decoder="1x8,2x8", features=4, bins=12)
    assert ModelArgs.from_dict(args.to_dict()) == args
    assert ModelArgs.from_dict(json.loads(json.dumps(args.to_dict()))) == args  # as a manifest carries them
    a, b = DslpNet(args), DslpNet(ModelArgs.from_dict(args.to_dict()))
    assert {k: v.shape for k, v in a.state_dict().items()} == {k: v.shape for k, v in b.state_dict().items()}
    out = a.eval()(torch.zeros(2, 9, 4, 4))
    assert out.dp.shape == (2, 12, 4, 4)
    assert args.multiple_px == 2


def test_bad_block_spec_is_refused() -> None:
    assert parse_blocks("1x16, 2x32") == [(1, 16), (2, 32)]
    with pytest.raises(ValueError, match="write LxF"):
        parse_blocks("1x16,x32")


def test_network_input_scales_and_masks_intensity() -> None:
    bev = torch.zeros(1, 9, 1, 3)
    bev[0, 0] = torch.tensor([0.5, 0.9, 0.2])  # road: unobserved, road, not road
    bev[0, 1] = torch.tensor([0.027, 0.8, 0.9])  # eps
    bev[0, 2:5] = 1.0
    bev[0, 5] = torch.tensor([0.9, 0.5, 0.3])  # ground: ground, unobserved, not ground
    bev[0, 6] = torch.tensor([0.8, 0.027, 0.9])  # the lidar's intensity
    bev[0, 7:] = 0.25
    x = network_input(bev)
    assert torch.allclose(x[0, 0, 0], torch.tensor([0.0, 0.8, -0.6]))
    assert torch.allclose(x[0, 1, 0], torch.tensor([0.0, 0.6, 0.0]))  # eps := 0.5 where r <= 0.5
    assert torch.equal(x[0, 2:5], torch.ones(3, 1, 3))
    assert torch.allclose(x[0, 5, 0], torch.tensor([0.8, 0.0, -0.4]))
    assert torch.allclose(x[0, 6, 0], torch.tensor([0.6, 0.0, 0.0]))  # intensity := 0.5 where ground <= 0.5
    assert torch.equal(x[0, 7:], torch.full((2, 1, 3), -0.5))
    assert bev[0, 1, 0, 0] == pytest.approx(0.027) and bev[0, 6, 0, 1] == pytest.approx(0.027)  # input untouched
