"""The ``edge bench`` studies: RFE and truncation cores on small data with known answers."""

from __future__ import annotations

import argparse
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("sklearn")
pytest.importorskip("matplotlib")

from edge.perception.dataset import ClusterSet  # noqa: E402
from edge.perception.features import FEATURE_NAMES  # noqa: E402
from plugins.tools.studies import rfe, truncation  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path: Path) -> bool:
    data = path.read_bytes()
    return data[:8] == PNG_MAGIC and data[12:16] == b"IHDR" and data[-8:-4] == b"IEND"


def _box(length: float, rng: np.random.Generator, n: int = 400, yaw: float = 0.6
         ) -> tuple[np.ndarray, np.ndarray]:
    p = rng.uniform([0, -0.5, -0.5], [length, 0.5, 0.5], size=(n, 3))
    c, s = np.cos(yaw), np.sin(yaw)
    p = p @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [20.0, 5.0, 0.0]
    return p.astype(np.float32), rng.uniform(10, 200, n).astype(np.float32)


def _planted_set(rng: np.random.Generator, n: int = 240, planted: int = 4) -> ClusterSet:
    y = np.array(["quay", "motor_boat", "ship"])[rng.integers(0, 3, n)]
    X = rng.normal(size=(n, len(FEATURE_NAMES))).astype(np.float32)
    code = np.searchsorted(np.array(["motor_boat", "quay", "ship"]), y)
    X[:, planted] = code * 3.0 + rng.normal(scale=0.3, size=n)
    return ClusterSet(X, y, np.arange(n) // 6, np.full(n, 100), np.full(n, 50.0))


def test_rfe_keeps_the_planted_feature_and_plots(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    data = _planted_set(rng)
    timing = [_box(5.0, rng, 80) for _ in range(3)]
    res = rfe.rfe_study(data, timing, folds=3, trees=(16,), repeats=1, verbose=False)
    order = res["elimination_order"]
    assert sorted(order) == sorted(FEATURE_NAMES)
    assert order[-1] == FEATURE_NAMES[4]  # the informative one survives every elimination
    rows = res["rows"]
    assert [r["n_features"] for r in rows] == list(range(19, 0, -1))
    assert rows[-1]["features"] == [FEATURE_NAMES[4]]
    assert rows[-1]["accuracy"]["16"]["mean"] > 0.95
    for r in rows:  # the timing used is the one the kept set needs
        assert r["spatial"] == bool({"moran_i", "geary_c"} & set(r["features"]))
        assert r["dropped_next"] in r["features"]
        assert len(r["features"]) == r["n_features"]
    assert "next dropped" in rfe.format_table(res)
    png = rfe.plot(res, tmp_path / "rfe.png")
    assert _is_png(png)


def test_elimination_order_drops_noise_first() -> None:
    rng = np.random.default_rng(0)
    n = 200
    y = rng.integers(0, 2, n)
    X = np.column_stack([rng.normal(size=n), y + rng.normal(scale=0.2, size=n),
                         rng.normal(size=n)])
    assert rfe.elimination_order(X, y, n_trees=16)[-1] == 1


def test_truncate_pc1_keeps_the_share_from_either_end() -> None:
    rng = np.random.default_rng(1)
    xyz, t = _box(10.0, rng, 2000)
    axis = np.array([np.cos(0.6), np.sin(0.6), 0.0])
    s = (xyz - xyz.mean(axis=0)) @ axis
    for from_low in (True, False):
        cut, ct = truncation.truncate_pc1(xyz, t, 0.3, from_low)
        sc = (cut - xyz.mean(axis=0)) @ axis
        assert np.ptp(sc) == pytest.approx(3.0, abs=0.1)
        assert len(cut) == pytest.approx(600, rel=0.15)
        assert len(ct) == len(cut)
        # the part kept is one end: it contains one extreme of the whole cluster
        ends = {round(float(sc.min()), 4), round(float(sc.max()), 4)}
        assert ends & {round(float(s.min()), 4), round(float(s.max()), 4)}
    whole, wt = truncation.truncate_pc1(xyz, t, 1.0)
    assert np.array_equal(whole, xyz)
    assert np.array_equal(wt, t)


class _LengthClassifier:
    """'long' when lambda1 (variance along PC1) says the cluster is over 4.5 m long."""

    classes = ["long", "short"]

    def predict_features(self, X: np.ndarray) -> np.ndarray:
        long_ = X[:, 0] > 4.5 ** 2 / 12.0
        return np.column_stack([long_, ~long_]).astype(np.float32)


def test_truncation_first_failure_is_the_known_level(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    clusters = [(*_box(10.0, rng, 3000), "long") for _ in range(4)]
    clusters += [(*_box(3.0, rng, 500), "short") for _ in range(2)]
    res = truncation.truncation_study(clusters, _LengthClassifier())
    acc = {lv["kept_pct"]: lv["per_class"]["long"] for lv in res["levels"]}
    assert acc[100] == acc[50] == 1.0
    assert acc[40] == 0.0
    assert all(lv["per_class"]["short"] == 1.0 for lv in res["levels"])
    ff = res["first_failure"]
    assert ff["long"]["mean_first_failure_pct"] == pytest.approx(60.0)
    assert ff["long"]["confusion_class"] == "short"
    assert ff["short"]["never_failed"] == 2
    assert ff["short"]["mean_first_failure_pct"] is None
    assert "Table 15" in truncation.format_table(res)
    assert _is_png(truncation.plot(res, tmp_path / "truncation.png"))


def test_shipped_model_whole_clusters_give_the_plain_accuracy() -> None:
    pytest.importorskip("onnxruntime")
    from edge.perception.classifier import ClusterClassifier
    from plugins.tools.train_classifier import render_xt32

    clf = ClusterClassifier()
    clusters = truncation.held_out_clusters(4, 1, 4242, render_xt32, progress=False)
    assert len(clusters) >= 8
    names, _ = clf.predict([SimpleNamespace(xyz=x, intensity=t) for x, t, _ in clusters])
    plain = float(np.mean(np.array(names) == np.array([c for _, _, c in clusters])))
    res = truncation.truncation_study(clusters, clf, levels=(1.0, 0.5))
    assert res["levels"][0]["accuracy"] == plain
    assert plain >= 0.75


def test_bench_command_registers_and_reports_missing_modules(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from edge.cli import build_parser
    from edge.plugins import build_registry
    from plugins.tools import bench_command

    reg = build_registry(load_entry_points=False)  # bench is a built-in
    assert "bench" in [e.name for e in reg.commands]
    parser, handlers = build_parser(reg)
    args = parser.parse_args(["bench", "rfe", "--quick", "--trees", "64,128"])
    assert args.report == "rfe"
    assert args.quick
    assert args.trees == [64, 128]
    assert args.out == Path("bench/out")
    assert set(bench_command.REPORTS) >= {"rfe", "truncation", "clustering", "plan-view"}
    assert bench_command.load_report("truncation") is truncation.main
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "nonsense"])
    monkeypatch.setitem(bench_command.REPORTS, "rfe", ("plugins.tools.studies.no_such:main", ""))
    assert handlers["bench"](argparse.Namespace(report="rfe")) == 2
    assert "report 'rfe' is not available" in capsys.readouterr().err
