"""The cluster classifier: the labelled set from the simulator, the shipped ONNX model on
held-out scenarios, refusal of damaged or foreign models, and a train/export round trip."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from edge.perception.classifier import (
    DEFAULT_MODEL,
    FULL_MODEL,
    META_FEATURES,
    META_SCHEMA,
    ClusterClassifier,
    ModelError,
    feature_schema,
)
from edge.perception.dataset import (
    CLASSES,
    build_dataset,
    random_scenario,
    split_clusters,
)
from edge.perception.features import FEATURE_NAMES, LIGHT_FEATURES
from plugins.tools.train_classifier import render_xt32

HELD_OUT_SEED = 424242  # the shipped model was trained on seed 1


@dataclass
class Cluster:
    xyz: np.ndarray
    intensity: np.ndarray


def hand_made() -> dict:
    """Own ship still, heading north, flat sea: a ship broadside 60 m ahead, a buoy 25 m
    to starboard."""
    return {
        "origin": {"lat": 63.44, "lon": 10.4},
        "own_ship": {"heading_deg": 0.0},
        "water": {"wave_height_m": 0.0}, "spray": {"points_per_frame": 0},
        "targets": [
            {"id": "s", "class": "ship", "position": {"range": 60, "bearing_deg": 0},
             "course_deg": 90.0, "size": {"length": 40, "width": 8, "height": 12}},
            {"id": "b", "class": "buoy", "position": {"range": 25, "bearing_deg": 90}}],
        "devices": [{"sim": "hesai_xt32", "mount": {"x": 2.0, "z": -2.5}}],
    }


def test_dataset_labels_hand_made_scenario() -> None:
    (frame,) = render_xt32(hand_made(), 1)
    assert frame.classes == ("ship", "buoy")
    clusters = split_clusters(frame, min_points=10, voxel_m=0.2)
    assert [c for _, _, c in clusters] == ["ship", "buoy"]
    ship, buoy = clusters[0][0], clusters[1][0]
    # the ship's near side is 60 - 8 / 2 = 56 m ahead of the body origin, and it is seen
    # whole: 40 m from port to starboard; the buoy (radius 0.8 m) is 25 m to starboard
    assert 55.5 < ship[:, 0].min() < 56.5
    assert -20.5 < ship[:, 1].min() < -19.0
    assert 19.0 < ship[:, 1].max() < 20.5
    assert abs(np.median(buoy[:, 0])) < 1.0
    assert 24.0 < buoy[:, 1].min() < 24.5
    # the frame's water returns stay out of every cluster
    assert (frame.label == -2).any()
    assert sum(len(x) for x, _, _ in split_clusters(frame, 1)) == (frame.label >= 0).sum()

    def featurize(cl: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        return np.array([[len(x), x[:, 1].mean()] for x, _ in cl])

    sc2 = hand_made()
    sc2["targets"] = sc2["targets"][::-1]  # the labels follow the targets, not their order
    data = build_dataset(0, 2, 0, render_xt32, featurize, min_points=10,
                         scenarios=[hand_made(), sc2], progress=False)
    assert list(data.y) == ["ship", "buoy"] * 2 + ["buoy", "ship"] * 2
    assert list(data.groups) == [0, 0, 0, 0, 1, 1, 1, 1]
    assert np.all(data.X[data.y == "buoy", 1] > 20.0)
    assert np.all(data.n_points == data.X[:, 0])


def test_random_scenarios_cover_every_class() -> None:
    rng = np.random.default_rng(3)
    seen = [t["class"] for _ in range(60) for t in random_scenario(rng)["targets"]]
    assert set(seen) == set(CLASSES)
    ranges = [t["position"]["range"] for _ in range(60)
              for t in random_scenario(rng)["targets"]]
    assert min(ranges) >= 15.0
    assert max(ranges) <= 150.0


def test_random_scenarios_are_the_simulators_world() -> None:
    """The set is drawn around the simulator's own class reflectivities, with its hull
    finishes and fog, and every scenario is one the simulator accepts."""
    from edge.perception import dataset
    from simulators.runner import parse_scenario
    from simulators.world import DEFAULT_REFLECTIVITY

    assert dataset._REFLECTIVITY == DEFAULT_REFLECTIVITY
    rng = np.random.default_rng(7)
    scenarios = [random_scenario(rng) for _ in range(80)]
    for sc in scenarios:
        parse_scenario(sc)
    targets = [t for sc in scenarios for t in sc["targets"]]
    finishes = {(t["class"], t["surface"]) for t in targets}
    assert {("ship", "dark"), ("motor_boat", "wet"), ("ship", "matte")} <= finishes
    assert all(t["surface"] == "matte" for t in targets if t["class"] in ("quay", "buoy"))
    ships = [t["reflectivity"] for t in targets if t["class"] == "ship"]
    assert min(ships) >= 7.5  # 15 % x 0.5..6: dark steel to white paint
    assert max(ships) <= 90.0
    assert max(ships) > 40.0
    fog = [sc["visibility_m"] for sc in scenarios if sc["visibility_m"] is not None]
    assert 0 < len(fog) < len(scenarios) / 2
    assert all(300 <= v <= 3000 for v in fog)


def test_holdout_table_by_class_and_range() -> None:
    from edge.perception.training import format_holdout, holdout_table

    truth = ["ship", "ship", "ship", "buoy", "quay", "quay"]
    pred = ["ship", "quay", "ship", "buoy", "quay", "ship"]
    rng = [30.0, 110.0, 120.0, 20.0, 60.0, 140.0]
    t = holdout_table(np.array(truth), np.array(pred), np.array(rng))
    assert t["all"] == {"accuracy": round(4 / 6, 4), "n": 6}
    assert t["per_class"]["ship"] == {"accuracy": round(2 / 3, 4), "n": 3}
    assert list(t["per_class"]) == ["quay", "ship", "buoy"]  # CLASSES order
    assert t["per_range"] == {"0-50": {"accuracy": 1.0, "n": 2},
                              "50-100": {"accuracy": 1.0, "n": 1},
                              ">100": {"accuracy": round(1 / 3, 4), "n": 3}}
    assert t["per_class_range"]["buoy"][">100"] == {"accuracy": None, "n": 0}
    assert t["per_class_range"]["ship"][">100"] == {"accuracy": 0.5, "n": 2}
    text = format_holdout({"previous": t, "new": t})
    assert "previous" in text.splitlines()[0]
    assert "range >100 m" in text
    assert "buoy >100 m" not in text  # empty cells are not listed


@pytest.fixture(scope="module")
def model() -> ClusterClassifier:
    return ClusterClassifier(DEFAULT_MODEL)


def test_shipped_model_classifies_held_out_clusters(model: ClusterClassifier) -> None:
    assert model.classes == list(CLASSES)
    assert model.feature_names == list(LIGHT_FEATURES)
    assert model.training["hyperparameters"]["n_estimators"] == 128
    rng = np.random.default_rng(HELD_OUT_SEED)
    clusters, truth = [], []
    for _ in range(40):  # the honest XT32 loses dark and far hulls: ~2 clusters a scenario
        for frame in render_xt32(random_scenario(rng), 1):
            for xyz, inten, cls in split_clusters(frame, 20, 0.2):
                clusters.append(Cluster(xyz, inten))
                truth.append(cls)
    assert len(clusters) >= 80
    assert set(truth) == set(CLASSES)
    names, probs = model.predict(clusters)
    assert len(names) == len(probs) == len(clusters)
    assert all(0.0 < p <= 1.0 for p in probs)
    acc = np.mean(np.array(names) == np.array(truth))
    assert acc >= 0.90, f"held-out accuracy {acc:.3f}"
    assert model.predict([]) == ([], [])


def test_shipped_model_past_100_m(model: ClusterClassifier) -> None:
    """Past 100 m, where the XT32 sees a dark steel ship (15 %) as a few weak rows, the
    shipped model still names it; a model trained on brighter ships called it a quay.
    Every target has the simulator's class reflectivity, as in the fusion harness."""
    rng = np.random.default_rng(HELD_OUT_SEED + 1)
    clusters, truth = [], []
    for _ in range(40):
        sc = random_scenario(rng, range_m=(100.0, 120.0))
        for t in sc["targets"]:
            del t["reflectivity"]
        for frame in render_xt32(sc, 1):
            for xyz, inten, cls in split_clusters(frame, 20, 0.2):
                clusters.append(Cluster(xyz, inten))
                truth.append(cls)
    truth_a = np.array(truth)
    assert len(truth) >= 50
    assert (truth_a == "ship").sum() >= 8
    names = np.array(model.predict(clusters)[0])
    acc = float(np.mean(names == truth_a))
    ships = float(np.mean(names[truth_a == "ship"] == "ship"))
    assert acc >= 0.90, f"accuracy past 100 m {acc:.3f}"
    assert ships >= 0.85, f"ships past 100 m {ships:.3f}"


def test_truncated_model_is_refused(tmp_path: Path) -> None:
    data = DEFAULT_MODEL.read_bytes()
    bad = tmp_path / "cut.onnx"
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(ModelError, match="truncated or corrupt"):
        ClusterClassifier(bad)
    with pytest.raises(ModelError, match="cannot read"):
        ClusterClassifier(tmp_path / "absent.onnx")


def test_model_of_another_feature_schema_is_refused(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(DEFAULT_MODEL))
    for p in m.metadata_props:
        if p.key == META_SCHEMA:
            assert p.value == feature_schema(LIGHT_FEATURES)
            p.value = feature_schema(LIGHT_FEATURES, version=0)
    other = tmp_path / "old.onnx"
    onnx.save(m, str(other))
    with pytest.raises(ModelError, match="feature schema"):
        ClusterClassifier(other)
    del m.metadata_props[:]
    onnx.save(m, str(other))
    with pytest.raises(ModelError, match="lacks metadata"):
        ClusterClassifier(other)
    m = onnx.load(str(DEFAULT_MODEL))  # features this build does not compute in this order
    for p in m.metadata_props:
        if p.key == META_FEATURES:
            p.value = json.dumps(list(reversed(LIGHT_FEATURES)))
    onnx.save(m, str(other))
    with pytest.raises(ModelError, match="expects features"):
        ClusterClassifier(other)


def test_the_default_model_skips_the_spatial_features_the_full_one_is_kept() -> None:
    """The shipped default is the 17-feature forest (no Moran's I, Geary's C: no k-d tree
    per cluster); the 19-feature one stays beside it, and both take full feature rows."""
    light, full = ClusterClassifier(DEFAULT_MODEL), ClusterClassifier(FULL_MODEL)
    assert light.feature_names == list(LIGHT_FEATURES)
    assert not light.spatial
    assert full.feature_names == list(FEATURE_NAMES)
    assert full.spatial
    X = np.random.default_rng(3).normal(size=(40, len(FEATURE_NAMES))).astype(np.float32)
    cols = [FEATURE_NAMES.index(n) for n in LIGHT_FEATURES]
    np.testing.assert_array_equal(light.predict_features(X), light.predict_features(X[:, cols]))
    with pytest.raises(ValueError, match="width"):
        light.predict_features(X[:, :5])
    # scored at training on the same held-out scenarios: within a point of the full forest
    a, b = light.training["holdout"], full.training["holdout"]
    assert a["dataset"] == b["dataset"]
    assert a["all"]["n"] == b["all"]["n"] > 1000
    assert a["all"]["accuracy"] >= b["all"]["accuracy"] - 0.01


def test_unavailable_provider_falls_back_to_cpu(caplog: pytest.LogCaptureFixture) -> None:
    clf = ClusterClassifier(DEFAULT_MODEL, providers=["NoSuchExecutionProvider"])
    assert clf.providers == ["CPUExecutionProvider"]
    assert "falling back" in caplog.text


def test_train_command_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("skl2onnx")
    from edge.plugins import build_registry
    from plugins.tools.train_classifier import add_train_command

    reg = build_registry(load_entry_points=False, builtins=("plugins.tools.train_classifier",))
    assert "train-classifier" in reg.commands
    ap = argparse.ArgumentParser()
    handler = add_train_command(ap.add_subparsers(dest="command"))
    out = tmp_path / "m.onnx"
    base = ["train-classifier", "--scenarios", "24", "--frames-per-scenario", "1", "--seed",
            "5", "--out", str(out), "--jobs", "1", "--folds", "2"]
    assert handler(ap.parse_args([*base, "--holdout-seed", "5"])) == 2
    assert "is the training seed" in capsys.readouterr().out
    assert not out.exists()
    args = ap.parse_args([*base, "--holdout-scenarios", "10", "--holdout-seed", "6",
                          "--compare", str(DEFAULT_MODEL)])
    assert handler(args) == 0
    printed = capsys.readouterr().out
    assert "previous" in printed
    assert "range >100 m" in printed
    clf = ClusterClassifier(out)
    held = clf.training["holdout"]
    assert held["dataset"]["seed"] == 6
    assert held["dataset"]["scenarios"] == 10
    assert held["all"]["n"] == sum(c["n"] for c in held["per_range"].values()) > 0
    assert 0.0 <= held["all"]["accuracy"] <= 1.0
    assert clf.training["dataset"]["scenarios"] == 24
    assert set(clf.classes) <= set(CLASSES)
    assert len(clf.classes) >= 3
    assert 0.0 <= clf.training["cv_accuracy_mean"] <= 1.0
    assert clf.feature_names == list(LIGHT_FEATURES)  # the default
    assert clf.training["features"] == list(LIGHT_FEATURES)
    probs = clf.predict_features(np.zeros((2, len(FEATURE_NAMES)), np.float32))
    assert probs.shape == (2, len(clf.classes))
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
