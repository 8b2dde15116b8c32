"""Equation tests: the MTRNN / attention modules against a direct re-computation of the paper's
Eqs. 2-10 written here, step vs sequence mode, and the no-attention ablation."""

import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from egg_agent.policy.attention import ModalityAttention
from egg_agent.policy.config import FeedbackConfig, ModelConfig, MTRNNConfig
from egg_agent.policy.io import io_layout
from egg_agent.policy.mtrnn import MTRNN, MTRNNCell

D, CF, CS = 18, 5, 3


def _small_cell(attention=True, seed=0):
    torch.manual_seed(seed)
    cfg = ModelConfig(modalities=["torque", "tactile", "motor"], mtrnn=MTRNNConfig(cf_size=CF, cs_size=CS),
                      feedback=FeedbackConfig(motor=0.8, torque=0.3, tactile=0.5), attention=attention)
    cell = MTRNNCell(io_layout(cfg), cfg.mtrnn, cfg.feedback, attention=attention)
    with torch.no_grad():  # non-trivial weights and biases
        for p in cell.parameters():
            p.normal_(0.0, 0.7)
    return cell


def _paper_rollout(cell, T, first_steps=(0,)):
    """Eqs. 2-10 written out with raw weight matrices, for one sequence T [steps, D]."""
    W = {n: m.weight.detach() for n, m in cell.named_children() if isinstance(m, torch.nn.Linear)}
    B = {n: m.bias.detach() for n, m in cell.named_children() if isinstance(m, torch.nn.Linear)}
    alpha = torch.tensor([0.3] * 7 + [0.5] * 4 + [0.8] * 7)  # torque, tactile, motor (Eq. 10)
    tf, ts = cell.tau_cf, cell.tau_cs
    res = []
    for t in range(T.shape[0]):
        if t in first_steps:
            u_cf, u_cs, y_io = torch.zeros(CF), torch.zeros(CS), torch.zeros(D)
            x_io = T[t]
        else:
            x_io = alpha * y_io + (1 - alpha) * T[t]  # Eq. 10
        x_cf, x_cs = torch.tanh(u_cf), torch.tanh(u_cs)  # Eq. 10: x[t] = y[t-1]
        if cell.attention.enabled:
            wa, ba = cell.attention.linear.weight.detach(), cell.attention.linear.bias.detach()
            u_a = wa @ torch.cat([x_io, x_cf]) + ba  # Eq. 2
            y_a = torch.tanh(u_a)  # Eq. 3
            e = torch.exp(y_a)
            A = 1.0 / (1.0 + torch.exp(-(e / e.sum())))  # Eq. 4
        else:
            A = torch.ones(D)
        u_cf = (1 - 1 / tf) * u_cf + (1 / tf) * (
            (W["cf_io"] @ (A * x_io) + B["cf_io"]) + (W["cf_cs"] @ x_cs + B["cf_cs"]) + (W["cf_cf"] @ x_cf + B["cf_cf"])
        )  # Eq. 7
        u_cs = (1 - 1 / ts) * u_cs + (1 / ts) * ((W["cs_cf"] @ x_cf + B["cs_cf"]) + (W["cs_cs"] @ x_cs + B["cs_cs"]))  # Eq. 8
        y_cf, y_cs = torch.tanh(u_cf), torch.tanh(u_cs)  # Eq. 9
        y_io = torch.tanh(W["io_cf"] @ y_cf + B["io_cf"])  # Eq. 6 from the updated Cf
        res.append({"y_io": y_io, "attention": A, "cf": y_cf, "cs": y_cs, "u_cs": u_cs})
    return {k: torch.stack([r[k] for r in res]) for k in res[0]}


def _step_run(mod, T, is_init):
    """Run the module step by step as a collector would: the state is carried via ("next", state) and
    zeros at the first step (the primer). Returns the stacked per-step tensordicts [B, T]."""
    b, steps, _ = T.shape
    state = TensorDict({("mtrnn", "state", k): torch.zeros(b, n) for k, n in (("u_cf", CF), ("u_cs", CS), ("y_io", D))}, [b])
    outs = []
    for t in range(steps):
        td = TensorDict({("mtrnn", "input"): T[:, t], "is_init": is_init[:, t]}, [b])
        td.update(state)
        td = mod(td)
        state = td["next"].clone()
        outs.append(td)
    return torch.stack(outs, 1)


def test_attention_equations_and_range():
    torch.manual_seed(1)
    att = ModalityAttention(6, 4)
    x, q = torch.randn(3, 6), torch.randn(3, 4)
    ref = torch.sigmoid(torch.softmax(torch.tanh(torch.cat([x, q], -1) @ att.linear.weight.T + att.linear.bias), -1))
    a = att(x, q)
    torch.testing.assert_close(a, ref)
    assert a.shape == (3, 6) and bool(((a > 0.5) & (a < 1.0 / (1.0 + torch.exp(torch.tensor(-1.0))) + 1e-6)).all())


def test_no_attention_gives_ones():
    cell = _small_cell(attention=False)
    assert cell.attention.linear is None
    mod = MTRNN(cell)
    T = torch.randn(2, 6, D)
    with set_recurrent_mode(True):
        td = mod(TensorDict({("mtrnn", "input"): T}, [2, 6]))
    assert torch.equal(td["mtrnn", "attention"], torch.ones(2, 6, D))
    ref = _paper_rollout(cell, T[1])
    torch.testing.assert_close(td["mtrnn", "y_io"][1], ref["y_io"], atol=1e-6, rtol=1e-5)


def test_constant_gate_is_the_fixed_value_and_scales_the_input_into_cf():
    """fixed_attention: A = c on every dim, so the cell equals an A = 1 cell with W_CfIO scaled by c
    (Eq. 7), and differs from the A = 1 cell with the same weights."""
    c = 0.5037
    cell = _small_cell(attention=False)
    const = _small_cell(attention=False)
    const.attention.fixed = c
    mod = MTRNN(const)
    T = torch.rand(2, 6, D) * 1.8 - 0.9
    with set_recurrent_mode(True):
        td = mod(TensorDict({("mtrnn", "input"): T}, [2, 6]))
    assert torch.equal(td["mtrnn", "attention"], torch.full((2, 6, D), c))
    ones = _paper_rollout(cell, T[1])
    assert (td["mtrnn", "y_io"][1] - ones["y_io"]).abs().max() > 1e-3
    with torch.no_grad():
        cell.cf_io.weight.mul_(c)
    ref = _paper_rollout(cell, T[1])
    torch.testing.assert_close(td["mtrnn", "y_io"][1], ref["y_io"], atol=1e-6, rtol=1e-5)


def test_mtrnn_matches_paper_equations():
    cell = _small_cell()
    mod = MTRNN(cell)
    T = torch.rand(3, 8, D) * 1.8 - 0.9
    is_init = torch.zeros(3, 8, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[2, 5] = True  # a new episode starts at t=5 in row 2
    with torch.no_grad():
        out = _step_run(mod, T, is_init)
    for b, firsts in ((0, (0,)), (1, (0,)), (2, (0, 5))):
        ref = _paper_rollout(cell, T[b], firsts)
        for k in ("y_io", "attention", "cf", "cs", "u_cs"):
            torch.testing.assert_close(out["mtrnn", k][b], ref[k], atol=1e-6, rtol=1e-5, msg=k)


def test_step_and_sequence_mode_identical_with_mid_sequence_init():
    cell = _small_cell(seed=3)
    mod = MTRNN(cell)
    b, steps = 3, 12
    T = torch.rand(b, steps, D) * 1.8 - 0.9
    is_init = torch.zeros(b, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[0, 4] = is_init[1, 9] = True
    with torch.no_grad():
        step_out = _step_run(mod, T, is_init)
        data = step_out.select(("mtrnn", "input"), "is_init", ("mtrnn", "state")).clone()
        with set_recurrent_mode(True):
            seq = mod(data.clone())
            part = mod(data[:, 6:].clone())  # a slice starting mid-episode: reloads the stored state
    for k in ("y_io", "attention", "cf", "cs", "u_cs"):
        torch.testing.assert_close(seq["mtrnn", k], step_out["mtrnn", k], atol=1e-6, rtol=0, msg=k)
    for k in ("u_cf", "u_cs", "y_io"):
        torch.testing.assert_close(seq["next", "mtrnn", "state", k], step_out["next", "mtrnn", "state", k], atol=1e-6, rtol=0)
    torch.testing.assert_close(part["mtrnn", "y_io"], step_out["mtrnn", "y_io"][:, 6:], atol=1e-6, rtol=0)
    # the "is_init" row-2 episode-start semantics: x_IO = T at the reset (same as a fresh start)
    fresh = _step_run(mod, T[1:2, 9:], is_init[1:2, 9:])
    torch.testing.assert_close(fresh["mtrnn", "y_io"][0], step_out["mtrnn", "y_io"][1, 9:], atol=1e-6, rtol=0)
