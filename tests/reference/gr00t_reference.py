"""A plain re-statement of GR00T N1.5's FlowmatchingActionHead, written from the public
Isaac-GR00T / diffusers equations, loop over blocks, explicit softmax.  No moss imports.

Weights are a flat dict in the real checkpoint layout (keys start with ``action_head.``);
``cfg`` is a dict in the checkpoint's ``action_head_cfg`` naming.  Eval mode (no dropout),
and like GR00T it ignores the backbone attention mask.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

P = "action_head."


def _lin(w, name, x):
    return x @ w[name + ".weight"].T + w[name + ".bias"]


def _ln(x, eps, w=None, name=None):
    mu = x.mean(-1, keepdim=True)
    var = (x - mu).pow(2).mean(-1, keepdim=True)
    y = (x - mu) / torch.sqrt(var + eps)
    if name is not None:
        y = y * w[name + ".weight"] + w[name + ".bias"]
    return y


def _attention(w, name, x, ctx, heads):
    q, k, v = _lin(w, name + ".to_q", x), _lin(w, name + ".to_k", ctx), _lin(w, name + ".to_v", ctx)
    B, T, inner = q.shape
    hd = inner // heads
    q = q.reshape(B, T, heads, hd).permute(0, 2, 1, 3)
    k = k.reshape(B, -1, heads, hd).permute(0, 2, 1, 3)
    v = v.reshape(B, -1, heads, hd).permute(0, 2, 1, 3)
    probs = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), dim=-1)
    out = (probs @ v).permute(0, 2, 1, 3).reshape(B, T, inner)
    return _lin(w, name + ".to_out.0", out)


def _ff(w, name, x):
    h = _lin(w, name + ".net.0.proj", x)
    h = 0.5 * h * (1 + torch.tanh(math.sqrt(2 / math.pi) * (h + 0.044715 * h**3)))  # gelu tanh
    return _lin(w, name + ".net.2", h)


def _cat_linear(w, name, x, e):
    return torch.einsum("bti,bio->bto", x, w[name + ".W"][e]) + w[name + ".b"][e][:, None, :]


def _cat_mlp(w, name, x, e):
    return _cat_linear(w, name + ".layer2", torch.relu(_cat_linear(w, name + ".layer1", x, e)), e)


def timestep_embedding(t, dim=256):
    """diffusers Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=1)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / (half - 1))
    a = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


def sinusoid(t, dim):
    half = dim // 2
    freqs = torch.exp(-torch.arange(half, dtype=torch.float32) * math.log(10000.0) / half)
    a = t.float()[..., None] * freqs
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


def process_backbone(w, cfg, vl):
    vcfg = cfg["vl_self_attention_cfg"]
    x = _ln(vl, 1e-5, w, P + "vlln")
    for i in range(vcfg["num_layers"]):
        b = f"{P}vl_self_attention.transformer_blocks.{i}"
        h = _ln(x, 1e-5, w, b + ".norm1")
        x = x + _attention(w, b + ".attn1", h, h, vcfg["num_attention_heads"])
        x = x + _ff(w, b + ".ff", _ln(x, 1e-5, w, b + ".norm3"))
    return x


def dit(w, cfg, sa, vl, t_disc):
    d = cfg["diffusion_model_cfg"]
    m = P + "model"
    temb = _lin(w, m + ".timestep_encoder.timestep_embedder.linear_2",
                F.silu(_lin(w, m + ".timestep_encoder.timestep_embedder.linear_1", timestep_embedding(t_disc))))
    x = sa
    for i in range(d["num_layers"]):
        b = f"{m}.transformer_blocks.{i}"
        scale, shift = _lin(w, b + ".norm1.linear", F.silu(temb)).chunk(2, dim=1)
        h = _ln(x, 1e-5) * (1 + scale[:, None]) + shift[:, None]
        ctx = h if (i % 2 == 1 and d["interleave_self_attention"]) else vl
        x = x + _attention(w, b + ".attn1", h, ctx, d["num_attention_heads"])
        x = x + _ff(w, b + ".ff", _ln(x, 1e-5))
    shift, scale = _lin(w, m + ".proj_out_1", F.silu(temb)).chunk(2, dim=1)
    x = _ln(x, 1e-6) * (1 + scale[:, None]) + shift[:, None]
    return _lin(w, m + ".proj_out_2", x)


def velocity(w, cfg, vl_embs, state, emb, noisy, t_disc):
    """vl_embs: already processed; state [B, 1, Ds]; noisy [B, H, A]; t_disc [B] long."""
    B, H, _ = noisy.shape
    s = _cat_mlp(w, P + "state_encoder", state, emb)
    a = _cat_linear(w, P + "action_encoder.W1", noisy, emb)
    tau_emb = sinusoid(t_disc[:, None].expand(B, H), a.shape[-1])
    x = _cat_linear(w, P + "action_encoder.W2", torch.cat([a, tau_emb], -1), emb)
    a = _cat_linear(w, P + "action_encoder.W3", x * torch.sigmoid(x), emb)
    a = a + w[P + "position_embedding.weight"][:H][None]
    fut = w[P + "future_tokens.weight"][None].expand(B, -1, -1)
    out = dit(w, cfg, torch.cat([s, fut, a], 1), vl_embs, t_disc)
    return _cat_mlp(w, P + "action_decoder", out, emb)[:, -H:]


def get_action(w, cfg, vl, state, emb, noise):
    vl_embs = process_backbone(w, cfg, vl)
    n = cfg["num_inference_timesteps"]
    x = noise
    for k in range(n):
        t = torch.full((x.shape[0],), int(k / float(n) * cfg["num_timestep_buckets"]))
        x = x + (1.0 / n) * velocity(w, cfg, vl_embs, state, emb, x, t)
    return x


def training_pieces(cfg, actions, noise, t):
    """GR00T forward: t [B] continuous -> (noisy_trajectory, target velocity, t_discretized)."""
    tb = t[:, None, None]
    return (1 - tb) * noise + tb * actions, actions - noise, (t * cfg["num_timestep_buckets"]).long()


def random_weights(cfg, seed=0, std=0.2):
    """A flat dict of random tensors with every key and shape of the real head."""
    g = torch.Generator().manual_seed(seed)
    d, v = cfg["diffusion_model_cfg"], cfg["vl_self_attention_cfg"]
    D = d["num_attention_heads"] * d["attention_head_dim"]
    Dc, hid, E = cfg["backbone_embedding_dim"], cfg["hidden_size"], cfg["max_num_embodiments"]
    shapes = {}

    def linear(name, i, o):
        shapes[name + ".weight"], shapes[name + ".bias"] = (o, i), (o,)

    def block(b, dim, kv):
        for p, i in (("to_q", dim), ("to_k", kv), ("to_v", kv), ("to_out.0", dim)):
            linear(f"{b}.attn1.{p}", i, dim)
        linear(b + ".ff.net.0.proj", dim, 4 * dim)
        linear(b + ".ff.net.2", 4 * dim, dim)

    m = P + "model"
    linear(m + ".timestep_encoder.timestep_embedder.linear_1", 256, D)
    linear(m + ".timestep_encoder.timestep_embedder.linear_2", D, D)
    for i in range(d["num_layers"]):
        b = f"{m}.transformer_blocks.{i}"
        linear(b + ".norm1.linear", D, 2 * D)
        block(b, D, D if i % 2 == 1 else d["cross_attention_dim"])
    linear(m + ".proj_out_1", D, 2 * D)
    linear(m + ".proj_out_2", D, d["output_dim"])
    for name, dims in (("state_encoder", (cfg["max_state_dim"], hid, D)), ("action_decoder", (hid, hid, cfg["action_dim"]))):
        shapes[f"{P}{name}.layer1.W"], shapes[f"{P}{name}.layer1.b"] = (E, dims[0], dims[1]), (E, dims[1])
        shapes[f"{P}{name}.layer2.W"], shapes[f"{P}{name}.layer2.b"] = (E, dims[1], dims[2]), (E, dims[2])
    for name, i in (("W1", cfg["action_dim"]), ("W2", 2 * D), ("W3", D)):
        shapes[f"{P}action_encoder.{name}.W"], shapes[f"{P}action_encoder.{name}.b"] = (E, i, D), (E, D)
    shapes[P + "future_tokens.weight"] = (cfg["num_target_vision_tokens"], D)
    shapes[P + "position_embedding.weight"] = (cfg["max_seq_len"], D)
    shapes[P + "vlln.weight"], shapes[P + "vlln.bias"] = (Dc,), (Dc,)
    for i in range(v["num_layers"]):
        b = f"{P}vl_self_attention.transformer_blocks.{i}"
        for n in ("norm1", "norm3"):
            shapes[f"{b}.{n}.weight"], shapes[f"{b}.{n}.bias"] = (Dc,), (Dc,)
        block(b, Dc, Dc)
    w = {k: torch.randn(s, generator=g) * std for k, s in shapes.items()}
    for k in w:  # LayerNorm gains near 1, as a trained model has them
        if k.endswith(("norm1.weight", "norm3.weight", "vlln.weight")):
            w[k] = 1.0 + w[k]
    return w
