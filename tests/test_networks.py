"""PGAs-Net and O-PointNet: shapes, gradients, overfitting a tiny batch, checkpoint round trips, bad input
and bad weights files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cell.errors import InputError
from perception.o_pointnet import OPointNet, check_cloud, point_features, width_centres
from perception.pgas_net import PGAsNet, check_tiles
from perception.weights import WeightsError, load_weights, save_weights

torch.set_num_threads(2)


def small_pointnet(**kw) -> OPointNet:
    return OPointNet(npoints=(64, 32, 8), k=16, **kw)


def test_pgas_net_shapes_and_gradients():
    torch.manual_seed(0)
    net = PGAsNet()
    x = torch.randn(5, 1, 32, 32, requires_grad=True)
    y = net(x)
    assert y.shape == (5,)
    y.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is not None for p in net.parameters())
    # The architecture the issue names: conv 9x9, 5x5, pool, 3x3, 3x3, pool, fc 1024, fc 1024.
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size for c in convs] == [(9, 9), (5, 5), (3, 3), (3, 3)]
    fcs = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [f.out_features for f in fcs] == [1024, 1024, 1]


def test_pgas_net_overfits_a_tiny_batch():
    torch.manual_seed(0)
    net = PGAsNet(fc=64)
    x = torch.randn(16, 1, 32, 32)
    y = (torch.arange(16) % 2).float()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(150):
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x), y)
        loss.backward()
        opt.step()
    net.eval()
    assert ((net(x) > 0).float() == y).all()


def test_o_pointnet_shapes_and_gradients():
    torch.manual_seed(0)
    net = small_pointnet()
    x = torch.randn(2, 256, 7) * 0.03
    x.requires_grad_(True)
    s, w = net(x)
    assert s.shape == (2, 256) and w.shape == (2, 256, 10)
    (s.sum() + w.sum()).backward()
    assert torch.isfinite(x.grad).all()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)


@pytest.mark.slow
def test_o_pointnet_overfits_a_tiny_batch():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (2, 256, 3))
    feats = np.concatenate([pts, np.tile([0, 0, 1.0], (2, 256, 1)), pts[..., 2:3] + 0.05], axis=-1)
    x = torch.tensor(feats, dtype=torch.float32)
    # Positives: points with x > 0.03 (a learnable, spatial rule); their width class: 3.
    labels = torch.tensor(pts[..., 0] > 0.03, dtype=torch.float32)
    width_cls = torch.full((2, 256), 3)
    net = small_pointnet()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(250):
        opt.zero_grad()
        s, w = net(x)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(s, labels, pos_weight=torch.tensor(3.0))
        pos = labels > 0
        loss = loss + torch.nn.functional.cross_entropy(w[pos], width_cls[pos])
        loss.backward()
        opt.step()
    net.eval()
    with torch.inference_mode():
        s, w = net(x)
    acc = ((s > 0).float() == labels).float().mean().item()
    assert acc > 0.95
    assert (w[labels > 0].argmax(-1) == 3).float().mean().item() > 0.95


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(1)
    net = small_pointnet().eval()
    hp = {"npoints": [64, 32, 8], "k": 16}
    path = save_weights(net, "o_pointnet", hp, tmp_path / "o.pt", meta={"seed": 1})
    net2, meta = load_weights(path, "o_pointnet")
    x = torch.randn(1, 128, 7) * 0.03
    with torch.inference_mode():
        a, b = net(x), net2(x)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert meta == {"seed": 1}
    pg = PGAsNet(fc=32).eval()
    p2 = save_weights(pg, "pgas_net", {"fc": 32}, tmp_path / "p.pt")
    pg2, _ = load_weights(p2, "pgas_net", expect={"tile_pixels": 32})
    t = torch.randn(3, 1, 32, 32)
    with torch.inference_mode():
        assert torch.equal(pg(t), pg2(t))


def test_bad_weights_files_give_clear_errors(tmp_path):
    with pytest.raises(WeightsError, match="does not exist.*perception.train pga"):
        load_weights(tmp_path / "missing.pt", "pgas_net")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file at all")
    with pytest.raises(WeightsError, match="truncated or corrupt"):
        load_weights(bad, "pgas_net")
    good = save_weights(PGAsNet(fc=32), "pgas_net", {"fc": 32}, tmp_path / "p.pt")
    half = tmp_path / "half.pt"
    half.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(WeightsError, match="truncated or corrupt"):
        load_weights(half, "pgas_net")
    with pytest.raises(WeightsError, match="'pgas_net' weights, but a 'o_pointnet'"):
        load_weights(good, "o_pointnet")
    with pytest.raises(WeightsError, match="tile_pixels"):
        save_weights(PGAsNet(tile_pixels=16, fc=32), "pgas_net", {"tile_pixels": 16, "fc": 32}, tmp_path / "s.pt")
        load_weights(tmp_path / "s.pt", "pgas_net", expect={"tile_pixels": 32})


def test_bad_inputs_are_rejected_clearly():
    with pytest.raises(InputError, match=r"\(B, 1, 32, 32\)"):
        check_tiles(np.zeros((4, 1, 16, 16)), 32)
    with pytest.raises(InputError, match="NaN"):
        check_tiles(np.full((2, 32, 32), np.nan), 32)
    with pytest.raises(InputError, match="empty"):
        check_tiles(np.zeros((0, 32, 32)), 32)
    assert check_tiles(np.zeros((2, 32, 32)), 32).shape == (2, 1, 32, 32)
    with pytest.raises(InputError, match=r"\(B, N, 7\)"):
        check_cloud(np.zeros((1, 500, 3)), 4)
    with pytest.raises(InputError, match="at least"):
        check_cloud(np.zeros((1, 10, 7)), 4)
    x = np.zeros((1, 500, 7))
    x[0, 3, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        check_cloud(x, 4)


def test_point_features_and_width_classes():
    pts = np.array([[0.7, 0.0, 0.02], [0.72, 0.0, 0.04]])
    f = point_features(pts, np.array([[1.0, 0, 0], [0, 0, 1.0]]), floor_z=0.0)
    np.testing.assert_allclose(f[:, :3], [[-0.01, 0, -0.01], [0.01, 0, 0.01]], atol=1e-7)
    np.testing.assert_allclose(f[:, 6], [0.02, 0.04], atol=1e-7)
    np.testing.assert_allclose(width_centres(0.11), (np.arange(10) + 0.5) * 0.011)
