"""Datasets: depth EXR files, WebDataset shards (writer and reader), statistics and contact sheets."""
