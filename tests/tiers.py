"""The default tier's budget: tests that ``make test`` leaves to the slow tier.

``make test`` (the default tier) must run in under 8 minutes on 2 cores; ``make test-all``
(what CI runs) runs everything. Almost all of a test's time here is XLA compiling a program
the rest of the default tier does not share (another storage format, cache size, frame size or
chunk), so the tests below are the ones whose claim the default tier already checks on a shared
program, at one shape or one format; they still run, in the slow tier, on every CI run. A test
that is the only check of a claim stays in the default tier however long it takes.

Keys are node ids under ``tests/`` (``module.py::test`` for every case of a test, or
``module.py::test[case]`` for one); each value says which default-tier test covers the claim.
``tests/conftest.py`` marks them ``slow`` and refuses an entry that names no collected test.
Tests marked ``@pytest.mark.slow`` in their module are slow for reasons of their own (long
streams, fuzzing, notebooks, subprocess smoke runs) and are not listed here.
"""

from __future__ import annotations

# a table of node id -> why it is slow and what guards its claim in the default tier (kept as laid out)
# fmt: off
SLOW_TESTS: dict[str, str] = {
    # the stream: one shape and cache per claim in the default tier
    "test_stream.py::test_stream_scan_in_chunks_equals_frame_by_frame[cache1]":
        "[cache0] (unbounded); chunk equivalence over every policy: test_config_space",
    "test_stream.py::test_nonfinite_frame_is_skipped_and_later_frames_equal_a_run_without_it":
        "test_config_space's bad frames (NaN, Inf, an overflowing pixel; frame 0 included) on every path, "
        "with and without skip_nonfinite; "
        "a left-out frame on packed storage: test_cache_oracle's drawn left-out frames, "
        "test_a_left_out_frame_leaves_a_quantized_unbounded_cache_as_it_was",
    "test_stream_programs.py::test_stream_scan_traces_once_and_does_not_grow[cache0]":
        "[cache1] (prune + INT4); test_stream_step_compiles_once_over_a_loop",
    "test_stream_programs.py::test_step_computes_the_rope_tables_once_for_all_blocks":
        "compiles the step twice (with and without the shared tables) to compare the programs' bits",
    "test_stream_programs.py::test_stream_scan_quantizes_its_empty_caches_at_run_time":
        "test_empty_packed_caches_are_quantized_at_run_time, test_init_state_quantizes_the_empty_caches_...",
    "test_stream_programs.py::test_bfloat16_compute_stays_bfloat16":
        "test_precision.py's bfloat16 layout and kernel tests",
    "test_train_stream.py::test_stream_gradient_straight_through_reaches_earlier_frames":
        "test_prune_selection_is_stop_gradient_and_gather_passes_gradient",
    # the reference's compressed caches: prune and prune + INT4 in the default tier
    "test_compression_parity.py::test_unquantized_compression_matches_reference[xstream_window]":
        "[xstream_prune]",
    "test_compression_parity.py::test_unquantized_compression_tracks_match_reference":
        "test_parity.py::test_stream_tracks_match_streamvggt (the track head on the stream)",
    "test_compression_parity.py::test_quantized_stream_within_10x_of_sensitivity_probe":
        "test_quantized_stream_keeps_the_reference_ids_until_outputs_diverge[xstream_quant_KCVT]",
    "test_compression_parity.py::test_quantized_stream_keeps_the_reference_ids_until_outputs_diverge"
    "[xstream_quant_only_KCVT]": "[xstream_quant_KCVT] (quantized and pruned)",
    # the family policies: parity with the reference and the NumPy rule on one storage format
    "test_ovggt.py::test_stream_scan_equals_stream_step_and_compiles_once":
        "test_config_space draws ovggt over step, chunk and scan",
    "test_ovggt.py::test_two_stage_pruning_streams_one_frame_at_a_time":
        "test_two_stage_pruning_through_a_frame_chunk[None] (the stream's path through the caches)",
    "test_ovggt.py::test_three_layers_equal_the_numpy_rule_on_every_format[KCVT-4-False-baseline]":
        "test_ovggt_layers_equal_the_numpy_rule_over_drawn_settings (its _SINGLE_STAGE_ROWS example: three "
        "layers, KCVT, the baseline scorer)",
    "test_ovggt.py::test_two_stage_pruning_through_a_frame_chunk[None-baseline]":
        "test_ovggt_layers_equal_the_numpy_rule_over_drawn_settings (its _BASELINE_ROWS example)",
    "test_ovggt.py::test_two_stage_pruning_through_a_frame_chunk[KCVT]":
        "[None] (the same rule on float storage; a storage format's step: test_three_layers_...)",
    "test_ovggt.py::test_xsv_stream_runs_it": "test_ovggt.py::test_options_are_checked; the CLI's cache flags",
    "test_ovggt.py::test_three_layers_equal_the_numpy_rule_on_every_format[KTVT-2-False]":
        "[None-4-False]; test_cache_oracle draws ovggt on every format",
    "test_ovggt.py::test_coverage_anchors_stream_from_the_heads_predictions":
        "test_coverage_anchors_follow_the_rule_on_given_predictions, test_coverage_equals_the_reference",
    "test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference[1.5]": "[None]",
    # training: a train step of the model compiles for most of a minute
    "test_train.py::test_train_step_compiles_once_reduces_loss_and_keeps_frozen_leaves":
        "frozen leaves: test_optimizer_zero_updates_on_frozen_leaves; every leaf's gradient: "
        "test_gradients_finite_and_nonzero_for_every_leaf; a train step's loop: test_train_cli.py's [stand_in] runs",
    "test_ovggt.py::test_kept_ids_budgets_anchors_and_outputs_equal_the_reference[intra_baseline]":
        "[intra] and [baseline] (each rule against the reference); the two together against the NumPy rule: "
        "test_two_stage_pruning_through_a_frame_chunk[None-baseline]",
    "test_ovggt.py::test_the_ranking_scores_equal_the_reference[intra_baseline_reference]":
        "[intra_reference] and [baseline_reference]; it reads the same run as the parity test above",
    # the fixtures' power to fail (each rule left out, the parity comparison must fail): a
    # property of the committed fixture, held every CI run; the default tier holds the parity
    # itself, and the mutation check's ovggt_* mutants fail the default-tier parity test
    "test_ovggt.py::test_parity_fails_without_each_rule":
        "test_kept_ids_budgets_anchors_and_outputs_equal_the_reference[None]; tools/mutants.py ovggt_*",
    "test_infinite.py::test_parity_fails_without_the_reallocation":
        "test_budgets_kept_ids_and_outputs_equal_the_reference[None]",
    "test_infinite.py::test_streams_from_step_and_scan_on_a_packed_cache":
        "test_stream_step_compiles_once; test_config_space draws infinite over step, chunk and scan",
    "test_infinite.py::test_shared_budgets_equal_the_numpy_rule[KCVT-4-False]":
        "[None-4-False]; test_cache_oracle draws infinite on every format",
    "test_infinite.py::test_xsv_stream_runs_it": "test_the_command_line_offers_it_and_streams_it_one_frame_a_step",
    "test_infinite.py::test_a_budget_above_the_cap_is_cut_to_it": "test_capacity_holds_every_budget",
    "test_policies.py::test_sink_window_differs_from_sliding_window_and_keeps_outputs_finite":
        "test_sink_window_keeps_first_frame_and_most_recent_tokens",
    # training: one compiled train step in the default tier
    "test_train.py::test_gradients_finite_and_nonzero_for_every_leaf":
        "test_train_step_compiles_once_reduces_loss_and_keeps_frozen_leaves",
    "test_train.py::test_remat_gradients_equal_plain_gradients":
        "test_train_step_compiles_once_reduces_loss_and_keeps_frozen_leaves",
    "test_train.py::test_bf16_compute_is_the_inference_mixed_precision":
        "test_precision.py's bfloat16 kernel tests",
    "test_train.py::test_stream_student_matches_batch_student_on_dense_terms":
        "the loss terms' own tests in test_train.py",
    # the command line: one run per feature in the default tier
    "test_cli_stream.py::test_frames_per_step_takes_frames_as_one_at_a_time":
        "test_stream.py::test_stream_chunk_takes_frames_as_stream_step_and_padding_leaves_the_state",
    "test_cli_stream.py::test_precision_bfloat16": "test_precision.py",
    "test_cli_stream.py::test_unbounded_capacity_holds_the_last_calls_padding_frames":
        "test_stream_programs.py::test_unbounded_overflow_poisons_instead_of_overwriting",
    "test_cli_common.py::test_compilation_cache_is_persistent":
        "test_cli_common.py's flag tests (two full CLI runs in subprocesses)",
    "test_checkpoint.py::test_sigterm_during_conversion_leaves_no_partial_directory":
        "test_checkpoint.py's partial-output tests",
    "test_checkpoint.py::test_params_file_of_the_old_layout_loads_transposed":
        "test_params_safetensors_round_trip_is_exact",
    "test_track_head.py::test_batch_track_parity": "test_stream_track_parity",
    "test_precision.py::test_bf16_stream_within_bound_of_float32":
        "test_bf16_kernel_multiplies_in_bf16_and_accumulates_in_f32 and the other bfloat16 kernel tests",
    "test_eval_datasets.py::test_model_depth_and_pose_are_finite_and_in_range":
        "test_oracle_depth_is_perfect and the metric tests",
    "test_hub.py::test_load_pretrained_by_name_converts_once": "test_cli_streams_hub_checkpoint",
    "test_bench.py::test_small_run_writes_the_schema": "xsv-bench's argument tests",
    # two processes: one in the default tier
    "test_distributed.py::test_xsv_stream_splits_its_inputs_over_two_processes":
        "test_two_processes_split_a_batch_and_gather_the_same_outputs",
    "test_distributed.py::test_xsv_eval_splits_the_sequences_over_two_processes":
        "test_two_processes_split_a_batch_and_gather_the_same_outputs",
    # the mesh tests run in a child process with 4 host devices, every program compiled anew
    "test_sharding.py::test_suite_on_forced_host_devices":
        "test_distributed.py::test_two_processes_split_a_batch_and_gather_the_same_outputs (devices of two "
        "processes); test_rule_table_splits_blocks_megatron_style (the sharding rules)",
    # second cases of one claim
    "test_stream.py::test_forward_shapes_both_modes":
        "test_parity.py's batch forward against the reference; test_config_space's forward(causal=True) oracle",
    "test_stream.py::test_batched_video_has_leading_batch": "test_config_space draws batches of 2 and 3",
    "test_train_stream.py::test_stream_gradient_packed_quantized_cache_is_constant":
        "test_packed_quantized_cache_passes_no_gradient_straight_through_is_bit_equal",
    "test_precision.py::test_bf16_keeps_the_cache_layout":
        "test_bf16_kernel_multiplies_in_bf16_and_accumulates_in_f32, test_cast_matmul_weights_casts_dense_kernels_only",
    "test_compression_parity.py::test_quantized_stream_before_pruning_within_10x_of_quant_only_probe":
        "test_quantized_stream_keeps_the_reference_ids_until_outputs_diverge[xstream_quant_KCVT]",
    "test_resume.py::test_family_policies_continue_bit_for_bit_from_a_saved_state":
        "test_resume_after_ctrl_c_equals_the_uninterrupted_run, test_state_round_trip_and_refusals",
    "test_conftest.py::test_missing_fixtures_skip_locally": "test_missing_fixture_directory_fails_the_run_in_ci",
    "test_conftest.py::test_the_tier_table_moves_what_it_names_to_the_slow_tier":
        "test_the_tier_table_names_whole_tests_or_single_cases, test_a_tier_entry_naming_no_test_stops_...",
    "test_cli_stream.py::test_ctrl_c_leaves_a_readable_store[1-compile_step-5]": "[4-compile_chunk-8]",
    "test_cli_stream.py::test_cache_input_and_point_cloud_options":
        "test_policy_options_and_budget_cap_reach_the_cache_config, test_builtin_scene",
    "test_ovggt.py::test_composes_with_every_storage_format":
        "test_three_layers_equal_the_numpy_rule_on_every_format; test_cache_oracle draws ovggt on every format",
    "test_ovggt.py::test_camera_trunk_on_a_storage_format[KTVT-2]": "[KCVT-4]",
    "test_eval_synthetic.py::test_any_length_streams_as_the_padded_whole":
        "test_a_padded_last_call_leaves_the_frames_it_holds_as_they_are (7 frames, 4 a call), "
        "test_a_shared_budget_streams_one_frame_a_call",
}
# fmt: on


def _keys(nodeid: str) -> tuple[str, str]:
    """The two keys an entry may use for ``nodeid`` (``tests/module.py::test[case]``): the case's
    and the whole test's."""
    name = nodeid.removeprefix("tests/")
    return name, name.split("[", 1)[0]


def slow_reason(nodeid: str) -> str | None:
    """The entry's reason if ``nodeid`` is listed (as itself or as its whole test), else None."""
    case, test = _keys(nodeid)
    return SLOW_TESTS.get(case, SLOW_TESTS.get(test))


def unmatched(nodeids) -> list[str]:
    """Entries of :data:`SLOW_TESTS` that name none of ``nodeids`` (a renamed or removed test)."""
    named = {key for nodeid in nodeids for key in _keys(nodeid)}
    return [key for key in SLOW_TESTS if key not in named]
