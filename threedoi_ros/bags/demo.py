"""`bag demo`: the whole loop on data shipped with the repository, so that a new user sees it work
in one command: the test photos' hand-made annotations written in the authors' layout, packed into
a bag, replayed through a node, scored and reported.

OUT/bag is the input bag and OUT/results the report with its recording; running the demo again
replaces both (and nothing else).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

from threedoi_ros.dataset import load_split, write_demo_datasets

from .evaluate import EvalOptions, EvalOutcome, evaluate
from .pack import PackResult, pack_split

SOURCE_DATA = Path(__file__).resolve().parents[1] / "test" / "data"  # annotations.json and images/
DATASETS = ("3doi_v1", "whirl")


def default_data() -> Path:
    """The shipped data: installed with the package (share/threedoi_ros/demo), else the source tree's."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        installed = Path(get_package_share_directory("threedoi_ros")) / "demo"
    except PackageNotFoundError:
        return SOURCE_DATA
    return installed if (installed / "annotations.json").is_file() else SOURCE_DATA


def run_demo(
    checkpoint: str,
    out: Path,
    *,
    command: Sequence[str] | str,
    dataset: str = "3doi_v1",
    data: Path | None = None,
    precision: str = "fp32",
    timeout_s: float = 60.0,
    env: Mapping[str, str] = os.environ,
) -> tuple[PackResult, EvalOutcome]:
    data = data or default_data()
    annotations, photos = data / "annotations.json", data / "images"
    if not annotations.is_file() or not photos.is_dir():
        raise ValueError(
            f"demo data: {data} has no annotations.json and images/ (the repository's test/data); pass --data"
        )
    if dataset not in DATASETS:
        raise ValueError(f"dataset: expected one of {', '.join(DATASETS)}, got {dataset!r}")
    with tempfile.TemporaryDirectory(prefix="threedoi_demo_") as root:
        written = write_demo_datasets(annotations, photos, root)
        if (dataset, "test") not in written:
            raise ValueError(f"demo data: {annotations} has no {dataset}/test split")
        packed = pack_split(load_split(root, dataset, "test"), out / "bag", replace=True)
    options = EvalOptions(
        bag=packed.path, out=out / "results", checkpoint=checkpoint, precision=precision, timeout_s=timeout_s
    )
    return packed, evaluate(options, command, env)
