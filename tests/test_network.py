"""The 2D3D-MatchNet models and loss (mmn.network)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mmn import network
from mmn.errors import CheckpointError, ConfigError, DataFormatError, MissingFileError
from mmn import configs
from mmn.network import (TORCHVISION_VGG16_INDEX, MatchNet, ModelConfig, euclidean_distance,
                         fill_zero_padding, hardest_negative_distances, load_vgg16_weights,
                         parameter_counts, shape_trace, soft_margin_triplet_loss, triplet_loss)


def _patches(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, 128, 128), generator=g, dtype=torch.uint8)


def _volumes(n, num_points, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, num_points, 3, generator=g) * 0.4


# ------------------------------------------------------------------------------------------- loss
def test_loss_value_and_gradient_match_hand_computation():
    alpha = 5.0
    p = torch.tensor([[0.6, 0.8], [1.0, 0.0]], dtype=torch.float64, requires_grad=True)
    q_pos = torch.tensor([[0.0, 1.0], [0.8, 0.6]], dtype=torch.float64, requires_grad=True)
    q_neg = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64, requires_grad=True)
    loss, d_pos, d_neg = triplet_loss(p, q_pos, q_neg, alpha=alpha)
    loss.backward()

    # by hand: d = sqrt(sum (a - b)^2); L = 1/B sum ln(1 + exp(alpha (d_pos - d_neg)))
    pv, qp, qn = p.detach().numpy(), q_pos.detach().numpy(), q_neg.detach().numpy()
    dp = [math.sqrt(sum((pv[i][j] - qp[i][j]) ** 2 for j in range(2))) for i in range(2)]
    dn = [math.sqrt(sum((pv[i][j] - qn[i][j]) ** 2 for j in range(2))) for i in range(2)]
    assert dp == pytest.approx([math.sqrt(0.36 + 0.04), math.sqrt(0.04 + 0.36)])
    assert dn == pytest.approx([math.sqrt(0.16 + 0.64), math.sqrt(1.0 + 1.0)])
    expected = sum(math.log(1 + math.exp(alpha * (dp[i] - dn[i]))) for i in range(2)) / 2
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-12)
    assert d_pos.detach().numpy() == pytest.approx(dp)
    assert d_neg.detach().numpy() == pytest.approx(dn)

    # dL/d d_pos_i = alpha/B * sigmoid(alpha (d_pos_i - d_neg_i)); d d/d a = (a - b)/d
    for i in range(2):
        w = alpha / 2 / (1 + math.exp(-alpha * (dp[i] - dn[i])))
        grad_qp = [-w * (pv[i][j] - qp[i][j]) / dp[i] for j in range(2)]
        grad_qn = [w * (pv[i][j] - qn[i][j]) / dn[i] for j in range(2)]
        grad_p = [-(grad_qp[j] + grad_qn[j]) for j in range(2)]
        assert q_pos.grad[i].numpy() == pytest.approx(grad_qp, rel=1e-10)
        assert q_neg.grad[i].numpy() == pytest.approx(grad_qn, rel=1e-10)
        assert p.grad[i].numpy() == pytest.approx(grad_p, rel=1e-10)


def test_loss_is_numerically_stable_for_extreme_arguments():
    d_pos = torch.tensor([1000.0, 0.0, 2.0], requires_grad=True)
    d_neg = torch.tensor([0.0, 1000.0, 2.0], requires_grad=True)
    loss = soft_margin_triplet_loss(d_pos, d_neg, alpha=5.0)
    loss.backward()
    # ln(1 + e^5000) = 5000 (to fp32 precision), ln(1 + e^-5000) = 0, ln 2 for a tie
    assert float(loss.detach()) == pytest.approx((5000.0 + 0.0 + math.log(2)) / 3, rel=1e-6)
    assert torch.isfinite(d_pos.grad).all() and torch.isfinite(d_neg.grad).all()
    assert d_pos.grad.numpy() == pytest.approx([5 / 3, 0.0, 2.5 / 3], abs=1e-6)


def test_distance_has_a_finite_gradient_at_zero():
    a = torch.tensor([[0.3, -0.2, 0.5]], requires_grad=True)
    b = a.detach().clone()
    d = euclidean_distance(a, b)
    d.sum().backward()
    assert float(d.detach()) == pytest.approx(0.0, abs=1e-5)
    assert torch.isfinite(a.grad).all()
    # and it is exact away from zero
    assert float(euclidean_distance(torch.tensor([[3.0, 4.0]]), torch.zeros(1, 2))) == pytest.approx(5.0)


def test_hardest_negative_excludes_the_same_keypoint_and_falls_back():
    anchor = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    cands = torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0], [-1.0, 0.0]])
    anchor_ids = torch.tensor([7, 9])
    cand_ids = torch.tensor([7, 8, 9, 9])
    fallback = torch.tensor([-1.0, -2.0])
    d = hardest_negative_distances(anchor, cands, anchor_ids, cand_ids, fallback)
    # anchor 0 (id 7): closest other id is candidate 1 (0.8, 0.6) at sqrt(0.04 + 0.36)
    # anchor 1 (id 9): candidates 0 (id 7) at sqrt 2 and 1 (id 8) at sqrt(0.64 + 0.16)
    assert d.numpy() == pytest.approx([math.sqrt(0.4), math.sqrt(0.8)], rel=1e-5)
    only_same = hardest_negative_distances(anchor[:1], cands[:1], anchor_ids[:1], cand_ids[:1], fallback[:1])
    assert only_same.numpy() == pytest.approx([-1.0])


def test_all_negatives_loss_matches_a_hand_computation():
    anchor = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    q_pos = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    q_neg = torch.tensor([[-1.0, 0.0], [0.8, 0.6]])
    ids, neg_ids = torch.tensor([3, 4]), torch.tensor([4, 5])
    loss, d_pos, d_neg = triplet_loss(anchor, q_pos, q_neg, alpha=5.0, volume_id=ids, neg_volume_id=neg_ids,
                                      all_negatives=True)
    cands = np.array([[0.6, 0.8], [0.0, 1.0], [-1.0, 0.0], [0.8, 0.6]])
    cand_ids = [3, 4, 4, 5]
    dp = [math.dist([1, 0], [0.6, 0.8]), 0.0]
    terms, means = [], []
    for a, (x, i) in enumerate(zip([[1.0, 0.0], [0.0, 1.0]], [3, 4])):
        ds = [math.dist(x, c) for c, j in zip(cands, cand_ids) if j != i]   # every other keypoint's volume
        terms += [math.log1p(math.exp(5.0 * (dp[a] - d))) for d in ds]
        means.append(sum(ds) / len(ds))
    assert float(loss) == pytest.approx(sum(terms) / len(terms), rel=1e-5)
    assert d_pos.numpy() == pytest.approx(dp, abs=1e-5)
    assert d_neg.numpy() == pytest.approx(means, rel=1e-5)
    with pytest.raises(ConfigError):
        triplet_loss(anchor, q_pos, q_neg, all_negatives=True)
    with pytest.raises(ConfigError):
        triplet_loss(anchor, q_pos, q_neg, volume_id=ids, neg_volume_id=neg_ids, all_negatives=True,
                     hard_negatives=True)


def test_triplet_loss_hard_negatives_need_ids_and_are_never_easier():
    g = torch.Generator().manual_seed(3)
    p, qp, qn = (torch.nn.functional.normalize(torch.randn(8, 16, generator=g), dim=1) for _ in range(3))
    ids = torch.arange(8)
    with pytest.raises(ConfigError):
        triplet_loss(p, qp, qn, hard_negatives=True)
    easy, _, d_easy = triplet_loss(p, qp, qn)
    hard, _, d_hard = triplet_loss(p, qp, qn, hard_negatives=True, volume_id=ids, neg_volume_id=ids + 100)
    assert (d_hard <= d_easy + 1e-6).all()
    assert float(hard) >= float(easy)


# ------------------------------------------------------------------------------------------ models
@pytest.mark.parametrize("preset", ["tiny", "cpu", "paper"])
def test_shapes_through_both_branches(preset):
    cfg = configs.get("model", preset)
    model = MatchNet(cfg).eval()
    with torch.no_grad():
        p, q_pos, q_neg = model(_patches(2), _volumes(2, cfg.num_points), _volumes(2, cfg.num_points, 1))
    for out in (p, q_pos, q_neg):
        assert out.shape == (2, cfg.descriptor_dim)
        assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)
    trace = shape_trace(model)
    img = dict(trace["image_branch"])
    s, w = cfg.patch_size, cfg.image_width
    c4 = max(1, round(512 * w))
    assert img["input (preprocessed)"] == (2, 3, s, s)
    assert img["pool3 (2x2 max)"] == (2, max(1, round(256 * w)), s // 8, s // 8)
    assert img[f"conv4_3 ({c4}->{c4}) + relu"] == (2, c4, s // 8, s // 8)   # no pool after conv4
    assert img["global average pool"] == (2, c4)
    assert trace["image_branch"][-1] == ("l2 normalise", (2, cfg.descriptor_dim))
    pts = dict(trace["point_branch"])
    assert pts["max pool"] == (2, max(1, round(1024 * cfg.point_width)))
    assert ("input T-Net (transform)" in pts) == cfg.input_tnet
    assert ("feature T-Net (transform)" in pts) == cfg.feature_tnet
    if cfg.feature_tnet:
        c64 = max(1, round(64 * cfg.point_width))
        assert pts["feature T-Net (transform)"] == (2, c64, c64)
    assert trace["point_branch"][-1] == ("l2 normalise", (2, cfg.descriptor_dim))
    assert sum(1 for n, _ in trace["image_branch"] if n.startswith("conv")) == 10


def test_paper_preset_is_the_authors_architecture():
    cfg = configs.get("model", "paper")
    assert (cfg.patch_size, cfg.num_points, cfg.image_width, cfg.point_width, cfg.descriptor_dim) == (128, 1024, 1, 1, 128)
    assert cfg.input_tnet and cfg.feature_tnet and not cfg.batch_norm and cfg.input_norm == "caffe"
    assert cfg.dropout == pytest.approx(0.3)
    model = MatchNet(cfg)
    counts = parameter_counts(model)
    # VGG16 conv1_1..conv4_3, counted independently: sum of c_in * c_out * 9 + c_out
    chans = [3, 64, 64, 128, 128, 256, 256, 256, 512, 512, 512]
    vgg = sum(a * b * 9 + b for a, b in zip(chans[:-1], chans[1:]))
    assert counts["image_branch"]["conv1_1..conv4_3"] == vgg == 7_635_264
    assert counts["image_branch"]["fc1"] == 512 * 512 + 512
    assert counts["image_branch"]["fc2"] == 512 * 128 + 128
    # PointNet trunk without T-Nets: 3-64-64 | 64-64-128-1024
    trunk = (3 * 64 + 64) + (64 * 64 + 64) + (64 * 64 + 64) + (64 * 128 + 128) + (128 * 1024 + 1024)
    assert counts["point_branch"]["mlp 64-64"] + counts["point_branch"]["mlp 64-128-1024"] == trunk
    assert counts["total"]["total"] == sum(p.numel() for p in model.parameters())
    for name in configs.names("model"):
        assert configs.get("model", name).differs_from_paper, name


def test_the_two_3d_branches_share_weights():
    cfg = configs.get("model", "tiny")
    model = MatchNet(cfg).eval()
    point_modules = [m for m in model.modules() if isinstance(m, network.PointBranch)]
    assert len(point_modules) == 1 and point_modules[0] is model.point_branch
    pos, neg = _volumes(3, cfg.num_points, 1), _volumes(3, cfg.num_points, 2)
    with torch.no_grad():
        _, q_pos, q_neg = model(_patches(3), pos, neg)
        assert torch.allclose(q_pos, model.point_branch(pos), atol=1e-6)
        assert torch.allclose(q_neg, model.point_branch(neg), atol=1e-6)
    # a loss on the negative descriptors alone trains the same parameters as one on the positives
    _, q_pos, q_neg = model(_patches(3), pos, neg)
    q_neg.sum().backward()
    grads = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert grads and all(n.startswith("point_branch.") for n in grads)


def test_repeat_padding_leaves_the_descriptor_of_the_real_points():
    cfg = configs.get("model", "tiny").replace(batch_norm=False)
    model = MatchNet(cfg).eval()
    with torch.no_grad():   # trained biases (at init they are 0, and a point at the origin is inert)
        g = torch.Generator().manual_seed(5)
        for name, param in model.point_branch.named_parameters():
            if name.endswith("bias"):
                param.add_(torch.randn(param.shape, generator=g) * 0.1)
    real = _volumes(1, 50, 4)[0] * 0.25 + torch.tensor([0.7, 0.0, 0.2])   # a surface beside the keypoint
    padded = torch.zeros(1, cfg.num_points, 3)
    padded[0, :50] = real
    filled = fill_zero_padding(padded)
    assert torch.equal(filled[0, :50], real)
    assert (filled != 0).any(-1).all()
    rows = {tuple(r) for r in filled[0].tolist()}
    assert rows == {tuple(r) for r in real.tolist()}
    with torch.no_grad():
        d_padded = model.point_branch(padded)
        d_real = model.point_branch(real.unsqueeze(0))
        zero_mode = MatchNet(cfg.replace(pad_mode="zero")).eval()
        zero_mode.load_state_dict(model.state_dict())
        d_zero = zero_mode.point_branch(padded)
    assert torch.allclose(d_padded, d_real, atol=1e-6)
    assert not torch.allclose(d_zero, d_real, atol=1e-4)  # the authors' zeros act as a point at the keypoint
    # an all-zero volume stays as it is (nothing to repeat), full volumes are untouched
    assert torch.equal(fill_zero_padding(torch.zeros(1, 5, 3)), torch.zeros(1, 5, 3))
    full = _volumes(2, 7)
    assert fill_zero_padding(full) is full


def test_preprocess_caffe_and_torchvision_conventions():
    model = MatchNet(configs.get("model", "paper"))
    patch = torch.zeros(1, 3, 128, 128, dtype=torch.uint8)
    patch[0, 0], patch[0, 1], patch[0, 2] = 200, 100, 50   # R, G, B
    x = model.image_branch.preprocess(patch)
    assert x.shape == (1, 3, 128, 128)
    # caffe: channel 0 is blue minus the blue mean, no /255
    assert x[0, :, 5, 5].tolist() == pytest.approx([50 - 103.939, 100 - 116.779, 200 - 123.68], abs=1e-4)
    model.image_branch.input_norm = "torchvision"
    x = model.image_branch.preprocess(patch)
    expected = [(200 / 255 - 0.485) / 0.229, (100 / 255 - 0.456) / 0.224, (50 / 255 - 0.406) / 0.225]
    assert x[0, :, 5, 5].tolist() == pytest.approx(expected, abs=1e-5)
    # resizing: a constant patch stays constant (bicubic, antialiased), the size follows the config
    small = MatchNet(configs.get("model", "cpu")).image_branch.preprocess(patch)
    assert small.shape == (1, 3, 64, 64)
    assert small[0, :, 10, 10].tolist() == pytest.approx([50 - 103.939, 100 - 116.779, 200 - 123.68], abs=1e-3)
    with pytest.raises(DataFormatError):
        model.image_branch.preprocess(torch.zeros(2, 128, 128, dtype=torch.uint8))
    with pytest.raises(DataFormatError):
        model.point_branch(torch.zeros(2, 10, 4))


def test_embed_is_batched_eval_and_restores_the_mode():
    cfg = configs.get("model", "tiny")
    model = MatchNet(cfg).train()
    patches = _patches(5).numpy()
    vols = _volumes(5, cfg.num_points).numpy()
    a = model.embed_patches(patches, batch_size=2)
    b = model.embed_patches(torch.from_numpy(patches), batch_size=5)
    v = model.embed_volumes(vols, batch_size=3)
    assert model.training
    assert a.dtype == np.float32 and a.shape == (5, cfg.descriptor_dim) and v.shape == (5, cfg.descriptor_dim)
    np.testing.assert_allclose(a, b, atol=1e-5)          # eval mode: batching does not matter
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1, atol=1e-5)


def test_embed_patches_folds_batch_norm_without_changing_the_descriptors():
    """embed_patches runs a copy with each conv's batch norm folded in: the descriptors equal the
    branch's own eval-mode output, and the model (its batch norms, its statistics) is untouched."""
    cfg = configs.get("model", "cpu")
    torch.manual_seed(0)
    model = MatchNet(cfg)
    g = torch.Generator().manual_seed(1)
    for bn in model.image_branch.conv_norms.values():     # non-trivial statistics, as after training
        bn.running_mean.uniform_(-0.5, 0.5, generator=g)
        bn.running_var.uniform_(0.5, 2.0, generator=g)
        bn.weight.data.uniform_(0.5, 1.5, generator=g)
        bn.bias.data.uniform_(-0.2, 0.2, generator=g)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    patches = _patches(6).numpy()
    with torch.no_grad():
        reference = model.image_branch.eval()(torch.from_numpy(patches)).numpy()
    fast = model.embed_patches(patches, batch_size=4)
    np.testing.assert_allclose(fast, reference, atol=1e-5)
    folded = network.fold_batch_norm(model.image_branch)
    assert all(isinstance(m, torch.nn.Identity) for m in folded.conv_norms.values())
    assert all(isinstance(m, torch.nn.BatchNorm2d) for m in model.image_branch.conv_norms.values())
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_embed_volumes_folds_batch_norm_without_changing_the_descriptors():
    """embed_volumes runs a copy of the point branch with every batch norm (shared MLPs, both
    T-Nets, the FC heads) folded into its linear layer: the descriptors equal the branch's own
    eval-mode output, and the model is untouched."""
    cfg = configs.get("model", "cpu")
    assert cfg.input_tnet and cfg.feature_tnet and cfg.batch_norm
    torch.manual_seed(0)
    model = MatchNet(cfg)
    g = torch.Generator().manual_seed(1)
    norms = [m for m in model.point_branch.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    for bn in norms:                                      # non-trivial statistics, as after training
        bn.running_mean.uniform_(-0.5, 0.5, generator=g)
        bn.running_var.uniform_(0.5, 2.0, generator=g)
        bn.weight.data.uniform_(0.5, 1.5, generator=g)
        bn.bias.data.uniform_(-0.2, 0.2, generator=g)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    vols = _volumes(7, cfg.num_points)
    with torch.no_grad():
        reference = model.point_branch.eval()(vols).numpy()
    fast = model.embed_volumes(vols.numpy(), batch_size=3)
    np.testing.assert_allclose(fast, reference, atol=1e-5)
    folded = network.fold_batch_norm(model.point_branch)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    assert len(norms) == 2 + 3 + 2 + 2 * 5             # mlp1 2, mlp2 3, heads 2, each T-Net 3 + 2
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_config_validation():
    with pytest.raises(ConfigError):
        ModelConfig(patch_size=100)
    with pytest.raises(ConfigError):
        ModelConfig(input_norm="imagenet")
    with pytest.raises(ConfigError):
        configs.get("model", "huge")
    with pytest.raises(ConfigError):
        ModelConfig.from_dict({"descriptor_dim": 64, "colour": True})
    cfg = configs.get("model", "cpu", descriptor_dim=256)
    assert cfg.descriptor_dim == 256 and ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert MatchNet(cfg).image_branch.fc2.out_features == 256


# ------------------------------------------------------------------------------------- VGG weights
def _torchvision_vgg16_state(width=1.0, seed=0):
    """A state dict shaped like torchvision.models.vgg16().state_dict() (features + classifier)."""
    g = torch.Generator().manual_seed(seed)
    cfg = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
    state, c_in, i = {}, 3, 0
    for v in cfg:
        if v == "M":
            i += 1
            continue
        c = max(1, round(v * width))
        state[f"features.{i}.weight"] = torch.randn(c, c_in, 3, 3, generator=g) * 0.05
        state[f"features.{i}.bias"] = torch.randn(c, generator=g) * 0.05
        c_in, i = c, i + 2  # conv + relu
    state["classifier.0.weight"] = torch.zeros(4096, 16)   # (shortened: unused by the loader)
    state["classifier.0.bias"] = torch.zeros(4096)
    return state


def test_load_vgg16_weights_from_a_torchvision_state_dict(tmp_path):
    state = _torchvision_vgg16_state()
    path = tmp_path / "vgg16.pth"
    torch.save(state, path)
    model = MatchNet(configs.get("model", "paper"))
    before_fc = model.image_branch.fc1.weight.clone()
    load_vgg16_weights(model, path)
    for name, index in TORCHVISION_VGG16_INDEX.items():
        conv = model.image_branch.convs[name]
        assert torch.equal(conv.weight, state[f"features.{index}.weight"]), name
        assert torch.equal(conv.bias, state[f"features.{index}.bias"]), name
    assert torch.equal(model.image_branch.fc1.weight, before_fc)       # heads untouched
    assert model.config.input_norm == "torchvision" == model.image_branch.input_norm
    assert model.config.image_weights == "vgg16.pth"
    # also a {"state_dict": ...} wrapper with DataParallel's "module." prefix
    torch.save({"state_dict": {"module." + k: v for k, v in state.items()}}, tmp_path / "wrapped.pth")
    load_vgg16_weights(MatchNet(configs.get("model", "paper")), tmp_path / "wrapped.pth")


def test_load_vgg16_weights_errors(tmp_path):
    with pytest.raises(MissingFileError):
        load_vgg16_weights(MatchNet(configs.get("model", "paper")), tmp_path / "nope.pth")
    half = tmp_path / "half.pth"
    torch.save(_torchvision_vgg16_state(width=0.5), half)
    with pytest.raises(CheckpointError, match="image_width"):          # wrong shapes for width 1
        load_vgg16_weights(MatchNet(configs.get("model", "paper")), half)
    full = tmp_path / "full.pth"
    torch.save(_torchvision_vgg16_state(), full)
    with pytest.raises(CheckpointError, match="image_width=1"):       # a width-0.5 model
        load_vgg16_weights(MatchNet(configs.get("model", "paper").replace(image_width=0.5)), full)
    with pytest.raises(CheckpointError, match="batch norm"):
        load_vgg16_weights(MatchNet(configs.get("model", "paper").replace(batch_norm=True)), full)
    partial = {k: v for k, v in _torchvision_vgg16_state().items() if not k.startswith("features.21.")}
    torch.save(partial, tmp_path / "partial.pth")
    with pytest.raises(CheckpointError, match="missing"):
        load_vgg16_weights(MatchNet(configs.get("model", "paper")), tmp_path / "partial.pth")
    # weights_only=True refuses arbitrary pickled objects
    torch.save({"features.0.weight": _Unsafe()}, tmp_path / "unsafe.pth")
    with pytest.raises(CheckpointError):
        load_vgg16_weights(MatchNet(configs.get("model", "paper")), tmp_path / "unsafe.pth")
    (tmp_path / "garbage.pth").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError):
        load_vgg16_weights(MatchNet(configs.get("model", "paper")), tmp_path / "garbage.pth")


class _Unsafe:
    pass


def test_network_cli_prints_the_architecture(capsys):
    assert network.main(["--model-preset", "tiny"]) == 0
    out = capsys.readouterr().out
    assert "conv4_3" in out and "max pool" in out and "differs from the paper" in out


def test_architecture_table_follows_a_real_forward_pass():
    for preset in ("tiny", "cpu"):
        model = MatchNet(configs.get("model", preset))
        rows = network.architecture_table(model)
        trace = shape_trace(model, batch_size=1)
        assert [(r["layer"], (1, *r["shape"])) for r in rows if r["branch"] == "image"] == trace["image_branch"]
        assert [(r["layer"], (1, *r["shape"])) for r in rows if r["branch"] == "point"] == trace["point_branch"]
        assert all(r["values"] == int(np.prod(r["shape"])) for r in rows)
        text = network.format_architecture_table(model)
        total = sum(p.numel() for p in model.parameters())
        assert f"MatchNet (total)" in text and f"{total:,}" in text
        assert "conv4_3" in text and "max pool" in text
