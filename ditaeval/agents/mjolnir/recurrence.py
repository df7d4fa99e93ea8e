"""An LSTM run over a whole recorded rollout, for training.

Replaying a rollout step by step with ``nn.LSTMCell`` costs, per step, a small input GEMM
([b, in] x [in, 4H]) and, in the backward pass, two small weight-gradient GEMMs plus an
accumulation into W_ih and W_hh, T times over. Only the recurrent part needs the steps in
order: ``lstm_over_rollout`` takes the input gates of all T x b rows, computed by the
caller in one GEMM, and runs the recurrence in a custom autograd function whose backward
forms W_hh's gradient with one [4H, T*b] x [T*b, H] GEMM at the end.

Gate layout and arithmetic are ``nn.LSTMCell``'s (i, f, g, o; c' = f c + i g,
h' = o tanh c'), so its weights are used as they are; ``keep`` resets the state where an
episode ended, as the step-by-step replay does.
"""

from __future__ import annotations

import torch


class _Recurrence(torch.autograd.Function):
    """h_t for t < T from input gates [T, b, 4H] (W_ih x_t + b_ih + b_hh), (h0, c0) [b, H],
    keep [T, b] (1.0 where the state carries on after step t, 0.0 where it resets) and
    W_hh [4H, H]; returns h [T, b, H] (before the reset of step t)."""

    @staticmethod
    def forward(ctx, input_gates, h0, c0, keep, weight_hh):
        steps, batch, width = input_gates.shape
        hidden = width // 4
        outputs = input_gates.new_empty(steps, batch, hidden)
        previous_h = input_gates.new_empty(steps, batch, hidden)
        previous_c = input_gates.new_empty(steps, batch, hidden)
        activated = input_gates.new_empty(steps, batch, width)  # sigmoid/tanh of each gate
        tanh_c = input_gates.new_empty(steps, batch, hidden)
        h, c = h0, c0
        for t in range(steps):
            previous_h[t], previous_c[t] = h, c
            gates = torch.addmm(input_gates[t], h, weight_hh.T)
            in_gate, forget_gate, cell_gate, out_gate = gates.chunk(4, dim=1)
            in_gate, forget_gate, out_gate = in_gate.sigmoid(), forget_gate.sigmoid(), out_gate.sigmoid()
            cell_gate = cell_gate.tanh()
            c = forget_gate * c + in_gate * cell_gate
            tanh_c[t] = c.tanh()
            h = out_gate * tanh_c[t]
            outputs[t] = h
            activated[t] = torch.cat([in_gate, forget_gate, cell_gate, out_gate], dim=1)
            carry = keep[t][:, None]
            h, c = h * carry, c * carry
        ctx.save_for_backward(previous_h, previous_c, activated, tanh_c, keep, weight_hh)
        return outputs

    @staticmethod
    def backward(ctx, grad_outputs):
        previous_h, previous_c, activated, tanh_c, keep, weight_hh = ctx.saved_tensors
        steps, batch, hidden = previous_h.shape
        grad_gates = torch.empty_like(activated)
        grad_h_carry = grad_outputs.new_zeros(batch, hidden)  # dL/d(h entering step t + 1)
        grad_c_carry = grad_outputs.new_zeros(batch, hidden)
        for t in reversed(range(steps)):
            carry = keep[t][:, None]
            in_gate, forget_gate, cell_gate, out_gate = activated[t].chunk(4, dim=1)
            grad_h = grad_outputs[t] + grad_h_carry * carry
            grad_c = grad_c_carry * carry + grad_h * out_gate * (1.0 - tanh_c[t] * tanh_c[t])
            grad_gates[t] = torch.cat([
                grad_c * cell_gate * in_gate * (1.0 - in_gate),
                grad_c * previous_c[t] * forget_gate * (1.0 - forget_gate),
                grad_c * in_gate * (1.0 - cell_gate * cell_gate),
                grad_h * tanh_c[t] * out_gate * (1.0 - out_gate)], dim=1)
            grad_h_carry = grad_gates[t] @ weight_hh
            grad_c_carry = grad_c * forget_gate
        flat_gates = grad_gates.reshape(steps * batch, -1)
        grad_weight = flat_gates.T @ previous_h.reshape(steps * batch, hidden)
        return grad_gates, grad_h_carry, grad_c_carry, None, grad_weight


def lstm_over_rollout(lstm: torch.nn.LSTMCell, inputs: torch.Tensor,
                      hidden: tuple[torch.Tensor, torch.Tensor],
                      keep: torch.Tensor) -> torch.Tensor:
    """The hidden states [T, b, H] of ``lstm`` over inputs [T, b, in] from ``hidden`` (h0, c0)
    [b, H] each, the state zeroed after step t where ``keep[t]`` [T, b] is 0: what calling
    ``lstm`` step by step gives (up to float rounding), with all input GEMMs in one."""
    steps, batch, width = inputs.shape
    input_gates = torch.addmm(lstm.bias_ih + lstm.bias_hh, inputs.reshape(steps * batch, width),
                              lstm.weight_ih.T).reshape(steps, batch, -1)
    return _Recurrence.apply(input_gates, hidden[0], hidden[1], keep.to(inputs.dtype), lstm.weight_hh)
