"""The issue-17 training step computes what the step before it computed.

``benchmarks/bench_train_step.py`` keeps a frozen copy of the step as it was (``LegacyGAGeoCriterion``: one
set of ops per stage; ``LegacyHungarianMatcher``: scipy per sample; ``legacy_gradients_finite``: one check
per tensor; the per-tensor AdamW). On fixed batches and a fixed seed, the stacked criterion gives every
loss term and metric entry (same keys, same order) and the same gradient of every parameter, and a whole
step with the fused AdamW gives the same parameters, to float32 rounding:

* loss terms and metric entries: rtol 1e-6, atol 1e-7 (they come out bit-identical here);
* gradients of every parameter tensor: every element within 1e-5 of that tensor's largest gradient
  (measured: ~1e-6; the stacked reductions sum in another order, and the network's backward carries it);
* the fused AdamW against the per-tensor loop on the same gradients: rtol 1e-6, atol 1e-8;
* three whole steps: losses rtol 1e-4, parameters within 1 % of the update size lr x steps.

Matching: the batched argmin gives the scipy assignment, ties included. A few seconds on one CPU core.
"""

from __future__ import annotations

import copy
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from gageo.engine.nonfinite import gradients_finite
from gageo.losses import GAGeoCriterion, HungarianMatcher
from gageo.models import build_gageo

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
LOSS_TOL = dict(rtol=1e-6, atol=1e-7)
GRAD_REL = 1e-5  # of the tensor's largest gradient
S = 56
PROMPTS = ("point", "box", "mask")


def _bench():
    if "bench_train_step" in sys.modules:
        return sys.modules["bench_train_step"]
    sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location("bench_train_step", BENCH / "bench_train_step.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_train_step"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench():
    torch.set_num_threads(1)
    return _bench()


def _batch(bench, b=4, partial_pose=True):
    batch = bench.make_batch(b, S, seed=3)
    if partial_pose:  # samples without pose ground truth add nothing to the pose terms
        batch["has_pose"][1] = False
        batch["has_rotation"][2] = False
    return batch


def _outputs(net, batch, prompt, seed=0):
    torch.manual_seed(seed)
    inputs = {**batch, "prompt_type": prompt, "contrastive_query_mask": batch["prompt_mask"],
              "contrastive_reference_mask": batch["target_mask"]}
    return net(inputs)


def _compare(new, old, params):
    assert list(new) == list(old)  # same entries in the same order (logging, the total's sum)
    for key in old:
        torch.testing.assert_close(new[key], old[key], **LOSS_TOL, msg=lambda m, k=key: f"{k}: {m}")
    g_new = torch.autograd.grad(new["loss"], params, retain_graph=True, allow_unused=True)
    g_old = torch.autograd.grad(old["loss"], params, retain_graph=True, allow_unused=True)
    for (name, _), a, b in zip(params_named(params), g_new, g_old):
        assert (a is None) == (b is None), name
        if a is not None:
            error, scale = (a - b).abs().max().item(), b.abs().max().item()
            assert error <= GRAD_REL * scale + 1e-12, f"grad {name}: max error {error:.3g}, largest gradient {scale:.3g}"


_NAMES: dict[int, str] = {}


def params_named(params):
    return [(_NAMES.get(id(p), "?"), p) for p in params]


@pytest.mark.parametrize("object_tokens", [1, 3])
def test_losses_and_gradients_match_the_old_criterion(bench, object_tokens):
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=S, num_object_tokens=object_tokens).train()
    _NAMES.update({id(p): n for n, p in net.named_parameters()})
    params = [p for p in net.parameters() if p.requires_grad]
    batch = _batch(bench)
    new_criterion, old_criterion = GAGeoCriterion(), bench.LegacyGAGeoCriterion()
    new_criterion.bind_network(net)
    old_criterion.bind_network(net)
    for prompt in PROMPTS:
        outputs = _outputs(net, batch, prompt)
        assert outputs["pred_boxes"].shape[1] == object_tokens
        new, old = new_criterion(outputs, batch), old_criterion(outputs, batch)
        assert any(k.startswith("inter_") for k in new) and "loss_contrastive" in new
        _compare(new, old, params)


GROUNDING = ("loss_bbox", "loss_giou", "loss_class", "loss_mask_bce", "loss_mask_dice")


@pytest.mark.parametrize(("kwargs", "net_kwargs"), [
    (dict(), dict(supervision_layers=[])),  # no deep supervision
    (dict(terms=GROUNDING), dict(contrastive=False)),
    (dict(weights={"loss_mask_bce": 0.0, "loss_class": 0.0}, smooth_rotation=False), dict()),
    (dict(terms=(*GROUNDING, "loss_rotation", "loss_contrastive"), supervision_weights=(0.4, 0.6)),
     dict(supervision_layers=(1, 3))),
])
def test_every_ablation_setting_matches(bench, kwargs, net_kwargs):
    torch.manual_seed(1)
    net = build_gageo(size="tiny", image_size=S, num_object_tokens=2, **net_kwargs).train()
    params = [p for p in net.parameters() if p.requires_grad]
    batch = _batch(bench)
    outputs = _outputs(net, batch, "box")
    new, old = GAGeoCriterion(**kwargs), bench.LegacyGAGeoCriterion(**kwargs)
    new.bind_network(net)
    old.bind_network(net)
    _compare(new(outputs, batch), old(outputs, batch), params)


def test_bf16_autocast_outputs_match(bench):
    torch.manual_seed(2)
    net = build_gageo(size="tiny", image_size=S).train()
    params = [p for p in net.parameters() if p.requires_grad]
    batch = _batch(bench)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        outputs = _outputs(net, batch, "mask")
        new, old = GAGeoCriterion(), bench.LegacyGAGeoCriterion()
        new.bind_network(net)
        old.bind_network(net)
        new, old = new(outputs, batch), old(outputs, batch)
    _compare(new, old, params)


def test_the_fused_adamw_is_the_per_tensor_update(bench):
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=S)
    nets = {impl: copy.deepcopy(net) for impl in ("loop", "fused")}
    opts = {impl: torch.optim.AdamW(list(n.parameters()), lr=1e-3, weight_decay=1e-4,
                                    **({"fused": True} if impl == "fused" else {})) for impl, n in nets.items()}
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        grads = [torch.randn(p.shape, generator=g) for p in net.parameters()]
        for impl, n in nets.items():
            for p, grad in zip(n.parameters(), grads):
                p.grad = grad.clone()
            opts[impl].step()
    for (name, a), b in zip(nets["fused"].named_parameters(), nets["loop"].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-8, msg=lambda m, n=name: f"{n}: {m}")


def test_a_whole_step_gives_the_same_losses_and_parameters(bench):
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=S)
    steps = {impl: bench.build_step(impl, batch=4, image_size=S, net=net) for impl in ("before", "after")}
    n_steps = 3
    for i in range(n_steps):  # point, box, mask; each step's losses see the previous updates
        torch.manual_seed(10 + i)
        old = steps["before"][0](i)
        torch.manual_seed(10 + i)
        new = steps["after"][0](i)
        assert list(new) == list(old)
        for key in old:
            torch.testing.assert_close(new[key], old[key], rtol=1e-4, atol=1e-6, msg=lambda m, k=key: f"{k}: {m}")
    # Adam divides by sqrt(v): where a gradient is rounding noise only (e.g. the attention key bias, to which
    # the softmax is invariant) two summation orders move that entry differently, by up to a part of lr per
    # step, and by how much depends on the CPU's kernels (5 % of lr on one machine, < 1 % on another). So
    # each tensor's whole update is compared: the two updates agree to 1 % of its norm.
    initial = dict(net.named_parameters())
    for (name, a), b in zip(steps["after"][1].named_parameters(), steps["before"][1].parameters()):
        moved = (b - initial[name]).detach()
        error = torch.linalg.vector_norm((a - b).detach()).item()
        assert error <= 1e-2 * torch.linalg.vector_norm(moved).item() + 1e-9, \
            f"{name}: |after - before| = {error:.3g}, update norm {torch.linalg.vector_norm(moved).item():.3g}"
    for name, a in steps["after"][1].named_buffers():  # the MoCo queue and key encoder moved alike
        b = dict(steps["before"][1].named_buffers())[name]
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6, msg=lambda m, n=name: f"{n}: {m}")


def test_batched_matching_is_the_scipy_assignment_ties_included(bench):
    g = torch.Generator().manual_seed(0)
    new, old = HungarianMatcher(), bench.LegacyHungarianMatcher()
    for trial in range(40):
        b, q = 6, int(torch.randint(2, 7, (1,), generator=g))
        boxes = torch.rand(b, q, 4, generator=g) * 0.5 + 0.2
        logits = torch.randn(b, q, 1, generator=g)
        if trial % 2:  # exact ties: repeated queries (equal cost) at random places
            src = torch.randint(0, q, (b,), generator=g)
            dst = torch.randint(0, q, (b,), generator=g)
            rows = torch.arange(b)
            boxes[rows, dst] = boxes[rows, src]
            logits[rows, dst] = logits[rows, src]
            if trial % 4 == 1:  # every query the same
                boxes[:] = boxes[:, :1]
                logits[:] = logits[:, :1]
        target = torch.rand(b, 4, generator=g) * 0.3 + 0.3
        assert torch.equal(new(boxes, logits, target), old(boxes, logits, target))
    # non-finite predictions are sanitised first, as before
    boxes[0, 0] = float("nan")
    logits[1, 0] = float("inf")
    assert torch.equal(new(boxes, logits, target), old(boxes, logits, target))


def test_gradient_guard_agrees_with_the_per_tensor_check(bench):
    torch.manual_seed(0)
    net = build_gageo(size="tiny", image_size=S)
    params = list(net.parameters())
    for p in params:
        p.grad = torch.randn_like(p)
    params[3].grad = None
    assert gradients_finite(params) and bench.legacy_gradients_finite(params)
    for bad in (float("nan"), float("inf"), -float("inf")):
        for index in (0, 100, len(params) - 1):
            grad = params[index].grad
            broken = grad.clone().flatten()
            broken[-1] = bad
            params[index].grad = broken.view_as(grad)
            assert not gradients_finite(params) and not bench.legacy_gradients_finite(params)
            params[index].grad = grad
    huge = copy.deepcopy(params[0].grad)
    params[0].grad = torch.full_like(huge, 3e38)  # finite, with a sum that overflows to inf
    assert gradients_finite(params) and bench.legacy_gradients_finite(params)
    assert gradients_finite([]) and gradients_finite([torch.nn.Parameter(torch.zeros(0))])
