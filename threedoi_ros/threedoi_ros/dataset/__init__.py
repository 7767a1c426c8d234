"""The authors' 3DOI / WHIRL annotation layout: reading, checking, writing, and ground truth in the model frame."""

from .annotation import DatasetError, ImageAnnotation, Instance, image_source, parse_entry, parse_instance
from .demo import synthetic_room_depth, write_demo_datasets
from .groundtruth import (
    InstanceGroundTruth,
    affordance_map,
    depth_to_model_frame,
    draw_gaussian,
    gaussian_kernel,
    polygon_mask,
    rasterize,
)
from .layout import (
    DatasetImage,
    DatasetSplit,
    DepthFiles,
    DepthGroundTruth,
    SplitImage,
    image_folder,
    load_split,
    omnidata_files,
    read_depth,
    read_image,
    write_depth,
    write_split,
)

__all__ = [
    "DatasetError",
    "DatasetImage",
    "DatasetSplit",
    "DepthFiles",
    "DepthGroundTruth",
    "ImageAnnotation",
    "Instance",
    "InstanceGroundTruth",
    "SplitImage",
    "affordance_map",
    "depth_to_model_frame",
    "draw_gaussian",
    "gaussian_kernel",
    "image_folder",
    "image_source",
    "load_split",
    "omnidata_files",
    "parse_entry",
    "parse_instance",
    "polygon_mask",
    "rasterize",
    "read_depth",
    "read_image",
    "synthetic_room_depth",
    "write_demo_datasets",
    "write_depth",
    "write_split",
]
