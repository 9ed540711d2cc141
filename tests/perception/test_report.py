"""The perception report: per-log figures, the sparsified logs, the CLI and its bad input.

The figures themselves come from the official evaluators (tests/metrics holds those to the
reference runs); here the report is checked to score what it says it scores: per log and pooled
from the same detections, and sparser logs made as `sparsify_scene` documents.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_detector import _prefix, make_scene, ring

from v4c_env.perception.config import PerceptionConfig
from v4c_env.perception.detector import accumulated_points, detection_probability
from v4c_env.perception.report import (
    POOLED,
    evaluate_config,
    evaluate_config_per_log,
    format_table,
    parse_presets,
    parse_sparsify,
    point_statistics,
    sparsify_scene,
)

# --- sparser logs ------------------------------------------------------------------------------


def test_sparsify_keeps_everything_but_the_points():
    scene = make_scene(ring(30, 20.0), points=np.arange(30) * 3, num_sweeps=50)
    same = sparsify_scene(scene, 1.0, 0.0, seed=3)
    np.testing.assert_array_equal(same.visibility, scene.visibility)
    sparse = sparsify_scene(scene, 0.4, 0.1, seed=3)
    for field in ("boxes", "valid", "class_ids", "ego_translation", "timestamps_ns"):
        np.testing.assert_array_equal(getattr(sparse, field), getattr(scene, field))
    assert (sparse.visibility <= scene.visibility).all()
    again = sparsify_scene(scene, 0.4, 0.1, seed=3)
    np.testing.assert_array_equal(again.visibility, sparse.visibility)
    assert not np.array_equal(sparsify_scene(scene, 0.4, 0.1, seed=4).visibility, sparse.visibility)


def test_sparsify_thins_returns_binomially_and_hides_in_spells():
    scene = make_scene(ring(200, 30.0), points=50, num_sweeps=200)
    thinned = sparsify_scene(scene, 0.4, seed=0).visibility
    # Binomial(50, 0.4): mean 20, variance 12.
    assert abs(thinned.mean() - 20.0) < 0.1 and abs(thinned.var() - 12.0) < 0.5
    hidden = sparsify_scene(scene, 1.0, 0.2, seed=0).visibility == 0
    assert abs(hidden.mean() - 0.2) < 0.02
    # Occlusion spells last OCCLUSION_SWEEPS (10) sweeps on average: few switches per sweep.
    switches = (hidden[1:] != hidden[:-1]).mean()
    assert 0.03 < switches < 0.05  # 2 * 0.2 * (1 / 10) = 0.04 for the stationary chain


def test_sparsify_and_its_parser_reject_bad_values(capsys):
    scene = make_scene(ring(3, 20.0), num_sweeps=5)
    for retention, hidden in ((0.0, 0.0), (1.5, 0.0), (float("nan"), 0.0), (0.5, 1.0), (0.5, -0.1)):
        with pytest.raises(ValueError, match="--sparsify"):
            sparsify_scene(scene, retention, hidden)
    assert parse_sparsify(None) is None
    assert parse_sparsify("0.4") == (0.4, 0.0) and parse_sparsify("1, 0.1") == (1.0, 0.1)
    for text in ("", "a", "0.4,0.1,0.2", "0", "0.5,1"):
        with pytest.raises(ValueError, match="--sparsify"):
            parse_sparsify(text)
    from v4c_env.cli import main

    assert main(["perception-report", "--sparsify", "2"]) == 2
    assert "--sparsify" in capsys.readouterr().err
    assert main(["perception-report", "--presets", "oracle", "--scenes", "1", "--sparsify", "0.5"]) == 2
    assert "needs --av2" in capsys.readouterr().err


def test_point_statistics_of_annotated_boxes():
    scene = make_scene(ring(4, 20.0), points=np.array([0, 2, 4, 100]), num_sweeps=3)
    scene.valid[:, 3] = False  # padding does not count
    stats = point_statistics([scene])
    assert stats == {"median_points": 2.0, "zero_point_fraction": pytest.approx(1 / 3), "boxes": 9}


def _expected_recall(scenes, config) -> float:
    """Mean detection probability of one simulated model over the tracking ground truth (boxes
    with a point, within 50 m): the recall the detection curve alone predicts."""
    model = config.models[0]
    values = []
    for s in scenes:
        points = accumulated_points(s.visibility, s.valid, config.accumulated_sweeps)
        range_m = np.linalg.norm(s.boxes[..., :2] - s.ego_translation[:, None, :2], axis=-1)
        gt = s.valid & (s.visibility > 0) & (range_m < 50.0)
        cls = np.broadcast_to(s.class_ids.astype(np.int64), gt.shape)
        values.append(detection_probability(config, model, cls[gt], points[gt], range_m[gt]))
    return float(np.concatenate(values).mean())


def test_thinned_real_logs_lose_what_the_detection_curve_predicts(av2_scenes):
    """The robustness check of the error model (see `detection_probability`): the shared logs with
    each LiDAR return kept with probability 0.4 (median 3 and 5 points per box, 26 % and 19 % of
    boxes without a point, sparser than the sparse real logs of issue 11) lose HOTA, but of the
    size the detection curve predicts for those point counts (the recall it gives the ground
    truth falls by about as much), and stay near the paper's band. HOTA is a mean over perception
    seeds: one seed's drop wanders by about 0.03, as much as the band is wide."""
    pytest.importorskip("trackeval")
    scenes = [_prefix(s, 60) for s in av2_scenes]
    sparse = [sparsify_scene(s, 0.4, seed=[0, i]) for i, s in enumerate(scenes)]
    stats = point_statistics(sparse)
    assert stats["median_points"] <= 4 and stats["zero_point_fraction"] > 0.2
    config = PerceptionConfig.preset("valeo4cast")
    seeds = range(4)
    dense_hota = np.mean([evaluate_config(scenes, config, seed=seed)["HOTA"] for seed in seeds])
    sparse_hota = np.mean([evaluate_config(sparse, config, seed=seed)["HOTA"] for seed in seeds])
    recall_drop = _expected_recall(scenes, config) - _expected_recall(sparse, config)
    print(dense_hota, sparse_hota, recall_drop)
    assert 0.03 < recall_drop < 0.12
    assert 0.5 * recall_drop < dense_hota - sparse_hota < 2.0 * recall_drop
    assert sparse_hota > 0.55


# --- per-log figures ---------------------------------------------------------------------------


def test_per_log_figures_come_from_the_pooled_run(av2_scenes):
    pytest.importorskip("trackeval")
    scenes = [_prefix(s, 20) for s in av2_scenes]
    config = PerceptionConfig.preset("valeo4cast")
    per_log = evaluate_config_per_log(scenes, config)
    assert list(per_log) == [POOLED] + [s.scene_id for s in scenes]
    assert per_log[POOLED] == evaluate_config(scenes, config)
    # Scene 0 draws from default_rng([seed, 0]) alone or pooled: the same detections.
    assert per_log[scenes[0].scene_id] == evaluate_config(scenes[:1], config)
    for figures in per_log.values():
        assert set(figures) == {"CDS", "AP", "HOTA", "MOTA", "id_switches"}
        assert 0 < figures["CDS"] < 1 and 0 < figures["HOTA"] < 1


def _short_log(source, target, num_sweeps: int):
    """A copy of the AV2 log `source` holding its first `num_sweeps` annotated sweeps (the map
    and the poses linked, not copied)."""
    import pandas as pd

    target.mkdir()
    annotations = pd.read_feather(source / "annotations.feather")
    keep = np.sort(annotations["timestamp_ns"].unique())[:num_sweeps]
    annotations[annotations["timestamp_ns"].isin(keep)].reset_index(drop=True).to_feather(
        target / "annotations.feather"
    )
    (target / "city_SE3_egovehicle.feather").symlink_to(source / "city_SE3_egovehicle.feather")
    (target / "map").symlink_to(source / "map", target_is_directory=True)


def test_report_cli_prints_pooled_and_per_log_figures(capsys, av2_mini_dir, tmp_path):
    pytest.importorskip("v4c_env.worlds.synthetic")
    pytest.importorskip("trackeval")
    from v4c_env.cli import main

    logs = sorted(p for p in av2_mini_dir.iterdir() if (p / "annotations.feather").is_file())
    for log in logs:
        _short_log(log, tmp_path / log.name, 15)
    args = ["perception-report", "--presets", "oracle", "--scenes", "1", "--av2", str(tmp_path)]
    assert main(args + ["--sparsify", "0.5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    sources = {"synthetic", "av2", "av2-sparse"} | {f"{s}/{log.name}" for s in ("av2", "av2-sparse") for log in logs}
    assert set(report) == sources | {"lidar_points"}
    assert set(report["lidar_points"]) == sources - {"synthetic"}
    for source in sources:
        assert set(report[source]) == {"oracle"}
        assert set(report[source]["oracle"]) == {"CDS", "AP", "HOTA", "MOTA", "id_switches"}
        assert report[source]["oracle"]["CDS"] == 1.0 and report[source]["oracle"]["HOTA"] > 0.8
    points = report["lidar_points"]
    assert points["av2"]["boxes"] == sum(points[f"av2/{log.name}"]["boxes"] for log in logs)
    pairs = [("av2", "av2-sparse")] + [(f"av2/{log.name}", f"av2-sparse/{log.name}") for log in logs]
    for dense_key, sparse_key in pairs:
        dense, sparse = points[dense_key], points[sparse_key]
        assert sparse["median_points"] < dense["median_points"]
        assert sparse["zero_point_fraction"] > dense["zero_point_fraction"]
        assert sparse["boxes"] == dense["boxes"]
    table = format_table(report)
    assert f"av2-sparse/{logs[0].name}  (median" in table and "lidar_points" not in table


def test_report_rejects_unknown_presets(capsys):
    from v4c_env.cli import main

    assert parse_presets("clean, oracle,clean") == ("clean", "oracle")
    with pytest.raises(ValueError, match="valid presets"):
        parse_presets("clean,perfect")
    assert main(["perception-report", "--presets", "perfect"]) == 2
    assert "valid presets: oracle, clean, valeo4cast, noisy, severe" in capsys.readouterr().err
    table = format_table(
        {
            "av2": {"oracle": {"CDS": 1.0, "AP": 1.0, "HOTA": float("nan"), "MOTA": 0.5, "id_switches": 3}},
            "lidar_points": {"av2": {"median_points": 8.0, "zero_point_fraction": 0.174, "boxes": 11364}},
        }
    )
    assert "oracle" in table and "nan" in table and "id_switches" in table
    assert "median 8 points per box, 17.4 % without a point, 11364 boxes" in table
    assert "lidar_points" not in table
