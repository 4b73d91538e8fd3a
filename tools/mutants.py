"""The mutation check: one-line changes to core rules, each of which the suite must catch.

Each mutant replaces one line fragment of the library (the text must occur exactly once) in a
scratch copy of the repository, then runs the tests named to guard that rule there; the
mutant is *caught* when at least one of them fails. The report lists mutant -> failing tests,
and the exit code is 1 if any mutant survives (or no longer applies: the rule moved, so the
table must follow it).

    python tools/mutants.py                 # every mutant
    python tools/mutants.py -k top_k       # those whose name contains a word
    python tools/mutants.py --list         # the table
    python tools/mutants.py --json report.json
    python tools/mutants.py --jobs 2       # two at a time

The slow tier runs it (``tests/test_mutants.py``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
LEVEL_0 = "--xla_backend_optimization_level=0"  # the default tier's flag (tests/conftest.py)


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    path: str  # a file of the library, relative to the repository root
    old: str  # the text replaced (exactly one occurrence)
    new: str
    tests: tuple[str, ...]  # pytest node ids (or files) that must catch it


MUTANTS = (
    Mutant(
        "top_k_direction",
        "xsv_jax/kvcache/prune.py",
        "_, idx = lax.top_k(scores, keep)",
        "_, idx = lax.top_k(-scores, keep)",
        ("tests/test_prune.py::test_prune_unit_fixture_cases",),
    ),
    Mutant(
        "first_frame_not_protected",
        "xsv_jax/kvcache/prune.py",
        "return (j < n_new) | ((j >= valid_len",
        "return (j < 0) | ((j >= valid_len",
        ("tests/test_prune.py::test_prune_unit_fixture_cases",),
    ),
    Mutant(
        "current_frame_not_protected",
        "xsv_jax/kvcache/prune.py",
        "((j >= valid_len - n_new) & (j < valid_len))",
        "((j >= valid_len) & (j < valid_len))",
        ("tests/test_prune.py::test_prune_unit_fixture_cases",),
    ),
    Mutant(
        "pool_size_off_by_one",
        "xsv_jax/kvcache/policies.py",
        "step.scores(self.pool_size)",
        "step.scores(self.pool_size + 1)",
        ("tests/test_cache_oracle.py::test_every_policy_and_format_equals_the_numpy_rule",),
    ),
    # (pooling consecutive vs strided queries is not observable: the score is linear in the
    # pooled rows, so only where the groups start and how a partial group weighs can change it)
    Mutant(
        "pooled_groups_start_inside_the_special_queries",
        "xsv_jax/kvcache/prune.py",
        "normal = q_new[:, :, num_special:, :]",
        "normal = q_new[:, :, num_special - 1 :, :]",
        ("tests/test_prune.py::test_prune_unit_fixture_cases",),
    ),
    Mutant(
        "pooled_partial_group_dropped",
        "xsv_jax/kvcache/prune.py",
        "        if n % pool_size:\n            rows.append(",
        "        if False:\n            rows.append(",
        ("tests/test_prune.py::test_prune_unit_fixture_cases",),
    ),
    Mutant(
        "k_per_token_in_kcvt",
        "xsv_jax/kvcache/quant.py",
        '"KCVT": ("per_channel", "per_token"),',
        '"KCVT": ("per_token", "per_token"),',
        ("tests/test_quant.py::test_reference_quant_steps",),
    ),
    Mutant(
        "zero_point_sign",
        "xsv_jax/kvcache/quant.py",
        "zero = jnp.round(_ieee_div(-xmin, scale))",
        "zero = jnp.round(_ieee_div(xmin, scale))",
        ("tests/test_quant.py::test_fake_quant_unit_bit_exact",),
    ),
    Mutant(
        "rounding_floor",
        "xsv_jax/kvcache/quant.py",
        "q = jnp.round(_ieee_div(xg, scale)) + zero",
        "q = jnp.floor(_ieee_div(xg, scale)) + zero",
        ("tests/test_quant.py::test_fake_quant_unit_bit_exact",),
    ),
    Mutant(
        "group_size_halved",
        "xsv_jax/kvcache/cache.py",
        "group_size=self.group_size, scale_dtype=self.scale_dtype)",
        "group_size=self.group_size // 2, scale_dtype=self.scale_dtype)",
        ("tests/test_quant.py::test_reference_quant_steps",),
    ),
    Mutant(
        "nibble_order",
        "xsv_jax/kvcache/quant.py",
        "packed = packed | (codes[..., i] << np.uint8(bits * i))",
        "packed = packed | (codes[..., per - 1 - i] << np.uint8(bits * i))",
        ("tests/test_quant.py::test_pack_unpack_round_trip",),
    ),
    Mutant(
        "rope_positions_from_zero",
        "xsv_jax/model/layers.py",
        "patches = np.stack([yy.ravel(), xx.ravel()], axis=-1) + 1",
        "patches = np.stack([yy.ravel(), xx.ravel()], axis=-1) + 0",
        ("tests/test_parity.py",),
    ),
    Mutant(
        "causal_mask_strict",
        "xsv_jax/model/aggregator.py",
        "return frame[None, :] <= frame[:, None]",
        "return frame[None, :] <= frame[:, None] + 1",
        ("tests/test_parity.py",),
    ),
    Mutant(
        "cache_length_update",
        "xsv_jax/kvcache/cache.py",
        "        new_length = jnp.minimum(total, spec.cap.store).astype(jnp.int32)\n"
        "        return LayerCache(k_s, v_s, ids, new_length, spec)\n\n    def _work_ids",
        "        new_length = jnp.minimum(total, spec.cap.store - 1).astype(jnp.int32)\n"
        "        return LayerCache(k_s, v_s, ids, new_length, spec)\n\n    def _work_ids",
        ("tests/test_cache_oracle.py::test_every_policy_and_format_equals_the_numpy_rule",),
    ),
    Mutant(
        "overflow_not_poisoned",
        "xsv_jax/stream/core.py",
        "return state.frame + jnp.cumsum(stored) - stored >= held",
        "return state.frame + jnp.cumsum(stored) - stored > held",
        ("tests/test_stream_programs.py::test_unbounded_overflow_poisons_instead_of_overwriting",),
    ),
    Mutant(
        "nan_stored_one_frame_path",
        "xsv_jax/stream/core.py",
        "keep = valid if skip_nonfinite else present",
        "keep = present",
        ("tests/test_config_space.py::test_a_bad_frame_is_left_out_on_every_path",),
    ),
    Mutant(
        "nan_stored_chunk_path",
        "xsv_jax/stream/core.py",
        "    elif skip_nonfinite:\n        passed, valid = _store_finite_frames",
        "    elif False:\n        passed, valid = _store_finite_frames",
        ("tests/test_config_space.py::test_a_bad_frame_is_left_out_on_every_path",),
    ),
    Mutant(
        "camera_trunk_cache_order",
        "xsv_jax/model/heads/camera.py",
        "for name, layer_cache in zip(names, caches):",
        "for name, layer_cache in zip(names, caches[::-1]):",
        ("tests/test_parity.py",),
    ),
    Mutant(
        "scores_on_float_keys",
        "xsv_jax/kvcache/cache.py",
        "scores=lambda pool: prune.xstream_scores(q_new, k_score, total, n, pool),",
        "scores=lambda pool: prune.xstream_scores(q_new, k_work, total, n, pool),",
        (
            "tests/test_quant.py::test_reference_quant_steps",
            "tests/test_compression_parity.py::test_quantized_stream_keeps_the_reference_ids_until_outputs_diverge",
            "tests/test_cache_oracle.py::test_a_quantized_cache_ranks_by_its_stored_codes",
        ),
    ),
    Mutant(
        "sink_window_drops_sink",
        "xsv_jax/kvcache/policies.py",
        "jnp.where(j < step.n, j, recent))",
        "jnp.where(j < 0, j, recent))",
        ("tests/test_policies.py",),
    ),
    Mutant(
        "sliding_window_off_by_one",
        "xsv_jax/kvcache/prune.py",
        "start = jnp.maximum(jnp.asarray(valid_len, jnp.int32) - keep, 0)",
        "start = jnp.maximum(jnp.asarray(valid_len, jnp.int32) - keep + 1, 0)",
        ("tests/test_prune.py::test_sliding_window_indices",),
    ),
    Mutant(
        "median_is_np_median",
        "xsv_jax/evaluation/metrics_depth.py",
        "return p * (torch_median(g) / torch_median(p))",
        "return p * (np.median(g) / np.median(p))",
        ("tests/test_eval_metrics.py::test_median_alignment_takes_the_lower_middle_of_an_even_count",),
    ),
    Mutant(
        "left_out_frame_kept_in_quantized_unbounded",
        "xsv_jax/kvcache/cache.py",
        "if not self.spec.holds_every_call or self.spec.quantizer is not None:",
        "if not self.spec.holds_every_call:",
        ("tests/test_cache_oracle.py::test_a_left_out_frame_leaves_a_quantized_unbounded_cache_as_it_was",),
    ),
    Mutant(
        "ovggt_old_tokens_by_similarity",
        "xsv_jax/kvcache/selective.py",
        "diversity = jnp.mean(1.0 - cos, axis=1)",
        "diversity = jnp.mean(cos, axis=1)",
        ("tests/test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference",),
    ),
    Mutant(
        "ovggt_anchor_interval_off_by_one",
        "xsv_jax/kvcache/policies.py",
        "// self.anchor_interval, self.max_anchors)",
        "// (self.anchor_interval + 1), self.max_anchors)",
        ("tests/test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference",),
    ),
    Mutant(
        "ovggt_smoothing_edge_padded",
        "xsv_jax/kvcache/selective.py",
        "padded = jnp.pad(patches, ((0, 0), (1, 1), (1, 1)))",
        'padded = jnp.pad(patches, ((0, 0), (1, 1), (1, 1)), mode="edge")',
        ("tests/test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference",),
    ),
    Mutant(
        "ovggt_importance_not_handed_on",
        "xsv_jax/kvcache/policies.py",
        "return state._replace(importance=previous.importance, has_importance=jnp.ones((), bool))",
        "return state",
        ("tests/test_ovggt.py::test_three_layers_equal_the_numpy_rule_on_every_format",),
    ),
    Mutant(
        "ovggt_baseline_importance_of_the_first_head",
        "xsv_jax/kvcache/selective.py",
        "return 1.0 - jnp.mean(jnp.sum(unit * mean, axis=-1), axis=1)",
        "return 1.0 - jnp.sum(unit * mean, axis=-1)[:, 0]",
        (
            "tests/test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference[baseline]",
            "tests/test_ovggt.py::test_three_layers_equal_the_numpy_rule_on_every_format[KCVT-4-False-baseline]",
        ),
    ),
    Mutant(
        "ovggt_intra_importance_of_the_previous_layer",
        "xsv_jax/kvcache/cache.py",
        "layer = self.before.observe(ffn_residual)",
        "layer = self.before",
        ("tests/test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference[intra]",),
    ),
    Mutant(
        "train_resume_from_the_next_step",
        "xsv_jax/training.py",
        "start = resumed_from or 0",
        "start = (resumed_from or 0) + (1 if resumed_from else 0)",
        ("tests/test_train_cli.py::test_a_killed_run_resumed_equals_the_uninterrupted_run",),
    ),
    Mutant(
        "export_the_oldest_checkpoint",
        "xsv_jax/training.py",
        "            step = steps[-1]",
        "            step = steps[0]",
        ("tests/test_train_cli.py::test_export_writes_a_model_directory_that_the_loader_reads",),
    ),
    Mutant(
        "the_default_model_is_random",
        "xsv_jax/cli/stream.py",
        "    if random_weights or arch is not None:",
        "    if random_weights or arch is None:",
        ("tests/test_shipped_model.py::test_make_stream_streams_the_shipped_model_and_prints_its_accuracy",),
    ),
    Mutant(
        "spans_paired_with_the_trajectories",
        "xsv_jax/training.py",
        "cfg.spans[(seed // n) % len(cfg.spans)]",
        "cfg.spans[seed % len(cfg.spans)]",
        ("tests/test_train_cli.py::test_spans_give_each_scene_the_first_frames_of_a_longer_path",),
    ),
    Mutant(
        "synthetic_caches_the_padding_frames",
        "xsv_jax/evaluation/synthetic.py",
        "present = np.arange(frames_per_step) < len(chunk)",
        "present = np.arange(frames_per_step) >= 0",
        ("tests/test_eval_synthetic.py::test_any_length_streams_as_the_padded_whole",),
    ),
    Mutant(
        "synthetic_streams_a_shared_budget_in_chunks",
        "xsv_jax/evaluation/synthetic.py",
        "frames_per_step = chunk_frames(cache.selector, frames_per_step)",
        "frames_per_step = int(frames_per_step)",
        ("tests/test_eval_synthetic.py::test_a_shared_budget_streams_one_frame_a_call",),
    ),
    Mutant(
        "screenshot_tool_feeds_no_view",
        "tools/view_screenshot.py",
        "summary = cli.run(cli.build_parser().parse_args(argv), view=view)",
        "summary = cli.run(cli.build_parser().parse_args(argv), view=None)",
        ("tests/test_view.py::test_the_screenshot_tool_shows_the_stream",),
    ),
    Mutant(
        "synthetic_keeps_the_padding_frames",
        "xsv_jax/evaluation/synthetic.py",
        "keep = slice(0, int(present.sum()))",
        "keep = slice(0, frames_per_step)",
        ("tests/test_eval_synthetic.py::test_a_padded_last_call_leaves_the_frames_it_holds_as_they_are",),
    ),
    Mutant(
        "static_baseline_ate_not_centred",
        "xsv_jax/evaluation/synthetic.py",
        "np.sum((centres - centres.mean(0)) ** 2, axis=1)",
        "np.sum(centres**2, axis=1)",
        ("tests/test_eval_synthetic.py::test_the_static_baseline_is_what_a_prediction_that_sees_nothing_scores",),
    ),
    Mutant(
        "ovggt_capacity_under_the_protected_prefix",
        "xsv_jax/kvcache/policies.py",
        "return cap if prefix <= cap.store else _bounded_capacity(prefix, n)",
        "return cap",
        ("tests/test_ovggt.py::test_ovggt_layers_equal_the_numpy_rule_over_drawn_settings",),
    ),
    Mutant(
        "ovggt_intra_kept_out_of_stream_order",
        "xsv_jax/kvcache/selective.py",
        "return jnp.sort(top.astype(jnp.int32), axis=-1)",
        "return top.astype(jnp.int32)",
        ("tests/test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference[intra]",),
    ),
    Mutant(
        "ovggt_coverage_width_for_height",
        "xsv_jax/kvcache/selective.py",
        "(v_p >= 0) & (v_p < h)",
        "(v_p >= 0) & (v_p < w)",
        ("tests/test_ovggt.py::test_coverage_equals_the_reference",),
    ),
    Mutant(
        "ovggt_coverage_anchor_never_renewed",
        "xsv_jax/kvcache/policies.py",
        "renew = (frame == 0) | register",
        "renew = frame == 0",
        ("tests/test_ovggt.py::test_coverage_anchors_follow_the_rule_on_given_predictions",),
    ),
    Mutant(
        "ovggt_camera_budgets_not_reallocated",
        "xsv_jax/kvcache/policies.py",
        "budgets = self._budgets(jnp.stack([layer.score for layer in states]))",
        "budgets = self._budgets(jnp.zeros((self.layers,), jnp.float32))",
        ("tests/test_ovggt.py::test_camera_trunk_equals_the_reference",),
    ),
    Mutant(
        "ovggt_camera_anchor_sync_skipped",
        "xsv_jax/kvcache/policies.py",
        "slots = jnp.where(event & can & (j < n), jnp.where(fifo, demote, promote), j)",
        "slots = j",
        ("tests/test_ovggt.py::test_camera_trunk_equals_the_reference",),
    ),
    Mutant(
        "ovggt_camera_importance_not_handed_on",
        "xsv_jax/kvcache/policies.py",
        "return state._replace(has_importance=jnp.ones((), bool), importance=previous.importance)",
        "return state",
        ("tests/test_ovggt.py::test_camera_trunk_equals_the_reference",),
    ),
    Mutant(
        "ovggt_camera_score_of_every_iteration",
        "xsv_jax/kvcache/policies.py",
        "last = st.calls % self.iterations == self.iterations - 1",
        "last = True",
        ("tests/test_ovggt.py::test_camera_trunk_scores_only_the_last_iteration",),
    ),
    Mutant(
        "span_loop_past_the_buffer",
        "xsv_jax/kvcache/attention.py",
        "if span <= length:  # static: a buffer shorter than one span has no span loop",
        "if True:  # static: a buffer shorter than one span has no span loop",
        ("tests/test_cache_oracle.py::test_a_buffer_between_two_blocks_and_one_span_attends",),
    ),
    # the pickle reader's safety by construction, one layer at a time: the grammar fuzzer must find each
    Mutant(
        "pickle_ordered_dict_is_real",
        "xsv_jax/loading/pth.py",
        "return {}",
        'return __import__("collections").OrderedDict()',
        ("tests/test_pickle_fuzz.py::test_fuzzed_programs_load_or_are_refused",),
    ),
    Mutant(
        "pickle_build_on_anything",
        "xsv_jax/loading/unpickler.py",
        "if type(inst) is not dict or m.called.get(id(inst)) is not inst:",
        (
            'if hasattr(inst, "__dict__") and type(state) is dict:  # the stdlib\'s BUILD\n'
            "        return inst.__dict__.update(state)\n"
            "    if type(inst) is not dict or m.called.get(id(inst)) is not inst:"
        ),
        ("tests/test_pickle_fuzz.py::test_fuzzed_programs_load_or_are_refused",),
    ),
    # the command line, the compiled scan, a resumed store and the test tiers
    Mutant(
        "policy_options_dropped",
        "xsv_jax/cli/stream.py",
        "parse_policy_options(args.policy_option),",
        "(),",
        ("tests/test_cli_stream.py::test_policy_options_and_budget_cap_reach_the_cache_config",),
    ),
    Mutant(
        "compiled_scan_any_shape",
        "xsv_jax/stream/core.py",
        "if tuple(video.shape) != self.video_shape or got_q != self.queries_shape:",
        "if False:",
        ("tests/test_stream_programs.py::test_compiled_scan_equals_stream_scan_and_compiles_once",),
    ),
    Mutant(
        "resume_moves_any_listed_file",
        "xsv_jax/cli/stream.py",
        'not (name == f"chunk_{i:06d}.npz" and type(frames) is int and frames >= 0)',
        'False\n            and not (name == f"chunk_{i:06d}.npz" and type(frames) is int and frames >= 0)',
        ("tests/test_output_safety.py::test_resume_moves_only_the_chunks_its_store_wrote",),
    ),
    Mutant(
        "tier_table_ignored",
        "tests/conftest.py",
        "if tiers.slow_reason(item.nodeid) is not None:",
        "if False:",
        ("tests/test_conftest.py::test_the_tier_table_moves_what_it_names_to_the_slow_tier",),
    ),
    Mutant(
        "abstract_params_traced_every_call",
        "xsv_jax/model/network.py",
        "return jax.tree.map(lambda leaf: leaf, _abstract_params(config))",
        "return jax.tree.map(lambda leaf: leaf, _abstract_params.__wrapped__(config))",
        ("tests/test_heads.py::test_abstract_params_is_traced_once_per_config_and_returns_new_containers",),
    ),
    Mutant(
        "abstract_params_shares_its_containers",
        "xsv_jax/model/network.py",
        "return jax.tree.map(lambda leaf: leaf, _abstract_params(config))",
        "return _abstract_params(config)",
        ("tests/test_heads.py::test_abstract_params_is_traced_once_per_config_and_returns_new_containers",),
    ),
    Mutant(
        "fast_turns_do_not_turn",
        "xsv_jax/scenes/trajectories.py",
        "yaw = yaw + self._turn_offset(index)",
        "yaw = yaw + 0.0 * self._turn_offset(index)",
        ("tests/test_procedural_scene.py::test_fast_turns_turn_by_tens_of_degrees_a_frame_and_the_walk_does_not",),
    ),
    Mutant(
        "format_name_taken_twice",
        "xsv_jax/kvcache/formats.py",
        "        if name in _FORMATS:\n            raise ValueError",
        "        if False:\n            raise ValueError",
        ("tests/test_formats.py::test_the_registry_refuses_a_taken_name_and_names_the_registered_ones",),
    ),
    Mutant(
        "per_channel_group_ids_by_heads",
        "xsv_jax/kvcache/quant.py",
        "codes=BATCH_HEADS, group_id=BATCH, scale=BATCH_HEADS",
        "codes=BATCH_HEADS, group_id=BATCH_HEADS, scale=BATCH_HEADS",
        (
            "tests/test_formats.py::test_every_format_counts_its_bytes_places_its_leaves_and_builds_its_empty_form",
            "tests/test_formats.py::test_sharding_places_a_stored_cache_as_its_format_says",
        ),
    ),
    # the package's layering (docs/architecture.md, "Layers")
    Mutant(
        "cache_imports_the_stream",
        "xsv_jax/kvcache/prune.py",
        "def gather_tokens(",
        "def _upward():\n    from xsv_jax.stream import core  # noqa: F401\n\n\ndef gather_tokens(",
        ("tests/test_package.py::test_imports_run_down_the_layers",),
    ),
    # xsv-bench
    Mutant(
        "bench_resume_drops_the_policies_not_asked_for",
        "xsv_jax/cli/bench.py",
        '    result["policies"].update(done)  # every policy it holds',
        '    result["policies"].update({k: v for k, v in done.items() if k in policies})  # every policy it holds',
        ("tests/test_bench.py::test_small_run_writes_the_schema",),
    ),
    # caches that cost what they hold (xsv_jax/kvcache/cache.py "Capacities")
    Mutant(
        "known_length_does_not_size_the_caches",
        "xsv_jax/kvcache/cache.py",
        "and max_calls * tokens_per_call <= cap.store:",
        "and max_calls * tokens_per_call < 0:",
        ("tests/test_cache_sizing.py",),
    ),
    Mutant(
        "eviction_policies_sized_by_the_length",
        "xsv_jax/kvcache/cache.py",
        "if max_calls and policy.bounded and policy.keeps_prefix_until_full and",
        "if max_calls and policy.bounded and",
        ("tests/test_cache_sizing.py::test_stream_scan_sizes_by_its_video_and_eviction_policies_keep_their_budgets",),
    ),
    Mutant(
        "sized_cache_overflow_not_poisoned",
        "xsv_jax/stream/core.py",
        "if kv is not None and kv[0].spec.holds_every_call:",
        "if kv is not None and not kv[0].spec.policy.bounded:",
        ("tests/test_cache_sizing.py::test_a_known_length_sizes_the_caches_by_what_they_hold",),
    ),
    # the default tier's compile flag (tests/conftest.py)
    Mutant(
        "default_tier_compiles_at_the_default_level",
        "tests/conftest.py",
        "        if is_default_tier(config):\n            _compile_for_speed()",
        "        if False:\n            _compile_for_speed()",
        ("tests/test_conftest.py::test_the_default_tier_alone_compiles_at_optimization_level_0",),
    ),
    # the run's order of modules (tests/conftest.py): the longest first on the xdist workers
    Mutant(
        "slow_modules_handed_out_by_size",
        "tests/conftest.py",
        "    config.option.loadscopereorder = False",
        "    pass",
        ("tests/test_conftest.py::test_xdist_hands_out_the_slow_modules_first_and_the_last_ones_last",),
    ),
    # the kept programs' lifetime (xsv_jax/stream/core.py)
    Mutant(
        "kept_programs_left_to_teardown",
        "xsv_jax/stream/core.py",
        "atexit.register(clear_programs)",
        "pass",
        ("tests/test_stream_programs.py::test_kept_programs_are_released_before_jax_shuts_down",),
    ),
    # xsv-bench's flatness reading (xsv_jax/cli/bench.py)
    Mutant(
        "trend_against_the_last_report_frame",
        "xsv_jax/cli/bench.py",
        '"trend_vs_first": line(f) / line(report[0]),',
        '"trend_vs_first": line(f) / line(report[-1]),',
        ("tests/test_bench.py::test_trend_is_the_least_squares_line_over_the_reported_span",),
    ),
    # a step's floor (xsv_jax/model/floor.py): the products, their dtypes, their counts
    Mutant(
        "floor_drops_attention_values_product",
        "xsv_jax/model/floor.py",
        '        Product(heads, tokens, keys, hd, count, "attention", module, "nn"),  # P V',
        "",
        ("tests/test_floor.py::test_products_are_every_flop_the_model_counts",),
    ),
    Mutant(
        "floor_camera_trunk_in_bfloat16",
        "xsv_jax/model/floor.py",
        'product.kind == "linear" and product.module not in FLOAT32_MODULES:',
        'product.kind == "linear":',
        ("tests/test_floor.py::test_product_dtype_is_the_dtype_of_the_weights_it_reads",),
    ),
    Mutant(
        "floor_counts_each_product_once",
        "xsv_jax/model/floor.py",
        "return sum(p.count * seconds[product_dtype(p, matmul_dtype)][p.shape] for p in products)",
        "return sum(seconds[product_dtype(p, matmul_dtype)][p.shape] for p in products)",
        ("tests/test_floor.py::test_floor_is_the_count_weighted_sum_of_the_times",),
    ),
)


def _copy_tree(dest: pathlib.Path) -> None:
    """The repository's tracked and untracked-but-not-ignored files, copied to ``dest``."""
    files = (
        subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True, capture_output=True
        )
        .stdout.decode()
        .split("\0")
    )
    for name in filter(None, files):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def apply(mutant: Mutant, root: pathlib.Path) -> None:
    path = root / mutant.path
    text = path.read_text()
    count = text.count(mutant.old)
    if count != 1:
        raise LookupError(f"{mutant.name}: {mutant.path} holds its text {count} times (expected once)")
    path.write_text(text.replace(mutant.old, mutant.new))


def run(mutant: Mutant, timeout: float) -> dict:
    """Applies ``mutant`` in a scratch copy and runs its tests there."""
    with tempfile.TemporaryDirectory(prefix=f"xsv-mutant-{mutant.name}-") as tmp:
        scratch = pathlib.Path(tmp) / ROOT.name
        scratch.mkdir()
        _copy_tree(scratch)
        try:
            apply(mutant, scratch)
        except LookupError as err:
            return {"name": mutant.name, "caught": False, "failed": [], "error": str(err)}
        env = {
            k: v
            for k, v in os.environ.items()  # not an xdist worker's test, when run by one
            if not k.startswith("PYTEST_XDIST") and k != "PYTEST_CURRENT_TEST"
        }
        env.update(PYTHONPATH=str(scratch), JAX_PLATFORMS="cpu", HYPOTHESIS_PROFILE="mutants")
        # compiled as the default tier compiles (tests/conftest.py's DEFAULT_TIER_XLA_FLAG): a
        # mutant is caught by what its tests compute, and level 0 halves their compile
        flags = env.get("XLA_FLAGS", "").split()
        if LEVEL_0 not in flags:
            env["XLA_FLAGS"] = " ".join([*flags, LEVEL_0])
        env.setdefault("XSV_FIXTURES", str(ROOT.parent / "shared" / "fixtures"))
        cmd = [
            sys.executable,
            "-m",
            "pytest",
            "-x",
            "-q",
            "-p",
            "no:cacheprovider",
            "-p",
            "no:randomly",
            "-o",
            "addopts=",
            *mutant.tests,
        ]
        start = time.time()
        try:
            proc = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True, text=True, timeout=timeout)
            out, code = proc.stdout + proc.stderr, proc.returncode
        except subprocess.TimeoutExpired:
            return {"name": mutant.name, "caught": False, "failed": [], "error": f"timed out after {timeout:.0f} s"}
        failed = sorted(set(re.findall(r"^FAILED (\S+)", out, re.M)))
        result = {
            "name": mutant.name,
            "caught": code == 1 and bool(failed),
            "failed": failed,
            "seconds": round(time.time() - start, 1),
        }
        if code not in (0, 1):
            result["error"] = f"pytest exit code {code}: " + out.strip().splitlines()[-1] if out.strip() else ""
        return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Mutation check of the core rules (see the module docstring).")
    parser.add_argument("-k", dest="match", default="", help="only mutants whose name contains this")
    parser.add_argument("--list", action="store_true", help="print the table and exit")
    parser.add_argument("--json", type=pathlib.Path, help="write the report here")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per mutant")
    parser.add_argument("--jobs", type=int, default=1, help="mutants run at a time (each its own scratch copy)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    chosen = [m for m in MUTANTS if args.match in m.name]
    if args.list:
        for m in chosen:
            print(f"{m.name:32s} {m.path}: {m.old!r} -> {m.new!r}  [{', '.join(m.tests)}]")
        return 0
    results = []
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:  # each run waits on its pytest process
        for m, r in zip(chosen, pool.map(lambda m: run(m, args.timeout), chosen)):  # reported in table order
            results.append(r)
            verdict = "caught by " + ", ".join(r["failed"]) if r["caught"] else "SURVIVED " + r.get("error", "")
            print(f"{m.name:32s} {verdict}", flush=True)
    survivors = [r["name"] for r in results if not r["caught"]]
    print(
        f"{len(results) - len(survivors)} of {len(results)} mutants caught"
        + (f"; survivors: {', '.join(survivors)}" if survivors else "")
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
