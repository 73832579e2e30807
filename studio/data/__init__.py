"""Datasets: loaders for the supported multi-view layouts and the in-memory :class:`Dataset`."""

from studio.data.bbox import estimate_bbox, mask_coverage
from studio.data.dataset import Dataset, DatasetError
from studio.data.loaders import SUPPORTED_LAYOUTS, detect_format, load_dataset

__all__ = [
    "Dataset",
    "DatasetError",
    "SUPPORTED_LAYOUTS",
    "detect_format",
    "estimate_bbox",
    "load_dataset",
    "mask_coverage",
]
