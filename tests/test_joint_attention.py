"""Joint cross-modal self-attention equals a naive per-stream reference (paper §3.1)."""

import math

import torch

from moss_core.attention import MemberQKV, block_causal_mask, joint_attention


def naive_joint(xs, weights, mask, n_heads, kv_heads, head_dim):
    """Loop over every query token and head: softmax over ALL members' keys, then each
    stream's own output projection.  xs: list of [B, T_i, D_i]; weights: (Wq, Wk, Wv, Wo)."""
    qs = [x @ w[0].T for x, w in zip(xs, weights)]
    ks = [x @ w[1].T for x, w in zip(xs, weights)]
    vs = [x @ w[2].T for x, w in zip(xs, weights)]
    K = torch.cat(ks, 1)
    V = torch.cat(vs, 1)
    B, S = K.shape[:2]
    group = n_heads // kv_heads
    outs, t0 = [], 0
    for i, q in enumerate(qs):
        out = torch.zeros(B, q.shape[1], n_heads * head_dim, dtype=q.dtype)
        for b in range(B):
            for t in range(q.shape[1]):
                for h in range(n_heads):
                    kh = h // group
                    qv = q[b, t, h * head_dim:(h + 1) * head_dim]
                    scores = []
                    for s in range(S):
                        allowed = True if mask is None else bool(mask[b, t0 + t, s])
                        kvec = K[b, s, kh * head_dim:(kh + 1) * head_dim]
                        scores.append(float(qv @ kvec) / math.sqrt(head_dim) if allowed else -math.inf)
                    p = torch.softmax(torch.tensor(scores, dtype=torch.float64), 0).to(q.dtype)
                    out[b, t, h * head_dim:(h + 1) * head_dim] = p @ V[b, :, kh * head_dim:(kh + 1) * head_dim]
        outs.append(out @ weights[i][3].T)
        t0 += q.shape[1]
    return outs


def make(n_members=3, widths=(12, 8, 10), tokens=(5, 3, 4), n_heads=4, kv_heads=2, head_dim=6, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    xs = [torch.randn(B, t, d, generator=g, dtype=torch.float64) for t, d in zip(tokens, widths)]
    weights = [
        (torch.randn(n_heads * head_dim, d, generator=g, dtype=torch.float64) / d**0.5,
         torch.randn(kv_heads * head_dim, d, generator=g, dtype=torch.float64) / d**0.5,
         torch.randn(kv_heads * head_dim, d, generator=g, dtype=torch.float64) / d**0.5,
         torch.randn(d, n_heads * head_dim, generator=g, dtype=torch.float64) / d**0.5)
        for d in widths
    ]
    return xs, weights


def moss_joint(xs, weights, mask, n_heads, kv_heads, head_dim, capture=False):
    parts = []
    for x, (wq, wk, wv, _) in zip(xs, weights):
        B, T, _ = x.shape
        parts.append(MemberQKV((x @ wq.T).view(B, T, n_heads, head_dim),
                               (x @ wk.T).view(B, T, kv_heads, head_dim),
                               (x @ wv.T).view(B, T, kv_heads, head_dim)))
    outs, mass = joint_attention(parts, mask, capture=capture)
    return [o @ w[3].T for o, w in zip(outs, weights)], mass


def test_joint_attention_equals_naive_reference_bidirectional():
    xs, w = make()
    ref = naive_joint(xs, w, None, 4, 2, 6)
    got, _ = moss_joint(xs, w, None, 4, 2, 6)
    for r, o in zip(ref, got):
        torch.testing.assert_close(o, r, atol=1e-10, rtol=1e-9)


def test_joint_attention_equals_naive_reference_with_block_causal_mask_and_padding():
    xs, w = make()
    S = sum(x.shape[1] for x in xs)
    valid = torch.ones(2, S, dtype=torch.bool)
    valid[0, 1] = False  # a padded prefix token
    valid[1, -2:] = False  # an absent stream's last tokens
    ar = torch.zeros(S, dtype=torch.long)
    ar[5] = 1  # the second member starts a causal block: the first member cannot see it
    mask = block_causal_mask(valid, ar)
    ref = naive_joint(xs, w, mask, 4, 2, 6)
    got, _ = moss_joint(xs, w, mask, 4, 2, 6)
    for b in range(2):  # fully masked query rows differ by convention; compare valid rows
        t0 = 0
        for r, o, x in zip(ref, got, xs):
            rows = valid[b, t0:t0 + x.shape[1]]
            torch.testing.assert_close(o[b][rows], r[b][rows], atol=1e-10, rtol=1e-9)
            t0 += x.shape[1]


def test_capture_path_equals_sdpa_path_and_mass_rows_sum_to_one():
    xs, w = make()
    a, _ = moss_joint(xs, w, None, 4, 2, 6)
    b, mass = moss_joint(xs, w, None, 4, 2, 6, capture=True)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-9)
    assert mass.shape == (2, 4, 3, 3)
    torch.testing.assert_close(mass.sum(-1), torch.ones(2, 4, 3, dtype=mass.dtype))


def test_block_causal_mask_is_pi0s_rule():
    valid = torch.tensor([[True, True, False, True, True, True]])
    ar = torch.tensor([0, 0, 0, 1, 1, 0])  # prefix (3, one padded) | state | action block of 2
    m = block_causal_mask(valid, ar)[0]
    assert not m[0, 3] and not m[0, 4]  # prefix never sees the suffix
    assert m[3, 0] and not m[3, 4]  # state sees prefix, not actions
    assert m[4, 3] and m[4, 5] and m[5, 4]  # actions see state and each other
    assert not m[:, 2].any() and not m[2].any()  # padding neither sees nor is seen

