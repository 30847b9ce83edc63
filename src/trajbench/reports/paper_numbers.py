"""The seed paper's numbers, as data, so every table can show them beside ours.

Everything here is *reported by the paper* ("On Improving Multimodal Pedestrian
Trajectory Prediction with CVAE: A Study on Benchmark and Robot Data", the seed paper in
``shared/seed/``), transcribed from its LaTeX source. None of it was measured by
trajbench; report writers must label it as reported (``REPORTED_SUFFIX``).

Table I's column order in the paper is ETH, HOTEL, ZARA1, ZARA2, UNIV, AVG; here every
row is a mapping keyed by trajbench's scene names (``SCENES`` plus ``"avg"``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

SOURCE = (
    "On Improving Multimodal Pedestrian Trajectory Prediction with CVAE: "
    "A Study on Benchmark and Robot Data (seed paper)"
)
REPORTED_SUFFIX = "(reported)"
SCENES: tuple[str, ...] = ("eth", "hotel", "zara1", "zara2", "univ")
AVG = "avg"
SCENE_LABELS: Mapping[str, str] = MappingProxyType({k: k.upper() for k in (*SCENES, AVG)})


@dataclass(frozen=True)
class ReportedAdeFde:
    """One row of the paper's Table I: best-of-20 ADE/FDE (m) per scene and AVG."""

    label: str
    cite: str
    ade: Mapping[str, float]
    fde: Mapping[str, float]
    group: str = "literature"
    note: str = ""


def _row(
    label: str, cite: str, cells: tuple[tuple[float, float], ...], group: str, note: str = ""
) -> ReportedAdeFde:
    keys = (*SCENES, AVG)
    if len(cells) != len(keys):
        raise ValueError(f"{label}: {len(cells)} cells, expected {len(keys)}")
    ade = MappingProxyType({k: a for k, (a, _) in zip(keys, cells, strict=True)})
    fde = MappingProxyType({k: f for k, (_, f) in zip(keys, cells, strict=True)})
    return ReportedAdeFde(label, cite, ade, fde, group, note)


# Table I ("tab:compare"), in the paper's row order. Cells: (ADE, FDE) for
# ETH, HOTEL, ZARA1, ZARA2, UNIV, AVG.
TABLE1: tuple[ReportedAdeFde, ...] = (
    _row(
        "S-LSTM",
        "alahi2016social",
        ((1.09, 2.35), (0.79, 1.76), (0.47, 1.00), (0.56, 1.17), (0.67, 1.40), (0.72, 1.54)),
        "literature",
    ),
    _row(
        "S-GAN-P",
        "gupta2018social",
        ((0.87, 1.62), (0.67, 1.37), (0.35, 0.68), (0.42, 0.84), (0.76, 1.52), (0.61, 1.21)),
        "literature",
    ),
    _row(
        "Sophie",
        "sadeghian2019sophie",
        ((0.70, 1.43), (0.76, 1.67), (0.30, 0.63), (0.38, 0.78), (0.54, 1.24), (0.54, 1.15)),
        "literature",
    ),
    _row(
        "CGNS",
        "li2019conditional",
        ((0.62, 1.40), (0.70, 0.93), (0.32, 0.59), (0.35, 0.71), (0.48, 1.22), (0.49, 0.97)),
        "literature",
    ),
    _row(
        "Social-BiGAT",
        "kosaraju2019social",
        ((0.69, 1.29), (0.49, 1.01), (0.30, 0.62), (0.36, 0.75), (0.55, 1.32), (0.48, 1.00)),
        "literature",
    ),
    _row(
        "AST-GNN",
        "zhou2021ast",
        ((0.66, 1.02), (0.37, 0.61), (0.32, 0.52), (0.28, 0.45), (0.46, 0.83), (0.42, 0.69)),
        "literature",
    ),
    _row(
        "Social-STGCNN, original paper",
        "mohamed2020social",
        ((0.64, 1.11), (0.49, 0.85), (0.34, 0.53), (0.30, 0.48), (0.44, 0.79), (0.44, 0.75)),
        "seed",
        "numbers of the Social-STGCNN paper, as quoted by the seed paper",
    ),
    _row(
        "Social-STGCNN, official checkpoints",
        "seed paper",
        ((0.74, 1.23), (0.41, 0.68), (0.33, 0.52), (0.30, 0.48), (0.49, 0.91), (0.45, 0.76)),
        "seed",
        "the seed paper's run of the public Social-STGCNN code and pretrained models",
    ),
    _row(
        "CVAE z_len=20",
        "seed paper",
        ((0.73, 0.93), (0.40, 0.55), (0.34, 0.44), (0.31, 0.41), (0.47, 0.69), (0.45, 0.60)),
        "seed",
        "the seed paper's model",
    ),
)


@dataclass(frozen=True)
class ReportedLatentRow:
    """One row of the paper's Table II (ETH, inference on an A100)."""

    label: str
    params_text: str  # as printed in the paper
    params: int  # params_text read as a number (rounded, as the paper rounds)
    inference_s: float  # "Inference time (s)", per step
    eth_ade: float
    eth_fde: float


# Table II ("tab:z_size"). The paper prints "24.6k" for z 20; the count is the same unit.
TABLE2: Mapping[str, ReportedLatentRow] = MappingProxyType(
    {
        "social_stgcnn": ReportedLatentRow("Social-STGCNN", "7.6K", 7600, 0.0011, 0.64, 1.11),
        "z10": ReportedLatentRow("CVAE z_len=10", "18.5K", 18500, 0.0022, 0.79, 1.10),
        "z20": ReportedLatentRow("CVAE z_len=20", "24.6K", 24600, 0.0024, 0.73, 0.93),
        "z30": ReportedLatentRow("CVAE z_len=30", "30.8K", 30800, 0.0025, 0.86, 1.07),
    }
)
TABLE2_MACHINE = "A100 GPU in Google Colab"
# The text (section V) says "The best model achieves an inference time of 0.0022 seconds
# per step" while Table II prints 0.0024 for z 20; both are kept, the table value is used.
TABLE2_TEXT_INFERENCE_Z20_S = 0.0022


# Table III ("tab:encoder_compare"), in the ``encoder_summary()`` shape that
# ``tables.encoder_table`` renders.
TABLE3: Mapping[str, Mapping[str, object]] = MappingProxyType(
    {
        "prior": MappingProxyType(
            {
                "input": "Past trajectories",
                "gcn_layers": 3,
                "tcn_layers": 3,
                "dropout": False,
                "noise": False,
                "role": "Conditional prior",
            }
        ),
        "recognition": MappingProxyType(
            {
                "input": "Past + future trajectories",
                "gcn_layers": 2,
                "tcn_layers": 2,
                "dropout": True,
                "noise": True,
                "role": "Approximate posterior",
            }
        ),
    }
)

# The robot table ("tab:robot"): the authors' own robot data (JKU Linz campus, not public),
# pretrained ETH/UCY models without fine-tuning. Different data from trajbench's PAMELA set.
ROBOT: Mapping[str, tuple[float, float]] = MappingProxyType(
    {"Social-STGCNN": (0.98, 1.55), "CVAE": (1.01, 1.29)}
)
ROBOT_DATA = "the authors' robot-collected set (JKU Linz campus), not public"
