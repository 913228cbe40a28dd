import math

import pytest
import torch
import trimesh

from pipeline.deform import (
    DeformationNetwork,
    DeformError,
    DeformNetConfig,
    GraphConfig,
    build_deformation_graph,
    positional_encoding,
    skin,
    symmetric_from_6,
)
from pipeline.structures import TriMesh

SMALL = DeformNetConfig(width=32, depth=4, skips=(2,), pos_freqs=4, time_freqs=3)


def test_positional_encoding_values():
    x = torch.tensor([[0.25, -0.5, 1.0]])
    enc = positional_encoding(x, 2)
    assert enc.shape == (1, 3 * 5)
    want = [0.25, -0.5, 1.0]
    for k in range(2):
        want += [math.sin(2**k * math.pi * v) for v in (0.25, -0.5, 1.0)]
        want += [math.cos(2**k * math.pi * v) for v in (0.25, -0.5, 1.0)]
    # layout: x, then for each octave sin(3) and cos(3)
    torch.testing.assert_close(enc[0], torch.tensor(want), atol=1e-6, rtol=0)
    assert torch.equal(positional_encoding(x, 0), x)


def test_symmetric_from_6():
    m = symmetric_from_6(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    assert torch.equal(m, torch.tensor([[1.0, 4.0, 5.0], [4.0, 2.0, 6.0], [5.0, 6.0, 3.0]]))
    with pytest.raises(DeformError, match="last dimension 6"):
        symmetric_from_6(torch.zeros(5))


@pytest.mark.parametrize("eta_bias", [0.0, 2.0])
def test_step_zero_is_exactly_the_identity(eta_bias):
    cfg = DeformNetConfig(eta_bias_init=eta_bias)  # the default (paper-sized) network
    net = DeformationNetwork(cfg)
    p = torch.rand(50, 3) - 0.5
    tf = net(p, torch.tensor([0.0, 0.3, 1.0]))
    assert tf.frame_shape == (3,) and tf.n_nodes == 50
    assert torch.equal(tf.quat_wxyz, torch.tensor([1.0, 0, 0, 0]).expand(3, 50, 4))
    assert torch.equal(tf.S, torch.eye(3).expand(3, 50, 3, 3))
    assert torch.equal(tf.t, torch.zeros(3, 50, 3))
    torch.testing.assert_close(tf.eta, torch.full((3, 50), 1 / (1 + math.exp(-eta_bias))))


def test_scalar_time_gives_an_unbatched_pose():
    net = DeformationNetwork(SMALL)
    tf = net(torch.rand(7, 3), 0.5)
    assert tf.frame_shape == () and tf.quat_wxyz.shape == (7, 4)


def test_outputs_are_valid_after_training_noise():
    torch.manual_seed(0)
    net = DeformationNetwork(SMALL)
    for head in (net.head_rot, net.head_strain, net.head_trans, net.head_eta):
        torch.nn.init.normal_(head.weight, std=1.0)
    tf = net(torch.rand(20, 3), torch.linspace(0, 1, 5))
    torch.testing.assert_close(tf.quat_wxyz.norm(dim=-1), torch.ones(5, 20))
    torch.testing.assert_close(tf.S, tf.S.transpose(-1, -2))
    assert ((tf.eta > 0) & (tf.eta < 1)).all()
    # the time input matters: different τ give different transforms
    assert not torch.allclose(tf.t[0], tf.t[-1])


def test_gradients_reach_the_network_and_a_step_helps():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    mesh = TriMesh(torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces))
    graph = build_deformation_graph(mesh, GraphConfig(n_nodes=24, k=4, metric="euclidean"))
    torch.manual_seed(0)
    net = DeformationNetwork(SMALL)
    tau = torch.tensor([0.25, 0.75])
    angle = 0.3
    c, s = math.cos(angle), math.sin(angle)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    target = torch.stack([mesh.verts + 0.05, mesh.verts @ Rz.T])

    def loss_fn():
        out = skin(mesh.verts, graph, net(graph.node_positions, tau), "hybrid")
        return ((out.verts - target) ** 2).mean()

    loss0 = loss_fn()
    loss0.backward()
    for head in (net.head_rot, net.head_strain, net.head_trans):
        assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
        assert head.bias.grad.abs().sum() > 0
    # zero-initialised heads block the trunk's gradient at step 0 only
    assert net.layers[0].weight.grad.abs().sum() == 0
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(5):
        opt.step()
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
    assert net.layers[0].weight.grad.abs().sum() > 0
    assert loss.item() < 0.9 * loss0.item()


def test_network_validation():
    with pytest.raises(DeformError, match="skips"):
        DeformNetConfig(depth=3, skips=(3,))
    with pytest.raises(DeformError, match="width"):
        DeformNetConfig(width=0)
    net = DeformationNetwork(SMALL)
    with pytest.raises(DeformError, match="shape \\(P, 3\\)"):
        net(torch.zeros(5, 2), 0.0)
    with pytest.raises(DeformError, match="tau"):
        net(torch.zeros(5, 3), torch.zeros(2, 2))
    assert DeformNetConfig.from_dict(SMALL.to_dict()) == SMALL


def test_pivot_turns_each_node_about_it():
    """With ``pivot`` = c the translation is the head's plus (R − I)(p − c), R the node's
    rotation; without it the head's alone. The pivot survives the dict round trip."""
    import dataclasses

    from pipeline.conventions.rotations import quat_rotate

    torch.manual_seed(3)
    plain = DeformationNetwork(SMALL)
    for head in (plain.head_rot, plain.head_trans):  # a non-trivial output
        torch.nn.init.normal_(head.weight, std=0.3)
        torch.nn.init.normal_(head.bias, std=0.3)
    c = (0.1, -0.2, 0.3)
    piv = DeformationNetwork(dataclasses.replace(SMALL, pivot=c))
    piv.load_state_dict(plain.state_dict())
    p, tau = torch.randn(7, 3), torch.tensor([0.2, 0.9])
    a, b = plain(p, tau), piv(p, tau)
    torch.testing.assert_close(a.quat_wxyz, b.quat_wxyz)
    arm = p - torch.tensor(c)
    want = a.t + quat_rotate(a.quat_wxyz, arm.expand_as(a.t)) - arm
    torch.testing.assert_close(b.t, want)
    assert (b.t - a.t).abs().max() > 0.01
    cfg = dataclasses.replace(SMALL, pivot=c)
    assert DeformNetConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(DeformError, match="pivot"):
        DeformNetConfig(pivot=(0.0, float("nan"), 0.0))
