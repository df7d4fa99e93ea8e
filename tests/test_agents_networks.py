"""MJOLNIR-o, the judge and the focal loss: shapes, fast == reference, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ditaeval.agents.judge.network import Judge, JudgeConfig, focal_loss
from ditaeval.agents.mjolnir.detection_table import DetectionPartTable
from ditaeval.agents.mjolnir.networks import (
    MjolnirConfig,
    MjolnirO,
    invariant_linear,
    linear,
    normalize_adjacency,
)


def make_policy(num_classes=101, embed_dim=300, seed=0):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    config = MjolnirConfig(num_classes=num_classes, embed_dim=embed_dim)
    embeddings = rng.standard_normal((num_classes, embed_dim)).astype(np.float32)
    adjacency = (rng.random((num_classes, num_classes)) < 0.1).astype(np.float32)
    return MjolnirO(config, embeddings, adjacency)


def make_inputs(batch, num_classes=101, seed=1):
    generator = torch.Generator().manual_seed(seed)
    detection = (torch.rand(batch, num_classes, generator=generator) < 0.1).float()
    detection[batch // 2] = detection[0]  # a repeated pattern exercises the dedupe
    context = torch.rand(batch, num_classes, 5, generator=generator) * detection[..., None]
    context[..., 4] = torch.rand(batch, num_classes, generator=generator)
    probs = torch.softmax(torch.randn(batch, 6, generator=generator), dim=1)
    hidden = (torch.randn(batch, 512, generator=generator), torch.randn(batch, 512, generator=generator))
    return detection, context, probs, hidden


def test_original_sizes():
    policy = make_policy()
    assert policy.config.lstm_input == 1027
    shapes = {name: tuple(p.shape) for name, p in policy.named_parameters()}
    assert shapes["A"] == (101, 101)
    assert shapes["W0.weight"] == (401, 401)
    assert shapes["W1.weight"] == (401, 401)
    assert shapes["W2.weight"] == (5, 401)
    assert shapes["W3.weight"] == (1, 10)
    assert shapes["final_mapping.weight"] == (512, 101)
    assert shapes["embed_action.weight"] == (10, 6)
    assert shapes["lstm.weight_ih"] == (4 * 512, 1027)
    assert shapes["actor_linear.weight"] == (6, 512)
    assert shapes["critic_linear.weight"] == (1, 512)
    assert "all_glove" in dict(policy.named_buffers())
    assert not any(name.startswith("W") and name.endswith("bias") for name in shapes)


def test_normalized_adjacency():
    adjacency = np.array([[0, 1, 0], [1, 0, 1], [0, 0, 0]], dtype=np.float32)
    degree = adjacency.sum(1)
    expected = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            if degree[i] > 0 and degree[j] > 0:
                expected[i, j] = adjacency[j, i] / math.sqrt(degree[i] * degree[j])
    np.testing.assert_allclose(normalize_adjacency(adjacency).numpy(), expected, atol=1e-7)


def test_forward_shapes_and_fast_equals_reference():
    policy = make_policy()
    inputs = make_inputs(7)
    logits, value, (h, c) = policy(*inputs)
    assert logits.shape == (7, 6) and value.shape == (7, 1) and h.shape == (7, 512) and c.shape == (7, 512)
    ref_logits, ref_value, (ref_h, ref_c) = policy.forward_reference(*inputs)
    for fast, ref in ((logits, ref_logits), (value, ref_value), (h, ref_h), (c, ref_c)):
        torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)


def test_fast_gradients_equal_reference_gradients():
    policy = make_policy(num_classes=23, embed_dim=17)
    inputs = make_inputs(5, num_classes=23)

    def grads(forward):
        policy.zero_grad()
        logits, value, (h, _) = forward(*inputs)
        (torch.log_softmax(logits, 1)[:, 2].sum() + value.pow(2).sum() + h.sum()).backward()
        return {name: p.grad.clone() for name, p in policy.named_parameters()}

    fast, reference = grads(policy.forward), grads(policy.forward_reference)
    assert set(fast) == set(reference)
    for name in fast:
        torch.testing.assert_close(fast[name], reference[name], atol=1e-5, rtol=1e-4, msg=name)
    assert fast["A"].abs().sum() > 0  # the adjacency is trained


@pytest.mark.slow
def test_invariant_detection_part_equals_detection_part_and_ignores_the_batch():
    policy = make_policy().eval()
    patterns = make_inputs(40)[0]
    with torch.no_grad():
        together = policy.invariant_detection_part(patterns)
        alone = torch.cat([policy.invariant_detection_part(patterns[i:i + 1]) for i in range(40)])
        torch.testing.assert_close(together, policy.detection_part(patterns), atol=1e-5, rtol=1e-5)
    assert torch.equal(together, alone)  # bitwise: a row does not depend on its batch


def test_detection_table_computes_each_pattern_once_and_drops_them_when_weights_change():
    policy = make_policy().eval()
    detected = make_inputs(9)[0].numpy().astype(bool)
    table = DetectionPartTable(policy)
    ids = table.register(detected)
    assert ids[9 // 2] == ids[0] and len(np.unique(ids)) == len(np.unique(detected, axis=0))
    assert np.array_equal(table.register(detected[::-1]), ids[::-1])  # known patterns keep their ids
    calls = []
    compute = policy.invariant_detection_part
    policy.invariant_detection_part = lambda rows: calls.append(len(rows)) or compute(rows)
    first = table.parts(ids)
    again = table.parts(ids[:3])
    assert calls == [len(np.unique(ids))] and torch.equal(again, first[:3])
    with torch.no_grad():
        torch.testing.assert_close(first, policy.detection_part(torch.from_numpy(detected).float()),
                                   atol=1e-5, rtol=1e-5)
        policy.W1.weight.mul_(0.5)  # an in-place update (as an optimiser step) must invalidate
        changed = table.parts(ids)
        torch.testing.assert_close(changed, policy.detection_part(torch.from_numpy(detected).float()),
                                   atol=1e-5, rtol=1e-5)
    assert len(calls) == 2 and not torch.allclose(changed, first)


def test_eval_forward_equals_reference_and_follows_weight_updates():
    policy = make_policy().eval()
    inputs = make_inputs(9)
    with torch.no_grad():
        first = policy(*inputs)
        reference = policy.forward_reference(*inputs)
        for fast, ref in zip(first[:2] + first[2], reference[:2] + reference[2], strict=True):
            torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)  # invariant + folded path
        policy.lstm.weight_ih.mul_(0.5)  # the folded weights must follow an in-place update
        changed = policy(*inputs)
        reference = policy.forward_reference(*inputs)
    torch.testing.assert_close(changed[0], reference[0], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(changed[0], first[0])


def test_judge_layout_and_output():
    torch.manual_seed(0)
    judge = Judge(JudgeConfig(embed_dim=300, frame_dim=64))
    widths = {name: tuple(p.shape) for name, p in judge.named_parameters() if name.endswith("weight")}
    assert sorted(widths.values()) == sorted([
        (32, 5), (64, 32), (128, 300), (64, 128), (1024, 64), (1024, 1024), (512, 1024),
        (64, 512), (10, 1), (2, 202)])
    probs = judge(torch.randn(4, judge.config.input_dim))
    assert probs.shape == (4, 2)
    torch.testing.assert_close(probs.sum(1), torch.ones(4))
    with pytest.raises(RuntimeError):
        judge(torch.randn(4, judge.config.input_dim + 1))


def test_focal_loss_hand_values_and_cross_entropy_at_gamma_zero():
    probs = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.6, 0.4]])
    labels = torch.tensor([0, 0, 1])
    gamma = 0.7
    hand = [-(0.1 ** gamma) * math.log(0.9), -(0.8 ** gamma) * math.log(0.2),
            -(0.6 ** gamma) * math.log(0.4)]
    assert focal_loss(probs, labels, gamma).item() == pytest.approx(sum(hand) / 3, rel=1e-6)
    cross_entropy = torch.nn.functional.nll_loss(torch.log(probs), labels)
    assert focal_loss(probs, labels, 0.0).item() == pytest.approx(cross_entropy.item(), rel=1e-6)
    # Focusing: a well-classified row loses more (relatively) than a hard one.
    assert focal_loss(probs[:1], labels[:1], 2.0) < focal_loss(probs[:1], labels[:1], 0.0) / 50


@pytest.mark.parametrize("dtype, tolerance", [(torch.float32, 1e-5), (torch.bfloat16, 2e-2)])
def test_training_detection_part_equals_detection_part(dtype, tolerance):
    """The trainer's node-major GCN (float32 or bfloat16 GEMMs) agrees with the plain one,
    values and gradients."""
    policy = make_policy(num_classes=23, embed_dim=17)
    patterns = make_inputs(9, num_classes=23)[0]
    weights = torch.randn(9, 23)

    def run(function):
        policy.zero_grad()
        out = function(patterns)
        (out * weights).sum().backward()
        return out.detach(), {name: p.grad.clone() for name, p in policy.named_parameters()
                              if p.grad is not None}

    plain, plain_grads = run(policy.detection_part)
    fast, fast_grads = run(lambda p: policy.training_detection_part(p, dtype))
    assert fast.dtype == torch.float32
    scale = plain.abs().max()
    torch.testing.assert_close(fast / scale, plain / scale, atol=tolerance, rtol=0)
    assert set(fast_grads) == set(plain_grads) == {"A", "W0.weight", "W1.weight", "W2.weight",
                                                   "W3.weight"}
    for name, grad in plain_grads.items():
        grad_scale = grad.abs().max()
        torch.testing.assert_close(fast_grads[name] / grad_scale, grad / grad_scale,
                                   atol=10 * tolerance, rtol=0, msg=name)


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.7, 2.0])
def test_focal_loss_gradient_is_finite_on_a_certain_row(gamma):
    """A row whose true-class probability is exactly 1 in float32 (a confident judge) has loss
    0 and gradient 0; with gamma < 1 the raw (1 - p)^gamma has an infinite derivative there."""
    logits = torch.tensor([[40.0, -40.0], [0.3, -0.2]], requires_grad=True)
    probs = torch.softmax(logits, dim=1)
    assert probs[0, 0].item() == 1.0
    loss = focal_loss(probs, torch.tensor([0, 1]), gamma)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    assert logits.grad[0].abs().max() < 1e-20 and logits.grad[1].abs().max() > 1e-3


def test_judge_log_area_scale_changes_only_how_the_area_is_read():
    torch.manual_seed(0)
    linear = Judge(JudgeConfig(embed_dim=8, frame_dim=4))
    log = Judge(JudgeConfig(embed_dim=8, frame_dim=4, area_scale="log"))
    log.load_state_dict(linear.state_dict())
    x = torch.rand(6, linear.config.input_dim)
    x[:, 3] = torch.tensor([1e-6, 1e-4, 1e-3, 1e-2, 0.1, 0.5])
    with torch.no_grad():
        assert not torch.allclose(linear(x), log(x))
        moved = x.clone()
        moved[:, 3] = (torch.log(x[:, 3].clamp_min(1.0 / 300 ** 2)) + 6.0) / 2.5
        torch.testing.assert_close(log(x), linear(moved))
    assert JudgeConfig.from_dict({"embed_dim": 8, "frame_dim": 4}).area_scale == "linear"  # older files
    assert JudgeConfig.from_dict(log.config.to_dict()) == log.config
    with pytest.raises(ValueError, match="area_scale"):
        JudgeConfig(area_scale="cubic")


def test_judge_box_geometry_reads_four_more_context_columns():
    torch.manual_seed(0)
    plain = Judge(JudgeConfig(embed_dim=8, frame_dim=4, area_scale="log"))
    wide = Judge(JudgeConfig(embed_dim=8, frame_dim=4, area_scale="log", box_geometry=True))
    assert wide.config.input_dim == plain.config.input_dim + 4
    assert wide.context_branch[0].in_features == 9
    x = torch.rand(6, wide.config.input_dim)
    x[:, 5:7] = torch.tensor([1e-4, 0.01, 0.1, 0.3, 0.6, 1.0]).view(6, 1)
    with torch.no_grad():
        base = wide(x)
        # The geometry columns matter, and width / height are read on a log scale.
        changed = x.clone()
        changed[:, 8] += 1.0
        assert not torch.allclose(wide(changed), base)
        floor = x.clone()
        floor[:, 5] = 1e-9  # below one pixel: clamped to one pixel
        at_pixel = x.clone()
        at_pixel[:, 5] = 1.0 / 300
        torch.testing.assert_close(wide(floor), wide(at_pixel))
        # Without geometry weights on the extra columns, the wide judge is the plain one.
        wide.load_state_dict({**plain.state_dict(), "context_branch.0.weight": torch.cat(
            [plain.context_branch[0].weight, torch.zeros(32, 4)], dim=1)})
        without = torch.cat([x[:, :5], x[:, 9:]], dim=1)
        torch.testing.assert_close(wide(x), plain(without))
    assert JudgeConfig.from_dict(wide.config.to_dict()) == wide.config
    assert not JudgeConfig.from_dict({"embed_dim": 8, "frame_dim": 4}).box_geometry  # older files


def test_head_over_rollout_equals_head_step_by_step_with_resets():
    """The training replay's whole-rollout LSTM (one input GEMM, a custom backward for the
    recurrence) gives the step-by-step ``head`` loop's outputs and every gradient."""
    torch.manual_seed(3)
    policy = make_policy(num_classes=12, embed_dim=8)
    steps, batch, n = 7, 5, 12
    detection_part = torch.randn(steps, batch, n, requires_grad=True)
    context = torch.rand(steps, batch, n, 5)
    prev = torch.softmax(torch.randn(steps, batch, 6), dim=2)
    h0, c0 = torch.randn(batch, 512) * 0.1, torch.randn(batch, 512) * 0.1
    keep = torch.ones(steps, batch)
    keep[2, 1] = keep[4, 3] = keep[5, 1] = 0.0  # episodes that end mid-rollout

    def step_by_step():
        hidden, logits, values = (h0, c0), [], []
        for t in range(steps):
            logit, value, hidden = policy.head(detection_part[t], context[t], prev[t], hidden)
            logits.append(logit)
            values.append(value.squeeze(1))
            hidden = (hidden[0] * keep[t][:, None], hidden[1] * keep[t][:, None])
        return torch.stack(logits), torch.stack(values)

    weights = torch.randn(steps, batch, 6)
    results = []
    for run in (step_by_step, lambda: policy.head_over_rollout(detection_part, context, prev, (h0, c0), keep)):
        policy.zero_grad()
        detection_part.grad = None
        logits, values = run()
        ((logits * weights).sum() + (values ** 2).sum()).backward()
        grads = {name: p.grad.clone() for name, p in policy.named_parameters() if p.grad is not None}
        results.append((logits.detach(), values.detach(), detection_part.grad.clone(), grads))
    (logits_a, values_a, part_a, grads_a), (logits_b, values_b, part_b, grads_b) = results
    assert torch.allclose(logits_a, logits_b, atol=1e-5)
    assert torch.allclose(values_a, values_b, atol=1e-5)
    assert torch.allclose(part_a, part_b, atol=1e-5)
    assert grads_a.keys() == grads_b.keys() and "lstm.weight_hh" in grads_a
    for name in grads_a:
        assert torch.allclose(grads_a[name], grads_b[name], atol=1e-5, rtol=1e-4), name


@pytest.mark.parametrize("outputs", [1, 2, 5, 6, 10, 16, 40])
def test_invariant_linear_rows_ignore_their_position(outputs):
    """Skinny layers are padded to 16 outputs: a row's bits do not depend on where it sits or
    on the number of rows (with MKL on an AVX2 AMD EPYC, plain F.linear with 1-15 outputs
    failed this)."""
    torch.manual_seed(outputs)
    x, weight, bias = torch.randn(256, 485), torch.randn(outputs, 485) / 22, torch.randn(outputs)
    order = torch.randperm(256)
    out = invariant_linear(x, weight, bias)
    assert out.shape == (256, outputs)
    assert torch.equal(invariant_linear(x[order], weight, bias), out[order])
    assert torch.equal(invariant_linear(x[:37], weight, bias), out[:37])
    torch.testing.assert_close(out, torch.nn.functional.linear(x, weight, bias), rtol=1e-4, atol=1e-4)
    with torch.no_grad():
        assert torch.equal(linear(x, weight, bias), out)
    with torch.enable_grad():  # training keeps the plain kernel
        assert torch.equal(linear(x, weight, bias), torch.nn.functional.linear(x, weight, bias))
