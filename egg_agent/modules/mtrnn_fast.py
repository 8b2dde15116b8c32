"""Fast BPTT over whole sequences for training: the MTRNN of Eqs. 2-10 as one autograd Function.

Same maths as :func:`egg_agent.modules.mtrnn.plain_sequence` (the per-step ``nn.Linear`` reference;
losses and gradients agree to float32 rounding), restructured for speed on small CPU matrices:

- the paper's weight matrices are packed once per call into a few block matrices, with the state
  kept as one vector u = [u_Cf, u_Cs] (tau per node), so a step is ~15 tensor ops instead of ~40;
- the backward pass is written by hand over the stored activations: the loop over t only propagates
  the input gradients (a few small matmuls per step); all weight gradients are accumulated afterwards
  with one big matmul each over all (t, batch) rows, and all elementwise derivatives
  (1 - y^2, A(1 - A), ...) are computed in bulk before the loop;
- no autograd graph is recorded inside the loop.

Packed layout (D = IO dims, H = Cf + Cs): with h = tanh(u_prev) = [x_Cf, x_Cs],
    M = h Wh^T + bh,  Wh = [[W_A[:, D:], 0], [W_CfCf, W_CfCs], [W_CsCf, W_CsCs]]   ((D + H) x H)
    l = M[:, :D] + x_IO W_A[:, :D]^T          (Eq. 2; the attention rows exist only with attention)
    p = M[:, D:] + (A * x_IO) Wg^T,  Wg = [W_CfIO; 0]                         (Eqs. 7-8, inputs)
    u = (1 - 1/tau) u_prev + (1/tau) p;  h = tanh(u);  y_IO = tanh(h Wo^T + b_IOCf),  Wo = [W_IOCf, 0]
Sequences start at an episode start: zero state and x_IO[0] = T[0] (Eq. 10 without feedback).
"""

from __future__ import annotations

import torch

from egg_agent.modules.mtrnn import MTRNNCell


def _b(lin, n, like):
    return lin.bias if lin.bias is not None else torch.zeros(n, dtype=like.dtype, device=like.device)


class _FastMTRNN(torch.autograd.Function):
    @staticmethod
    def forward(ctx, t_seq, alpha, tau, attention, w_a, b_a, w_cfio, b_cfio, w_cfcf, b_cfcf, w_cfcs, b_cfcs,
                w_cscf, b_cscf, w_cscs, b_cscs, w_iocf, b_iocf):
        bsz, steps, d = t_seq.shape
        cf, cs = w_cfcf.shape[0], w_cscs.shape[0]
        hdim = cf + cs
        dt, dev = t_seq.dtype, t_seq.device
        dec = torch.cat([torch.full((cf,), 1.0 - 1.0 / tau[0]), torch.full((cs,), 1.0 - 1.0 / tau[1])]).to(dev, dt)
        rate = torch.cat([torch.full((cf,), 1.0 / tau[0]), torch.full((cs,), 1.0 / tau[1])]).to(dev, dt)
        za = lambda *s: torch.zeros(*s, dtype=dt, device=dev)  # noqa: E731
        zb = lambda b, n: b if b is not None else za(n)  # noqa: E731
        na = d if attention else 0
        wh = za(na + hdim, hdim)
        wh[na:na + cf, :cf], wh[na:na + cf, cf:] = w_cfcf, w_cfcs
        wh[na + cf:, :cf], wh[na + cf:, cf:] = w_cscf, w_cscs
        bh_parts = [zb(b_cfio, cf) + zb(b_cfcf, cf) + zb(b_cfcs, cf), zb(b_cscf, cs) + zb(b_cscs, cs)]
        if attention:
            wh[:d, :cf] = w_a[:, d:]
            bh_parts.insert(0, zb(b_a, d))
            wax_t = w_a[:, :d].t().contiguous()
        bh = torch.cat(bh_parts)
        wg = za(hdim, d)
        wg[:cf] = w_cfio
        wo = za(d, hdim)
        wo[:, :cf] = w_iocf
        bo = zb(b_iocf, d)
        wh_t, wg_t, wo_t = wh.t().contiguous(), wg.t().contiguous(), wo.t().contiguous()

        tt = t_seq.transpose(0, 1)  # time-major views
        tm = ((1.0 - alpha) * tt).unbind(0)
        t0 = tt[0]
        u = za(bsz, hdim)
        h = za(bsz, hdim)
        y = None
        xs, hs, ys, ss, as_, ls = [], [], [], [], [], []
        for t in range(steps):
            x = t0 if t == 0 else torch.addcmul(tm[t], alpha, y)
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
            y = torch.tanh(torch.addmm(bo, h, wo_t))  # Eq. 6
            xs.append(x)
            hs.append(h)
            ys.append(y)
        y_all = torch.stack(ys, 0)  # [T, B, D]
        ctx.attention, ctx.dims = attention, (bsz, steps, d, cf, cs)
        ctx.biases = tuple(b is not None for b in (b_a, b_cfio, b_cfcf, b_cfcs, b_cscf, b_cscs, b_iocf))
        saved = [alpha, dec, rate, wh, wg, wo, y_all, torch.stack(xs, 0), torch.stack(hs, 0)]
        if attention:
            saved += [w_a[:, :d].contiguous(), torch.stack(ls, 0), torch.stack(ss, 0), torch.stack(as_, 0)]
        ctx.save_for_backward(*saved)
        return y_all.transpose(0, 1)

    @staticmethod
    def backward(ctx, g_y):
        attention = ctx.attention
        bsz, steps, d, cf, cs = ctx.dims
        saved = ctx.saved_tensors
        alpha, dec, rate, wh, wg, wo, y_all, x_all, h_all = saved[:9]
        g_y = g_y.transpose(0, 1)
        d_o = 1.0 - y_all * y_all  # tanh' of the IO output
        d_h = 1.0 - h_all * h_all  # tanh' of the context nodes
        if attention:
            wax, l_all, s_all, a_all = saved[9:]
            d_l = 1.0 - l_all * l_all
            d_a = a_all * (1.0 - a_all)
            g_all = a_all * x_all
            wh_a = wh  # [D + H, H]
        else:
            g_all = x_all
        gy_l, gd_l = g_y.unbind(0), d_o.unbind(0)
        dh_l, x_l = d_h.unbind(0), x_all.unbind(0)
        if attention:
            s_l, da_l, dl_l, a_l = s_all.unbind(0), d_a.unbind(0), d_l.unbind(0), a_all.unbind(0)
        go_s, gm_s, gl_s, gp_s, gx_s = [None] * steps, [None] * steps, [None] * steps, [None] * steps, [None] * steps
        gx = gu = gm = None
        for t in range(steps - 1, -1, -1):
            gy = gy_l[t] if gx is None else torch.addcmul(gy_l[t], alpha, gx)
            go = gy * gd_l[t]
            gh = go.mm(wo) if gm is None else torch.addmm(go.mm(wo), gm, wh_a if attention else wh)
            gu = gh * dh_l[t] if gu is None else torch.addcmul(gu * dec, gh, dh_l[t])
            gp = gu * rate
            gg = gp.mm(wg)
            if attention:
                gs = gg * x_l[t] * da_l[t]
                gl = torch._softmax_backward_data(gs, s_l[t], -1, gs.dtype) * dl_l[t]
                gx = torch.addmm(gg * a_l[t], gl, wax)
                gm = torch.cat([gl, gp], 1)
                gl_s[t] = gl
            else:
                gx = gg
                gm = gp
            go_s[t], gm_s[t], gp_s[t], gx_s[t] = go, gm, gp, gx
        rows = steps * bsz
        go_a = torch.stack(go_s, 0).reshape(rows, d)
        gm_a = torch.stack(gm_s, 0).reshape(rows, -1)
        gp_a = torch.stack(gp_s, 0).reshape(rows, -1)
        h_prev = torch.cat([torch.zeros_like(h_all[:1]), h_all[:-1]], 0).reshape(rows, -1)
        g_wh, g_bh = gm_a.t().mm(h_prev), gm_a.sum(0)
        g_wg = gp_a.t().mm(g_all.reshape(rows, d))
        g_wo, g_bo = go_a.t().mm(h_all.reshape(rows, -1)), go_a.sum(0)
        na = d if attention else 0
        has = ctx.biases
        g_w_a = g_b_a = None
        if attention:
            gl_a = torch.stack(gl_s, 0).reshape(rows, d)
            g_w_a = torch.cat([gl_a.t().mm(x_all.reshape(rows, d)), g_wh[:d, :cf]], 1)
            g_b_a = g_bh[:d] if has[0] else None
        g_cf_b, g_cs_b = g_bh[na:na + cf], g_bh[na + cf:]
        g_t = None
        if ctx.needs_input_grad[0]:
            gx_a = torch.stack(gx_s, 0)
            g_t = torch.cat([gx_a[:1], (1.0 - alpha) * gx_a[1:]], 0).transpose(0, 1)
        return (
            g_t, None, None, None,
            g_w_a, g_b_a,
            g_wg[:cf], g_cf_b if has[1] else None,
            g_wh[na:na + cf, :cf], g_cf_b if has[2] else None,
            g_wh[na:na + cf, cf:], g_cf_b if has[3] else None,
            g_wh[na + cf:, :cf], g_cs_b if has[4] else None,
            g_wh[na + cf:, cf:], g_cs_b if has[5] else None,
            g_wo[:, :cf], g_bo if has[6] else None,
        )


def fast_sequence(cell: MTRNNCell, t_seq: torch.Tensor) -> torch.Tensor:
    """y_IO [B, T, D] for T [B, T, D] from a zero state (t=0 is an episode start), differentiable w.r.t.
    the cell's parameters; equal to :func:`~egg_agent.modules.mtrnn.plain_sequence` up to rounding."""
    att = cell.attention.enabled
    w_a = cell.attention.linear.weight if att else None
    b_a = cell.attention.linear.bias if att else None
    return _FastMTRNN.apply(
        t_seq, cell.alpha.to(t_seq.dtype), (cell.tau_cf, cell.tau_cs), att, w_a, b_a,
        cell.cf_io.weight, cell.cf_io.bias, cell.cf_cf.weight, cell.cf_cf.bias, cell.cf_cs.weight, cell.cf_cs.bias,
        cell.cs_cf.weight, cell.cs_cf.bias, cell.cs_cs.weight, cell.cs_cs.bias, cell.io_cf.weight, cell.io_cf.bias,
    )


def backend_name() -> str:
    """Which implementation :func:`fast_sequence` uses."""
    return "python"
