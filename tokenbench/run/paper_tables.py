"""The SToRM paper's published numbers (arXiv 2602.11656, /work/shared/paper/storm.tex, §IV), for the report.

These are the PAPER's numbers, measured on LangAuto in CARLA 0.9.10 with LLaVA-7B / TinyLLaVA-1.5B on an
RTX 4090 (means over three runs; ± is the paper's). They are shown beside ours, labelled, never mixed
into our columns: our driving proxy (highway-env) and our small LLMs make absolute values incomparable;
only orderings and ratios can be compared. Keys are our reducer ids.
"""

from __future__ import annotations

from dataclasses import dataclass

SOURCE = "SToRM paper (arXiv 2602.11656), LangAuto on CARLA, RTX 4090; not comparable in absolute terms"


@dataclass(frozen=True)
class Metric:
    mean: float
    std: float | None = None

    def __str__(self) -> str:
        return f"{self.mean:g}" if self.std is None else f"{self.mean:g} ± {self.std:g}"


@dataclass(frozen=True)
class DrivingRow:
    ds: Metric
    rc: Metric
    is_: Metric


@dataclass(frozen=True)
class EfficiencyRow:
    visual_tokens: int
    tflops: float
    memory_gb: float
    fps: float


def _d(ds: float, rc: float, is_: float, sds: float | None = None, src: float | None = None,
       sis: float | None = None) -> DrivingRow:
    return DrivingRow(Metric(ds, sds), Metric(rc, src), Metric(is_, sis))


# Table I (tab:main_result), LangAuto-Long. "LMDrive" = LLaVA + Q-Former reduction (our `qformer`).
TABLE1: dict[str, dict[str, tuple[DrivingRow, EfficiencyRow]]] = {
    "LLaVA-7B": {
        "all": (_d(44.0, 56.5, 0.82, 2.2, 3.8, 0.02), EfficiencyRow(3000, 30.80, 16.20, 4)),
        "qformer": (_d(36.2, 46.5, 0.81, 2.3, 4.3, 0.03), EfficiencyRow(120, 1.04, 14.10, 24)),
        "storm": (_d(44.2, 56.8, 0.82, 2.5, 3.3, 0.02), EfficiencyRow(120, 1.02, 14.10, 25)),
    },
    "TinyLLaVA-1.5B": {
        "all": (_d(39.6, 48.7, 0.82, 2.1, 4.0, 0.03), EfficiencyRow(1800, 2.65, 3.70, 6)),
        "qformer": (_d(30.9, 39.5, 0.82, 2.6, 4.1, 0.01), EfficiencyRow(120, 0.18, 3.30, 34)),
        "storm": (_d(40.8, 49.3, 0.84, 1.9, 3.5, 0.01), EfficiencyRow(120, 0.16, 3.30, 36)),
    },
}

# Table II (tab:langauto_short): LangAuto-Short and -Tiny, no ±. Track ids are ours.
TABLE2: dict[str, dict[str, dict[str, DrivingRow]]] = {
    "LLaVA-7B": {
        "qformer": {"short": _d(50.6, 60.0, 0.84), "tiny": _d(66.5, 77.9, 0.85)},
        "storm": {"short": _d(64.5, 74.7, 0.88), "tiny": _d(78.8, 86.9, 0.92)},
    },
    "TinyLLaVA-1.5B": {
        "qformer": {"short": _d(43.2, 56.1, 0.83), "tiny": _d(60.5, 74.9, 0.86)},
        "storm": {"short": _d(55.4, 65.4, 0.86), "tiny": _d(75.0, 82.1, 0.94)},
    },
}
# Table I's LangAuto-Long rows complete Table II's per-track view.
for _llm, _rows in TABLE2.items():
    for _rid in _rows:
        _rows[_rid]["long"] = TABLE1[_llm][_rid][0]

# Table III (tab:token_reduction_comparison): LLaVA-7B, LangAuto-Long, 120 visual tokens.
TABLE3: dict[str, DrivingRow] = {
    "random": _d(24.3, 36.2, 0.75, 1.8, 2.2, 0.02),
    "tome": _d(28.4, 38.0, 0.75, 1.3, 1.9, 0.01),
    "prumerge": _d(30.7, 39.6, 0.80, 2.6, 2.9, 0.03),
    "divprune": _d(31.5, 39.8, 0.79, 2.0, 2.7, 0.01),
    "visionzip": _d(34.7, 44.3, 0.78, 2.2, 2.5, 0.02),
    "qformer": _d(36.2, 46.5, 0.81, 2.3, 4.3, 0.03),
    "hired": _d(36.6, 46.7, 0.80, 2.3, 4.0, 0.01),
    "hicom": _d(37.5, 49.5, 0.78, 2.5, 3.8, 0.02),
    "storm": _d(44.2, 56.8, 0.82, 2.5, 3.3, 0.02),
}

# Table IV (tab:score_predictor_comparison): predictor designs, with the predictor's GFLOPs.
TABLE4: dict[str, tuple[DrivingRow, float]] = {
    "storm-transformer-nowindow": (_d(46.1, 59.8, 0.82), 11.3),
    "storm-transformer": (_d(45.0, 58.1, 0.80), 5.4),
    "storm-nowindow": (_d(45.7, 59.6, 0.81), 6.2),
    "storm": (_d(44.2, 56.8, 0.82), 2.1),
}
TABLE4_LABELS: dict[str, str] = {
    "storm-transformer-nowindow": "Transformer, no window",
    "storm-transformer": "Transformer, sliding window",
    "storm-nowindow": "MLP-Mixer, no window",
    "storm": "MLP-Mixer, sliding window (SToRM)",
}

# Table V (tab:ACM_variants): token reduction schemes in ACM.
TABLE5: dict[str, DrivingRow] = {
    "storm-anchors": _d(41.8, 53.6, 0.83),
    "storm-soft": _d(40.1, 51.2, 0.80),
    "storm": _d(44.2, 56.8, 0.82),
}
TABLE5_LABELS: dict[str, str] = {
    "storm-anchors": "Only anchor tokens",
    "storm-soft": "Soft merging",
    "storm": "Hard merging (SToRM)",
}

# Table VI (tab:window_big_o): complexity of token mixing, as the paper states it.
TABLE6: dict[str, str] = {
    "storm-nowindow": "O(D (TN)^2)",
    "storm": "O(D (2l+1)^2 (T/kappa) N^2)",
}
