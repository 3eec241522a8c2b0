"""Building blocks: MLP, masked multi-head attention, transformer layer, multi-scale node,
and the paper's bilateral query.

Attention is written out (not nn.MultiheadAttention) so that masks, the bilateral
query's shared affinity and the ONNX export are all under our control.
"""

from __future__ import annotations

import contextlib
import contextvars
import math

import torch
import torch.nn.functional as F
import torch.onnx.ops
from torch import Tensor, nn


def over_rows(x: Tensor, layers) -> Tensor:
    """Apply layers that act on each row of the last axis to x [..., C], on one 2-D [rows, C] view.

    A 2-D Linear exports as one ONNX Gemm (product and bias fused), where a 3-D or 4-D one
    exports as MatMul plus a separate full-size Add: 11 % of onnxruntime's time once the
    graph's sizes became data-dependent.
    """
    out = x.reshape(-1, x.shape[-1])
    for layer in layers:
        out = layer(out)
    return out.reshape(*x.shape[:-1], out.shape[-1])


class Linear(nn.Linear):
    """nn.Linear over the last axis of any shape, computed as one 2-D product with its bias
    (over_rows). Same parameters as nn.Linear."""

    def forward(self, x: Tensor) -> Tensor:
        return over_rows(x, (super().forward,))


def linear_of_concat(linear: nn.Linear, first: Tensor, second: Tensor) -> Tensor:
    """linear(torch.cat([first, second], -1)) for inputs that broadcast against each other.

    The weight is split instead of the inputs expanded and concatenated: a part repeated
    along an axis (a per-segment feature at every timestamp) is projected once, and the
    concatenation is never written to memory.
    """
    split = first.shape[-1]
    return F.linear(first, linear.weight[:, :split], linear.bias) + F.linear(second, linear.weight[:, split:])


class RowWise(nn.Sequential):
    """Layers that act on each row of the last axis (Linear, LayerNorm, ReLU), all on one 2-D
    view (over_rows): the exported graph then has Gemm -> Relu adjacent, which onnxruntime
    fuses into one kernel (a Reshape between them, one per Linear, kept them apart)."""

    def forward(self, x: Tensor) -> Tensor:
        return over_rows(x, self)


def feed_forward(dim: int, hidden: int) -> RowWise:
    """The transformer's position-wise FFN: Linear -> ReLU -> Linear."""
    return RowWise(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim))


class MLP(RowWise):
    """Linear -> LayerNorm -> ReLU -> Linear (the paper's MLP blocks)."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__(nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(inplace=True), nn.Linear(d_hidden, d_out))

    def of_concat(self, first: Tensor, second: Tensor) -> Tensor:
        """self(torch.cat([first, second], -1)) for inputs that broadcast (see linear_of_concat)."""
        return over_rows(linear_of_concat(self[0], first, second), list(self)[1:])


def _any_key(key_mask: Tensor) -> Tensor:
    """Rows with no valid key attend to all keys (their output is unused) instead of NaN."""
    return key_mask | ~key_mask.any(dim=-1, keepdim=True)


_FUSED_EXPORT = contextvars.ContextVar("macformer_fused_attention_export", default=True)


@contextlib.contextmanager
def standard_onnx_attention():
    """Within this block an ONNX export writes attention with standard operators only
    (MatMul, Softmax) instead of com.microsoft.MultiHeadAttention: for runtimes other than
    onnxruntime, at the cost of speed."""
    token = _FUSED_EXPORT.set(False)
    try:
        yield
    finally:
        _FUSED_EXPORT.reset(token)


def attend(query: Tensor, key: Tensor, value: Tensor, heads: int, key_mask: Tensor | None = None) -> Tensor:
    """Multi-head scaled dot-product attention, one fused kernel: [N, Lq, E] over [N, Lk, E] -> [N, Lq, E].

    key_mask [N, Lk], True = attend. PyTorch runs F.scaled_dot_product_attention, a flash
    kernel on CPU and GPU (CPU training keeps the plain softmax, see below). The exported
    graph gets onnxruntime's fused com.microsoft.MultiHeadAttention with the same inputs
    (standard_onnx_attention() for plain operators). Either way the [N, H, Lq, Lk] logits
    are never written to memory: materialised, their mask Add, Softmax and MatMuls were a
    quarter of onnxruntime's time.
    """
    n, lq, _ = query.shape
    lk = key.shape[1]
    if key_mask is not None:
        key_mask = _any_key(key_mask)
    if torch.onnx.is_in_onnx_export() and _FUSED_EXPORT.get():
        return _onnxruntime_attention(query, key, value, heads, key_mask)
    q = query.reshape(n, lq, heads, -1).transpose(1, 2)  # [N, H, Lq, hd]
    k = key.reshape(n, lk, heads, -1).transpose(1, 2)  # [N, H, Lk, hd]
    v = value.reshape(n, lk, heads, -1).transpose(1, 2)  # [N, H, Lk, hv]
    mask = None if key_mask is None else key_mask[:, None, None, :]
    if torch.is_grad_enabled() and query.device.type == "cpu":
        # Training on CPU: the materialised softmax's backward is faster than the flash kernel's
        # (1.18 against 1.38 s for [800, 4, 128, 128] under bf16 autocast).
        logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])  # [N, H, Lq, Lk]
        if mask is not None:  # an additive bias of the mask's small shape: one pass, where masked_fill is two
            logits = logits + torch.zeros(mask.shape, dtype=logits.dtype, device=logits.device).masked_fill(~mask, float("-inf"))
        out = torch.softmax(logits, dim=-1) @ v
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [N, H, Lq, hv]
    return out.transpose(1, 2).reshape(n, lq, -1)


def _onnxruntime_attention(query: Tensor, key: Tensor, value: Tensor, heads: int, key_mask: Tensor | None) -> Tensor:
    """attend() as com.microsoft.MultiHeadAttention, always without a mask.

    onnxruntime runs its flash kernel only when no mask is given; with key_padding_mask it
    falls back to an unfused kernel 2.4x slower. So the mask goes into the values instead,
    exactly: masked keys and values are zeroed (logit 0, no contribution) and each head's
    values get one more channel, 1 for a valid key and 0 for a masked one. That channel of
    the output is then the share of the softmax that fell on valid keys, and dividing by it
    gives the masked softmax. (It could only underflow if every valid logit of a row were
    about 80 below 0, far from what scaled dot products of normalised features give.)
    """
    n, lq, _ = query.shape
    lk = key.shape[1]
    if key_mask is None:
        return _multi_head_attention(query, key, value, heads)
    keep = key_mask.to(query.dtype)[..., None]  # [N, Lk, 1]
    hv = value.shape[-1] // heads
    flagged = torch.cat(
        [(value * keep).reshape(n, lk, heads, hv), keep[..., None].expand(n, lk, heads, 1)], dim=-1
    )  # [N, Lk, H, hv + 1]
    out = _multi_head_attention(query, key * keep, flagged.reshape(n, lk, heads * (hv + 1)), heads).reshape(n, lq, heads, hv + 1)
    return (out[..., :hv] / out[..., hv:]).reshape(n, lq, heads * hv)


def _multi_head_attention(query: Tensor, key: Tensor, value: Tensor, heads: int) -> Tensor:
    """com.microsoft.MultiHeadAttention (export only): [N, Lq, E] over [N, Lk, E], values [N, Lk, Ev] -> [N, Lq, Ev]."""
    return torch.onnx.ops.symbolic(
        "com.microsoft::MultiHeadAttention",
        (query, key, value),
        {"num_heads": heads},
        dtype=query.dtype,
        shape=(*query.shape[:2], value.shape[-1]),
        version=1,
    )


class Attention(nn.Module):
    """Multi-head attention of queries [N, Lq, D] over keys/values [N, Lk, D], inner width E.

    few_queries: the same attention (same parameters) computed without projecting the context,
    for a few queries over many keys (see _over_unprojected_context)."""

    def __init__(self, dim: int, heads: int, inner: int, few_queries: bool = False):
        super().__init__()
        self.heads = heads
        self.few_queries = few_queries
        self.q = Linear(dim, inner)
        self.kv = Linear(dim, 2 * inner)
        self.out = Linear(inner, dim)

    def forward(self, query: Tensor, context: Tensor, key_mask: Tensor | None = None) -> Tensor:
        if self.few_queries:
            return self._over_unprojected_context(query, context, key_mask)
        if key_mask is not None and torch.onnx.is_in_onnx_export() and _FUSED_EXPORT.get():
            return self._onnxruntime_masked(query, context, key_mask)
        e = self.q.out_features
        # Two projections from the halves of one weight: no Split of a [N, Lk, 2E] tensor.
        rows = context.reshape(-1, context.shape[-1])  # 2-D, as in Linear
        k = F.linear(rows, self.kv.weight[:e], self.kv.bias[:e]).reshape(*context.shape[:-1], e)  # [N, Lk, E]
        v = F.linear(rows, self.kv.weight[e:], self.kv.bias[e:]).reshape(*context.shape[:-1], e)  # [N, Lk, E]
        return self.out(attend(self.q(query), k, v, self.heads, key_mask))

    def _onnxruntime_masked(self, query: Tensor, context: Tensor, key_mask: Tensor) -> Tensor:
        """forward() as exported for onnxruntime with a key mask: _onnxruntime_attention's flag
        channel, with its two full-size copies folded into the weights (measured: about 60 ms of
        Concat and 40 to 80 ms of Split on the dense scene). The value projection gets a zero
        weight row and a bias of 1 after each head's rows, so its output carries the flag channel;
        the output, divided by that channel, goes into an output projection with a zero column for
        it, so nothing is cut out of it.
        """
        n, lq, d = query.shape
        lk = context.shape[1]
        e, heads, d_out = self.q.out_features, self.heads, self.out.out_features
        hd = e // heads
        keep = _any_key(key_mask).to(query.dtype)[..., None]  # [N, Lk, 1]
        rows = context.reshape(-1, d)
        key = F.linear(rows, self.kv.weight[:e], self.kv.bias[:e]).reshape(n, lk, e) * keep  # [N, Lk, E], masked keys at logit 0
        w_value = torch.cat([self.kv.weight[e:].reshape(heads, hd, d), query.new_zeros(heads, 1, d)], dim=1)  # [H, hd + 1, D]
        b_value = torch.cat([self.kv.bias[e:].reshape(heads, hd), query.new_ones(heads, 1)], dim=1)  # [H, hd + 1]
        value = F.linear(rows, w_value.reshape(-1, d), b_value.reshape(-1)).reshape(n, lk, -1) * keep  # [N, Lk, H (hd + 1)]
        out = _multi_head_attention(self.q(query), key, value, heads).reshape(n, lq, heads, hd + 1)
        out = out / out[..., hd:]  # the masked softmax's output; the flag channel becomes 1
        w_out = torch.cat([self.out.weight.reshape(d_out, heads, hd), query.new_zeros(d_out, heads, 1)], dim=-1)  # [D, H, hd + 1]
        return F.linear(out.reshape(n * lq, -1), w_out.reshape(d_out, -1), self.out.bias).reshape(n, lq, d_out)

    def _over_unprojected_context(self, query: Tensor, context: Tensor, key_mask: Tensor | None) -> Tensor:
        """forward() [N, Lq, D] without projecting the context: for a few queries over many keys.

        For each head h, q_h . (W_k,h c + b_k,h) = (W_k,h^T q_h) . c + q_h . b_k,h, and the last
        term is the same for every key, so the softmax drops it; and sum_j p_j (W_v,h c_j + b_v,h)
        = W_v,h (sum_j p_j c_j) + b_v,h, since the p_j sum to 1. So the key projection folds into
        the query projection (W_k,h^T W_q,h) and the value projection into the output projection
        (W_out,h W_v,h), and the raw context is read. In the reference extractor (6 mode tokens
        over up to 128 segments at every timestamp of every target: 168,000 key rows on a dense
        scene) that leaves out a [168000, D] x [D, 2E] projection and its output.
        """
        n, lq, d = query.shape
        e, heads = self.q.out_features, self.heads
        hd = e // heads
        w_q, w_k, w_v = (weight.reshape(heads, hd, d) for weight in (self.q.weight, self.kv.weight[:e], self.kv.weight[e:]))
        scale = 1.0 / math.sqrt(hd)
        query_weight = (w_k.transpose(1, 2) @ w_q).reshape(heads * d, d) * scale  # [H D, D]
        query_bias = (w_k.transpose(1, 2) @ self.q.bias.reshape(heads, hd, 1)).reshape(heads * d) * scale  # [H D]
        w_out = self.out.weight.reshape(-1, heads, hd).transpose(0, 1)  # [H, D, hd]
        out_weight = (w_out @ w_v).transpose(0, 1).reshape(-1, heads * d)  # [D, H D]
        out_bias = self.out.weight @ self.kv.bias[e:] + self.out.bias  # [D]
        queries = F.linear(query.reshape(n * lq, d), query_weight, query_bias).reshape(n, lq * heads, d)  # [N, Lq H, D]
        logits = queries @ context.transpose(1, 2)  # [N, Lq H, Lk]
        if key_mask is not None:
            logits = logits + torch.where(_any_key(key_mask), 0.0, float("-inf")).to(logits.dtype)[:, None, :]
        read = torch.softmax(logits, dim=-1) @ context  # [N, Lq H, D]: each head's weighted mean of the context
        return F.linear(read.reshape(n * lq, heads * d), out_weight, out_bias).reshape(n, lq, -1)


class TransformerLayer(nn.Module):
    """Post-norm transformer layer: x = LN(x + Attn(x, ctx)); x = LN(x + FFN(x))."""

    def __init__(self, dim: int, heads: int, inner: int, ffn_hidden: int, dropout: float = 0.0, few_queries: bool = False):
        super().__init__()
        self.attention = Attention(dim, heads, inner, few_queries)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = feed_forward(dim, ffn_hidden)
        self.norm2 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, context: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        x = self.norm1(x + self.dropout(self.attention(x, x if context is None else context, key_mask)))
        return self.norm2(x + self.dropout(self.ffn(x)))


class MultiScaleNode(nn.Module):
    """The paper's MSN: three Conv1d of different kernel sizes, fused, then an LSTM.

    Input [N, L, D] (a batch of sequences over points or over time) -> the LSTM's output at
    every position, time-major [L, N, D] (the LSTM's own layout: no transpose back; callers
    pool or reorder it once). Masked positions are zeroed before the convolutions.
    """

    def __init__(self, dim: int, kernels: tuple[int, ...]):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv1d(dim, dim, k, padding=k // 2) for k in kernels)
        self.fuse = RowWise(nn.Linear(len(kernels) * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True))
        self.lstm = nn.LSTM(dim, dim)

    def multi_scale(self, x: Tensor) -> Tensor:
        """All kernels as one channels-last convolution along L, then ReLU: [N, L, D] -> [N, L, 3D],
        equal to concatenating the three Conv1d outputs.

        Each kernel is zero-padded to the widest one (same centre), so a single convolution
        with 3D output channels replaces three and their concatenation. It runs as a 2-D
        convolution of height 1 on a channels-last view: PyTorch (oneDNN) and onnxruntime
        (its NCHWc kernels, which read and write channels-last directly) both run that 1.5-1.8x
        faster than Conv1d on [N, D, L] with a transpose on each side.
        """
        widest = max(conv.kernel_size[0] for conv in self.convs)
        weight = torch.cat(
            [F.pad(conv.weight, ((widest - conv.kernel_size[0]) // 2,) * 2) for conv in self.convs]
        )  # [3D, D, widest]
        bias = torch.cat([conv.bias for conv in self.convs])
        image = x[:, None].permute(0, 3, 1, 2)  # [N, D, 1, L], a view of channels-last memory
        out = F.relu(F.conv2d(image, weight[:, :, None, :], bias, padding=(0, widest // 2)))  # [N, 3D, 1, L]
        return out.permute(0, 2, 3, 1).reshape(x.shape[0], x.shape[1], -1)  # [N, L, 3D]

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is not None:
            x = x * mask[..., None]
        fused = self.fuse(self.multi_scale(x))  # [N, L, D]
        out, _ = self.lstm(fused.transpose(0, 1))  # [L, N, D]
        return out


class BilateralQuery(nn.Module):
    """The paper's bilateral query: one shared affinity, read from both sides.

    z_agent = W_bq F_A, z_map = W_bq F_C (one projection), M_aff = z_agent z_map^T per
    head: one affinity. Each direction reads it inside a fused attention kernel, which is
    cheaper than writing [N, H, A, M] to memory once and reading it twice. The paper's
    "scaled element-product with the mean query" is read as an input-dependent scale per head (docs/design.md): the
    mean agent query (one value per head) scales M_aff before the softmax over segments (agents gather map
    values); the mean map query scales M_aff^T before the softmax over agents (segments
    gather agent values). Then residual + LayerNorm + MLP on each side.
    """

    def __init__(self, dim: int, heads: int, inner: int, ffn_hidden: int):
        super().__init__()
        self.heads = heads
        self.w_bq = Linear(dim, inner)  # shared by both domains
        self.q_agent = Linear(dim, heads)
        self.q_map = Linear(dim, heads)
        self.v_agent = Linear(dim, dim)
        self.v_map = Linear(dim, dim)
        for query in (self.q_agent, self.q_map):  # start as plain scaled dot-product: softplus(0.5413) = 1
            nn.init.zeros_(query.weight)
            nn.init.constant_(query.bias, math.log(math.e - 1))
        self.norm_agent = nn.LayerNorm(dim)
        self.norm_map = nn.LayerNorm(dim)
        self.mlp_agent = feed_forward(dim, ffn_hidden)
        self.mlp_map = feed_forward(dim, ffn_hidden)

    @staticmethod
    def _mean(x: Tensor, mask: Tensor) -> Tensor:
        """Masked mean over axis 1 of [N, L, H] with mask [N, L]."""
        weights = mask.to(x.dtype)[..., None]
        return (x * weights).sum(1) / weights.sum(1).clamp(min=1.0)

    def forward(self, agents: Tensor, agent_mask: Tensor, segments: Tensor, segment_mask: Tensor) -> tuple[Tensor, Tensor]:
        """agents [N, A, D], segments [N, M, D], masks [N, A] / [N, M] -> updated (agents, segments)."""
        z_agent = self.w_bq(agents)  # [N, A, E]
        z_map = self.w_bq(segments)  # [N, M, E]

        def scaled(z: Tensor, scale: Tensor) -> Tensor:
            """z [N, L, E] with each head's part times its scale [N, H]."""
            return (z.reshape(*z.shape[:2], self.heads, -1) * scale[:, None, :, None]).reshape(z.shape)

        scale_agent = F.softplus(self._mean(self.q_agent(agents), agent_mask))  # [N, H]
        scale_map = F.softplus(self._mean(self.q_map(segments), segment_mask))  # [N, H]
        # softmax_M(scale_agent * M_aff) V_map and softmax_A(scale_map * M_aff^T) V_agent
        to_agents = attend(scaled(z_agent, scale_agent), z_map, self.v_map(segments), self.heads, segment_mask)  # [N, A, D]
        to_map = attend(scaled(z_map, scale_map), z_agent, self.v_agent(agents), self.heads, agent_mask)  # [N, M, D]
        h_agent = self.norm_agent(to_agents + agents)
        h_map = self.norm_map(to_map + segments)
        return h_agent + self.mlp_agent(h_agent), h_map + self.mlp_map(h_map)


class StackAttention(nn.Module):
    """The ablation's context fusion: 2 cross-attention + 4 self-attention layers (SceneTransformer-style).

    Order: agents <- map (cross), map <- agents (cross), then self-attention twice in each
    domain.
    """

    def __init__(self, dim: int, heads: int, inner: int, ffn_hidden: int):
        super().__init__()
        self.agent_from_map = TransformerLayer(dim, heads, inner, ffn_hidden)
        self.map_from_agents = TransformerLayer(dim, heads, inner, ffn_hidden)
        self.agent_self = nn.ModuleList(TransformerLayer(dim, heads, inner, ffn_hidden) for _ in range(2))
        self.map_self = nn.ModuleList(TransformerLayer(dim, heads, inner, ffn_hidden) for _ in range(2))

    def forward(self, agents: Tensor, agent_mask: Tensor, segments: Tensor, segment_mask: Tensor) -> tuple[Tensor, Tensor]:
        new_agents = self.agent_from_map(agents, segments, segment_mask)
        new_segments = self.map_from_agents(segments, agents, agent_mask)
        for agent_layer, map_layer in zip(self.agent_self, self.map_self):
            new_agents = agent_layer(new_agents, key_mask=agent_mask)
            new_segments = map_layer(new_segments, key_mask=segment_mask)
        return new_agents, new_segments
