"""Datasets: depth EXR files, WebDataset shards (writer and reader), statistics and contact sheets.

`wds_decode` and `decode_depth_exr` are the two names a user of another loader needs.
"""

from .exr import decode_depth_exr, read_depth_exr
from .shards import DatasetReader, wds_decode

__all__ = ["DatasetReader", "decode_depth_exr", "read_depth_exr", "wds_decode"]
