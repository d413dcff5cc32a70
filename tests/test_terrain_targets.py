"""The terrain targets' arithmetic (ratio, Z = 128 margin, exported 5c robot side) on given numbers."""

from __future__ import annotations

from tasknet_edge.benchmarks.terrain_targets import CUTS_4C_ON, check_targets, export_checks


def _row(scheme, acc, agree, cut="5c", unc=0.95):
    return {"scheme": scheme, "test_accuracy": acc, "agreement_with_f": agree, "cut": cut,
            "uncompressed_test_accuracy": unc}


def test_ratio_passes_at_3x_and_fails_below():
    z16 = [_row("tasknet", 0.94, 0.97), _row("task-aware", 0.95, 0.98), _row("task-agnostic", 0.84, 0.87)]
    (name, ok, detail), = check_targets([], z16)
    assert ok and "3.20x lower" in detail and "tasknet 6.00% error" in detail
    z16[2] = _row("task-agnostic", 0.86, 0.88)
    assert not check_targets([], z16)[0][1]


def test_z128_needs_every_cut_within_1_5_points():
    z16 = [_row("task-aware", 0.95, 0.98), _row("task-agnostic", 0.85, 0.87)]
    z128 = [_row("task-aware", 0.94, 0.99, cut=c) for c in CUTS_4C_ON]
    assert check_targets(z128, z16)[1][1]
    z128[0] = _row("task-aware", 0.93, 0.99, cut="4c")
    assert not check_targets(z128, z16)[1][1]
    partial = check_targets(z128[1:], z16)[1]
    assert not partial[1] and "not run: 4c" in partial[2]


def test_export_checks():
    rep = {"ops_total": 60, "ops_on_edgetpu": 60, "robot_tflite_bytes": 800_000, "off_chip_param_bytes": 0,
           "on_chip_param_bytes": 700_000, "on_chip_budget_bytes": 6 << 20, "float_test_accuracy": 0.93,
           "int8_test_accuracy": 0.925, "test_samples": 1600, "message_agreement": {"exact_fraction": 0.5},
           "export_seconds": 95.0}
    assert all(ok for _, ok, _ in export_checks(rep))
    bad = {**rep, "ops_on_edgetpu": 59, "off_chip_param_bytes": 1, "int8_test_accuracy": 0.915,
           "export_seconds": 181.0}
    assert not any(ok for _, ok, _ in export_checks(bad))
