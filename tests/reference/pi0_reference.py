"""An independent plain-torch pi0 (velocity + 10-step sampler) over a flat LeRobot state dict.

Written from the public equations (openpi ``pi0.py`` / ``gemma.py``, LeRobot
``modeling_pi0.py``) without importing moss: no modules, only functions over
``weights[key]``.  It runs the full [prefix, suffix] sequence every time (no K/V cache), as
pi0's training forward does, and uses HF's rotate_half RoPE, an explicit float32 softmax
with openpi's big negative -2.3819763e38 and grouped-query einsums, so that it shares no
code path with moss's implementation.

dims: {"prefix": {...}, "expert": {...}, "state_dim", "action_dim", "horizon"} with member
dicts {"width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim"}.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

EXPERT = "model.paligemma_with_expert.gemma_expert.model."
LM = {
    "model_language_model": "model.paligemma_with_expert.paligemma.model.language_model.",
    "language_model_model": "model.paligemma_with_expert.paligemma.language_model.model.",
}
BIG_NEG = -2.3819763e38


def random_weights(dims: dict, layout: str = "model_language_model", seed: int = 0,
                   dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """Random tensors in LeRobot's pi0 layout, including the parts moss skips (vision
    tower, projector, embedding table, LM heads).  Norm weights are random too."""
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape, scale=None):
        scale = scale if scale is not None else 1.0 / math.sqrt(shape[-1])
        return (torch.randn(*shape, generator=g) * scale).to(dtype)

    w: dict[str, torch.Tensor] = {}
    for base, d in ((LM[layout], dims["prefix"]), (EXPERT, dims["expert"])):
        D, Fm, N, K, H = d["width"], d["mlp_dim"], d["num_heads"], d["num_kv_heads"], d["head_dim"]
        for i in range(d["depth"]):
            p = f"{base}layers.{i}."
            w[p + "self_attn.q_proj.weight"] = rnd(N * H, D)
            w[p + "self_attn.k_proj.weight"] = rnd(K * H, D)
            w[p + "self_attn.v_proj.weight"] = rnd(K * H, D)
            w[p + "self_attn.o_proj.weight"] = rnd(D, N * H)
            w[p + "mlp.gate_proj.weight"] = rnd(Fm, D)
            w[p + "mlp.up_proj.weight"] = rnd(Fm, D)
            w[p + "mlp.down_proj.weight"] = rnd(D, Fm)
            w[p + "input_layernorm.weight"] = rnd(D, scale=0.2)
            w[p + "post_attention_layernorm.weight"] = rnd(D, scale=0.2)
        w[base + "norm.weight"] = rnd(D, scale=0.2)
    De, Dp = dims["expert"]["width"], dims["prefix"]["width"]
    for name, (o, i) in {
        "state_proj": (De, dims["state_dim"]),
        "action_in_proj": (De, dims["action_dim"]),
        "action_time_mlp_in": (De, 2 * De),
        "action_time_mlp_out": (De, De),
        "action_out_proj": (dims["action_dim"], De),
    }.items():
        w[f"model.{name}.weight"] = rnd(o, i)
        w[f"model.{name}.bias"] = rnd(o, scale=0.1)
    # parts of the checkpoint that belong to the backbone / are unused by the expert
    vocab = 11
    vt = "model.paligemma_with_expert.paligemma." + ("model." if layout == "model_language_model" else "")
    w[vt + "vision_tower.vision_model.embeddings.patch_embedding.weight"] = rnd(8, 3, 2, 2)
    w[vt + "multi_modal_projector.linear.weight"] = rnd(Dp, 8)
    w[LM[layout] + "embed_tokens.weight"] = rnd(vocab, Dp)
    lm_head = ("model.paligemma_with_expert.paligemma.lm_head.weight" if layout == "model_language_model"
               else "model.paligemma_with_expert.paligemma.language_model.lm_head.weight")
    w[lm_head] = rnd(vocab, Dp)
    w["model.paligemma_with_expert.gemma_expert.lm_head.weight"] = rnd(vocab, De)
    return w


def _rms(x, weight, eps=1e-6):
    x32 = x.float()
    return (x32 / torch.sqrt(x32.pow(2).mean(-1, keepdim=True) + eps) * (1.0 + weight.float())).to(x.dtype)


def _rotate_half(x):
    h = x.shape[-1] // 2
    return torch.cat((-x[..., h:], x[..., :h]), dim=-1)


def _rope(x, positions, theta=10000.0):
    """x [B, N, T, H], positions [B, T] (HF Gemma form: cos/sin duplicated over halves)."""
    H = x.shape[-1]
    inv_freq = 1.0 / (theta ** (torch.arange(0, H, 2, dtype=torch.float32) / H))  # [H/2]
    freqs = positions.float()[..., None] * inv_freq  # [B, T, H/2]
    emb = torch.cat((freqs, freqs), dim=-1)[:, None]  # [B, 1, T, H]
    return x * emb.cos() + _rotate_half(x) * emb.sin()


def _time_embedding(t, dim, min_period=4e-3, max_period=4.0):
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** frac
    arg = (2 * math.pi / period)[None, :] * t.double()[:, None]
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=1).float()


def _lin(w, name, x):
    return F.linear(x, w[f"model.{name}.weight"], w[f"model.{name}.bias"])


def embed_suffix(w, dims, state, x_t, t):
    """state [B, Ds], x_t [B, H, A], t [B] -> suffix [B, 1 + H, De], its ar flags."""
    st = _lin(w, "state_proj", state)[:, None]
    act = _lin(w, "action_in_proj", x_t)
    temb = _time_embedding(t, act.shape[-1])[:, None].expand_as(act)
    mixed = _lin(w, "action_time_mlp_out", F.silu(_lin(w, "action_time_mlp_in", torch.cat([act, temb], -1))))
    ar = [1] + [1] + [0] * (dims["horizon"] - 1)
    return torch.cat([st, mixed], dim=1), ar


def forward(w, dims, layout, prefix, prefix_mask, suffix, suffix_ar):
    """The two-expert Gemma over [prefix, suffix] -> (prefix_out, suffix_out) after final norms."""
    B, S, _ = prefix.shape
    T = suffix.shape[1]
    pad = torch.cat([prefix_mask.bool(), torch.ones(B, T, dtype=torch.bool)], dim=1)  # [B, S+T]
    ar = torch.tensor([0] * S + list(suffix_ar))
    cum = torch.cumsum(ar, 0)
    allowed = (cum[None, :] <= cum[:, None])[None] & pad[:, None, :] & pad[:, :, None]  # [B, q, k]
    pos = torch.cumsum(pad.long(), dim=1) - 1
    bases = (LM[layout], EXPERT)
    cfgs = (dims["prefix"], dims["expert"])
    xs = [prefix, suffix]
    N, K, H = cfgs[0]["num_heads"], cfgs[0]["num_kv_heads"], cfgs[0]["head_dim"]
    for layer in range(cfgs[0]["depth"]):
        qs, ks, vs = [], [], []
        for x, base in zip(xs, bases):
            p = f"{base}layers.{layer}."
            y = _rms(x, w[p + "input_layernorm.weight"])
            L = x.shape[1]
            qs.append(F.linear(y, w[p + "self_attn.q_proj.weight"]).view(B, L, N, H).transpose(1, 2))
            ks.append(F.linear(y, w[p + "self_attn.k_proj.weight"]).view(B, L, K, H).transpose(1, 2))
            vs.append(F.linear(y, w[p + "self_attn.v_proj.weight"]).view(B, L, K, H).transpose(1, 2))
        q = _rope(torch.cat(qs, 2), pos) * H**-0.5  # [B, N, L, H]
        k = _rope(torch.cat(ks, 2), pos)  # [B, K, L, H]
        v = torch.cat(vs, 2)
        q = q.reshape(B, K, N // K, S + T, H)
        logits = torch.einsum("bkgth,bksh->bkgts", q, k).float()
        logits = torch.where(allowed[:, None, None], logits, torch.tensor(BIG_NEG))
        probs = logits.softmax(-1).to(v.dtype)
        out = torch.einsum("bkgts,bksh->btkgh", probs, v).reshape(B, S + T, N * H)
        new, start = [], 0
        for x, base in zip(xs, bases):
            p = f"{base}layers.{layer}."
            L = x.shape[1]
            h = x + F.linear(out[:, start:start + L], w[p + "self_attn.o_proj.weight"])
            y = _rms(h, w[p + "post_attention_layernorm.weight"])
            mlp = F.linear(F.gelu(F.linear(y, w[p + "mlp.gate_proj.weight"]), approximate="tanh")
                           * F.linear(y, w[p + "mlp.up_proj.weight"]), w[p + "mlp.down_proj.weight"])
            new.append(h + mlp)
            start += L
        xs = new
    return [_rms(x, w[base + "norm.weight"]) for x, base in zip(xs, bases)]


def velocity(w, dims, layout, prefix, prefix_mask, state, x_t, t):
    """pi0 v_t [B, H, A] for x_t [B, H, A] at flow time t [B]."""
    suffix, ar = embed_suffix(w, dims, state, x_t, t)
    _, out = forward(w, dims, layout, prefix, prefix_mask, suffix, ar)
    return _lin(w, "action_out_proj", out[:, -dims["horizon"]:])


def sample(w, dims, layout, prefix, prefix_mask, state, noise, num_steps=10):
    """Euler from t = 1 (noise) to t = 0 with dt = -1/num_steps (LeRobot's time = 1 + k dt)."""
    dt = -1.0 / num_steps
    x = noise
    for k in range(num_steps):
        t = torch.full((noise.shape[0],), 1.0 + k * dt, dtype=torch.float32)
        x = x + dt * velocity(w, dims, layout, prefix, prefix_mask, state, x, t)
    return x
