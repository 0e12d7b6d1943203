"""PolylineEncoder: the in-place ReLUs of its point layers change nothing autograd sees."""

import copy

import torch
from torch import nn

from flows.model.polyline_encoder import PolylineEncoder


def test_in_place_relu_equals_out_of_place_values_and_gradients():
    torch.manual_seed(0)
    enc = PolylineEncoder(in_dim=7, hidden_dim=16, out_dim=24, num_layers=4).double()
    assert any(isinstance(m, nn.ReLU) and m.inplace for m in enc.modules())
    ref = copy.deepcopy(enc)
    for module in ref.modules():
        if isinstance(module, nn.ReLU):
            module.inplace = False
    g = torch.Generator().manual_seed(1)
    features = torch.randn(2, 5, 6, 7, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 5, 6, generator=g) > 0.3
    valid[0, 1] = False  # a polyline without a valid element
    x = features.clone().requires_grad_(True)
    x_ref = features.clone().requires_grad_(True)
    out, out_ref = enc(x, valid), ref(x_ref, valid)
    assert torch.equal(out, out_ref)
    w = torch.randn(out.shape, generator=g, dtype=torch.float64)
    grads = torch.autograd.grad((out * w).sum(), [x, *enc.parameters()])
    ref_grads = torch.autograd.grad((out_ref * w).sum(), [x_ref, *ref.parameters()])
    for a, b in zip(grads, ref_grads, strict=True):
        assert torch.equal(a, b)
