"""Golden fixtures of InfiniteVGGT's rolling memory, from its own code, for ``tests/test_infinite.py``.

Runs the reference ``Aggregator`` (AutoLab-SAI-SJTU/InfiniteVGGT, ``src/streamvggt/models/
aggregator.py``; its global blocks' ``Attention.eviction`` and ``_calculate_dynamic_budgets``)
on CPU in float32 with random weights of a small architecture, frame by frame with its KV
cache, from given patch tokens (the DINO patch embedding is replaced by a module that returns
them: xsv_jax's DINO is parity-tested on its own, and the rolling memory lives after it). Per
frame and global layer it records the budget the layer was given, whether it evicted, the mean
score the next frame's budgets read, the per-head kept token ids (recovered by matching the
kept keys to the concatenated ones, bit for bit), the per-head scores the ranking used, and
the layer's output tokens.

Torch is a tool here, never a dependency of xsv_jax or of its tests. Made with::

    git clone https://github.com/AutoLab-SAI-SJTU/InfiniteVGGT ref/InfiniteVGGT
    mkdir -p ref/infinitevggt-src && git -C ref/InfiniteVGGT archive \\
        7f9a5a26c2e2f9603151d1dcc61fd402ef3f6a27 src/streamvggt | tar -x -C ref/infinitevggt-src
    python -m venv ref/env && ref/env/bin/pip install torch==2.13.0 numpy einops safetensors
    ref/env/bin/python tools/make_family_fixtures.py --reference ref/infinitevggt-src \\
        --commit 7f9a5a26c2e2f9603151d1dcc61fd402ef3f6a27 --out tests/data/infinitevggt

Writes ``weights.npz`` (the aggregator's state dict in PyTorch names and layout, the patch
embedding left out), ``golden.npz`` and ``meta.json`` (architecture, budget, commit).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ARCH = dict(
    embed_dim=64,
    depth=4,
    num_heads=2,
    mlp_ratio=1.0,
    num_register_tokens=4,
    patch_size=14,
    qk_norm=True,
    rope_freq=100,
    init_values=0.01,
)
IMAGE_HW = (42, 56)  # a 3 x 4 patch grid: 12 patches + 5 special tokens per frame
FRAMES = 48
MAX_TOKENS = 64  # per layer on average: total_budget = MAX_TOKENS * depth
SEED = 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="folder holding the reference's src/streamvggt")
    ap.add_argument("--commit", required=True, help="the reference commit the folder was exported from")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    sys.path.insert(0, str(pathlib.Path(args.reference) / "src"))
    import torch
    from streamvggt.layers.attention import Attention
    from streamvggt.models.aggregator import Aggregator
    from torch import nn

    torch.manual_seed(SEED)
    torch.set_num_threads(1)
    agg = Aggregator(
        img_size=IMAGE_HW[1], patch_embed="conv", aa_order=["frame", "global"], aa_block_size=1, **ARCH
    ).eval()
    # random special tokens of a visible size (the reference initialises them at 1e-6)
    with torch.no_grad():
        agg.camera_token.normal_()
        agg.register_token.normal_()

    class GivenPatches(nn.Module):
        """Stands in for the patch embedding: returns the tokens set before each call."""

        tokens = None

        def forward(self, images):
            return self.tokens

    agg.patch_embed = GivenPatches()
    depth, heads = ARCH["depth"], ARCH["num_heads"]
    gh, gw = IMAGE_HW[0] // ARCH["patch_size"], IMAGE_HW[1] // ARCH["patch_size"]
    n = gh * gw + 1 + ARCH["num_register_tokens"]
    total_budget = MAX_TOKENS * depth

    # kept ids, recovered from the eviction's own input and output keys
    record = {}
    original = Attention.eviction

    def recording_eviction(self, k, v, cache_budget, num_anchor_tokens):
        out = original(self, k, v, cache_budget, num_anchor_tokens)
        record[id(self)] = (k.detach().clone(), out[0].detach().clone(), num_anchor_tokens)
        return out

    Attention.eviction = recording_eviction

    rng = np.random.default_rng(SEED)
    scene = rng.standard_normal((gh * gw, ARCH["embed_dim"])).astype(np.float32)
    patches = np.stack([scene + 0.7 * rng.standard_normal(scene.shape).astype(np.float32) for _ in range(FRAMES)])

    outputs = {i: [] for i in range(depth)}
    hooks = [
        blk.register_forward_hook(lambda mod, inp, out, i=i: outputs[i].append(out[0].detach().numpy().copy()))
        for i, blk in enumerate(agg.global_blocks)
    ]

    cap = total_budget + n
    ids = [np.zeros((heads, 0), np.int64) for _ in range(depth)]
    rec = {k: [] for k in ("budgets", "scores", "lengths", "evicted", "ids", "rank_scores")}
    past = [None] * depth
    images = torch.zeros(1, 1, 3, *IMAGE_HW)
    with torch.no_grad():
        for f in range(FRAMES):
            record.clear()
            agg.patch_embed.tokens = torch.from_numpy(patches[f][None])
            budgets = agg._calculate_dynamic_budgets(total_budget).numpy().copy()
            _, _, past = agg(images, past_key_values=past, use_cache=True, past_frame_idx=f, total_budget=total_budget)
            current = np.broadcast_to(np.arange(f * n, (f + 1) * n), (heads, n))
            lengths, evicted = [], []
            ids_f = np.full((depth, heads, cap), -1, np.int64)
            rank_f = np.full((depth, heads, cap), np.nan, np.float32)
            for layer in range(depth):
                full = np.concatenate([ids[layer], current], axis=1)
                attn = agg.global_blocks[layer].attn
                if id(attn) in record:
                    k_in, k_out, anchor = record[id(attn)]
                    kept = []
                    for h in range(heads):
                        rows = {k_in[0, h, j].numpy().tobytes(): j for j in range(k_in.shape[2])}
                        kept.append([rows[k_out[0, h, j].numpy().tobytes()] for j in range(k_out.shape[2])])
                    ids[layer] = np.stack([full[h, kept[h]] for h in range(heads)])
                    # the ranking's scores, re-stated from the eviction's input (for the record)
                    cand = torch.nn.functional.normalize(k_in[:, :, anchor:], p=2, dim=-1)
                    s = torch.sum(cand * torch.mean(cand, dim=2, keepdim=True), dim=-1)[0].numpy()
                    rank_f[layer, :, anchor : anchor + s.shape[1]] = s
                    evicted.append(True)
                else:
                    ids[layer] = full
                    evicted.append(False)
                assert past[layer][0].shape[2] == ids[layer].shape[1]
                lengths.append(ids[layer].shape[1])
                ids_f[layer, :, : lengths[-1]] = ids[layer]
            rec["budgets"].append(budgets)
            rec["scores"].append(agg.last_scores.numpy().copy())
            rec["lengths"].append(lengths)
            rec["evicted"].append(evicted)
            rec["ids"].append(ids_f)
            rec["rank_scores"].append(rank_f)
    for h in hooks:
        h.remove()
    Attention.eviction = original

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.numpy()
        for k, v in agg.state_dict().items()
        if not k.startswith("patch_embed") and not k.startswith("_resnet")
    }
    np.savez_compressed(out / "weights.npz", **{f"aggregator.{k}": v for k, v in state.items()})
    width = max(max(r) for r in rec["lengths"])
    golden = dict(
        patches=patches,
        budgets=np.asarray(rec["budgets"], np.int64),  # [F, L] the budget each layer was given
        scores=np.asarray(rec["scores"], np.float32),  # [F, L] last_scores after the frame
        lengths=np.asarray(rec["lengths"], np.int64),  # [F, L] cache tokens after the frame
        evicted=np.asarray(rec["evicted"], bool),  # [F, L]
        ids=np.asarray(rec["ids"])[..., :width].astype(np.int32),  # [F, L, heads, width], -1 pad
        rank_scores=np.asarray(rec["rank_scores"])[..., : width + n],  # [F, L, heads, slots], NaN pad
        outputs=np.stack([np.concatenate(outputs[i]) for i in range(depth)], 1).astype(np.float32),  # [F, L, N, C]
    )
    np.savez_compressed(out / "golden.npz", **golden)
    meta = dict(
        reference="AutoLab-SAI-SJTU/InfiniteVGGT",
        commit=args.commit,
        torch=torch.__version__,
        architecture=ARCH,
        image_hw=IMAGE_HW,
        frames=FRAMES,
        tokens_per_frame=n,
        max_tokens=MAX_TOKENS,
        total_budget=total_budget,
        temperature=0.5,
        seed=SEED,
    )
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(
        f"evictions {int(golden['evicted'].sum())} of {golden['evicted'].size} layer-frames; "
        f"budgets {golden['budgets'].min()}..{golden['budgets'].max()}, "
        f"{len({tuple(b) for b in golden['budgets'].tolist()})} distinct budget vectors"
    )


if __name__ == "__main__":
    main()
