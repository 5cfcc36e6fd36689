"""Cluster classification at run time: paper 001's Random Forest, run by onnxruntime.

Why ONNX (exported with skl2onnx) and not a pickled scikit-learn model, for the Jetson:

- the appliance needs only onnxruntime, already a runtime dependency (aarch64 and JetPack
  wheels exist); scikit-learn and skl2onnx are needed on the training machine only;
- a pickle is tied to the exact scikit-learn (and numpy) version that wrote it and executes
  code when loaded; an ONNX file is a versioned, declarative graph that any onnxruntime of a
  recent enough opset runs, so the shipped model survives upgrades on either side;
- the ONNX file carries its own metadata (class names, feature names, the feature-schema
  version, the training summary), so a model trained on other features is refused on load
  instead of silently producing wrong classes;
- TreeEnsembleClassifier runs in C++ on one thread in well under a millisecond for a frame's
  clusters, which is what paper 001's 9-12 ms budget for the whole detection needs.

A tree ensemble gains nothing from a GPU, so the default provider is the CPU; a list of
providers may still be given (the first available is used, the CPU is the fallback).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge.errors import EdgeError
from edge.perception.features import FEATURE_NAMES, N_FEATURES, SPATIAL_FEATURES, batch_features

_LOG = logging.getLogger(__name__)

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "lidar_rf.onnx"  # 17 features
FULL_MODEL = DEFAULT_MODEL.with_name("lidar_rf19.onnx")  # all 19, Moran's I and Geary's C too
FEATURE_K = 8  # k of the k-NN weights behind Moran's I and Geary's C
# Bump when the meaning of any feature changes (not only its name): old models are refused.
FEATURE_SCHEMA_VERSION = 1
META_CLASSES = "edge.classes"
META_FEATURES = "edge.feature_names"
META_SCHEMA = "edge.feature_schema"
META_TRAINING = "edge.training"


def feature_schema(names: Sequence[str] = FEATURE_NAMES, k: int = FEATURE_K,
                   version: int = FEATURE_SCHEMA_VERSION) -> str:
    """The id a model is trained against: version, k-NN k and a hash of the feature names."""
    digest = hashlib.sha1(",".join(names).encode()).hexdigest()[:12]
    return f"paper001-cluster-features/v{version}/k{k}/{len(names)}:{digest}"


class ModelError(EdgeError):
    """The classifier model file is missing, unreadable, or made for other features."""


class HasPoints(Protocol):
    """A cluster: its body-frame points and their intensities (read-only is enough)."""

    @property
    def xyz(self) -> np.ndarray: ...

    @property
    def intensity(self) -> np.ndarray: ...


class ClusterClassifier:
    """Load once, then ``predict`` the class of every cluster of a frame."""

    def __init__(self, path: str | Path = DEFAULT_MODEL,
                 providers: Sequence[str] = ("CPUExecutionProvider",),
                 threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except OSError as err:
            raise ModelError(f"classifier model {self.path}: cannot read it ({err})") from None
        available = ort.get_available_providers()
        chosen = [p for p in providers if p in available]
        if not chosen:
            _LOG.warning("classifier: none of the providers %s is available (have %s); "
                         "falling back to CPUExecutionProvider", list(providers), available)
            chosen = ["CPUExecutionProvider"]
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self._sess = ort.InferenceSession(data, sess_options=opts, providers=chosen)
        except Exception as err:  # onnxruntime raises its own untyped errors
            raise ModelError(f"classifier model {self.path} is truncated or corrupt "
                             f"({len(data)} bytes): {str(err).splitlines()[0][:200]}"
                             ) from None
        self.providers = self._sess.get_providers()
        meta = self._sess.get_modelmeta().custom_metadata_map
        self.classes, self.feature_names, self.training = self._check(meta)
        self._columns = [FEATURE_NAMES.index(n) for n in self.feature_names]
        self.spatial = any(n in SPATIAL_FEATURES for n in self.feature_names)
        self._input = self._sess.get_inputs()[0].name
        outs = [o.name for o in self._sess.get_outputs()]
        self._prob_output = "probabilities" if "probabilities" in outs else outs[-1]

    def _check(self, meta: dict[str, str]) -> tuple[list[str], list[str], dict[str, Any]]:
        missing = [k for k in (META_CLASSES, META_FEATURES, META_SCHEMA) if k not in meta]
        if missing:
            raise ModelError(f"classifier model {self.path} lacks metadata {missing}: it was "
                             "not written by `edge train-classifier`")
        try:
            classes = [str(c) for c in json.loads(meta[META_CLASSES])]
            names = [str(c) for c in json.loads(meta[META_FEATURES])]
            training = json.loads(meta.get(META_TRAINING, "{}"))
        except (ValueError, TypeError) as err:
            raise ModelError(f"classifier model {self.path}: bad metadata ({err})") from None
        # any of this build's features, in their order (the 17 without the spatial pair)
        if not names or names != [n for n in FEATURE_NAMES if n in names]:
            raise ModelError(f"classifier model {self.path} expects features {names}, this "
                             f"build computes {list(FEATURE_NAMES)} (or some of them, in "
                             "that order)")
        want = feature_schema(names)
        if meta[META_SCHEMA] != want:
            raise ModelError(
                f"classifier model {self.path} was trained on feature schema "
                f"{meta[META_SCHEMA]!r}, this build computes {want!r}: retrain it with "
                "`edge train-classifier`")
        if not classes:
            raise ModelError(f"classifier model {self.path} names no classes")
        return classes, names, training

    def predict_features(self, X: np.ndarray) -> np.ndarray:
        """Class probabilities (M, n_classes) of feature rows: all of ``FEATURE_NAMES``
        (M, 19), or the model's own columns (M, len(feature_names))."""
        X = np.asarray(X)
        if X.size == 0:
            return np.zeros((0, len(self.classes)), np.float32)
        X = X.reshape(1, -1) if X.ndim == 1 else X
        width = X.shape[-1] if X.ndim == 2 else 0
        if width == N_FEATURES and len(self._columns) != N_FEATURES:
            X = X[:, self._columns]
        elif width != len(self.feature_names):
            raise ValueError(f"feature rows of width {width}: this model takes "
                             f"{N_FEATURES} (all) or its {len(self.feature_names)}")
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.shape[0] == 0:
            return np.zeros((0, len(self.classes)), np.float32)
        X = np.nan_to_num(X, nan=0.0, posinf=0.0, neginf=0.0)
        (prob,) = self._sess.run([self._prob_output], {self._input: X})
        return np.asarray(prob, dtype=np.float32)

    def predict(self, clusters: Sequence[HasPoints]) -> tuple[list[str], list[float]]:
        """The most probable class of each cluster and its probability."""
        if not clusters:
            return [], []
        X = batch_features([(c.xyz, c.intensity) for c in clusters], k=FEATURE_K,
                           spatial=self.spatial)
        prob = self.predict_features(X)
        best = prob.argmax(axis=1)
        return ([self.classes[i] for i in best],
                [float(p) for p in prob[np.arange(len(best)), best]])
