"""Golden fixtures of OVGGT's self-selective caching, from its own code, for ``tests/test_ovggt.py``.

Runs the reference ``Aggregator`` (VAISR/OVGGT, ``src/ovggt/models/aggregator.py``; its global
blocks' ``Block.forward`` with the ``repr_shift_spatial`` importance of ``importance_scorer.py``,
``Attention.eviction``, and the fixed-interval ``HistoryAnchorManager`` of
``utils/history_anchor.py`` driven as ``OVGGT.inference`` drives it) on CPU in float32 with
random weights of a small architecture, frame by frame with its KV cache, from given patch
tokens (the DINO patch embedding is replaced by a module that returns them, as in
``tools/make_family_fixtures.py``). Per frame it records the protected anchor count and the
history anchors, and per global layer the budget it was given, whether it evicted, whether the
ranking was hybrid, the mean score the next frame's budgets read, the per-head kept token ids
(recovered by matching the kept keys to the concatenated ones, bit for bit), the scores the
ranking sorted by (re-stated from the eviction's own inputs), the importance the block handed
to the next layer, and the layer's output tokens. With ``--baseline-out`` it also writes the
same record of the same model (the same weights: ``meta.json`` names the first folder's) with
the ``baseline`` scorer (each global layer hands on the key diversity of its last ``N`` kept
keys) over the first 24 frames; with ``--intra-out`` the same model (the same weights) with
two-stage pruning (``intra_frame_keep_ratio=0.6``: every frame after the first keeps its 10 most
important of 17 tokens after each global block, then the budget's eviction), which also records
each layer's stage-1 kept tokens in its kept ids; with ``--intra-baseline-out`` two-stage
pruning with the ``baseline`` scorer (stage 1 ranks the current tokens by their keys'
diversity). (The ratio is one whose evictions never drop exactly one candidate: the hybrid
ranking's two exact zeros, each group's normalised minimum, would then tie at the cut, which
``torch.topk`` breaks either way; at 0.5, 6 of the 72 evictions do.)

With ``--camera-out`` it also records the reference's ``CameraHead`` trunk cache (its own small
random head, ``CAMERA_ARCH``, ``total_budget=CAMERA_BUDGET``) on given camera tokens with
fixed-interval anchors, driven as ``OVGGT.inference`` drives it (``anchor_token_count`` from the
anchor manager, ``sync_anchor_change`` after the head of a registering frame): per frame the
budgets and ``last_scores``, per iteration and trunk layer the per-head kept ids and lengths, the
ids after the anchor sync, and the per-iteration poses (:func:`run_camera_reference`).

Torch is a tool here, never a dependency of xsv_jax or of its tests. Made with::

    git clone https://github.com/VAISR/OVGGT ref/OVGGT
    mkdir -p ref/ovggt-src && git -C ref/OVGGT archive \\
        e58ab5911936562c7cf5c9fa297363d6ad2948e3 src/ovggt | tar -x -C ref/ovggt-src
    python -m venv ref/env && ref/env/bin/pip install torch==2.13.0 numpy einops
    ref/env/bin/python tools/make_ovggt_fixtures.py --reference ref/ovggt-src \\
        --commit e58ab5911936562c7cf5c9fa297363d6ad2948e3 --out tests/data/ovggt \\
        --baseline-out tests/data/ovggt_baseline --intra-out tests/data/ovggt_intra \\
        --intra-baseline-out tests/data/ovggt_intra_baseline \\
        --camera-out tests/data/ovggt_camera

Writes ``weights.npz`` (the aggregator's state dict in PyTorch names and layout, the patch
embedding left out), ``golden.npz``, ``meta.json`` (architecture, budget, anchors, commit) and
``coverage.npz`` (the coverage-anchor rule's ``compute_coverage`` on random depths and poses);
in the baseline and intra folders ``golden.npz`` and ``meta.json``; in the camera folder
``weights.npz`` (the camera head's state dict), ``golden.npz`` and ``meta.json``.
"""

from __future__ import annotations

import argparse
import json
import os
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
BASELINE_FRAMES = 24  # the baseline scorer's fixture: the same model, the first 24 frames
INTRA_FRAMES, INTRA_KEEP_RATIO = 24, 0.6  # two-stage pruning's fixture: the same model, 24 frames
MAX_TOKENS = 64  # per layer on average: total_budget = MAX_TOKENS * depth
# the reference's defaults (OVGGT.__init__), but anchors every 6 frames (not 250) and a larger
# share of each anchor protected (0.25, not 0.05: 5 % of 17 tokens rounds down to none)
SCORER, SPATIAL_ALPHA, IMPORTANCE_WEIGHT = "repr_shift_spatial", 0.5, 0.5
ANCHOR_INTERVAL, MAX_ANCHORS, ANCHOR_KEEP_RATIO = 6, 3, 0.25
SEED = 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reference", required=True, help="folder holding the reference's src/ovggt")
    ap.add_argument("--commit", required=True, help="the reference commit the folder was exported from")
    ap.add_argument("--out", required=True)
    ap.add_argument("--baseline-out", help="also the baseline scorer's fixture here (the weights of --out)")
    ap.add_argument("--intra-out", help="also two-stage pruning's fixture here (the weights of --out)")
    ap.add_argument(
        "--intra-baseline-out", help="also two-stage pruning with the baseline scorer here (the weights of --out)"
    )
    ap.add_argument("--camera-out", help="also the camera trunk's fixture here (its own small camera head)")
    args = ap.parse_args()
    sys.path.insert(0, str(pathlib.Path(args.reference) / "src"))
    out = pathlib.Path(args.out)
    write_fixture(out, SCORER, FRAMES, args.commit)
    coverage_cases(out)
    if args.baseline_out:
        write_fixture(pathlib.Path(args.baseline_out), "baseline", BASELINE_FRAMES, args.commit, weights_of=out)
    if args.intra_out:
        write_fixture(
            pathlib.Path(args.intra_out), SCORER, INTRA_FRAMES, args.commit, weights_of=out, keep_ratio=INTRA_KEEP_RATIO
        )
    if args.intra_baseline_out:
        write_fixture(
            pathlib.Path(args.intra_baseline_out),
            "baseline",
            INTRA_FRAMES,
            args.commit,
            weights_of=out,
            keep_ratio=INTRA_KEEP_RATIO,
        )
    if args.camera_out:
        write_camera_fixture(pathlib.Path(args.camera_out), args.commit)


def run_reference(scorer: str, frames: int, keep_ratio: float = 1.0):
    """The reference aggregator with ``scorer`` and ``intra_frame_keep_ratio=keep_ratio`` over
    the first ``frames`` frames of the patches: ``(its state dict, what it did, torch's version)``."""
    import torch
    import torch.nn.functional as F
    from ovggt.layers.attention import Attention
    from ovggt.models.aggregator import Aggregator
    from ovggt.utils.history_anchor import HistoryAnchorConfig, HistoryAnchorManager
    from torch import nn

    torch.manual_seed(SEED)
    torch.set_num_threads(1)
    agg = Aggregator(
        img_size=IMAGE_HW[1],
        patch_embed="conv",
        aa_order=["frame", "global"],
        aa_block_size=1,
        eviction_strategy=scorer,
        intra_frame_keep_ratio=keep_ratio,
        spatial_alpha=SPATIAL_ALPHA,
        **ARCH,
    ).eval()
    with torch.no_grad():  # special tokens of a visible size (the reference: 1e-6)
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

    # the eviction's own inputs and outputs, per attention
    record = {}
    original = Attention.eviction

    def recording_eviction(
        self, k, v, cache_budget, num_anchor_tokens, importance_scores=None, num_new_tokens=0, importance_weight=0.5
    ):
        out = original(
            self,
            k,
            v,
            cache_budget,
            num_anchor_tokens,
            importance_scores=importance_scores,
            num_new_tokens=num_new_tokens,
            importance_weight=importance_weight,
        )
        record[id(self)] = dict(
            k=k.detach().clone(),
            kept=out[0].detach().clone(),
            anchor=num_anchor_tokens,
            importance=None if importance_scores is None else importance_scores.clone(),
            new=num_new_tokens,
            weight=importance_weight,
        )
        return out

    Attention.eviction = recording_eviction

    # stage 1's kept current tokens, per attention (two-stage pruning)
    pruned = {}
    original_prune = Attention.intra_frame_prune

    def recording_prune(self, k, v, importance, keep_count):
        out = original_prune(self, k, v, importance, keep_count)
        if out[2] is not None:
            pruned[id(self)] = out[2][0].numpy().copy()
        return out

    Attention.intra_frame_prune = recording_prune

    rng = np.random.default_rng(SEED)
    scene = rng.standard_normal((gh * gw, ARCH["embed_dim"])).astype(np.float32)
    patches = np.stack([scene + 0.7 * rng.standard_normal(scene.shape).astype(np.float32) for _ in range(frames)])

    outputs = {i: [] for i in range(depth)}
    importance = {i: [] for i in range(depth)}

    def hook(mod, inp, out, i):
        outputs[i].append(out[0].detach().numpy().copy())
        importance[i].append(out[3].detach().numpy().copy())

    hooks = [
        blk.register_forward_hook(lambda mod, inp, out, i=i: hook(mod, inp, out, i))
        for i, blk in enumerate(agg.global_blocks)
    ]

    manager = HistoryAnchorManager(
        HistoryAnchorConfig(
            strategy="fixed_interval",
            interval=ANCHOR_INTERVAL,
            max_anchors=MAX_ANCHORS,
            anchor_keep_ratio=ANCHOR_KEEP_RATIO,
        ),
        n,
    )
    cap = total_budget + n
    ids = [np.zeros((heads, 0), np.int64) for _ in range(depth)]
    rec = {
        k: []
        for k in (
            "budgets",
            "scores",
            "lengths",
            "evicted",
            "hybrid",
            "ids",
            "rank_scores",
            "anchor_count",
            "history_anchors",
            "fifo",
        )
    }
    past = [None] * depth
    images = torch.zeros(1, 1, 3, *IMAGE_HW)
    with torch.no_grad():
        for f in range(frames):
            record.clear()
            pruned.clear()
            fifo = False
            registered, fifo, _ = manager.should_become_anchor(frame_idx=f)  # as OVGGT.inference
            if registered:
                manager.register_anchor(f)
            anchor_count = manager.get_protected_token_count()
            agg.patch_embed.tokens = torch.from_numpy(patches[f][None])
            budgets = agg._calculate_dynamic_budgets(total_budget).numpy().copy()
            _, _, past = agg(
                images,
                past_key_values=past,
                use_cache=True,
                past_frame_idx=f,
                total_budget=total_budget,
                anchor_token_count=anchor_count,
                importance_weight=IMPORTANCE_WEIGHT,
            )
            current = np.broadcast_to(np.arange(f * n, (f + 1) * n), (heads, n))
            lengths, evicted, hybrid = [], [], []
            ids_f = np.full((depth, heads, cap), -1, np.int64)
            rank_f = np.full((depth, heads, cap), np.nan, np.float32)
            for layer in range(depth):
                attn = agg.global_blocks[layer].attn
                stored = current[:, pruned[id(attn)]] if id(attn) in pruned else current  # stage 1
                full = np.concatenate([ids[layer], stored], axis=1)
                used_hybrid = False
                if id(attn) in record:
                    r = record[id(attn)]
                    k_in, k_out, anchor = r["k"], r["kept"], r["anchor"]
                    kept = []
                    for h in range(heads):
                        rows = {k_in[0, h, j].numpy().tobytes(): j for j in range(k_in.shape[2])}
                        kept.append([rows[k_out[0, h, j].numpy().tobytes()] for j in range(k_out.shape[2])])
                    ids[layer] = np.stack([full[h, kept[h]] for h in range(heads)])
                    # the scores the ranking sorted by, re-stated from the eviction's inputs
                    cand = F.normalize(k_in[:, :, anchor:], p=2, dim=-1)
                    cos = torch.sum(cand * torch.mean(cand, dim=2, keepdim=True), dim=-1)  # [1, H, cand]
                    n_old = cos.shape[2] - r["new"]
                    used_hybrid = r["importance"] is not None and r["new"] > 0 and n_old > 0
                    if used_hybrid:
                        div = (1.0 - cos).mean(dim=1)[:, :n_old]
                        imp = r["importance"]
                        old_n = (div - div.min(-1, keepdim=True)[0]) / (
                            div.max(-1, keepdim=True)[0] - div.min(-1, keepdim=True)[0] + 1e-8
                        )
                        new_n = (imp - imp.min(-1, keepdim=True)[0]) / (
                            imp.max(-1, keepdim=True)[0] - imp.min(-1, keepdim=True)[0] + 1e-8
                        )
                        mixed = torch.cat([(1.0 - r["weight"]) * old_n, r["weight"] * new_n], dim=-1)[0]
                        rank_f[layer, :, anchor : anchor + mixed.shape[0]] = mixed.numpy()
                    else:
                        rank_f[layer, :, anchor : anchor + cos.shape[2]] = -cos[0].numpy()
                    evicted.append(True)
                else:
                    ids[layer] = full
                    evicted.append(False)
                hybrid.append(used_hybrid)
                assert past[layer][0].shape[2] == ids[layer].shape[1]
                lengths.append(ids[layer].shape[1])
                ids_f[layer, :, : lengths[-1]] = ids[layer]
            rec["budgets"].append(budgets)
            rec["scores"].append(agg.last_scores.numpy().copy())
            rec["lengths"].append(lengths)
            rec["evicted"].append(evicted)
            rec["hybrid"].append(hybrid)
            rec["ids"].append(ids_f)
            rec["rank_scores"].append(rank_f)
            rec["anchor_count"].append(anchor_count)
            rec["history_anchors"].append(manager.num_history_anchors)
            rec["fifo"].append(bool(registered and fifo))
    for h in hooks:
        h.remove()
    Attention.eviction = original
    Attention.intra_frame_prune = original_prune

    state = {
        k: v.numpy()
        for k, v in agg.state_dict().items()
        if not k.startswith("patch_embed") and not k.startswith("_resnet")
    }
    width = max(max(r) for r in rec["lengths"])
    golden = dict(
        patches=patches,
        budgets=np.asarray(rec["budgets"], np.int64),  # [F, L] the budget each layer was given
        scores=np.asarray(rec["scores"], np.float32),  # [F, L] last_scores after the frame
        lengths=np.asarray(rec["lengths"], np.int64),  # [F, L] cache tokens after the frame
        evicted=np.asarray(rec["evicted"], bool),  # [F, L]
        hybrid=np.asarray(rec["hybrid"], bool),  # [F, L] ranked by the hybrid score
        ids=np.asarray(rec["ids"])[..., :width].astype(np.int32),  # [F, L, heads, width], -1 pad
        rank_scores=np.asarray(rec["rank_scores"])[..., : width + n],  # [F, L, heads, slots], NaN pad
        importance=np.stack([np.concatenate(importance[i]) for i in range(depth)], 1).astype(np.float32),  # [F, L, N]
        anchor_count=np.asarray(rec["anchor_count"], np.int64),  # [F] protected prefix
        history_anchors=np.asarray(rec["history_anchors"], np.int64),  # [F]
        fifo=np.asarray(rec["fifo"], bool),  # [F] an anchor registered with the oldest demoted
        outputs=np.stack([np.concatenate(outputs[i]) for i in range(depth)], 1).astype(np.float32),  # [F, L, N, C]
    )
    return state, golden, torch.__version__


def write_fixture(
    out: pathlib.Path, scorer: str, frames: int, commit: str, weights_of=None, keep_ratio: float = 1.0
) -> None:
    """``weights.npz`` (or, with ``weights_of``, a check that the weights are that folder's,
    named in ``meta.json``), ``golden.npz`` and ``meta.json`` of the reference with ``scorer``."""
    state, golden, torch_version = run_reference(scorer, frames, keep_ratio)
    out.mkdir(parents=True, exist_ok=True)
    weights = {f"aggregator.{k}": v for k, v in state.items()}
    if weights_of is None:
        np.savez_compressed(out / "weights.npz", **weights)
    else:  # the same seed, the same architecture: the same weights (the scorer has none)
        with np.load(weights_of / "weights.npz") as w:
            assert sorted(w.files) == sorted(weights) and all(np.array_equal(w[k], weights[k]) for k in w.files)
    np.savez_compressed(out / "golden.npz", **golden)
    meta = dict(
        reference="VAISR/OVGGT",
        commit=commit,
        torch=torch_version,
        architecture=ARCH,
        image_hw=IMAGE_HW,
        frames=frames,
        tokens_per_frame=int(golden["importance"].shape[-1]),
        max_tokens=MAX_TOKENS,
        total_budget=MAX_TOKENS * ARCH["depth"],
        temperature=0.5,
        scorer=scorer,
        spatial_alpha=SPATIAL_ALPHA,
        importance_weight=IMPORTANCE_WEIGHT,
        anchors="fixed_interval",
        anchor_interval=ANCHOR_INTERVAL,
        max_anchors=MAX_ANCHORS,
        anchor_keep_ratio=ANCHOR_KEEP_RATIO,
        seed=SEED,
    )
    if keep_ratio < 1.0:
        meta["intra_frame_keep_ratio"] = keep_ratio
    if weights_of is not None:
        meta["weights"] = os.path.relpath(weights_of / "weights.npz", out)
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    n = golden["importance"].shape[-1]
    ids = golden["ids"]
    current = np.arange(n)[None, None, None] + n * np.arange(frames)[:, None, None, None]  # [F, 1, 1, N]
    tail = np.take_along_axis(ids, golden["lengths"][:, :, None, None] - n + np.arange(n), axis=-1)
    print(
        f"{out.name} ({scorer}, {frames} frames): evictions {int(golden['evicted'].sum())} of "
        f"{golden['evicted'].size} layer-frames, {int(golden['hybrid'].sum())} hybrid; budgets "
        f"{golden['budgets'].min()}..{golden['budgets'].max()}, "
        f"{len({tuple(b) for b in golden['budgets'].tolist()})} distinct budget vectors; anchor counts "
        f"{sorted(set(golden['anchor_count'].tolist()))}, {int(golden['fifo'].sum())} FIFO demotions; "
        f"{int((tail != current).any(axis=(2, 3)).sum())} layer-frames whose last {n} kept slots hold older tokens"
    )


CAMERA_ARCH = dict(dim_in=64, trunk_depth=4, num_heads=2, mlp_ratio=4)
CAMERA_FRAMES, CAMERA_ITERATIONS = 40, 4
# the trunk layers share 64 tokens (the reference's camera_budget: 384); anchors every 4 frames,
# at most 1 (the second registration on demotes the older one, first in, first out)
CAMERA_BUDGET, CAMERA_ANCHOR_INTERVAL, CAMERA_MAX_ANCHORS = 64, 4, 1


def _stable_topk(torch):
    """``torch.topk`` whose exact ties keep the lower index (``lax.top_k``'s order)."""

    def topk(x, k, dim=-1, largest=True, sorted=True):
        order = torch.sort(x if largest else -x, dim=dim, descending=True, stable=True).indices
        idx = order.narrow(dim, 0, k)
        return torch.gather(x, dim, idx), idx

    return topk


def run_camera_reference():
    """The reference ``CameraHead`` (``total_budget=CAMERA_BUDGET``) over ``CAMERA_FRAMES`` frames of
    given camera tokens, driven as ``OVGGT.inference`` drives it with fixed-interval anchors
    (``anchor_token_count = get_num_anchors() * 4``; ``sync_anchor_change`` after the head of a
    frame that registered one). Its ``Attention.eviction`` ranks with a ``torch.topk`` whose
    exact ties keep the lower index: the trunk's hybrid ranking always ties (the current token's
    importance, alone in its group, normalises to 0, as does the old candidates' minimum), and
    ``torch.topk`` leaves the order of ties unspecified (it breaks this one either way); how often the reference's own
    ``torch.topk`` would have kept another set is counted (``flips``)."""
    import torch
    from ovggt.heads.camera_head import CameraHead
    from ovggt.layers.attention import Attention
    from ovggt.utils.history_anchor import HistoryAnchorConfig, HistoryAnchorManager

    torch.manual_seed(SEED)
    torch.set_num_threads(1)
    head = CameraHead(**CAMERA_ARCH, total_budget=CAMERA_BUDGET).eval()
    depth, heads, iters = CAMERA_ARCH["trunk_depth"], CAMERA_ARCH["num_heads"], CAMERA_ITERATIONS
    rng = np.random.default_rng(SEED + 2)
    base = rng.standard_normal(CAMERA_ARCH["dim_in"]).astype(np.float32)
    tokens = np.stack([base + 0.8 * rng.standard_normal(base.shape).astype(np.float32) for _ in range(CAMERA_FRAMES)])

    original, original_topk, stable = Attention.eviction, torch.topk, _stable_topk(torch)
    calls = []  # per trunk call: the eviction's keys in and out, and whether torch's own topk differs

    def recording_eviction(self, k, v, cache_budget, num_anchor_tokens, **kw):
        torch.topk = original_topk
        own = original(self, k, v, cache_budget, num_anchor_tokens, **kw)
        torch.topk = stable
        out = original(self, k, v, cache_budget, num_anchor_tokens, **kw)
        flip = own[0].shape != out[0].shape or not torch.equal(own[0], out[0])
        imp = kw.get("importance_scores")
        n_old = k.shape[2] - num_anchor_tokens - kw.get("num_new_tokens", 0)
        calls.append(dict(k=k.clone(), kept=out[0].clone(), flip=flip, hybrid=imp is not None and n_old > 0))
        return out

    Attention.eviction = recording_eviction
    torch.topk = stable
    manager = HistoryAnchorManager(
        HistoryAnchorConfig(strategy="fixed_interval", interval=CAMERA_ANCHOR_INTERVAL, max_anchors=CAMERA_MAX_ANCHORS),
        1,
    )
    cap = 4 * CAMERA_BUDGET
    ids = [np.zeros((heads, 0), np.int64) for _ in range(depth)]
    rec = {
        k: []
        for k in (
            "budgets",
            "scores",
            "ids",
            "lengths",
            "evicted",
            "hybrid",
            "flips",
            "synced",
            "synced_lengths",
            "anchor_count",
            "registered",
            "fifo",
            "poses",
        )
    }
    past = [None] * depth
    blocks = list(head.trunk)

    def trunk_hook(mod, args, kwargs, out):
        layer = blocks.index(mod)
        it = step["it"]
        current = np.full((heads, 1), step["frame"] * iters + it)
        full = np.concatenate([ids[layer], current], axis=1)
        if calls:
            r = calls.pop()
            k_in, k_out = r["k"], r["kept"]
            kept = []
            for h in range(heads):
                rows = {k_in[0, h, j].numpy().tobytes(): j for j in range(k_in.shape[2])}
                kept.append([rows[k_out[0, h, j].numpy().tobytes()] for j in range(k_out.shape[2])])
            ids[layer] = np.stack([full[h, kept[h]] for h in range(heads)])
            step["evicted"][it, layer], step["hybrid"][it, layer] = True, r["hybrid"]
            step["flips"] += int(r["flip"])
        else:
            ids[layer] = full
        assert out[1][0].shape[2] == ids[layer].shape[1]
        step["lengths"][it, layer] = ids[layer].shape[1]
        step["ids"][it, layer, :, : ids[layer].shape[1]] = ids[layer]
        if layer == depth - 1:
            step["it"] += 1

    hooks = [blk.register_forward_hook(trunk_hook, with_kwargs=True) for blk in blocks]
    with torch.no_grad():
        for f in range(CAMERA_FRAMES):
            registered, fifo, _ = manager.should_become_anchor(frame_idx=f)  # as OVGGT.inference
            if registered:
                manager.register_anchor(f)
            count = manager.get_num_anchors() * iters
            step = dict(
                frame=f,
                it=0,
                flips=0,
                ids=np.full((iters, depth, heads, cap), -1, np.int64),
                lengths=np.zeros((iters, depth), np.int64),
                evicted=np.zeros((iters, depth), bool),
                hybrid=np.zeros((iters, depth), bool),
            )
            budgets = head._calculate_dynamic_budgets(CAMERA_BUDGET).numpy().copy()
            agg = [torch.from_numpy(tokens[f])[None, None, None]]  # [B, S, N, C]: the camera token
            poses, past = head(
                agg, num_iterations=iters, past_key_values_camera=past, use_cache=True, anchor_token_count=count
            )
            assert step["it"] == iters
            if registered:
                before = [p[0].shape[2] for p in past]
                past = head.sync_anchor_change(past, anchor_token_count=count, num_cam_iters=iters, is_fifo=fifo)
                for layer in range(depth):  # the same concatenation of the ids
                    n_l = ids[layer].shape[1]
                    if n_l <= count:
                        continue
                    x, start = ids[layer], n_l - iters
                    if fifo:
                        assert n_l >= count + iters, "the reference's FIFO sync is a permutation only here"
                        ids[layer] = np.concatenate(
                            [
                                x[:, :iters],
                                x[:, 2 * iters : count],
                                x[:, start:],
                                x[:, count:start],
                                x[:, iters : 2 * iters],
                            ],
                            1,
                        )
                    else:
                        ids[layer] = np.concatenate(
                            [x[:, : count - iters], x[:, start:], x[:, count - iters : start]], 1
                        )
                    assert ids[layer].shape[1] == before[layer] == past[layer][0].shape[2]
            synced = np.full((depth, heads, cap), -1, np.int64)
            for layer in range(depth):
                synced[layer, :, : ids[layer].shape[1]] = ids[layer]
            rec["budgets"].append(budgets)
            rec["scores"].append(head.last_scores.numpy().copy())
            rec["ids"].append(step["ids"])
            rec["lengths"].append(step["lengths"])
            rec["evicted"].append(step["evicted"])
            rec["hybrid"].append(step["hybrid"])
            rec["flips"].append(step["flips"])
            rec["synced"].append(synced)
            rec["synced_lengths"].append([ids[layer].shape[1] for layer in range(depth)])
            rec["anchor_count"].append(count)
            rec["registered"].append(registered)
            rec["fifo"].append(bool(registered and fifo))
            rec["poses"].append(np.stack([p[0, 0].numpy() for p in poses]))
    for h in hooks:
        h.remove()
    Attention.eviction, torch.topk = original, original_topk
    width = max(int(np.max(rec["lengths"])), int(np.max(rec["synced_lengths"])))
    golden = dict(
        tokens=tokens,  # [F, C] each frame's camera token (the last aggregator layer's, before token_norm)
        budgets=np.asarray(rec["budgets"], np.int64),  # [F, L] (frame 0: none applied)
        scores=np.asarray(rec["scores"], np.float32),  # [F, L] last_scores after the frame
        ids=np.asarray(rec["ids"])[..., :width].astype(np.int32),  # [F, iters, L, heads, width], -1 pad
        lengths=np.asarray(rec["lengths"], np.int64),  # [F, iters, L]
        evicted=np.asarray(rec["evicted"], bool),  # [F, iters, L]
        hybrid=np.asarray(rec["hybrid"], bool),  # [F, iters, L]
        flips=np.asarray(rec["flips"], np.int64),  # [F] evictions where torch.topk's own tie-break differs
        synced_ids=np.asarray(rec["synced"])[..., :width].astype(np.int32),  # [F, L, heads, width] after the sync
        synced_lengths=np.asarray(rec["synced_lengths"], np.int64),  # [F, L]
        anchor_count=np.asarray(rec["anchor_count"], np.int64),  # [F] the camera's protected prefix
        registered=np.asarray(rec["registered"], bool),  # [F]
        fifo=np.asarray(rec["fifo"], bool),  # [F]
        poses=np.asarray(rec["poses"], np.float32),  # [F, iters, 9] activated pose encodings
    )
    state = {f"camera_head.{k}": v.numpy() for k, v in head.state_dict().items()}
    return state, golden, torch.__version__


def write_camera_fixture(out: pathlib.Path, commit: str) -> None:
    """``weights.npz`` (the camera head's state dict), ``golden.npz`` and ``meta.json`` of the
    reference camera head's trunk cache (:func:`run_camera_reference`)."""
    state, golden, torch_version = run_camera_reference()
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "weights.npz", **state)
    np.savez_compressed(out / "golden.npz", **golden)
    meta = dict(
        reference="VAISR/OVGGT",
        commit=commit,
        torch=torch_version,
        architecture=CAMERA_ARCH,
        frames=CAMERA_FRAMES,
        num_iterations=CAMERA_ITERATIONS,
        camera_budget=CAMERA_BUDGET,
        temperature=0.5,
        importance_weight=0.5,
        anchors="fixed_interval",
        anchor_interval=CAMERA_ANCHOR_INTERVAL,
        max_anchors=CAMERA_MAX_ANCHORS,
        seed=SEED,
    )
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    ev = golden["evicted"]
    print(
        f"{out.name} ({CAMERA_FRAMES} frames x {CAMERA_ITERATIONS} iterations): evictions {int(ev.sum())} of "
        f"{ev.size} layer-calls, {int(golden['hybrid'].sum())} hybrid; budgets {golden['budgets'][1:].min()}.."
        f"{golden['budgets'][1:].max()}, {len({tuple(b) for b in golden['budgets'].tolist()})} distinct budget "
        f"vectors; anchor counts {sorted(set(golden['anchor_count'].tolist()))}, "
        f"{int(golden['registered'].sum())} registrations, "
        f"{int(golden['fifo'].sum())} FIFO; lengths {golden['lengths'].min()}..{golden['lengths'].max()}; "
        f"{int(golden['flips'].sum())} evictions where torch.topk's own tie-break keeps another set"
    )


def coverage_cases(out: pathlib.Path, cases: int = 24, hw: tuple[int, int] = (28, 42), draws: int = 20) -> None:
    """``coverage.npz``: the reference's ``compute_coverage`` on random anchor depths (a tenth of
    the pixels without depth) and pairs of poses that move further apart case by case, on every
    valid pixel (``sample_ratio=1.0``: the reference then takes them all, in a random order that
    does not change the mean) and on its default random tenth (``draws`` times per case)."""
    import torch
    from ovggt.utils.history_anchor import compute_coverage

    rng = np.random.default_rng(SEED + 1)
    depth = rng.uniform(0.5, 4.0, (cases, *hw)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    step = np.linspace(0.0, 1.0, cases, dtype=np.float32)[:, None]

    def poses(scale):
        t = rng.standard_normal((cases, 3)).astype(np.float32) * scale
        q = np.concatenate(
            [rng.standard_normal((cases, 3)).astype(np.float32) * scale, np.ones((cases, 1), np.float32)], 1
        )
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        fov = rng.uniform(0.8, 1.2, (cases, 2)).astype(np.float32)
        return np.concatenate([t, q, fov], 1)

    anchor, current = poses(0.05), poses(step)
    full = np.zeros(cases, np.float32)
    sampled = np.zeros((cases, draws), np.float32)
    for i in range(cases):
        args = (torch.from_numpy(depth[i]), torch.from_numpy(anchor[i]), torch.from_numpy(current[i]), hw)
        full[i] = compute_coverage(*args, sample_ratio=1.0)
        for j in range(draws):
            torch.manual_seed(j)
            sampled[i, j] = compute_coverage(*args)
    np.savez_compressed(
        out / "coverage.npz", depth=depth, anchor_pose=anchor, current_pose=current, coverage=full, sampled=sampled
    )
    print(
        f"coverage {full.min():.3f}..{full.max():.3f}; the default tenth's spread around it: "
        f"max {np.abs(sampled - full[:, None]).max():.4f}"
    )


if __name__ == "__main__":
    main()
