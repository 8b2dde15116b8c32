"""Fast BPTT over whole sequences for training: the MTRNN of Eqs. 2-10 as one autograd Function.

Same maths as :func:`egg_agent.policy.mtrnn.plain_sequence` (the per-step ``nn.Linear`` reference;
losses and gradients agree to float32 rounding, tested), restructured for small CPU matrices:

- no autograd graph inside the time loop: the backward pass is written by hand over the stored
  activations. The loop over t only propagates the *input* gradients (go, gl, gp, gx below); the
  weight gradients are sums of outer products over all (t, episode) rows (one big matmul each in the
  torch path, chunked lane-wise accumulation in C);
- the loops run in C (:mod:`egg_agent.policy.fast.ckernel`, compiled on first use) when a C compiler
  is available, else in torch with the weights packed into a few block matrices so that a step is ~15
  tensor ops (``backend_name()`` tells which; ``EGG_AGENT_MTRNN_KERNEL=python`` forces torch).

Packed layout of the torch loop (D = IO dims, H = Cf + Cs; with h = tanh(u_prev) = [x_Cf, x_Cs]):
    M = h Wh^T + bh,  Wh = [[W_A[:, D:], 0], [W_CfCf, W_CfCs], [W_CsCf, W_CsCs]]   ((D + H) x H)
    l = M[:, :D] + x_IO W_A[:, :D]^T          (Eq. 2; the attention rows exist only with attention)
    p = M[:, D:] + (A * x_IO) Wg^T,  Wg = [W_CfIO; 0]                         (Eqs. 7-8, the bracket)
    u = (1 - 1/tau) u_prev + (1/tau) p;  h = tanh(u);  y_IO = tanh(h Wo^T + b_IOCf),  Wo = [W_IOCf, 0]
Gradients carried backwards: go = dE/d(pre-tanh y_IO), gl = dE/du_A (Eq. 2), gp = dE/dp, gx = dE/dx_IO.
Sequences start at an episode start: zero state and x_IO[0] = T[0] (Eq. 10 without feedback).
"""

from __future__ import annotations

import torch

from egg_agent.policy.fast import ckernel as mtrnn_ckernel
from egg_agent.policy.mtrnn import MTRNNCell

_NAMES = ("a", "b_a", "cfio", "b_cfio", "cfcf", "b_cfcf", "cfcs", "b_cfcs", "cscf", "b_cscf", "cscs", "b_cscs", "iocf", "b_iocf")


def backend_name() -> str:
    """"c" when the compiled kernel is in use, else "torch"."""
    return "c" if mtrnn_ckernel.get_lib() is not None else "torch"


def _weights(params, d, cf, cs, dtype, device):
    w = dict(zip(_NAMES, params))
    z = lambda n: torch.zeros(n, dtype=dtype, device=device)  # noqa: E731
    zb = lambda k, n: w[k] if w[k] is not None else z(n)  # noqa: E731
    w["b_cf"] = zb("b_cfio", cf) + zb("b_cfcf", cf) + zb("b_cfcs", cf)
    w["b_cs"] = zb("b_cscf", cs) + zb("b_cscs", cs)
    w["b_io"] = zb("b_iocf", d)
    if w["a"] is not None:
        w["b_a"] = zb("b_a", d)
    return w


def _torch_forward(t_tm, alpha, dec, rate, w, attention):
    steps, bsz, d = t_tm.shape
    cf, cs = w["cfcf"].shape[0], w["cscs"].shape[0]
    hdim = cf + cs
    dt, dev = t_tm.dtype, t_tm.device
    na = d if attention else 0
    wh = torch.zeros(na + hdim, hdim, dtype=dt, device=dev)
    wh[na:na + cf, :cf], wh[na:na + cf, cf:] = w["cfcf"], w["cfcs"]
    wh[na + cf:, :cf], wh[na + cf:, cf:] = w["cscf"], w["cscs"]
    bh = [w["b_cf"], w["b_cs"]]
    if attention:
        wh[:d, :cf] = w["a"][:, d:]
        bh.insert(0, w["b_a"])
        wax_t = w["a"][:, :d].t().contiguous()
    bh = torch.cat(bh)
    wg = torch.zeros(hdim, d, dtype=dt, device=dev)
    wg[:cf] = w["cfio"]
    wo = torch.zeros(d, hdim, dtype=dt, device=dev)
    wo[:, :cf] = w["iocf"]
    wh_t, wg_t, wo_t = wh.t().contiguous(), wg.t().contiguous(), wo.t().contiguous()
    tm = ((1.0 - alpha) * t_tm).unbind(0)
    u = torch.zeros(bsz, hdim, dtype=dt, device=dev)
    h = torch.zeros(bsz, hdim, dtype=dt, device=dev)
    y = None
    xs, hs, ys, ss, as_, ls = [], [], [], [], [], []
    for t in range(steps):
        x = t_tm[0] if t == 0 else torch.addcmul(tm[t], alpha, y)
        m = torch.addmm(bh, h, wh_t)
        if attention:
            yl = torch.tanh(torch.addmm(m[:, :d], x, wax_t))  # Eqs. 2-3
            s = torch.softmax(yl, -1)
            a = torch.sigmoid(s)  # Eq. 4
            p = torch.addmm(m[:, d:], a * x, wg_t)
            ls.append(yl)
            ss.append(s)
            as_.append(a)
        else:
            p = torch.addmm(m, x, wg_t)
        u = torch.addcmul(u * dec, p, rate)  # Eqs. 7-8
        h = torch.tanh(u)  # Eq. 9
        y = torch.tanh(torch.addmm(w["b_io"], h, wo_t))  # Eq. 6
        xs.append(x)
        hs.append(h)
        ys.append(y)
    acts = {"x": torch.stack(xs), "h": torch.stack(hs), "y": torch.stack(ys)}
    if attention:
        acts.update(yl=torch.stack(ls), s=torch.stack(ss), a=torch.stack(as_))
    return acts, (wh, wg, wo)


def _torch_backward(g_y, alpha, dec, rate, packed, acts, attention, wax):
    wh, wg, wo = packed
    steps = g_y.shape[0]
    d_o = (1.0 - acts["y"] * acts["y"]).unbind(0)
    d_h = (1.0 - acts["h"] * acts["h"]).unbind(0)
    gy_l, x_l = g_y.unbind(0), acts["x"].unbind(0)
    if attention:
        s_l, a_l = acts["s"].unbind(0), acts["a"].unbind(0)
        da_l = (acts["a"] * (1.0 - acts["a"])).unbind(0)
        dl_l = (1.0 - acts["yl"] * acts["yl"]).unbind(0)
    go_s, gl_s, gp_s, gx_s = [None] * steps, [None] * steps, [None] * steps, [None] * steps
    gx = gu = gm = None
    for t in range(steps - 1, -1, -1):
        gy = gy_l[t] if gx is None else torch.addcmul(gy_l[t], alpha, gx)
        go = gy * d_o[t]
        gh = go.mm(wo) if gm is None else torch.addmm(go.mm(wo), gm, wh)
        gu = gh * d_h[t] if gu is None else torch.addcmul(gu * dec, gh, d_h[t])
        gp = gu * rate
        gg = gp.mm(wg)
        if attention:
            gs = gg * x_l[t] * da_l[t]
            gl = torch._softmax_backward_data(gs, s_l[t], -1, gs.dtype) * dl_l[t]
            gx = torch.addmm(gg * a_l[t], gl, wax)
            gm = torch.cat([gl, gp], 1)
            gl_s[t] = gl
        else:
            gx, gm = gg, gp
        go_s[t], gp_s[t], gx_s[t] = go, gp, gx
    return {"go": torch.stack(go_s), "gl": torch.stack(gl_s) if attention else None, "gp": torch.stack(gp_s),
            "gx": torch.stack(gx_s)}


class _FastMTRNN(torch.autograd.Function):
    @staticmethod
    def forward(ctx, t_seq, alpha, tau, attention, *params):
        bsz, steps, d = t_seq.shape
        w = _weights(params, d, params[4].shape[0], params[10].shape[0], t_seq.dtype, t_seq.device)
        cf, cs = w["cfcf"].shape[0], w["cscs"].shape[0]
        dec_f, rate_f, dec_s, rate_s = 1.0 - 1.0 / tau[0], 1.0 / tau[0], 1.0 - 1.0 / tau[1], 1.0 / tau[1]
        lib = mtrnn_ckernel.get_lib() if (t_seq.dtype == torch.float32 and t_seq.device.type == "cpu") else None
        if lib is not None:
            packed = mtrnn_ckernel.pack_weights(w, attention)
            y, blk = mtrnn_ckernel.forward(lib, t_seq, alpha, dec_f, rate_f, dec_s, rate_s, packed, cf, cs, attention)
            acts = {"blocked": blk, "y_bt": y}
        else:
            dec = torch.cat([torch.full((cf,), dec_f), torch.full((cs,), dec_s)]).to(t_seq)
            rate = torch.cat([torch.full((cf,), rate_f), torch.full((cs,), rate_s)]).to(t_seq)
            acts, packed = _torch_forward(t_seq.transpose(0, 1).contiguous(), alpha, dec, rate, w, attention)
            acts["y_bt"] = acts["y"].transpose(0, 1)
        ctx.lib, ctx.packed, ctx.w, ctx.acts, ctx.attention = lib, packed, w, acts, attention
        ctx.rates = (dec_f, rate_f, dec_s, rate_s)
        ctx.alpha = alpha
        ctx.has_bias = tuple(p is not None for p in params[1::2])
        return acts["y_bt"]

    @staticmethod
    def backward(ctx, g_y):
        attention, w, acts, alpha = ctx.attention, ctx.w, ctx.acts, ctx.alpha
        bsz, steps, d = g_y.shape
        cf, cs = w["cfcf"].shape[0], w["cscs"].shape[0]
        dec_f, rate_f, dec_s, rate_s = ctx.rates
        want_gx = ctx.needs_input_grad[0]
        if ctx.lib is not None:
            pg = mtrnn_ckernel.backward(ctx.lib, g_y, alpha, dec_f, rate_f, dec_s, rate_s, ctx.packed, acts["blocked"],
                                        cf, cs, attention, want_gx)
            grads = {"cfio": pg["wcf"][:, :d], "cfcf": pg["wcf"][:, d:d + cf], "cfcs": pg["wcf"][:, d + cf:],
                     "cscf": pg["wcs"][:, :cf], "cscs": pg["wcs"][:, cf:], "iocf": pg["wio"],
                     "b_cf": pg["bcf"], "b_cs": pg["bcs"], "b_io": pg["bio"]}
            if attention:
                grads["a"], grads["b_a"] = pg["wa"], pg["ba"]
            gx_bt = pg["gx"]
        else:
            grads, gx_bt = _torch_backward_grads(ctx, g_y.transpose(0, 1).contiguous(), cf, cs, d, want_gx)
        g_t = None
        if want_gx:
            g_t = torch.cat([gx_bt[:, :1], (1.0 - alpha) * gx_bt[:, 1:]], 1)
        hb = ctx.has_bias
        bias = lambda i, k: grads[k] if hb[i] else None  # noqa: E731
        ctx.acts = ctx.w = ctx.packed = None
        return (
            g_t, None, None, None,
            grads.get("a"), bias(0, "b_a") if attention else None,
            grads["cfio"], bias(1, "b_cf"), grads["cfcf"], bias(2, "b_cf"), grads["cfcs"], bias(3, "b_cf"),
            grads["cscf"], bias(4, "b_cs"), grads["cscs"], bias(5, "b_cs"), grads["iocf"], bias(6, "b_io"),
        )


def _torch_backward_grads(ctx, g_tm, cf, cs, d, want_gx):
    """Torch fallback: input-gradient loop, then each weight gradient as one matmul over all rows."""
    attention, w, acts, alpha = ctx.attention, ctx.w, ctx.acts, ctx.alpha
    steps, bsz, _ = g_tm.shape
    dec_f, rate_f, dec_s, rate_s = ctx.rates
    dec = torch.cat([torch.full((cf,), dec_f), torch.full((cs,), dec_s)]).to(g_tm)
    rate = torch.cat([torch.full((cf,), rate_f), torch.full((cs,), rate_s)]).to(g_tm)
    wax = w["a"][:, :d].contiguous() if attention else None
    g = _torch_backward(g_tm, alpha, dec, rate, ctx.packed, acts, attention, wax)
    rows = steps * bsz
    flat = lambda t_: t_.reshape(rows, t_.shape[-1])  # noqa: E731
    go, gp, x, h = flat(g["go"]), flat(g["gp"]), flat(acts["x"]), flat(acts["h"])
    h_prev = flat(torch.cat([torch.zeros_like(acts["h"][:1]), acts["h"][:-1]], 0))
    hcf_prev, hcs_prev = h_prev[:, :cf], h_prev[:, cf:]
    gpf, gps = gp[:, :cf], gp[:, cf:]
    g_in = flat(acts["a"] * acts["x"]) if attention else x  # A * x_IO, the input of W_CfIO
    grads = {
        "cfio": gpf.t().mm(g_in), "cfcf": gpf.t().mm(hcf_prev), "cfcs": gpf.t().mm(hcs_prev),
        "cscf": gps.t().mm(hcf_prev), "cscs": gps.t().mm(hcs_prev), "iocf": go.t().mm(h[:, :cf]),
        "b_cf": gpf.sum(0), "b_cs": gps.sum(0), "b_io": go.sum(0),
    }
    if attention:
        gl = flat(g["gl"])
        grads["a"] = torch.cat([gl.t().mm(x), gl.t().mm(hcf_prev)], 1)
        grads["b_a"] = gl.sum(0)
    return grads, (g["gx"].transpose(0, 1) if want_gx else None)


def fused_supported(cell: MTRNNCell) -> bool:
    """Whether the fused kernels compute this cell: the paper's gate (Eq. 4) or a constant A. The gate
    variants of ``model.attention_kind`` run on the readable cell (:func:`~egg_agent.policy.loss.mtrnn_predict`
    routes them there)."""
    return not cell.attention.enabled or cell.attention.kind == "paper"


def fast_sequence(cell: MTRNNCell, t_seq: torch.Tensor) -> torch.Tensor:
    """y_IO [B, T, D] for T [B, T, D] from a zero state (t=0 is an episode start), differentiable w.r.t.
    the cell's parameters; equal to :func:`~egg_agent.policy.mtrnn.plain_sequence` up to rounding."""
    if not fused_supported(cell):
        raise ValueError(f"fast_sequence: the fused kernels implement Eq. 4's gate only, not attention_kind="
                         f"{cell.attention.kind!r} (use the readable cell: mtrnn_predict(..., impl='plain'))")
    att = cell.attention.enabled
    lin = cell.attention.linear
    # A constant gate (attention off, A = fixed) is W_CfIO (fixed x_IO) = (fixed W_CfIO) x_IO: the kernels
    # run the A = 1 path on the scaled weights and autograd carries the factor into W_CfIO's gradient.
    fixed = 1.0 if att else cell.attention.fixed
    w_cfio = cell.cf_io.weight if fixed == 1.0 else cell.cf_io.weight * fixed
    return _FastMTRNN.apply(
        t_seq, cell.alpha.to(t_seq.dtype), (cell.tau_cf, cell.tau_cs), att,
        lin.weight if att else None, lin.bias if att else None,
        w_cfio, cell.cf_io.bias, cell.cf_cf.weight, cell.cf_cf.bias, cell.cf_cs.weight, cell.cf_cs.bias,
        cell.cs_cf.weight, cell.cs_cf.bias, cell.cs_cs.weight, cell.cs_cs.bias, cell.io_cf.weight, cell.io_cf.bias,
    )
